"""The soak test, short: a run killed at random moments (SIGKILL, SIGTERM, SIGINT) and resumed
each time equals, byte for byte, the same run done in one go (taichi_slides.soak)."""
import os

import pytest

from taichi_slides.soak import soak

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_a_run_cut_many_times_equals_the_run_done_in_one_go(tmp_path):
    env = {**os.environ, "PYTHONPATH": ROOT}
    run = ["--L", "64", "--mu0", "0.7", "--replicas", "2", "--grains", "1000000", "--seed", "64",
           "--transient", "20000", "--init", "random", "--threads", "1"]
    r = soak(run, str(tmp_path), faults=8, seed=1, min_s=0.5, max_s=5.0, env=env, log=lambda s: None)
    # kills come at random moments: on a quick machine the run can finish before all 8 land
    assert 3 <= r["faults"] <= 8 and r["grains_per_replica"] == 1_000_000
    assert r["equal"] == {"records": True, "state": True, "summary": True}


@pytest.mark.slow
def test_a_sigkilled_inline_writer_leaves_a_journal_that_the_resume_adopts(tmp_path):
    # A run that writes its own file (--writer inline: the default when every core runs
    # kernels) writes a journal until it ends (format 3).  SIGKILLed once a checkpoint holds
    # records, it leaves RUN.h5.partial-HOST-PID, which reads back as that checkpoint; the
    # resume adopts it (folds it into the run file) and ends equal to the run done in one go.
    import signal
    import subprocess
    import sys
    import time

    from taichi_slides.recorder.errors import RunFileError
    from taichi_slides.recorder.journal import is_journal, open_checkpoint
    from taichi_slides.soak import compare

    env = {**os.environ, "PYTHONPATH": ROOT}
    run = ["--L", "32", "--mu0", "0.7", "--replicas", "1", "--threads", "1", "--grains", "6000000",
           "--transient", "1000", "--init", "random", "--seed", "5", "--writer", "inline", "--quiet"]
    once, cut = tmp_path / "once.h5", tmp_path / "cut.h5"
    p = subprocess.Popen([sys.executable, "-m", "taichi_slides.simulate", *run, "--out", str(cut)], env=env)
    recorded, partial, deadline = 0, None, time.time() + 120
    while not recorded and p.poll() is None and time.time() < deadline:   # until a checkpoint holds records
        time.sleep(0.2)
        found = [n for n in os.listdir(tmp_path) if n.startswith("cut.h5.partial-")]
        if not found:
            continue
        partial = tmp_path / found[0]
        assert is_journal(str(partial))
        try:
            with open_checkpoint(str(partial), scan=False) as cp:
                recorded = cp.recorded
        except RunFileError:   # no checkpoint yet
            continue
    assert p.poll() is None, "the run ended before it could be killed"
    p.send_signal(signal.SIGKILL)
    p.wait()
    with open_checkpoint(str(partial), scan=False) as cp:   # the checkpoint seen, or a newer one
        assert cp.recorded >= recorded > 0
    assert not cut.exists()
    res = subprocess.run([sys.executable, "-m", "taichi_slides.simulate", "--resume", "--out", str(cut), "--quiet"],
                         env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "adopted" in res.stderr and "damaged" not in res.stderr, res.stderr
    assert subprocess.run([sys.executable, "-m", "taichi_slides.simulate", *run, "--out", str(once)],
                          env=env).returncode == 0
    assert compare(str(cut), str(once)) == {"records": True, "state": True, "summary": True}


def _short_soak(tmp_path, mode, faults, min_s, max_s, run=None, **kw):
    env = {**os.environ, "PYTHONPATH": ROOT}
    run = run or ["--L", "32", "--mu0", "0.7", "--replicas", "1", "--grains", "3000000", "--seed", "7",
                  "--transient", "1000", "--init", "random", "--threads", "1"]
    return soak(run, str(tmp_path), faults=faults, seed=3, min_s=min_s, max_s=max_s, env=env,
                log=lambda s: None, mode=mode, **kw)


@pytest.mark.slow
def test_sigkills_only_lose_at_most_the_work_since_the_last_checkpoint(tmp_path):
    from taichi_slides.soak import passed
    run = ["--L", "32", "--mu0", "0.7", "--replicas", "1", "--grains", "20000000", "--seed", "7",
           "--transient", "1000", "--init", "random", "--threads", "1"]   # long enough for 6 kills
    r = _short_soak(tmp_path, "sigkill", faults=6, min_s=5.0, max_s=9.0, run=run)
    assert r["sigkills"] >= 3 and r["by_signal"]["SIGTERM"] == r["by_signal"]["SIGINT"] == 0
    assert r["equal"] == {"records": True, "state": True, "summary": True}
    assert r["set_aside"] == 0 and r["checkpoints_lost"] == 0 and passed(r)   # SIGKILLs only: no 2 s rule at stake
    # a kill costs at most the work since the checkpoint before it: every such checkpoint survived
    # (checkpoints_lost above); the time since it (lost_s) also counts a resumed leg's start-up
    assert r["lost_s"] is None or r["lost_s"]["max"] <= 9.0 + 0.5


@pytest.mark.slow
def test_walltime_pairs_end_gracefully_or_lose_at_most_one_checkpoint(tmp_path):
    r = _short_soak(tmp_path, "walltime", faults=5, min_s=2.0, max_s=6.0)
    assert r["faults"] >= 3 and r["by_signal"]["SIGTERM"] == r["faults"]
    # the 2 s rule is the full soak's (docs/reliability.md); here, on a test host under load, 5 s
    assert r["exit_s"]["max"] <= 5.0 and r["set_aside"] == 0 and r["checkpoints_lost"] == 0
    assert r["equal"] == {"records": True, "state": True, "summary": True}


@pytest.mark.slow
def test_stops_during_the_folds_of_a_resumed_file_leave_it_whole(tmp_path):
    run = ["--L", "16", "--mu0", "0.7", "--replicas", "1", "--grains", "2100000", "--seed", "9",
           "--transient", "1000", "--init", "random", "--threads", "1"]
    r = _short_soak(tmp_path, "fold", faults=5, min_s=0.5, max_s=4.0, run=run, base_grains=2000000)
    assert r["faults"] >= 3 and r["set_aside"] == 0 and r["checkpoints_lost"] == 0
    assert r["exit_s"] is None or r["exit_s"]["max"] <= 5.0
    assert r["equal"] == {"records": True, "state": True, "summary": True}
