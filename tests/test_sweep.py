"""Sweeps: specs and --set grids, the index, failures, re-runs, resume, stale and damaged files."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from taichi_slides import runtime, simulate, sweep as sw
from taichi_slides.recorder.reader import read_run

from .conftest import THREADS

TINY = {"L": 10, "grains": 300, "transient": 0, "replicas": 1}


def write_spec(path, base, grid, scene="fig6"):
    lines = [f'scene = "{scene}"', "[base]"]
    lines += [f"{k} = {sw._toml_value(v)}" for k, v in base.items()]
    lines += ["[grid]"] + [f"{k} = {sw._toml_value(v)}" for k, v in grid.items()]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def index(d):
    return json.loads((d / "index.json").read_text())


def snapshot(d):
    """Bytes and mtimes of every file in the folder."""
    return {n: (os.stat(d / n).st_mtime_ns, (d / n).read_bytes()) for n in sorted(os.listdir(d))
            if os.path.isfile(d / n)}


def direct_run(tmp_path, argv):
    out = tmp_path / "direct.h5"
    try:
        assert simulate.main([*argv, "--out", str(out), "--quiet"]) == 0
    finally:
        runtime.init("cpu", threads=THREADS)
    return read_run(str(out))


def test_grid_is_the_cartesian_product_and_names_are_readable_and_unique():
    pts = sw.grid_points(["mu0=1,0.5", "sigma-c=4,8"])
    assert pts == [{"mu0": "1", "sigma_c": "4"}, {"mu0": "1", "sigma_c": "8"},
                   {"mu0": "0.5", "sigma_c": "4"}, {"mu0": "0.5", "sigma_c": "8"}]
    assert sw.run_label(pts[1]) == "mu0-1_sigma_c-8"
    # the key ends at its '-': mu0 = 0.5 and a key 'mu' = 00.5 no longer read alike
    assert sw.run_label({"mu0": "0.5"}) == "mu0-0.5" != sw.run_label({"mu": "00.5"})
    assert sw._unique(["a", "b", "a"]) == ["a-1", "b", "a-2"]


def test_seed_groups_pool_the_seeds_of_one_configuration(tmp_path):
    def point(mu0, seed, status="done"):
        return {"status": status, "file": f"mu{mu0}_seed{seed}.h5",
                "config": {"model": {"L": 8, "mu0": mu0}, "run": {"grains": 10, "seed": seed}}}
    pts = [point(0.5, 1), point(0.9, 1), point(0.5, 2), point(0.9, 2, "failed"), point(0.9, 3)]
    (tmp_path / "index.json").write_text(json.dumps({"sweep": {}, "points": pts}))
    groups = sw.seed_groups(str(tmp_path))
    assert [(cfg["model"]["mu0"], [os.path.basename(f) for f in files]) for cfg, files in groups] == \
        [(0.5, ["mu0.5_seed1.h5", "mu0.5_seed2.h5"]), (0.9, ["mu0.9_seed1.h5", "mu0.9_seed3.h5"])]
    assert all("seed" not in cfg["run"] for cfg, _ in groups)


def test_names_hash_the_resolved_configuration(tmp_path):
    """Another --grains or L gives another file; threads, batch or engine do not."""
    def point_file(*extra):
        [p] = sw.make_points(str(tmp_path), "fig6", list(extra), ["mu0=0.5"])
        sw.resolve(p, str(tmp_path))
        return os.path.basename(p.file)
    base = point_file("--L", "10", "--grains", "300")
    assert base.startswith("mu0-0.5_") and base.endswith(".h5")
    assert point_file("--L", "10", "--grains", "300", "--threads", "1", "--batch", "64",
                      "--engine", "dense") == base
    assert point_file("--L", "10", "--grains", "301") != base
    assert point_file("--L", "12", "--grains", "300") != base
    assert os.listdir(tmp_path) == []  # resolving writes nothing


def test_bad_sweeps_are_refused_before_anything_runs(tmp_path, capsys):
    d = str(tmp_path / "s")
    spec = write_spec(tmp_path / "a.toml", {"L": 10, "colour": 3}, {"mu0": [0.5]})
    cases = [
        ([spec, "--dir", d], "unknown key 'colour'"),
        ([write_spec(tmp_path / "b.toml", {}, {"mu0": 0.5}), "--dir", d], "non-empty list"),
        ([write_spec(tmp_path / "c.toml", {"mu0": 1}, {"mu0": [0.5]}), "--dir", d], "both"),
        (["--set", "mu0=1", "--mu0", "0.5", "--dir", d], "grid axis and also a flag"),
        (["--set", "mu0=1", "--out", "x.h5", "--dir", d], "--out is set by the sweep"),
        (["--set", "mu0", "--dir", d], "KEY=V1,V2"),
        ([str(tmp_path / "none.toml"), "--dir", d], "does not exist"),
        ([spec, "--config", spec, "--dir", d], "give one or the other"),
        (["--dir", d], "spec file"),
        ([write_spec(tmp_path / "d.toml", {}, {"mu0": [0.5]}, scene="fig9"), "--dir", d],
         "scene must be one of default"),
        (["--scene", "fig9", "--set", "mu0=1", "--dir", d], "--scene must be one of default"),
        (["--set", "mu0=1", "--dir", "/proc/no/such/dir"], "--dir: cannot create or write /proc/no/such/dir"),
    ]
    for argv, message in cases:
        assert sw.main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (argv, err)
    (tmp_path / "file").write_text("x")
    assert sw.main(["--set", "mu0=1", "--dir", str(tmp_path / "file")]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert not os.path.exists("/proc/no")
    assert not os.path.exists(d) or os.listdir(d) in ([], [sw.POINTS_DIR])


def test_spec_on_a_local_cluster_runs_the_valid_points_and_reruns_nothing(tmp_path, capsys):
    pytest.importorskip("dask.distributed")
    d = tmp_path / "s"
    spec = write_spec(tmp_path / "spec.toml", TINY, {"mu0": [0.4, 2.0, 1.0]})
    assert sw.main([spec, "--dir", str(d), "--workers", "2", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == ("sweep: 2 of 3 points done, 1 failed: mu0-2.0: mu0 must be in [0, 1], got 2.0")
    idx = index(d)
    assert [p["status"] for p in idx["points"]] == ["done", "failed", "done"]
    assert idx["sweep"]["counts"] == {"done": 2, "failed": 1, "running": 0, "pending": 0}
    bad = idx["points"][1]
    assert bad["file"] is None and bad["error"] == "mu0 must be in [0, 1], got 2.0"
    for p in (idx["points"][0], idx["points"][2]):
        data = read_run(str(d / p["file"]))
        assert data.status == "complete" and data.model.mu0 == p["grid"]["mu0"]
        assert data.model.L == 10 and data.records["outflow_bottom"].shape == (1, 300)
        assert sw._canonical(data.model.to_dict(), data.run) == p["config"]
        assert p["wall_seconds"] > 0 and p["host"]
        # each of the two workers got one of the two cores (or more where there are more)
        legs = json.loads(data.attrs["legs"])
        assert legs[0]["threads"] == max(1, (os.cpu_count() or 1) // 2)
    # the point equals a direct run of the same settings
    direct = direct_run(tmp_path, ["--scene", "fig6", "--L", "10", "--grains", "300", "--transient",
                                   "0", "--replicas", "1", "--mu0", "0.4"])
    a = read_run(str(d / idx["points"][0]["file"]))
    for k in direct.records:
        assert np.array_equal(a.records[k], direct.records[k])
    # the analysis pools each configuration's seeds and replicas, one chain per replica
    pooled = sw.pools(str(d))
    assert [cfg["model"]["mu0"] for cfg, _ in pooled] == [0.4, 1.0]
    for (cfg, pool), p in zip(pooled, (idx["points"][0], idx["points"][2])):
        assert len(pool.chains) == 1 and pool.sources == (str(d / p["file"]),)
        assert np.array_equal(pool.chains[0]["outflow_bottom"],
                              read_run(str(d / p["file"])).records["outflow_bottom"][0])
    # a re-run rewrites nothing: same bytes, same mtimes, index included
    before = snapshot(d)
    assert sw.main([spec, "--dir", str(d), "--workers", "2", "--no-progress"]) == 1
    assert snapshot(d) == before


def test_interrupted_point_resumes_bit_identical_and_damaged_file_is_reported(tmp_path, capsys):
    d = tmp_path / "s"
    spec = write_spec(tmp_path / "spec.toml", {**TINY, "batch": 100, "mu0": 0.6}, {"seed": [3, 4]})
    points = sw.make_points(str(d), None, [], spec=spec)
    for p in points:
        sw.resolve(p, str(d))
    damaged = points[1].file
    with open(damaged, "wb") as fh:
        fh.write(b"\x89HDF\r\n\x1a\n" + bytes(range(256)) * 8)
    damaged_bytes = open(damaged, "rb").read()
    # first sweep: the runner's test hook stops the run after one batch
    assert sw.main([spec, "--dir", str(d), "--workers", "0", "--no-progress",
                    "--stop-after-batches", "1"]) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("sweep: 0 of 2 points done, 2 failed: seed-3: interrupted with 200 grains to go")
    assert "seed-4: " in line and "is damaged" in line
    st = {p["label"]: p["status"] for p in index(d)["points"]}
    assert st == {"seed-3": "failed", "seed-4": "failed"}
    assert read_run(points[0].file, records=False).status == "interrupted"
    # second sweep: the interrupted point is continued, the damaged file left as it was
    assert sw.main([spec, "--dir", str(d), "--workers", "0", "--no-progress"]) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("sweep: 1 of 2 points done, 1 failed: seed-4: ") and "damaged" in line
    assert open(damaged, "rb").read() == damaged_bytes
    resumed = read_run(points[0].file)
    assert resumed.status == "complete" and [leg["resume"] for leg in json.loads(resumed.attrs["legs"])] \
        == [False, True]
    direct = direct_run(tmp_path, ["--scene", "fig6", "--config", str(d / ".points" / "seed-3.toml")])
    for k in direct.records:
        assert np.array_equal(resumed.records[k], direct.records[k]), k
    assert np.array_equal(resumed.state["heights"], direct.state["heights"])
    for k in direct.state["totals"]:
        assert np.array_equal(resumed.state["totals"][k], direct.state["totals"][k])


def test_stale_file_of_other_grains_is_never_reused(tmp_path):
    """A file at a point's name with another configuration is refused and left untouched."""
    d = tmp_path / "s"
    [p] = sw.make_points(str(d), "fig6", ["--L", "10", "--grains", "300", "--transient", "0",
                                          "--replicas", "1"], ["mu0=0.5"])
    os.makedirs(d)
    sw.resolve(p, str(d))
    try:  # a complete file with 200 grains, placed under the 300-grain point's name
        assert simulate.main(["--scene", "fig6", "--L", "10", "--grains", "200", "--transient", "0",
                              "--replicas", "1", "--mu0", "0.5", "--out", p.file, "--quiet"]) == 0
    finally:
        runtime.init("cpu", threads=THREADS)
    before = open(p.file, "rb").read()
    sw.probe(p)
    assert p.status == "failed" and "another configuration (run.grains differs)" in p.error
    assert open(p.file, "rb").read() == before
    with pytest.raises(sw.SweepFailed, match="run.grains differs"):
        sw.sweep("fig6", ["mu0=0.5"], str(d), extra=["--L", "10", "--grains", "300", "--transient",
                                                     "0", "--replicas", "1"], workers=0, progress=False)
    assert open(p.file, "rb").read() == before


