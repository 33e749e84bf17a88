"""The engines against hand-worked avalanches, the pure-Python oracle and each other."""
import itertools

import numpy as np
import pytest

from taichi_slides import ModelConfig, runtime
from taichi_slides.dense import DenseEngine
from taichi_slides.engine import FastEngine
from taichi_slides.schema import RECORD_FIELDS
from taichi_slides.state import random_heights

from .conftest import THREADS
from .oracle import Oracle

ENGINES = [FastEngine, DenseEngine]


def as_lists(records, replica=0):
    return [{k: int(records[k][replica, g]) for k in RECORD_FIELDS} for g in range(records["size"].shape[1])]


def run_oracle(cfg, seed, heights, grains, column=None):
    o = Oracle(cfg, seed, heights)
    recs = [o.drop(column) for _ in range(grains)]
    return recs, np.array(o.heights())


# --- hand-worked avalanches ---------------------------------------------------

@pytest.mark.parametrize("engine", ENGINES)
def test_single_diffusion_toppling(engine):
    # L = 3, W = 3, open, mu0 = 1.  (0,1) holds 1; a grain lands there: h = 2 topples once,
    # one grain each to (1,0) and (1,1) (row 0 is even: columns j-1 and j), which stay at 1.
    cfg = ModelConfig(L=3, W=3, mu0=1.0)
    h = np.zeros((3, 3), int)
    h[0, 1] = 1
    with engine(cfg, seed=1, capture_largest=True) as eng:
        eng.set_state(h)
        rec = as_lists(eng.run(1, column=1))[0]
        assert rec == dict(duration=1, size=1, mass=1, grains_moved=2, outflow_bottom=0,
                           outflow_side=0, length=1, width=1)
        assert eng.heights()[0].tolist() == [[0, 0, 0], [1, 1, 0], [0, 0, 0]]
        assert eng.toppling_map()[0].tolist() == [[0, 1, 0], [0, 0, 0], [0, 0, 0]]


@pytest.mark.parametrize("engine", ENGINES)
def test_dhar_ramaswamy_cascade_to_the_bottom(engine):
    # L = 3, W = 2, periodic, mu0 = 1, every site at 1.  The grain at (0,0) makes it 2:
    # step 1: (0,0) -> (1,1), (1,0) [even row: j-1 = -1 wraps to 1, and j = 0]; both reach 2.
    # step 2: (1,0) -> (2,0),(2,1); (1,1) -> (2,1),(2,0) [odd row: j, j+1 wraps]; row 2 gets 3, 3.
    # step 3: (2,0), (2,1) topple into the bottom sink: 4 grains out; they keep 1 each.
    cfg = ModelConfig(L=3, W=2, mu0=1.0, boundary="periodic")
    with engine(cfg, seed=2) as eng:
        eng.set_state(np.ones((3, 2), int))
        rec = as_lists(eng.run(1, column=0))[0]
        assert rec == dict(duration=3, size=5, mass=5, grains_moved=10, outflow_bottom=4,
                           outflow_side=0, length=3, width=2)
        assert eng.heights()[0].tolist() == [[0, 1], [0, 0], [1, 1]]


@pytest.mark.parametrize("engine", ENGINES)
def test_slope_rule_alone_spills_into_the_side_sink(engine):
    # L = 2, W = 2, open, mu0 = 0 (rule (i) never fires), sigma_c = 2.
    # (0,0) holds 1, (1,0) holds 1.  The grain makes (0,0) = 2; its left neighbour is the side
    # sink (slope 2), its right (1,0) (slope 1): one grain to the side sink.  (0,0) = 1 then has
    # slopes 1 and 0: stable.
    cfg = ModelConfig(L=2, W=2, mu0=0.0, sigma_c=2)
    h = np.array([[1, 0], [1, 0]])
    with engine(cfg, seed=3) as eng:
        eng.set_state(h)
        rec = as_lists(eng.run(1, column=0))[0]
        assert rec == dict(duration=1, size=1, mass=1, grains_moved=1, outflow_bottom=0,
                           outflow_side=1, length=1, width=1)
        assert eng.heights()[0].tolist() == [[1, 0], [1, 0]]
        assert eng.totals()["diffusion_topplings"][0] == 0


