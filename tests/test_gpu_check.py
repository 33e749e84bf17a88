"""scripts/gpu_check.py without a GPU: everything but the GPU call, CPU against CPU."""
import ctypes.util
import importlib.util
import os
import re

import numpy as np
import pytest

from taichi_slides import runtime

from .conftest import THREADS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", os.path.join(ROOT, "scripts", "gpu_check.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    yield mod
    runtime.init("cpu", threads=THREADS)


@pytest.mark.slow  # the whole check script, about 30 s
def test_check_compares_bit_for_bit_and_benchmarks(gpu_check, capsys):
    # the checked side: 1 thread, batch 37; the reference: 2 threads, batch 64
    assert gpu_check.main(["--arch", "cpu", "--threads", "1", "--batch", "37", "--ref-threads", "2",
                           "--ref-batch", "64", "--L", "12", "--replicas", "3", "--grains", "300",
                           "--bench-L", "8", "--bench-replicas", "1,4", "--bench-grains", "500",
                           "--bench-warmup", "64"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "records and final state bit-identical" in out[0]
    rates = [re.search(r"R=\s*(\d+) x (\d+) grains after (\d+) warm-up grains: ([0-9.e+]+) topplings/s", line)
             for line in out[1:]]
    # the same warm-up and the same timed grains per replica for every R
    assert [(int(m.group(1)), int(m.group(2)), int(m.group(3))) for m in rates] == [(1, 500, 64), (4, 500, 64)]
    assert all(float(m.group(4)) > 0 for m in rates)


def test_differences_names_what_differs(gpu_check):
    rng = np.random.default_rng(0)
    a = {"records": {"size": rng.integers(0, 9, (2, 50)), "mass": rng.integers(0, 9, (2, 50))},
         "heights": rng.integers(0, 3, (2, 4, 4)), "grains": np.array([50, 50]),
         "totals": {"topplings": np.array([7, 9])}}
    b = {"records": {k: v.copy() for k, v in a["records"].items()}, "heights": a["heights"].copy(),
         "grains": a["grains"].copy(), "totals": {"topplings": a["totals"]["topplings"].copy()}}
    assert gpu_check.differences(a, b) == []
    b["records"]["mass"][1, 7] += 1
    b["heights"][0, 0, 0] += 1
    b["totals"]["topplings"][1] += 1
    assert gpu_check.differences(a, b) == ["records/mass", "heights", "totals/topplings"]


@pytest.mark.skipif(ctypes.util.find_library("cuda") is not None, reason="a CUDA driver is present")
def test_without_a_gpu_the_check_refuses_in_one_line(gpu_check, capsys):
    assert gpu_check.main(["--arch", "gpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gpu_check: gpu unavailable")