def test_success_is_judged_by_the_file_not_only_the_exit_status(tmp_path):
    d = tmp_path / "s"
    [p] = sw.make_points(str(d), "fig6", ["--L", "10", "--grains", "100", "--transient", "0",
                                          "--replicas", "1"], ["mu0=0.5"])
    os.makedirs(d)
    sw.resolve(p, str(d))
    sw.judge(p, {"returncode": 0, "log": "", "wall": 1.0, "host": "h"})  # exit 0, no file
    assert p.status == "failed" and p.error.startswith("exit status 0")
    try:
        assert simulate.main([*p.argv, "--out", p.file, "--quiet"]) == 0
    finally:
        runtime.init("cpu", threads=THREADS)
    sw.judge(p, {"returncode": -11, "log": "Segmentation fault", "wall": 1.0, "host": "h"})
    assert p.status == "done" and p.note == "exit status -11 after writing a complete file"


def test_a_partial_file_left_by_a_killed_point_is_adopted_and_continued(tmp_path):
    """SIGKILL leaves FILE.partial-PID (status running); the next sweep renames it and resumes."""
    import h5py
    d = tmp_path / "s"
    extra = ["--L", "10", "--grains", "300", "--transient", "0", "--replicas", "1", "--batch", "100"]
    [p] = sw.make_points(str(d), "fig6", extra, ["mu0=0.6"])
    os.makedirs(d)
    sw.resolve(p, str(d))
    cut = tmp_path / "cut.h5"
    try:
        assert simulate.main([*p.argv, "--out", str(cut), "--quiet", "--stop-after-batches", "1"]) == 130
    finally:
        runtime.init("cpu", threads=THREADS)
    with h5py.File(cut, "r+") as f:
        f.attrs["status"] = "running"  # as a killed run leaves it
    # ... and marked open for write in its superblock, as a writer killed outright leaves it
    subprocess.run([sys.executable, "-c", f"import h5py, os; f = h5py.File({str(cut)!r}, 'r+'); f.flush(); os._exit(0)"],
                   check=True)
    with open(cut, "rb") as fh:
        assert fh.read(12)[11] & 1
    dead = 2**22 + 12345  # above Linux's largest PID
    os.rename(cut, p.file + f".partial-{dead}")
    assert sw.main(["--scene", "fig6", "--set", "mu0=0.6", "--dir", str(d), "--workers", "0",
                    "--no-progress", *extra]) == 0
    assert not os.path.exists(p.file + f".partial-{dead}")
    got = read_run(p.file)
    assert got.status == "complete" and len(json.loads(got.attrs["legs"])) == 2
    direct = direct_run(tmp_path, [*p.argv])
    for k in direct.records:
        assert np.array_equal(got.records[k], direct.records[k]), k
    assert np.array_equal(got.state["heights"], direct.state["heights"])