def _seed_where(condition, limit=5000):
    for seed in range(limit):
        if condition(seed):
            return seed
    raise AssertionError("no seed found")


@pytest.mark.parametrize("engine", ENGINES)
def test_supercritical_candidate_that_fails_its_draw_ends_the_avalanche(engine):
    # L = 2, W = 2, open, mu0 = 1/2.  (0,0) = 1, (1,0) = 1.  The grain makes (0,0) = 2 and, with a
    # seed whose step-0 draw succeeds, it sends one grain to the side sink and one to (1,0) = 2.
    # (1,0) is now a candidate with h >= hc; with a step-1 draw that fails, nothing topples at
    # step 1: the avalanche stops and (1,0) stays at 2 ("temporarily stable").
    from taichi_slides import rng
    cfg = ModelConfig(L=2, W=2, mu0=0.5)

    def wanted(seed):
        gk = rng.grain_key_py(seed, 0, 0)
        ok0 = rng.site_draw_py(rng.step_key_py(gk, 0), 0, 0) >> 32 < cfg.mu0_threshold
        ok1 = rng.site_draw_py(rng.step_key_py(gk, 1), 2, 0) >> 32 < cfg.mu0_threshold
        return ok0 and not ok1
    seed = _seed_where(wanted)
    with engine(cfg, seed=seed) as eng:
        eng.set_state(np.array([[1, 0], [1, 0]]))
        rec = as_lists(eng.run(1, column=0))[0]
        assert rec == dict(duration=1, size=1, mass=1, grains_moved=2, outflow_bottom=0,
                           outflow_side=1, length=1, width=1)
        assert eng.heights()[0].tolist() == [[0, 0], [2, 0]]


def test_the_oracle_with_memory_one_against_memory_inf():
    # (On the engines directly: test_a_site_that_sends_and_receives_as_much_is_not_affected and
    # test_the_memory_window_ends_at_a_plus_tc_minus_one below.)
    # memory = 1: a site may topple at step t only if it was affected at step t (MODEL.md's
    # Ref. LTU limit); memory = inf lets a candidate that failed its draw retry later.  Same
    # lattice and seeds: the memory = 1 rule holds in every step, and the dynamics do differ.
    base = ModelConfig(L=4, W=3, mu0=0.5, boundary="periodic")
    heights = random_heights(base, 1, 7)[0]
    differ = retried = 0
    for seed in range(30):
        one = Oracle(base.replace(memory=1), seed, heights)
        inf = Oracle(base, seed, heights)
        for _ in range(20):
            r1, ri = one.drop(), inf.drop()
            for t, moves in enumerate(one.trace):
                assert moves.keys() <= one.affected[t]
            for t, moves in enumerate(inf.trace):
                retried += len(moves.keys() - inf.affected[t])
            differ += r1 != ri
    assert differ > 0 and retried > 0
    # and the engines agree with the oracle in that limit (also covered by the table below)
    seed = 3
    expect, expect_h = run_oracle(base.replace(memory=1), seed, heights, 50)
    for engine in ENGINES:
        with engine(base.replace(memory=1), seed=seed) as eng:
            eng.set_state(heights)
            assert as_lists(eng.run(50)) == expect
            assert np.array_equal(eng.heights()[0], expect_h)


def test_the_oracle_with_global_disorder_diffuses_all_or_none():
    # disorder = global: in each step the candidates with h >= hc share one draw, so either all of
    # them diffuse (d = 1) or none does.  This checks the oracle (which the engines must equal,
    # below); the engines are checked directly in test_global_disorder_diffuses_all_candidates_or_none.
    cfg = ModelConfig(L=6, W=5, mu0=0.5, disorder="global", boundary="periodic", sigma_c=3)
    o = Oracle(cfg, 1, random_heights(cfg, 1, 1)[0])
    all_steps = none_steps = 0
    for _ in range(300):
        o.drop()
        for moves, supercritical in zip(o.trace, o.supercritical):
            diffused = {x for x, (_, _, d) in moves.items() if d}
            assert diffused in (set(), supercritical)
            all_steps += bool(diffused)
            none_steps += bool(supercritical) and not diffused
    assert all_steps > 20 and none_steps > 20


# --- the oracle, the dense stepper and the fast engine agree bit for bit ----------

