"""Reading a run while it is written (recorder.live): `analyze RUN.h5` and `--watch` read the
last checkpoint of the live partial, never block or change the writer, and the finished run
equals, record for record, a run nobody read."""
import contextlib
import hashlib
import io
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from taichi_slides import analyze
from taichi_slides.recorder.reader import read_run

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARGS = ["--L", "64", "--mu0", "0.7", "--grains", "1000000", "--replicas", "2", "--seed", "23",
        "--transient", "2000", "--init", "random", "--threads", "1", "--quiet"]
# the writer checkpoints every 0.1 s (runner.FLUSH_SECONDS, no CHECKPOINT_SHARE), so a reader sees many checkpoints
WRITER = ("import sys\nfrom taichi_slides import runner, simulate\nrunner.FLUSH_SECONDS = 0.1\nrunner.CHECKPOINT_SHARE = float(\"inf\")\n"
          "sys.exit(simulate.main(sys.argv[1:]))")


def writer(out, env):
    return subprocess.Popen([sys.executable, "-c", WRITER, *ARGS, "--out", str(out)], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def analyze_cli(*args, env, timeout=300):
    return subprocess.run([sys.executable, "-m", "taichi_slides.analyze", *map(str, args)], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def counts(path):
    d = read_run(str(path))
    keep = ("grains_recorded", "grains_per_replica", "target_per_replica", "replicas", "avalanches",
            "mean_outflow", "mean_mass", "mean_height", "transient_grains", "transient_settled")
    return d, {k: d.summary.get(k) for k in keep}


@pytest.mark.slow
def test_a_reader_beside_the_writer_gets_numbers_and_changes_nothing(tmp_path):
    env = {**os.environ, "PYTHONPATH": ROOT}
    read_out = tmp_path / "read.h5"
    watch = subprocess.Popen([sys.executable, "-m", "taichi_slides.analyze", str(read_out), "--watch", "0.5"],
                             env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(8.0)   # --watch started (imports done) before any file: it waits and says so
    w = writer(read_out, env)
    got, notes, partial_seen = 0, set(), False
    while w.poll() is None:
        partial_seen = partial_seen or any(".partial-" in n for n in os.listdir(tmp_path))
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = analyze.main([str(read_out), "--json"])
        # numbers from the live partial: the note says so (the run may have ended since)
        if rc == 0 and "read its last checkpoint" in err.getvalue():
            got += 1
            notes.add(err.getvalue().strip())
            assert json.loads(out.getvalue())["L"] == 64
        else:
            assert rc in (0, 2), err.getvalue()
            assert len(err.getvalue().strip().splitlines()) <= 1, err.getvalue()   # one line, never a crash
        time.sleep(0.2)
    assert w.returncode == 0, w.stderr
    out, err = watch.communicate(timeout=300)
    assert watch.returncode == 0, err
    assert "no run file yet" in err.splitlines()[0]
    assert out.count("--- ") >= 1 and "L = 64" in out   # at least the final table
    assert partial_seen and got >= 1, (got, notes)
    assert any("a run is writing it; read its last checkpoint" in n for n in notes), notes

    quiet = tmp_path / "quiet.h5"
    q = writer(quiet, env)
    assert q.wait(timeout=600) == 0, q.stderr.read()
    a, sa = counts(read_out)
    b, sb = counts(quiet)
    assert a.status == b.status == "complete" and sa == sb
    for k in b.records:
        np.testing.assert_array_equal(a.records[k], b.records[k], err_msg=k)
    np.testing.assert_array_equal(a.state["heights"], b.state["heights"])
    for k in b.state["totals"]:
        np.testing.assert_array_equal(a.state["totals"][k], b.state["totals"][k])
    assert sorted(os.listdir(tmp_path)) == ["quiet.h5", "read.h5"]   # no partial, lock or copy left behind


def test_analyze_of_a_file_nobody_writes_says_nothing_extra(tmp_path, capsys):
    from .test_analyze import write_run
    p = write_run(tmp_path / "a.h5")
    before = hashlib.sha256(open(p, "rb").read()).hexdigest()
    assert analyze.main([p]) == 0
    assert capsys.readouterr().err == ""
    assert analyze.main([p, "--watch", "0.1"]) == 0   # complete already: one table, exit 0
    assert capsys.readouterr().out.count("--- ") == 1
    assert hashlib.sha256(open(p, "rb").read()).hexdigest() == before


def test_watch_must_be_positive(tmp_path, capsys):
    assert analyze.main([str(tmp_path / "x.h5"), "--watch", "0"]) == 2
    assert capsys.readouterr().err.strip() == "error: --watch must be a number of seconds > 0, got 0"


@pytest.mark.slow
@pytest.mark.parametrize("L", [128, 1024])
def test_live_reads_of_a_first_leg_at_default_settings(tmp_path, L):
    """A first leg with the default checkpoint interval, read as a user reads it (`analyze
    RUN.h5` and `render RUN.h5` while RUN.h5 does not exist yet): before anything is recorded
    the reader says so in one line, and once it has, at least 19 reads in 20 get numbers
    (issue 33); every fifth read is a render of the largest avalanche among the next grains."""
    env = {**os.environ, "PYTHONPATH": ROOT}
    out = tmp_path / "live.h5"
    w = subprocess.Popen([sys.executable, "-m", "taichi_slides.simulate", "--L", str(L), "--mu0", "0.7",
                          "--grains", "100000000", "--replicas", "2", "--seed", "5", "--init", "random",
                          *([] if L <= 128 else ["--transient", "2000"]),  # 1024: auto would take minutes
                          "--quiet", "--out", str(out)], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        early, reads, deadline = [], [], time.time() + 600
        while len(reads) < 20 and time.time() < deadline and w.poll() is None:
            o, e = io.StringIO(), io.StringIO()
            render = bool(reads) and len(reads) % 5 == 4
            if render:
                png = tmp_path / f"map{len(reads)}.png"
                r = subprocess.run([sys.executable, "-m", "taichi_slides.render", str(out), "--largest-in", "20",
                                    "--png", str(png), "--quiet"], env=env, cwd=ROOT, capture_output=True,
                                   text=True, timeout=300)
                rc, err = r.returncode, r.stderr
                ok = rc == 0 and png.stat().st_size > 0
            else:
                with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
                    rc = analyze.main([str(out), "--json"])
                err = e.getvalue()
                ok = rc == 0 and "read its last checkpoint" in err and json.loads(o.getvalue())["L"] == L
            if ok:
                reads.append(True)
            elif reads:
                reads.append((render, rc, err.strip()[-300:]))
            else:   # nothing recorded yet (its transient): one line that says so
                early.append(err.strip())
            time.sleep(0.5)
        assert w.poll() is None and not out.exists()
        assert sum(r is True for r in reads) >= 19 and len(reads) == 20, (reads, early)
        assert all(len(x.splitlines()) == 1 and ("not checkpointed any records yet" in x or "no run file yet" in x
                                                 or "does not exist" in x) for x in early), early
    finally:
        w.terminate()
        w.wait(timeout=120)