def test_an_unreachable_scheduler_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    """Port 1 of the loopback answers nothing; the sweep gives up after its connect timeout
    (shortened here) with one line, before any point is resolved."""
    pytest.importorskip("dask.distributed")
    monkeypatch.setattr(sw, "SCHEDULER_TIMEOUT", 1)
    d = tmp_path / "s"
    assert sw.main(["--set", "mu0=0.5", "--dir", str(d), "--scheduler", "tcp://127.0.0.1:1",
                    "--L", "8", "--grains", "10", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--scheduler: cannot reach a Dask scheduler at tcp://127.0.0.1:1" in err[0], err
    assert not (d / sw.INDEX_NAME).exists()


def test_point_command_writes_inline_when_the_workers_fill_the_cores():
    """Workers x threads fill the host: a writer process would find no free core."""
    from taichi_slides.sweep import point_command
    cmd, threads = point_command(["--L", "8"], True, workers=2, cores=2)
    assert threads == 1 and cmd[-4:] == ["--threads", "1", "--writer", "inline"]
    cmd, threads = point_command(["--L", "8", "--writer", "process"], True, workers=2, cores=2)
    assert threads == 1 and cmd.count("--writer") == 1 and cmd[cmd.index("--writer") + 1] == "process"
    cmd, threads = point_command(["--L", "8"], True, workers=3, cores=8)  # 3 x 2 threads: 2 cores free
    assert threads == 2 and "--writer" not in cmd
    cmd, _ = point_command(["--L", "8", "--threads", "1"], False, workers=2, cores=2)  # the user's threads
    assert "--writer" not in cmd