SHAPES = [(1, 1), (1, 4), (3, 1), (2, 2), (4, 3), (5, 6)]
PARAMS = [  # (mu0, hc, sigma_c, boundary, memory, disorder)
    (1.0, 2, 8, "open", "inf", "site"),
    (0.7, 2, 3, "periodic", "inf", "site"),
    (0.4, 3, 2, "open", 1, "site"),
    (0.2, 2, 1, "periodic", 2, "site"),
    (0.0, 2, 2, "open", "inf", "site"),
    (0.6, 5, 4, "periodic", "inf", "global"),
    (0.5, 2, 8, "open", 3, "global"),
]
# every parameter set on the two larger shapes, and a rotating third of them on the tiny ones
CASES = [(shape, p) for k, (shape, p) in enumerate(itertools.product(SHAPES, PARAMS))
         if k % 3 == 0 or shape in [(4, 3), (5, 6)]]


@pytest.mark.parametrize("shape,params", CASES, ids=lambda v: str(v))
def test_oracle_dense_and_fast_agree(shape, params):
    L, W = shape
    mu0, hc, sigma_c, boundary, memory, disorder = params
    cfg = ModelConfig(L=L, W=W, mu0=mu0, hc=hc, sigma_c=sigma_c, boundary=boundary,
                      memory=memory, disorder=disorder)
    seed, grains = 11, 120
    start = random_heights(cfg, 1, seed)[0]
    expect, expect_h = run_oracle(cfg, seed, start, grains)
    for engine in ENGINES:
        with engine(cfg, seed=seed, batch=64) as eng:
            eng.set_state(start)
            got = as_lists(eng.run(grains))
            assert got == expect, f"{engine.name} differs from the oracle"
            assert np.array_equal(eng.heights()[0], expect_h)


@pytest.mark.parametrize("params", PARAMS, ids=str)
def test_fast_equals_dense_on_bigger_lattices_and_many_replicas(params):
    mu0, hc, sigma_c, boundary, memory, disorder = params
    cfg = ModelConfig(L=12, W=9, mu0=mu0, hc=hc, sigma_c=sigma_c, boundary=boundary,
                      memory=memory, disorder=disorder)
    out = []
    for engine in ENGINES:
        with engine(cfg, replicas=3, seed=5, batch=100) as eng:
            eng.initialize("random")
            recs = eng.run(250)
            out.append((recs, eng.heights(), eng.totals()))
    (ra, ha, ta), (rb, hb, tb) = out
    for k in RECORD_FIELDS:
        assert np.array_equal(ra[k], rb[k]), k
    assert np.array_equal(ha, hb)
    for k in ta:
        assert np.array_equal(ta[k], tb[k]), k
    if sigma_c > 1:  # (with sigma_c = 1 every grain slides straight out: mass = L, always)
        assert not np.array_equal(ra["mass"][0], ra["mass"][1])  # replicas are independent streams


# --- conservation for every record --------------------------------------------------

CONSERVATION_SHAPES = [(1, 1), (2, 5), (7, 4), (16, 16)]
CONSERVATION_PARAMS = PARAMS + [(0.3, 4, 1, "open", 1, "site")]
# every parameter set on one shape in turn (each shape twice) in the fast tier; the rest of
# the product, each case a kernel compile of its own, in the slow tier
CONSERVATION_CASES = [
    pytest.param(shape, params, id=f"shape{j}-{params}",
                 marks=() if j == i % len(CONSERVATION_SHAPES) else pytest.mark.slow)
    for i, params in enumerate(CONSERVATION_PARAMS) for j, shape in enumerate(CONSERVATION_SHAPES)]


@pytest.mark.parametrize("shape,params", CONSERVATION_CASES)
def test_grains_are_conserved_in_every_record(shape, params):
    L, W = shape
    mu0, hc, sigma_c, boundary, memory, disorder = params
    cfg = ModelConfig(L=L, W=W, mu0=mu0, hc=hc, sigma_c=sigma_c, boundary=boundary,
                      memory=memory, disorder=disorder)
    # the dense stepper is checked too, on the smaller shapes (it takes a Python step per step)
    for engine, grains in [(FastEngine, 600)] + ([(DenseEngine, 60)] if L * W <= 28 else []):
        _check_conservation(engine, cfg, grains)


