"""Sweeps on a local Dask cluster: one run per grid point, equal to a direct run."""
import numpy as np
import pytest

from taichi_slides import runtime, simulate
from taichi_slides.recorder import read_run
from taichi_slides.sweep import grid_points, run_name, sweep

from .conftest import THREADS


def test_grid_is_the_cartesian_product():
    pts = grid_points(["mu0=1,0.5", "sigma_c=4,8"])
    assert pts == [{"mu0": "1", "sigma-c": "4"}, {"mu0": "1", "sigma-c": "8"},
                   {"mu0": "0.5", "sigma-c": "4"}, {"mu0": "0.5", "sigma-c": "8"}]
    assert run_name(pts[1]) == "mu01_sigmac8"


def test_sweep_runs_every_point_like_a_direct_run(tmp_path):
    pytest.importorskip("dask.distributed")
    extra = ["--L", "12", "--grains", "300", "--transient", "0", "--replicas", "1"]
    outs = sweep("fig6", ["mu0=1,0.4"], str(tmp_path / "s"), extra=extra, workers=2)
    assert [read_run(o).model.mu0 for o in outs] == [1.0, 0.4]
    direct = tmp_path / "direct.h5"
    try:
        assert simulate.main(["--scene", "fig6", *extra, "--mu0", "0.4", "--out", str(direct), "--quiet"]) == 0
    finally:
        runtime.init("cpu", threads=THREADS)
    a, b = read_run(outs[1]), read_run(str(direct))
    assert sorted(a.records) == ["outflow_bottom", "outflow_side"]
    for k in a.records:
        assert np.array_equal(a.records[k], b.records[k])
    # a second call finds the complete files and runs nothing
    assert sweep("fig6", ["mu0=1,0.4"], str(tmp_path / "s"), extra=extra) == outs
