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