def _check_conservation(engine, cfg, grains):
    with engine(cfg, replicas=2, seed=9, batch=256, check_conservation=True) as eng:
        eng.initialize("random")
        before = eng.heights().reshape(2, -1).sum(1)
        recs = eng.run(grains)
        content = eng.take_content()
        previous = np.concatenate([before[:, None], content[:, :-1]], axis=1)
        out = recs["outflow_bottom"] + recs["outflow_side"]
        assert np.array_equal(previous + 1, content + out)
        assert np.array_equal(content[:, -1], eng.heights().reshape(2, -1).sum(1))
        t = eng.totals()
        assert np.array_equal(t["grains_moved"], t["slope_grains"] + 2 * t["diffusion_topplings"])
        assert np.array_equal(t["outflow_bottom"] + t["outflow_side"], out.sum(1))


# --- reproducibility: threads, batches, resumes ------------------------------------

def _reference_run(batch=50, grains=300, replicas=3):
    cfg = ModelConfig(L=10, W=7, mu0=0.45, sigma_c=3)
    with FastEngine(cfg, replicas=replicas, seed=123, batch=batch) as eng:
        eng.initialize("random")
        return eng.run(grains), eng.heights()


def test_identical_across_thread_counts():
    r2, h2 = _reference_run()
    try:
        runtime.init("cpu", threads=1)
        r1, h1 = _reference_run()
    finally:
        runtime.init("cpu", threads=THREADS)
    for k in RECORD_FIELDS:
        assert np.array_equal(r1[k], r2[k])
    assert np.array_equal(h1, h2)


def test_identical_across_batch_sizes():
    ra, ha = _reference_run(batch=300)
    rb, hb = _reference_run(batch=7)
    for k in RECORD_FIELDS:
        assert np.array_equal(ra[k], rb[k])
    assert np.array_equal(ha, hb)


@pytest.mark.parametrize("engine_class", [FastEngine, DenseEngine])
def test_a_gpus_batch_window_gives_the_same_records(monkeypatch, engine_class):
    """On a GPU `run` hands the kernels one batch's record buffer (each array argument is
    copied both ways per call) instead of writing in place: the same records either way."""
    cfg = ModelConfig(L=10, W=7, mu0=0.45, sigma_c=3)
    results = []
    for gpu in (False, True):
        monkeypatch.setattr(runtime, "is_gpu", lambda gpu=gpu: gpu)
        with engine_class(cfg, replicas=3, seed=123, batch=7) as eng:
            eng.initialize("random")
            results.append(eng.run(40))
    for k in RECORD_FIELDS:
        assert results[0][k].shape == (3, 40)
        assert np.array_equal(results[0][k], results[1][k]), k


def test_identical_across_a_cut_and_resume():
    cfg = ModelConfig(L=10, W=7, mu0=0.45, sigma_c=3)
    full, h_full = _reference_run()
    with FastEngine(cfg, replicas=3, seed=123, batch=50) as eng:
        eng.initialize("random")
        first = eng.run(130)
        saved = eng.state()
    with DenseEngine(cfg, replicas=3, seed=123, batch=50) as eng:  # resumed in the other engine
        eng.set_state(**saved)
        second = eng.run(170)
        h = eng.heights()
    for k in RECORD_FIELDS:
        assert np.array_equal(np.concatenate([first[k], second[k]], axis=1), full[k])
    assert np.array_equal(h, h_full)


def test_the_seed_matters():
    cfg = ModelConfig(L=10, W=7, mu0=0.45, sigma_c=3)
    runs = []
    for seed in (1, 2):
        with FastEngine(cfg, seed=seed) as eng:
            eng.initialize("random")
            runs.append(eng.run(200)["mass"])
    assert not np.array_equal(*runs)


def test_largest_avalanche_map_matches_its_record():
    cfg = ModelConfig(L=16, W=16, mu0=0.6)
    with FastEngine(cfg, replicas=2, seed=4, batch=128, capture_largest=True) as eng:
        eng.initialize("random")
        recs = eng.run(500)
        maps, sizes, grains = eng.largest_map()
        for r in range(2):
            g = int(np.argmax(recs["size"][r]))
            assert sizes[r] == recs["size"][r, g]
            assert grains[r] == g  # grain index since the start of the run
            assert (maps[r] > 0).sum() == recs["size"][r, g]
            assert maps[r].sum() == recs["mass"][r, g]


