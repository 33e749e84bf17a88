"""The command line, the HDF5 file, resume and interruption."""
import ctypes.util
import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from taichi_slides.recorder.layout import MODEL_NAME
from taichi_slides.recorder.reader import read_run
from taichi_slides.schema import RECORD_FIELDS

from .cli_helpers import digest, restore_runtime, run_cli  # noqa: F401 (autouse fixture)

SMALL = ["--L", "16", "--width", "12", "--mu0", "0.6", "--transient", "300", "--quiet", "--batch", "256"]


SUMMARY_KEYS = ("grains_recorded", "avalanches", "mean_outflow", "mean_mass", "mean_height",
                "transient_grains", "transient_settled")


def same_run(a, b):
    ra, rb = read_run(a), read_run(b)
    assert sorted(ra.records) == sorted(rb.records)
    for k in ra.records:
        assert np.array_equal(ra.records[k], rb.records[k]), k
    for k in SUMMARY_KEYS:
        assert ra.summary[k] == rb.summary[k], k
    assert np.array_equal(ra.state["heights"], rb.state["heights"])
    assert np.array_equal(ra.state["grains"], rb.state["grains"])
    for k in ra.state["totals"]:
        assert np.array_equal(ra.state["totals"][k], rb.state["totals"][k]), k


def test_file_is_self_describing(tmp_path, capsys):
    out = tmp_path / "a.h5"
    assert run_cli(*SMALL, "--grains", 2000, "--out", out) == 0
    printed = capsys.readouterr().out
    assert "avalanches" in printed and "mean outflow" in printed and str(out) in printed
    with h5py.File(out) as f:
        assert f.attrs["model"] == MODEL_NAME
        assert f.attrs["status"] == "complete"
        for key in ("taichi_slides_version", "config", "seed", "created", "versions"):
            assert key in f.attrs
        config = json.loads(f.attrs["config"])
        assert config["model"]["L"] == 16 and config["model"]["W"] == 12 and config["model"]["mu0"] == 0.6
        assert config["run"]["grains"] == 2000
        assert json.loads(f.attrs["versions"])["taichi"].startswith("1.7")
        assert sorted(f["records"]) == sorted(RECORD_FIELDS)
        assert f["records/size"].shape == (2, 2000)
        assert f["records/size"].compression == "gzip"
        assert f["state/height"].shape == (2, 16, 12)
        s = f["summary"].attrs
        assert s["grains_recorded"] == 4000
        for key in ("avalanches", "mean_outflow", "mean_height", "wall_seconds", "topplings_per_second"):
            assert key in s
    data = read_run(str(out))
    # the summary agrees with the records it summarises
    assert data.summary["avalanches"] == int((data.records["size"] > 0).sum())
    J = data.records["outflow_bottom"] + data.records["outflow_side"]
    assert data.summary["mean_outflow"] == pytest.approx(J.mean())
    assert data.state["grains"].tolist() == [2300, 2300]  # transient + recorded: the RNG counter
    assert data.summary["mean_height"] == pytest.approx(data.state["heights"].mean())


def test_resume_is_bit_identical_to_one_go(tmp_path):
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    assert run_cli(*SMALL, "--grains", 3000, "--out", one) == 0
    assert run_cli(*SMALL, "--grains", 1100, "--out", two) == 0
    assert run_cli("--resume", "--out", two, "--grains", 1900, "--quiet", "--threads", 1,
                   "--engine", "fast", "--batch", 100) == 0
    same_run(one, two)
    assert read_run(str(two)).status == "complete"


def test_interrupted_then_resumed_equals_uninterrupted(tmp_path):
    one, cut = tmp_path / "one.h5", tmp_path / "cut.h5"
    assert run_cli(*SMALL, "--grains", 3000, "--out", one) == 0
    # behaves as Ctrl-C after two batches: exit status 130, a valid file with what was done
    assert run_cli(*SMALL, "--grains", 3000, "--out", cut, "--stop-after-batches", 2) == 130
    part = read_run(str(cut))
    assert part.status == "interrupted"
    done = part.state["recorded"]
    assert 0 < done < 3000 and part.records["size"].shape == (2, done)
    assert run_cli("--resume", "--out", cut, "--grains", 3000 - done, "--quiet") == 0
    same_run(one, cut)


