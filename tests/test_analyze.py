"""python -m taichi_slides.analyze: the JSON shape, pooling, several L, mu0*, and every bad input.

The run files are written through recorder.writer.RunWriter (the one writer) from synthetic
records with known exponents, so these tests need no engine and run in seconds.
"""
import hashlib
import json
import math
import subprocess
import sys

import h5py
import numpy as np
import pytest

from taichi_slides import analyze
from taichi_slides.config import ModelConfig, RunConfig
from taichi_slides.recorder.writer import RunWriter
from taichi_slides.schema import RECORD_FIELDS, TOTAL_FIELDS

TAU_S = 1.4   # P(size >= s) = s^(1 - TAU_S) exactly, floored Pareto


def synthetic_records(L, grains, rng, replicas=2):
    """Avalanches (60 % of grains) with exact cumulative size law, compact geometry
    (length ~ size^(2/3), width ~ size / length), outflow when they reach the bottom."""
    shape = (replicas, grains)
    aval = rng.random(shape) < 0.6
    size = np.floor((1 - rng.random(shape)) ** (-1 / (TAU_S - 1)))
    size = np.where(aval, np.minimum(size, L * L), 0).astype(np.int64)
    length = np.where(aval, np.minimum(L, np.ceil(size ** (2 / 3))), 0).astype(np.int64)
    width = np.where(aval, np.maximum(1, np.ceil(size / np.maximum(length, 1))), 0).astype(np.int64)
    out = np.where(length == L, 2 * width, 0).astype(np.int64)
    return {"duration": length, "size": size, "mass": size, "grains_moved": 2 * size,
            "outflow_bottom": out, "outflow_side": np.zeros(shape, np.int64), "length": length,
            "width": width}


def write_run(path, L=32, mu0=0.7, seed=1, grains=20_000, fields=RECORD_FIELDS, boundary="open", quiet=False):
    """quiet: every grain is recorded but nothing topples (all records 0)."""
    rng = np.random.default_rng(seed)
    model = ModelConfig(L=L, mu0=mu0, boundary=boundary)
    run = RunConfig(grains=grains, replicas=2, seed=seed, record=tuple(fields) or ()).to_dict()
    w = RunWriter.create(str(path), model, run, "test", tuple(fields), maps=False)
    recs = synthetic_records(L, grains, rng)
    if quiet:
        recs = {k: np.zeros_like(v) for k, v in recs.items()}
    if fields and grains:
        w.append_records({k: recs[k] for k in fields})
    heights = rng.integers(0, 2, (2, L, L)).astype(np.int32)
    totals = {k: np.zeros(2, np.int64) for k in TOTAL_FIELDS}
    w.checkpoint({"heights": heights, "grains": np.full(2, grains, np.int64), "totals": totals,
                  "start_totals": totals, "recorded": grains, "target": grains,
                  "transient_done": True}, summary={})
    w.commit("complete")
    return str(path)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("analyze")
    files = {
        "a": write_run(d / "a.h5", seed=1),
        "b": write_run(d / "b.h5", seed=2),
        "a_again": write_run(d / "a_again.h5", seed=1),
        "L16": write_run(d / "L16.h5", L=16, seed=3),
        "L64": write_run(d / "L64.h5", L=64, seed=4),
        "mu05": write_run(d / "mu05.h5", mu0=0.5, seed=5),
        "mu03": write_run(d / "mu03.h5", mu0=0.3, seed=6),
        "size_only": write_run(d / "size_only.h5", seed=7, fields=("size",)),
        "empty": write_run(d / "empty.h5", seed=8, grains=0),
        "quiet": write_run(d / "quiet.h5", seed=9, grains=500, quiet=True),
    }
    (d / "notes.txt").write_text("not a run\n")
    files["text"] = str(d / "notes.txt")
    with h5py.File(d / "other.h5", "w") as f:
        f["x"] = np.arange(3)
    files["other_h5"] = str(d / "other.h5")
    return files


def cli(*args):
    return analyze.main([str(a) for a in args])


def json_of(capsys, *args):
    assert cli(*args, "--json") == 0
    out = capsys.readouterr().out
    return json.loads(out)


E_KEYS = {"tau", "stat", "sys", "error", "xmin", "xmax", "n", "crossover", "small"}
V_KEYS = {"value", "stat", "sys", "error"}


def test_json_shape_and_pooling(runs, capsys):
    one = json_of(capsys, runs["a"])
    both = json_of(capsys, runs["a"], runs["b"])
    assert set(both["exponents"]) == {"duration", "size", "mass", "length", "outflow"}
    for name, e in both["exponents"].items():
        assert E_KEYS <= set(e), name
        assert e["error"] == pytest.approx(math.hypot(e["stat"], e["sys"]))
        assert e["xmin"] < e["xmax"] and e["n"] > 0
        if e["small"] is not None:
            assert {"tau", "stat", "sys", "error", "xmin", "xmax", "n"} <= set(e["small"])
    for v in (both["D_par"], both["zeta"], both["outflow"]["mean_interval"], both["outflow"]["mean_current"],
              both["state"]["mean_height"], both["state"]["mean_slope"]):
        assert V_KEYS <= set(v) and v["error"] == pytest.approx(math.hypot(v["stat"], v["sys"]))
    assert "moments" not in both
    eff = both["exponents"]["size"]["effective"]
    assert len(eff["x"]) == len(eff["tau"]) == len(eff["stat"]) > 3
    dist = both["outflow"]["distribution"]
    assert len(dist["J"]) == len(dist["P"]) > 0 and all(p > 0 for p in dist["P"])
    # two seeds pool into one sample: more events, and the size exponent is the synthetic one
    assert both["exponents"]["size"]["n"] > one["exponents"]["size"]["n"]
    s = both["exponents"]["size"]
    assert abs(s["tau"] - TAU_S) <= 3 * s["error"]