# --- hand-worked cases of the lattice's edges, "affected" and the memory window ---------

@pytest.mark.parametrize("engine", ENGINES)
def test_odd_row_right_neighbour_of_the_last_column_is_a_side_sink(engine):
    # L = 3, W = 2, open, mu0 = 1.  (0,1) = 1 and (1,1) = 1.  The grain makes (0,1) = 2: it
    # sends one grain to each of (1,0), (1,1) (even row: columns j-1, j).  Step 1: (1,1) = 2
    # sends one grain to (2,1) and one to its right neighbour, column 2 of an odd row: the
    # side sink.  (1,0) = 1 and (2,1) = 1 stay.
    cfg = ModelConfig(L=3, W=2, mu0=1.0)
    with engine(cfg, seed=5) as eng:
        eng.set_state(np.array([[0, 1], [0, 1], [0, 0]]))
        rec = as_lists(eng.run(1, column=1))[0]
        assert rec == dict(duration=2, size=2, mass=2, grains_moved=4, outflow_bottom=0,
                           outflow_side=1, length=2, width=1)
        assert eng.heights()[0].tolist() == [[0, 0], [1, 0], [0, 1]]


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("L", [1, 2])
def test_bottom_corner_sites_drain_into_the_bottom_sink(engine, L):
    # The corner of the last row whose neighbour column lies outside 0 .. W-1 sends both
    # grains to the bottom sink, none to the side (the bottom sink takes precedence).
    # L = 1: the last row is even, (0,0)'s left neighbour is column -1.
    # L = 2: the last row is odd, (1,1)'s right neighbour is column W = 2; the grain reaches
    # it through (0,1) = 2, which sends one grain each to (1,0) and (1,1).
    cfg = ModelConfig(L=L, W=2, mu0=1.0)
    with engine(cfg, seed=6) as eng:
        if L == 1:
            eng.set_state(np.array([[1, 0]]))
            rec = as_lists(eng.run(1, column=0))[0]
            assert rec == dict(duration=1, size=1, mass=1, grains_moved=2, outflow_bottom=2,
                               outflow_side=0, length=1, width=1)
            assert not eng.heights().any()
        else:
            eng.set_state(np.array([[0, 1], [0, 1]]))
            rec = as_lists(eng.run(1, column=1))[0]
            assert rec == dict(duration=2, size=2, mass=2, grains_moved=4, outflow_bottom=2,
                               outflow_side=0, length=2, width=1)
            assert eng.heights()[0].tolist() == [[0, 0], [1, 0]]


# L = 2, W = 2, open: a = (0,0) -> (side sink, c); b = (0,1) -> (c, d); c = (1,0) and
# d = (1,1) drain into the bottom sink.  c is fed by a and b, d by b alone.
A, B, C, D = 0, 1, 2, 3  # site indices i * W + j


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("memory", [1, "inf"])
def test_a_site_that_sends_and_receives_as_much_is_not_affected(engine, memory):
    # mu0 = 1, hc = 2, heights a = 2, b = 3, c = 1, d = 0; the grain lands on b.
    # step 0: b = 4 topples: c = 2, d = 1, b = 2.  Affected at 1: b, c, d and a (feeds c).
    # step 1: a, b, c (all at 2) topple: a -> side sink and c, b -> c and d, c -> bottom 2.
    #   c sent 2 and got 2: no net change.  a, b, d changed.
    # memory = 1: only sites affected at 2 are candidates at 2: a, b, d (c is not: its own
    #   height and its downward "neighbours", the sink, did not change).  d = 2 topples; c
    #   keeps its 2 grains.  Records: mass 1 + 3 + 1, outflow bottom 2 + 2.
    # memory = inf: c is still a candidate (affected at 1) and topples again at step 2.
    cfg = ModelConfig(L=2, W=2, mu0=1.0, memory=memory)
    with engine(cfg, seed=7) as eng:
        eng.set_state(np.array([[2, 3], [1, 0]]))
        rec = as_lists(eng.run(1, column=1))[0]
        if memory == 1:
            assert rec == dict(duration=3, size=4, mass=5, grains_moved=10, outflow_bottom=4,
                               outflow_side=1, length=2, width=2)
            assert eng.heights()[0].tolist() == [[0, 0], [2, 0]]
        else:
            assert rec == dict(duration=3, size=4, mass=6, grains_moved=12, outflow_bottom=6,
                               outflow_side=1, length=2, width=2)
            assert not eng.heights().any()


