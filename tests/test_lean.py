"""The lean fast engine: neighbours by arithmetic, the bounded toppled list, the height guard."""
import numpy as np
import pytest
import taichi as ti

from taichi_slides import ModelConfig, runtime
from taichi_slides import engine as engine_module
from taichi_slides.dense import DenseEngine
from taichi_slides.engine import FastEngine
from taichi_slides.lattice import build_neighbours
from taichi_slides.workspace import POOL


@pytest.mark.slow   # a whole engine compile per shape; the golden, oracle and dense tests run these neighbours too
@pytest.mark.parametrize("boundary", ["open", "periodic"])
def test_arithmetic_neighbours_equal_the_tables(boundary):
    runtime.ensure_initialized()
    for L, W in ((1, 1), (2, 1), (3, 2), (4, 3), (5, 7)):
        cfg = ModelConfig(L=L, W=W, mu0=0.5, boundary=boundary)
        with FastEngine(cfg, seed=0, batch=1) as eng:
            ws = eng._ws
            got = np.zeros((5, cfg.sites), np.int32)

            @ti.kernel
            def tables(out: ti.types.ndarray()):
                for s in range(ws.N):
                    out[0, s] = ws.neighbour(s, True, 0)
                    out[1, s] = ws.neighbour(s, True, 1)
                    out[2, s] = ws.neighbour(s, False, 0)
                    out[3, s] = ws.neighbour(s, False, 1)
                    out[4, s] = ws.row_of(s)

            tables(got)
        nb = build_neighbours(cfg)
        for k, name in enumerate(("down_left", "down_right", "up_a", "up_b", "row")):
            assert got[k].tolist() == getattr(nb, name).tolist(), (L, W, boundary, name)


def _fresh(cls, cfg, **kw):
    """An engine on a workspace of its own (not handed to later engines of the shape)."""
    eng = cls(cfg, **kw)
    POOL._free.clear()
    return eng


def test_a_full_toppled_list_clears_the_counts_by_rows(monkeypatch):
    # a list of 2 entries: every avalanche of 2 or more sites is cleared by its rows, and
    # the records, heights and maps equal the dense reference's
    runtime.ensure_initialized()
    monkeypatch.setattr(engine_module, "TOPPLED_MIN", 1)
    monkeypatch.setattr(engine_module, "TOPPLED_SHARE", 10**6)
    cfg = ModelConfig(L=9, W=6, mu0=1.0, boundary="periodic")
    fast = _fresh(FastEngine, cfg, replicas=2, seed=4, batch=64)
    assert fast._ws.toppled_cap == 2
    try:
        with DenseEngine(cfg, replicas=2, seed=4, batch=64) as dense:
            for eng in (fast, dense):
                eng.initialize("random")
            sizes = []
            for _ in range(40):
                a, b = fast.run(5), dense.run(5)
                assert all(np.array_equal(a[k], b[k]) for k in a)
                assert np.array_equal(fast.toppling_map(), dense.toppling_map())
                sizes.append(a["size"])
            assert np.array_equal(fast.heights(), dense.heights())
            assert np.concatenate(sizes, axis=1).max() >= 10  # the rows path ran
    finally:
        fast._ws = None  # drop the small-list workspace


def test_a_height_that_reaches_the_limit_is_refused_not_wrapped(monkeypatch):
    # the guard, with the limit lowered to 3: the cascade of test_engine piles 3 grains on
    # the bottom row (two upper neighbours send 1 + 1 to a site holding 1)
    runtime.ensure_initialized()
    monkeypatch.setattr(engine_module, "HEIGHT_LIMIT", 3)
    cfg = ModelConfig(L=3, W=2, mu0=1.0, boundary="periodic")
    eng = _fresh(FastEngine, cfg, seed=2, batch=7)
    try:
        eng.set_state(np.ones((3, 2), int))
        with pytest.raises(RuntimeError, match="a height reached 3 inside an avalanche"):
            eng.run(1, column=0)
    finally:
        eng._ws = None