def test_given_windows_are_used(runs, capsys):
    r = json_of(capsys, runs["a"], "--window", "size=10:300", "--small-window", "size=1:5")
    s = r["exponents"]["size"]
    assert (s["xmin"], s["xmax"]) == (10, 300)
    assert (s["small"]["xmin"], s["small"]["xmax"]) == (1, 5)


def test_table_output(runs, capsys):
    assert cli(runs["a"]) == 0
    out = capsys.readouterr().out
    assert "duration" in out and "D_par" in out and "stat" in out and "sys" in out


def test_several_L_give_moments_and_collapses(runs, capsys):
    r = json_of(capsys, runs["L16"], runs["a"], runs["L64"])
    assert r["L"] == 64
    m = r["moments"]["size"]
    assert m["L"] == [16, 32, 64] and len(m["sigma"]) == len(m["q"])
    assert V_KEYS <= set(m["D"]) and V_KEYS <= set(m["tau"]) and isinstance(m["linear"], bool)
    assert {"multifractal", "fss"} <= set(r["collapse"]["size"])


def test_mu0_star_from_a_grid(runs, capsys):
    r = json_of(capsys, runs["a"], runs["mu05"], runs["mu03"], "--mu0-star")
    assert [g["mu0"] for g in r["grid"]] == [0.7, 0.5, 0.3]
    assert set(r["mu0_star"]) == {"plateau", "spanning", "interval"}
    for v in r["mu0_star"].values():
        assert v["criterion"] and (v["value"] is None or 0.3 <= v["value"] <= 0.7)


def test_the_module_runs_as_a_program_and_leaves_files_alone(runs):
    before = hashlib.sha256(open(runs["a"], "rb").read()).hexdigest()
    p = subprocess.run([sys.executable, "-m", "taichi_slides.analyze", runs["a"], "--json"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "exponents" in json.loads(p.stdout)
    assert hashlib.sha256(open(runs["a"], "rb").read()).hexdigest() == before


BAD = [
    (["text"], [], "not a readable HDF5"),
    (["other_h5"], [], "not a taichi_slides run"),
    (["empty"], [], "no recorded grains"),
    (["size_only"], ["--window", "duration=2:10"], "duration was not recorded"),
    (["size_only"], ["--observables", "zeta"], "zeta needs length and width"),
    (["a"], ["--window", "size=10:1000000000"], "outside the data"),
    (["a"], ["--small-window", "duration=0:5"], "LO < HI"),
    (["a"], ["--window", "size=10-100"], "OBS=LO:HI"),
    (["a"], ["--window", "bogus=1:10"], "OBS=LO:HI"),
    (["a", "mu05"], [], "different model parameters"),
    (["a", "a_again"], [], "same seed"),
    (["a", "L16"], ["--mu0-star"], "differ only in mu0"),
    # inside 1 .. max but without a usable slope: sizes are capped at L^2 = 1024 (two values here),
    # outflow events are even and >= 12, length 1 and 2 are two points
    (["a"], ["--window", "size=1020:1024"], "2 distinct values (need >= 30 events and >= 3 distinct"),
    (["a"], ["--window", "outflow=1:3"], "holds 0 events"),
    (["a"], ["--small-window", "outflow=2:11"], "holds 0 events"),
    (["a"], ["--window", "zeta=1:2"], "--window zeta=1:2 holds"),
    (["quiet"], [], "no avalanches in 1000 recorded grains"),
]


@pytest.mark.parametrize("files,flags,message", BAD, ids=[b[2] + "/" + "+".join(b[0]) for b in BAD])
def test_bad_input_is_one_line_and_exit_2(runs, capsys, files, flags, message):
    assert cli(*[runs[f] for f in files], *flags) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], cap.err


def test_missing_file_is_refused(tmp_path, capsys):
    assert cli(tmp_path / "nope.h5") == 2
    assert "does not exist" in capsys.readouterr().err


def test_table_prints_a_dash_for_missing_numbers(runs, capsys):
    result = json_of(capsys, runs["a"])
    result["exponents"]["size"].update(tau=None, stat=None, sys=None)
    result["zeta"].update(value=None)
    lines = analyze._table(result).splitlines()
    size = next(x for x in lines if x.startswith("size "))
    zeta = next(x for x in lines if x.startswith("zeta "))
    assert size.split()[1:4] == ["-", "-", "-"] and zeta.split()[1] == "-"


def test_a_closed_pipe_is_not_an_error(runs):
    """`analyze RUN | head`: the reader leaves early (`true` leaves before the analysis has
    printed a line, so the write meets a closed pipe); no traceback, exit 0."""
    p = subprocess.run(f"{sys.executable} -m taichi_slides.analyze {runs['a']} | true; "
                       "exit ${PIPESTATUS[0]}", shell=True, executable="/bin/bash",
                       capture_output=True, text=True)
    assert p.returncode == 0 and "Error" not in p.stderr, p.stderr