def _draw_ok(seed, step, site, cfg):
    from taichi_slides import rng
    gk = rng.grain_key_py(seed, 0, 0)
    return rng.site_draw_py(rng.step_key_py(gk, step), site, 0) >> 32 < cfg.mu0_threshold


@pytest.mark.parametrize("engine", ENGINES)
def test_the_memory_window_ends_at_a_plus_tc_minus_one(engine):
    # mu0 = 1/2, hc = 2, sigma_c = 7, heights a = 0, b = 1, c = 1, d = 5; the grain lands on b.
    # A seed is chosen (from the RNG twins) whose draws give: step 0 b succeeds (b -> c, d);
    # then c = 2 and d = 6 are affected at step a = 1.  d succeeds at steps 1, 2, 3 (it
    # changes every step, so it stays affected, 6 -> 4 -> 2 -> 0, keeping the avalanche
    # going); c fails at steps 1 and 2 and succeeds at step 3.  c is never affected again:
    # its height does not change and its downward neighbours are the sink.
    # memory = 3: step 3 = a + t_c - 1 is in c's window, so c topples there (2 grains out).
    # memory = 2: step 3 = a + t_c is not; c keeps its 2 grains.
    base = ModelConfig(L=2, W=2, mu0=0.5, sigma_c=7)

    def wanted(seed):
        return (_draw_ok(seed, 0, B, base) and all(_draw_ok(seed, t, D, base) for t in (1, 2, 3))
                and not _draw_ok(seed, 1, C, base) and not _draw_ok(seed, 2, C, base)
                and _draw_ok(seed, 3, C, base))
    seed = _seed_where(wanted)
    for memory, c_topples in [(3, True), (2, False)]:
        with engine(base.replace(memory=memory), seed=seed) as eng:
            eng.set_state(np.array([[0, 1], [1, 5]]))
            rec = as_lists(eng.run(1, column=1))[0]
            n = 1 + 3 + c_topples
            assert rec == dict(duration=4, size=2 + c_topples, mass=n, grains_moved=2 * n,
                               outflow_bottom=6 + 2 * c_topples, outflow_side=0, length=2,
                               width=1 + c_topples), memory
            assert eng.heights()[0].tolist() == [[0, 0], [0 if c_topples else 2, 0]], memory


@pytest.mark.parametrize("engine", ENGINES)
def test_global_disorder_diffuses_all_candidates_or_none(engine):
    # The net-zero lattice above with mu0 = 1/2 and memory = 1, on 256 replicas (independent
    # draws), all from a = 2, b = 3, c = 1, d = 0 with the grain on b.  Step 0: b alone draws.
    # Step 1: a, b, c (all at 2) are candidates with h >= hc.  disorder = global: one draw,
    # so all three topple or none; then step 2 has d alone.  The mass is 0, 1, 1 + 3 or
    # 1 + 3 + 1, never 2 or 3, with probabilities 1/2, 1/4, 1/8, 1/8.  disorder = site:
    # partial steps (mass 2 or 3) occur.
    R = 256
    heights = np.array([[2, 3], [1, 0]])
    masses = {}
    for disorder in ("global", "site"):
        cfg = ModelConfig(L=2, W=2, mu0=0.5, memory=1, disorder=disorder)
        with engine(cfg, replicas=R, seed=8) as eng:
            eng.set_state(heights)
            masses[disorder] = eng.run(1, column=1)["mass"][:, 0]
    g = masses["global"]
    assert set(g.tolist()) == {0, 1, 4, 5}
    sigma = np.sqrt(0.25 / R)
    assert abs((g == 0).mean() - 0.5) < 4 * sigma  # b's step-0 draw, 4 sigma
    assert np.isin(masses["site"], [2, 3]).any()