def test_interrupted_during_transient_then_resumed(tmp_path):
    one, cut = tmp_path / "one.h5", tmp_path / "cut.h5"
    args = ["--L", "16", "--mu0", "0.6", "--transient", "auto", "--quiet", "--init", "empty"]
    assert run_cli(*args, "--grains", 500, "--out", one) == 0
    assert run_cli(*args, "--grains", 500, "--out", cut, "--stop-after-batches", 0) == 130
    part = read_run(str(cut))
    assert part.status == "interrupted" and not part.state["transient_done"]
    assert run_cli("--resume", "--out", cut, "--grains", 500, "--quiet") == 0
    same_run(one, cut)
    assert read_run(str(cut)).transient["settled"]


def test_sigterm_leaves_a_valid_file_that_resumes(tmp_path):
    out = tmp_path / "long.h5"
    cmd = [sys.executable, "-m", "taichi_slides.simulate", "--L", "24", "--mu0", "0.6",
           "--transient", "0", "--grains", "100000000", "--out", str(out), "--quiet", "--batch", "512"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    partial = None
    while time.time() < deadline and partial is None:
        names = [n for n in os.listdir(tmp_path) if n.startswith("long.h5.partial-")]
        partial = names[0] if names else None
        time.sleep(0.2)
    time.sleep(3.0)  # let it record some batches
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, stderr.decode()
    assert not any(n.startswith("long.h5.partial-") for n in os.listdir(tmp_path))
    part = read_run(str(out))
    assert part.status == "interrupted"
    n = int(part.state["recorded"])
    assert n > 0 and part.records["mass"].shape == (2, n)
    # what it recorded equals the first n grains of an uninterrupted run
    ref = tmp_path / "ref.h5"
    assert run_cli("--L", 24, "--mu0", 0.6, "--transient", 0, "--grains", n, "--out", ref, "--quiet") == 0
    same_run(out, ref)
    assert run_cli("--resume", "--out", out, "--grains", 100, "--quiet") == 0
    assert read_run(str(out)).records["mass"].shape == (2, n + 100)


def test_init_from_an_earlier_file_continues_its_state(tmp_path):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    assert run_cli(*SMALL, "--grains", 800, "--out", a) == 0
    before = read_run(str(a))
    assert run_cli(*SMALL[:6], "--init", a, "--transient", 0, "--grains", 700, "--out", b, "--quiet") == 0
    assert run_cli("--resume", "--out", a, "--grains", 700, "--quiet") == 0
    # same model, seed and replicas: starting from a's final state (and its RNG counter) is
    # the same as continuing a
    ra, rb = read_run(str(a)), read_run(str(b))
    for k in RECORD_FIELDS:
        assert np.array_equal(ra.records[k][:, 800:], rb.records[k])
    assert np.array_equal(ra.state["heights"], rb.state["heights"])
    assert before.state["recorded"] == 800


def test_toml_config_with_flags_overriding(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text('L = 12\nmu0 = 0.9\nsigma_c = 5\nboundary = "periodic"\ngrains = 300\n'
                   'transient = 0\nreplicas = 1\nrecord = ["size", "mass"]\n')
    out = tmp_path / "t.h5"
    assert run_cli("--config", cfg, "--mu0", 0.8, "--out", out, "--quiet") == 0
    d = read_run(str(out))
    assert (d.model.L, d.model.mu0, d.model.sigma_c, d.model.boundary) == (12, 0.8, 5, "periodic")
    assert sorted(d.records) == ["mass", "size"] and d.records["size"].shape == (1, 300)


def test_scene_records_only_what_it_needs(tmp_path):
    out = tmp_path / "fig6.h5"
    assert run_cli("--scene", "fig6", "--L", 12, "--grains", 500, "--transient", 0, "--out", out,
                   "--quiet") == 0
    d = read_run(str(out))
    assert sorted(d.records) == ["outflow_bottom", "outflow_side"] and not d.maps
    assert d.model.boundary == "periodic" and d.scene == "fig6"
    out = tmp_path / "fig1.h5"
    assert run_cli("--scene", "fig1", "--L", 16, "--grains", 500, "--transient", 0, "--out", out,
                   "--quiet") == 0
    d = read_run(str(out))
    assert d.records == {} and d.maps["count"].shape == (2, 16, 16)  # maps, no tables
    maps = d.maps
    out = tmp_path / "fig1_tables.h5"  # the same run with two tables, to check the maps
    assert run_cli("--scene", "fig1", "--L", 16, "--grains", 500, "--transient", 0, "--out", out,
                   "--quiet", "--record", "size,mass") == 0
    d = read_run(str(out))
    assert sorted(d.records) == ["mass", "size"]
    assert all(np.array_equal(maps[k], d.maps[k]) for k in maps)
    r = int(np.argmax(d.maps["size"]))
    g = int(d.maps["grain"][r])
    assert (d.maps["count"][r] > 0).sum() == d.maps["size"][r] == d.records["size"].max(axis=1)[r]
    assert d.maps["count"][r].sum() == d.records["mass"][r, g]  # grain indices count from the start


def test_engines_and_thread_counts_give_the_same_file_contents(tmp_path):
    paths = []
    for extra in (["--engine", "fast", "--threads", 2], ["--engine", "dense", "--threads", 1]):
        out = tmp_path / f"{extra[1]}.h5"
        assert run_cli("--L", 10, "--width", 7, "--mu0", 0.5, "--transient", 50, "--grains", 200,
                       "--out", out, "--quiet", *extra) == 0
        paths.append(out)
    same_run(*paths)


BAD = [
    (["--mu0", "1.5"], "mu0"),
    (["--L", "0"], "L"),
    (["--hc", "1"], "hc"),
    (["--sigma-c", "0"], "sigma_c"),
    (["--memory", "0"], "memory"),
    (["--memory", "soon"], "memory"),
    (["--grains", "-3"], "grains"),
    (["--transient", "later"], "transient"),
    (["--replicas", "0"], "replicas"),
    (["--boundary", "sticky"], "boundary"),
    (["--scene", "fig99"], "scene"),
    (["--record", "size,colour"], "record"),
    (["--init", "no_such_file.h5"], "does not exist"),
    (["--seed", "-1"], "seed"),
    (["--threads", "0"], "threads"),
    (["--width", "0"], "W"),
    (["--L", "100000"], "L"),
]
if ctypes.util.find_library("cuda") is None:  # where CUDA exists, --arch gpu is valid input
    BAD.append((["--arch", "gpu"], "gpu"))


@pytest.mark.parametrize("args,word", BAD, ids=[b[1] for b in BAD])
def test_bad_input_is_refused_in_one_line(tmp_path, capsys, args, word):
    out = tmp_path / "x.h5"
    code = run_cli(*args, "--out", out, "--quiet")
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and word in err[0] and "Traceback" not in err[0]
    assert not out.exists() and not list(tmp_path.iterdir())  # no work started, nothing written


def test_bad_files_are_refused_and_existing_files_untouched(tmp_path, capsys):
    good = tmp_path / "good.h5"
    assert run_cli(*SMALL, "--grains", 300, "--out", good) == 0
    before = digest(good)
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    toml = tmp_path / "c.toml"
    toml.write_text("L = 8\ncolour = 'red'\n")
    typed = {}
    for name, text in {"record": "record = 5", "out": "out = 5", "maps": "maps = 'no'",
                       "mu0": "mu0 = 'high'", "memory": "memory = 'soon'"}.items():
        typed[name] = tmp_path / f"{name}.toml"
        typed[name].write_text(text + "\n")
    cases = [
        ([*SMALL, "--grains", 10, "--out", good], "exists"),                        # no --force
        (["--resume", "--out", good, "--grains", 10, "--mu0", 0.5], "mu0"),          # other model
        (["--resume", "--out", good, "--grains", 10, "--replicas", 3], "replicas"),
        (["--resume", "--out", tmp_path / "none.h5", "--grains", 10], "does not exist"),
        (["--resume", "--out", good], "--grains"),
        ([*SMALL, "--init", junk, "--out", tmp_path / "n.h5"], "readable"),
        (["--L", 20, "--init", good, "--out", tmp_path / "n.h5"], "lattice"),        # incompatible
        (["--L", 16, "--width", 12, "--sigma-c", 1, "--init", good, "--out", tmp_path / "n.h5"],
         "slope"),
        (["--config", toml, "--out", tmp_path / "n.h5"], "colour"),
        (["--config", tmp_path / "missing.toml"], "does not exist"),
        ([*SMALL, "--out", tmp_path, "--force"], "directory"),
    ] + [(["--config", path] + ([] if name == "out" else ["--out", tmp_path / "n.h5"]), name)
         for name, path in typed.items()]
    for args, word in cases:
        code = run_cli(*args, "--quiet")
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2, args
        assert len(err) == 1 and word in err[0], (args, err)
    assert digest(good) == before
    assert not (tmp_path / "n.h5").exists()


def test_force_overwrites_but_a_failing_run_keeps_the_old_file(tmp_path, monkeypatch):
    out = tmp_path / "f.h5"
    assert run_cli(*SMALL, "--grains", 300, "--out", out) == 0
    before = digest(out)
    from taichi_slides import engine
    calls = []

    def failing(real):  # fails in the middle of recording (2 replicas on 2 threads run ahead)
        def run(self, *a, **k):
            calls.append(1)
            if len(calls) > 3:
                raise RuntimeError("simulated failure")
            return real(self, *a, **k)
        return run
    for name in ("run", "run_ahead"):
        monkeypatch.setattr(engine.FastEngine, name, failing(getattr(engine.FastEngine, name)))
    with pytest.raises(RuntimeError):
        run_cli(*SMALL, "--grains", 300, "--out", out, "--force")
    assert digest(out) == before
    assert os.listdir(tmp_path) == ["f.h5"]  # the private copy is gone too
    monkeypatch.undo()
    assert run_cli(*SMALL, "--grains", 400, "--out", out, "--force") == 0
    assert read_run(str(out)).records["size"].shape == (2, 400)


def test_auto_transient_criterion():
    from taichi_slides.runner import MIN_BLOCKS, transient_settled
    rng = np.random.default_rng(0)
    flat = list(0.5 + 0.01 * rng.standard_normal(40))
    ones = list(1 + 0.05 * rng.standard_normal(40))
    assert not transient_settled(flat[:MIN_BLOCKS - 1], ones[:MIN_BLOCKS - 1])  # too few blocks
    assert transient_settled(flat, ones)                                          # stationary noise
    rising = list(np.linspace(0.2, 0.4, 40) + 0.01 * rng.standard_normal(40))
    assert not transient_settled(rising, ones)                                    # a drift beyond noise
    assert not transient_settled(flat, list(np.full(40, 0.9)))                    # outflow below input
    assert transient_settled([3.0] * 20, [1.0] * 20)                              # a frozen pile


def test_auto_transient_from_the_steady_state_stops_at_the_minimum(tmp_path):
    # mu0 = 1: the uniform random start is the steady state, so the test passes at its first chance
    from taichi_slides.runner import MIN_BLOCKS
    out = tmp_path / "dr.h5"
    assert run_cli("--L", 48, "--mu0", 1, "--boundary", "periodic", "--grains", 100, "--out", out,
                   "--quiet", "--transient", "auto") == 0
    d = read_run(str(out), records=False)
    assert d.transient["settled"] and d.transient["grains"] <= (MIN_BLOCKS + 3) * d.transient["block"]
    assert abs(d.state["heights"].mean() - 0.5) < 0.03


def test_a_killed_runs_partial_file_can_be_resumed(tmp_path):
    # A run killed with no chance to clean up (SIGKILL, power loss) leaves NAME.partial-PID with
    # status "running", possibly with one batch of records written but not its state.  Renamed to
    # NAME it resumes exactly: records past the saved state are dropped first.
    one, cut = tmp_path / "one.h5", tmp_path / "cut.h5"
    assert run_cli(*SMALL, "--grains", 2000, "--out", one) == 0
    assert run_cli(*SMALL, "--grains", 2000, "--out", cut, "--stop-after-batches", 2) == 130
    with h5py.File(cut, "r+") as f:  # make it look killed mid-batch
        f.attrs["status"] = "running"
        n = f["state"].attrs["recorded"]
        for ds in f["records"].values():
            ds.resize(n + 7, axis=1)
            ds[:, n:] = 99
    gone = subprocess.Popen([sys.executable, "-c", "pass"])   # its pid names no live process once reaped
    gone.wait()
    killed = tmp_path / f"cut.h5.partial-{gone.pid}"
    os.rename(cut, killed)
    # --resume adopts the dead run's partial by itself (docs/reliability.md) and says so in one line
    assert run_cli("--resume", "--out", cut, "--grains", 2000 - n, "--quiet") == 0
    assert not killed.exists()
    same_run(one, cut)
    legs = json.loads(read_run(str(cut)).attrs["legs"])
    assert [leg["resume"] for leg in legs] == [False, True] and legs[1]["grains"] == 2000 - n


def test_a_killed_runs_copy_no_further_than_the_file_is_removed_a_damaged_one_set_aside(tmp_path):
    # A fault in a resume's first seconds leaves its copy of FILE, no further on: recovery
    # removes it (it holds nothing FILE lacks); a damaged partial is only renamed.
    from taichi_slides.recorder.recovery import recover_partial
    out = tmp_path / "r.h5"
    assert run_cli(*SMALL, "--grains", 500, "--out", out) == 0
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    copy, broken = tmp_path / f"r.h5.partial-{gone.pid}", tmp_path / f"r.h5.partial-{gone.pid}.1"
    copy.write_bytes(out.read_bytes())
    broken.write_bytes(b"not hdf5")
    before = out.read_bytes()
    note = recover_partial(str(out))
    assert f"removed {copy.name}" in note and "set aside the damaged" in note, note
    assert not copy.exists() and not broken.exists() and (tmp_path / f"r.h5.damaged-{gone.pid}.1").exists()
    assert out.read_bytes() == before


def test_no_arguments_runs_the_default_scene(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert run_cli("--grains", 3000) == 0  # the default scene, shortened
    captured = capsys.readouterr()
    assert "recording" in captured.err and "grains/s" in captured.err  # the progress bar
    d = read_run("slides.h5")
    assert (d.model.L, d.model.mu0, d.model.boundary, d.run["init"], d.run["transient"]) == \
        (64, 0.7, "open", "random", "auto")
    assert d.scene == "default" and d.transient["settled"]
    assert run_cli("--list-scenes") == 0
    assert "fig6" in capsys.readouterr().out


def test_maps_are_of_recorded_grains_only(tmp_path):
    # the transient has many more grains than the recording; the stored map must still be one of
    # the recorded avalanches (grain index at or after the transient, size among the records)
    out = tmp_path / "m.h5"
    assert run_cli("--L", 16, "--mu0", 0.6, "--transient", 5000, "--grains", 60, "--maps",
                   "--record", "size", "--out", out, "--quiet") == 0
    d = read_run(str(out))
    assert (d.maps["grain"] >= 5000).all()
    assert np.array_equal(d.maps["size"], d.records["size"].max(axis=1))


def test_movie_refusals_and_resume_refusals(tmp_path, capsys):
    base = ["--L", 8, "--transient", 0, "--quiet"]
    cases = [
        ([*base, "--movie", "--record", "size", "--out", tmp_path / "a.h5"], "record"),
        ([*base, "--movie", "--maps", "--out", tmp_path / "b.h5"], "maps"),
        # a single grain on an empty lattice topples nothing: nothing to film
        ([*base, "--movie", "--grains", 1, "--init", "empty", "--out", tmp_path / "c.h5"], "toppled"),
    ]
    for args, word in cases:
        assert run_cli(*args) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0], err
    assert not any(p.suffix == ".h5" for p in tmp_path.iterdir())
    out = tmp_path / "ok.h5"
    assert run_cli(*base, "--movie", "--grains", 200, "--out", out) == 0  # --movie implies no tables
    assert read_run(str(out)).records == {}
    for flag in (["--scene", "fig6"], ["--force"]):
        assert run_cli("--resume", "--out", out, "--grains", 5, *flag) == 2
        assert "drop --" in capsys.readouterr().err


def test_a_run_cut_off_during_the_transient_restarts_it_exactly(tmp_path):
    # the file is consistent from its creation on: cut off inside the transient (no clean-up),
    # it resumes to the same result as a run done in one go
    one, cut = tmp_path / "one.h5", tmp_path / "cut.h5"
    args = ["--L", "16", "--mu0", "0.6", "--transient", "3000", "--quiet", "--batch", "256"]
    assert run_cli(*args, "--grains", 400, "--out", one) == 0
    assert run_cli(*args, "--grains", 400, "--out", cut, "--stop-after-batches", 0) == 130
    with h5py.File(cut, "r+") as f:  # as a SIGKILL would leave it: status running, no summary
        f.attrs["status"] = "running"
        for k in list(f["summary"].attrs):
            del f["summary"].attrs[k]
    assert run_cli("--resume", "--out", cut, "--grains", 400, "--quiet") == 0
    same_run(one, cut)


def test_a_damaged_file_is_refused_in_one_line(tmp_path, capsys):
    out = tmp_path / "d.h5"
    assert run_cli(*SMALL, "--grains", 3000, "--out", out) == 0
    raw = bytearray(out.read_bytes())
    # overwrite the middle of the file (chunk data) with garbage
    mid = len(raw) // 2
    raw[mid:mid + 4096] = b"\xff" * 4096
    out.write_bytes(bytes(raw))
    code = run_cli("--resume", "--out", out, "--grains", 10, "--quiet")
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and ("damaged" in err[0] or "readable" in err[0]), err
    assert [p.name for p in tmp_path.iterdir()] == ["d.h5"]


def test_a_partial_that_reads_only_through_the_live_view_never_replaces_the_file(tmp_path):
    # a dead run's partial, further on than FILE, marked open for write with a superblock
    # checksum that no longer matches: the live view (which recomputes the checksum) reads it,
    # but its flag cannot be cleared safely, so it is set aside and FILE stays as it was
    from taichi_slides.recorder.recovery import recover_partial
    out, more = tmp_path / "r.h5", tmp_path / "more.h5"
    assert run_cli(*SMALL, "--grains", 2000, "--out", out, "--stop-after-batches", 1) == 130
    assert run_cli(*SMALL, "--grains", 2000, "--out", more) == 0
    raw = bytearray(more.read_bytes())
    raw[11] |= 1                     # "open for write"; the stored checksum no longer matches
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    partial = tmp_path / f"r.h5.partial-{gone.pid}"
    partial.write_bytes(bytes(raw))
    before = out.read_bytes()
    note = recover_partial(str(out)) or ""
    assert "set aside the damaged" in note and "adopted" not in note, note
    assert out.read_bytes() == before and (tmp_path / f"r.h5.damaged-{gone.pid}").exists()
