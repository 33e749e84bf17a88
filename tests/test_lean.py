"""The lean fast engine: neighbours by arithmetic, flags in the heights, the bounded toppled list,
the height guard."""
import numpy as np
import pytest
import taichi as ti

from taichi_slides import ModelConfig, memory, runtime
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
            got = np.zeros((9, cfg.sites), np.int32)

            @ti.kernel
            def tables(out: ti.types.ndarray()):
                for s in range(ws.N):
                    out[0, s] = ws.neighbour(s, True, 0)
                    out[1, s] = ws.neighbour(s, True, 1)
                    out[2, s] = ws.neighbour(s, False, 0)
                    out[3, s] = ws.neighbour(s, False, 1)
                    out[4, s] = ws.row_of(s)
                    out[5, s], out[6, s] = ws.neighbour_pair(s, True)
                    out[7, s], out[8, s] = ws.neighbour_pair(s, False)

            tables(got)
        nb = build_neighbours(cfg)
        for k, name in enumerate(("down_left", "down_right", "up_a", "up_b", "row")):
            assert got[k].tolist() == getattr(nb, name).tolist(), (L, W, boundary, name)
        for k, name in zip((5, 6, 7, 8), ("down_left", "down_right", "up_a", "up_b")):  # the pairs
            assert got[k].tolist() == getattr(nb, name).tolist(), (L, W, boundary, name, "pair")


def _fresh(cls, cfg, **kw):
    """An engine on a workspace of its own (not handed to later engines of the shape)."""
    eng = cls(cfg, **kw)
    POOL._free.clear()
    return eng


@pytest.mark.parametrize("maps, spans", [(False, False), (True, False), (False, True)])
def test_a_full_toppled_list_clears_the_flags_or_counts_by_rows(monkeypatch, maps, spans):
    # a list of 2 entries: every avalanche of 2 or more sites is cleared by its rows (the
    # TOPPLED flags of the heights, or with maps the counts), or with row spans (large
    # lattices, here forced) by the columns each row's toppled sites span; the records,
    # heights and maps equal the dense reference's.  Periodic: a span may wrap the row's ends.
    runtime.ensure_initialized()
    monkeypatch.setattr(memory, "TOPPLED_MIN", 1)
    monkeypatch.setattr(memory, "TOPPLED_SHARE", 10**6)
    monkeypatch.setattr(engine_module, "ROW_SPAN_SITES", 0 if spans else 2**20)
    cfg = ModelConfig(L=9, W=6, mu0=1.0, boundary="periodic")
    fast = _fresh(FastEngine, cfg, replicas=2, seed=4, batch=64, capture_largest=maps)
    assert fast._ws.toppled_cap == 2
    assert fast._ws.row_spans == spans
    try:
        with DenseEngine(cfg, replicas=2, seed=4, batch=64) as dense:
            for eng in (fast, dense):
                eng.initialize("random")
            sizes = []
            for _ in range(40):
                a, b = fast.run(5), dense.run(5)
                assert all(np.array_equal(a[k], b[k]) for k in a)
                if maps:
                    assert np.array_equal(fast.toppling_map(), dense.toppling_map())
                assert np.array_equal(fast.heights(), dense.heights())  # no flag left behind
                sizes.append(a["size"])
            assert np.concatenate(sizes, axis=1).max() >= 10  # the rows path ran
    finally:
        fast._ws = None  # drop the small-list workspace


def test_the_fast_engine_without_maps_refuses_a_toppling_map():
    runtime.ensure_initialized()
    with FastEngine(ModelConfig(L=4, mu0=1.0), seed=1) as eng:
        eng.run(3)
        with pytest.raises(RuntimeError, match="capture_largest=True"):
            eng.toppling_map()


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


def _bytes_per_site(ws):
    """(bytes of the per-site fields, bytes of the rest per replica), per site and replica."""
    per_site = rest = 0
    for v in vars(ws).values():
        if isinstance(v, ti.Field):
            shape = v.shape
            nbytes = int(np.prod(shape)) * np.dtype(ti.lang.util.to_numpy_type(v.dtype)).itemsize
            if len(shape) == 2 and shape[0] == ws.R and shape[1] >= ws.N:
                per_site += nbytes
            elif shape and shape[0] == ws.R:
                rest += nbytes
    return per_site / (ws.R * ws.N), rest / (ws.R * ws.N)


@pytest.mark.parametrize("memory, maps, expected", [("inf", False, 12), (50, False, 16), ("inf", True, 20)])
def test_the_fast_engine_keeps_12_bytes_per_site(memory, maps, expected):
    # heights (with the flags), net changes, one list: 12; a finite memory adds the
    # last-affected steps, maps the exact counts and the largest avalanche's map; the rest
    # (the toppled list, per-row counts, scalars) is at most 1/64 of the sites' 4 bytes
    # plus a per-row and per-replica part
    runtime.ensure_initialized()
    cfg = ModelConfig(L=128, W=128, mu0=0.7, memory=memory)
    with FastEngine(cfg, replicas=2, seed=0, batch=16, capture_largest=maps) as eng:
        per_site, rest = _bytes_per_site(eng._ws)
    assert expected <= per_site <= expected + 12 / cfg.sites  # the lists' slack slot
    assert rest <= 4 / 64 + 4 / cfg.W + 1024 / cfg.sites


def test_huge_pages_keep_the_memory_as_it_was():
    # a 32 MiB array made after the snapshot of mappings is collapsed (where the system lets
    # it) chunk by chunk; its contents do not change, and only whole resident chunks count
    from taichi_slides import hugepages
    before = hugepages.mappings()
    a = np.arange(8 << 20, dtype=np.int32)  # 32 MiB: its own mapping
    got = hugepages.collapse_new(before)
    assert got % hugepages.HUGE == 0 and 0 <= got <= a.nbytes
    assert np.array_equal(a, np.arange(8 << 20, dtype=np.int32))


@pytest.mark.slow   # an L = 1024 compile
def test_an_engine_on_huge_pages_gives_the_same_records(monkeypatch):
    runtime.ensure_initialized()
    cfg = ModelConfig(L=1024, W=1024, mu0=0.7)
    out = []
    for huge in (True, False):
        monkeypatch.setattr(FastEngine, "_wants_huge_pages", lambda self, h=huge: h)
        eng = _fresh(FastEngine, cfg, seed=3, batch=256)
        try:
            assert (eng.huge_page_bytes > 0) <= huge
            eng.initialize("random")
            out.append((eng.run(300), eng.heights()))
        finally:
            eng.close()
            POOL._free.clear()
    assert all(np.array_equal(out[0][0][k], out[1][0][k]) for k in out[0][0])
    assert np.array_equal(out[0][1], out[1][1])
