"""scsm with redraw = toppling: thresholds held until a site topples (docs/MODEL.md, "When
the critical slope is redrawn"), and its control, the one-dimensional Oslo model.

The exact checks of MODEL.md: conservation on every record, p = 0 and p = 1 as the Tadić
model at mu0 = 0, hand-worked tiny lattices (a tie, and a threshold redrawn between two
topplings of one site), the oracle (tests/oracle.py, written from MODEL.md) against both
engines, dense = fast (running ahead included), resume = uninterrupted, and in 1D the mean
mass per grain L and the potential identity on every record.
"""
import json

import h5py
import numpy as np
import pytest

from taichi_slides import rng, runtime, simulate
from taichi_slides.config import ConfigError, ModelConfig, RunConfig
from taichi_slides.dense import DenseEngine
from taichi_slides.engine import FastEngine
from taichi_slides.recorder.reader import read_run
from taichi_slides.schema import RECORD_FIELDS
from taichi_slides.state import ramp_heights, relax_start, start_thresholds
from taichi_slides.sweep import _canonical, config_hash

from .conftest import THREADS
from .oracle import Oracle

ENGINES = [FastEngine, DenseEngine]


def held(L=8, W=None, p=0.5, sigma_1=2, sigma_2=4, **kw) -> ModelConfig:
    return ModelConfig(L=L, W=W, model="scsm", sigma_1=sigma_1, sigma_2=sigma_2, p=p, redraw="toppling", **kw)


def as_lists(records, replica=0):
    return [{k: int(records[k][replica, g]) for k in RECORD_FIELDS} for g in range(records["size"].shape[1])]


def outflow(records):
    return records["outflow_bottom"] + records["outflow_side"]


# --- the configuration ----------------------------------------------------------

def test_redraw_is_toppling_by_default_and_step_when_stored_without_it():
    c = ModelConfig(L=8, model="scsm")
    assert c.redraw == "toppling" and c.held_thresholds
    assert c.to_dict()["redraw"] == "toppling" and ModelConfig.from_stored(c.to_dict()) == c
    step = c.replace(redraw="step")
    assert "redraw" not in step.to_dict()  # stored as every file before the key
    assert ModelConfig.from_stored(step.to_dict()) == step and not step.held_thresholds
    assert ModelConfig.from_dict(step.to_dict()) == c  # a user's model without the key: the default
    assert ModelConfig(L=8, mu0=0.5).redraw is None


@pytest.mark.parametrize("kw,word", [
    (dict(model="scsm", memory=3), "memory must be inf with redraw = toppling"),
    (dict(model="scsm", disorder="global"), "disorder must be site with redraw = toppling"),
    (dict(model="scsm", redraw="sometimes"), "redraw must be one of toppling, step"),
    (dict(mu0=0.5, redraw="toppling"), "redraw does not apply to model tadic"),
])
def test_bad_redraw_settings_are_refused_in_one_line(kw, word):
    with pytest.raises(ConfigError, match=word) as exc:
        ModelConfig(L=8, **kw)
    assert "\n" not in str(exc.value)
    ModelConfig(L=8, model="scsm", redraw="step", memory=3, disorder="global")  # the first rule takes them


def test_sweep_points_of_the_first_rule_keep_their_hashes():
    # computed at 14a6f77, before the key existed: cached scsm points keep their file names
    run = RunConfig(grains=1000, seed=3, init="ramp").to_dict()
    for model, want in [(dict(L=64, sigma_1=2, sigma_2=4, p=0.5), "0c94575b"),
                        (dict(L=32, sigma_1=2, sigma_2=3, p=0.3, boundary="periodic", memory=2), "95c1c9ca")]:
        cfg = ModelConfig(model="scsm", redraw="step", **model)
        assert config_hash(_canonical(cfg.to_dict(), run)) == want
        assert config_hash(_canonical(cfg.replace(redraw="toppling", memory="inf").to_dict(), run)) != want


# --- the thresholds as state ------------------------------------------------------

def test_first_thresholds_are_drawn_per_site_with_probability_p():
    cfg = held(L=64, W=64, p=0.3, sigma_1=2, sigma_2=5)
    t = start_thresholds(cfg, 2, seed=9)
    assert set(np.unique(t)) == {2, 5} and not np.array_equal(t[0], t[1])
    share = (t == 2).mean()
    assert abs(share - 0.3) < 4 * np.sqrt(0.3 * 0.7 / t.size)  # 4 sigma of a binomial share
    assert np.array_equal(start_thresholds(cfg, 2, seed=9), t)  # a pure function of (seed, replica)
    o = Oracle(held(L=5, W=4, p=0.3), 9, np.zeros((5, 4), int))  # the oracle's own derivation
    assert np.array_equal(np.array(o.thresholds()), start_thresholds(held(L=5, W=4, p=0.3), 1, 9)[0])


@pytest.mark.parametrize("engine", ENGINES, ids=lambda e: e.name)
def test_thresholds_are_set_and_read_back(engine):
    cfg = held(L=6, W=5)
    theta = np.where(np.arange(30).reshape(6, 5) % 3 == 0, 2, 4)
    with engine(cfg, replicas=2, seed=1, batch=16) as eng:
        eng.set_state(np.zeros((6, 5), np.int32), thresholds=theta)
        assert np.array_equal(eng.state()["thresholds"], np.broadcast_to(theta, (2, 6, 5)))
        with pytest.raises(ConfigError, match="thresholds must each be sigma_1 = 2 or sigma_2 = 4"):
            eng.set_state(thresholds=np.full((6, 5), 3))
    with FastEngine(ModelConfig(L=6, W=5, mu0=0.5), seed=1) as eng:
        assert "thresholds" not in eng.state()
        with pytest.raises(ConfigError, match="thresholds apply only to scsm"):
            eng.set_state(thresholds=theta)


def test_an_unstable_start_is_relaxed_by_the_rule_as_the_oracle_does():
    # a ramp at slope 2 holds slopes >= sigma_1 = 2 where a site drew the loose threshold
    cfg = held(L=7, W=6, p=0.5, sigma_1=2, sigma_2=4)
    steep = 2 * ramp_heights(cfg, 1)[0]
    o = Oracle(cfg, 5, steep)
    assert o.relax_steps > 0
    h, theta, steps = relax_start(steep[None], start_thresholds(cfg, 1, 5), cfg, 5)
    assert steps == o.relax_steps
    assert np.array_equal(h[0], np.array(o.heights())) and np.array_equal(theta[0], np.array(o.thresholds()))
    expect = [o.drop() for _ in range(60)]
    for engine in ENGINES:
        with engine(cfg, seed=5, batch=32) as eng:
            eng.set_state(steep)
            assert as_lists(eng.run(60)) == expect, engine.name
            assert np.array_equal(eng.thresholds()[0], np.array(o.thresholds()))


# --- hand-worked tiny lattices -------------------------------------------------------

def _draws(seed, steps, site=0):
    """(loose threshold drawn, tie coin says left) of `site` at each step of grain 0, replica 0,
    p = 1/2, from rng's Python twins."""
    gk = rng.grain_key_py(seed, 0, 0)
    out = []
    for t in range(steps):
        k = rng.step_key_py(gk, t)
        out.append(((rng.site_draw_py(k, site, 0) >> 32) < 2**31, (rng.site_draw_py(k, site, 1) >> 63) == 0))
    return out


def _seed_where(want, steps):
    """The first seed whose draws match `want` (a predicate of _draws)."""
    return next(s for s in range(10_000) if want(_draws(s, steps)))


# A tie: L = 2, W = 2, open, sigma_1 = 2, sigma_2 = 3, heights [[1, 0], [0, 0]], every threshold
# 2 (stable: the top-left site's slopes are 1).  The grain lands on (0, 0): h = 2; its left
# neighbour is a side sink, its right one (1, 0) has h = 0: slopes 2 and 2, a tie, >= 2.
#   coin left: the grain leaves by the side sink; coin right: it lands on (1, 0), whose slope
#   to the bottom sink, 1, is below 2.  Either way one toppling in one step, and (0, 0) keeps
#   the threshold it drew (draw 0).
@pytest.mark.parametrize("left", [True, False])
def test_hand_worked_tie(left):
    seed = _seed_where(lambda d: d[0][1] == left, 1)
    cfg = held(L=2, W=2, p=0.5, sigma_1=2, sigma_2=3, boundary="open")
    start = np.array([[1, 0], [0, 0]])
    want = dict(duration=1, size=1, mass=1, grains_moved=1, outflow_bottom=0, outflow_side=int(left),
                length=1, width=1)
    heights = [[1, 0], [0, 0]] if left else [[1, 0], [1, 0]]
    theta = [[2 if _draws(seed, 1)[0][0] else 3, 2], [2, 2]]
    for engine in ENGINES:
        with engine(cfg, seed=seed, batch=4) as eng:
            eng.set_state(start, thresholds=np.full((2, 2), 2))
            assert as_lists(eng.run(1, column=0)) == [want], engine.name
            assert eng.heights()[0].tolist() == heights and eng.thresholds()[0].tolist() == theta


# A threshold redrawn between two topplings of one site: L = 1, W = 1, sigma_1 = 1,
# sigma_2 = 3, h = 2 under the firm threshold 3 (stable).  The grain makes h = 3 >= 3: one
# grain to the bottom sink, h = 2, and the site draws again (step 0, draw 0):
#   firm (3): 2 < 3, stop: one toppling.
#   loose (1): 2 >= 1 at step 1: h = 1, draw again: firm: stop (two topplings, h = 1);
#     loose: 1 >= 1 at step 2: h = 0 (three topplings), then nothing can move.
HAND = {
    "firm": (lambda d: not d[0][0], 1, 2, 3),
    "loose, firm": (lambda d: d[0][0] and not d[1][0], 2, 1, 3),
    "loose, loose": (lambda d: d[0][0] and d[1][0], 3, 0, None),
}


@pytest.mark.parametrize("case", sorted(HAND))
def test_hand_worked_threshold_redrawn_between_topplings(case):
    want_draws, topplings, h_end, theta_end = HAND[case]
    seed = _seed_where(want_draws, 3)
    if theta_end is None:  # the third toppling's draw
        theta_end = 1 if _draws(seed, 3)[2][0] else 3
    cfg = held(L=1, W=1, p=0.5, sigma_1=1, sigma_2=3)
    want = dict(duration=topplings, size=1, mass=topplings, grains_moved=topplings, outflow_bottom=topplings,
                outflow_side=0, length=1, width=1)
    for engine in ENGINES:
        with engine(cfg, seed=seed, batch=4) as eng:
            eng.set_state(np.array([[2]]), thresholds=np.array([[3]]))
            assert as_lists(eng.run(1)) == [want], engine.name
            assert eng.heights()[0].tolist() == [[h_end]] and eng.thresholds()[0].tolist() == [[theta_end]]
    o = Oracle(cfg, seed, [[2]], thresholds=[[3]])
    assert o.drop() == want and o.heights() == [[h_end]]


# --- the engines against each other and against the oracle ------------------------

CONFIGS = [
    dict(p=0.5),
    dict(p=0.3, boundary="periodic"),
    dict(p=0.7, sigma_1=1, sigma_2=3),
    dict(p=0.5, sigma_1=3, sigma_2=4, boundary="periodic"),
]


@pytest.mark.parametrize("kw", CONFIGS, ids=str)
def test_the_oracle_agrees_with_both_engines(kw):
    cfg = held(L=6, W=5, **kw)
    seed, grains = 13, 150
    start = ramp_heights(cfg, 1)[0]
    o = Oracle(cfg, seed, start)
    expect = [o.drop() for _ in range(grains)]
    for engine in ENGINES:
        with engine(cfg, seed=seed, batch=64) as eng:
            eng.set_state(start)
            assert as_lists(eng.run(grains)) == expect, engine.name
            assert np.array_equal(eng.heights()[0], np.array(o.heights()))
            assert np.array_equal(eng.thresholds()[0], np.array(o.thresholds()))
    assert sum(r["mass"] for r in expect) > grains and any(r["mass"] > r["size"] for r in expect)


@pytest.mark.parametrize("kw", CONFIGS[:2], ids=str)
def test_dense_equals_fast_on_every_record(kw):
    cfg = held(L=11, W=9, **kw)
    out = []
    for engine in ENGINES:
        with engine(cfg, replicas=3, seed=8, batch=50) as eng:
            eng.initialize("ramp")
            out.append((eng.run(120), eng.state()))
    for k in RECORD_FIELDS:
        np.testing.assert_array_equal(out[0][0][k], out[1][0][k], err_msg=k)
    for k in ("heights", "thresholds", "grains"):
        np.testing.assert_array_equal(out[0][1][k], out[1][1][k], err_msg=k)
    assert out[0][0]["mass"].sum() > 100


def test_running_ahead_keeps_records_and_thresholds():
    cfg = held(L=10, W=7, p=0.4)
    with FastEngine(cfg, replicas=3, seed=123, batch=50) as eng:
        eng.initialize("ramp")
        plain = eng.run(200)
        plain_state = eng.state()
    with FastEngine(cfg, replicas=3, seed=123, batch=50, ahead=True) as eng:
        eng.initialize("ramp")
        parts, got, states = [], 0, []
        while got < 200:
            recs = eng.run_ahead(min(37, 200 - got), 20, until=200 - got)
            got += recs["size"].shape[1]
            parts.append({k: v.copy() for k, v in recs.items()})
            states.append(eng.state())
    for k in RECORD_FIELDS:
        np.testing.assert_array_equal(np.concatenate([p[k] for p in parts], axis=1), plain[k], err_msg=k)
    for k in ("heights", "thresholds", "grains"):
        np.testing.assert_array_equal(states[-1][k], plain_state[k], err_msg=k)


# --- exact checks on the engines ----------------------------------------------

@pytest.mark.parametrize("kw", [dict(p=0.5), dict(p=0.2, boundary="periodic")], ids=str)
def test_conservation_on_every_record(kw):
    cfg = held(L=10, W=8, **kw)
    with FastEngine(cfg, replicas=2, seed=3, batch=64, check_conservation=True) as eng:
        eng.initialize("ramp")
        before = eng.heights().reshape(2, -1).sum(axis=1)
        recs = eng.run(2000)
        after = eng.take_content()
    prev = np.concatenate([before[:, None], after[:, :-1]], axis=1)
    np.testing.assert_array_equal(prev + 1, after + outflow(recs))
    assert np.array_equal(recs["mass"], recs["grains_moved"])  # one grain per toppling
    assert recs["mass"].max() > recs["size"].max()  # sites topple more than once


@pytest.mark.parametrize("engine", ENGINES, ids=lambda e: e.name)
@pytest.mark.parametrize("p,which", [(0.0, "sigma_2"), (1.0, "sigma_1")])
@pytest.mark.parametrize("boundary", ["open", "periodic"])
def test_p_0_and_1_are_the_tadic_model_at_mu0_0(engine, p, which, boundary):
    # MODEL.md: no threshold draws, and from a stable start a single walker, so records are
    # bit-identical to tadic at mu0 = 0 with sigma_c = sigma_2 (p = 0) or sigma_1 (p = 1)
    cfg = held(L=9, W=7, p=p, sigma_1=2, sigma_2=5, boundary=boundary)
    tadic = ModelConfig(L=9, W=7, mu0=0.0, sigma_c=getattr(cfg, which), boundary=boundary)
    start = ramp_heights(tadic, 1)[0]  # every slope sigma_c - 1: stable for both, and steep
    grains = 300 if engine is FastEngine else 60
    out = []
    for c in (cfg, tadic):
        with engine(c, seed=9, batch=64) as eng:
            eng.set_state(start)
            out.append((eng.run(grains), eng.heights()))
    for k in RECORD_FIELDS:
        np.testing.assert_array_equal(out[0][0][k], out[1][0][k], err_msg=k)
    np.testing.assert_array_equal(out[0][1], out[1][1])
    assert out[0][0]["grains_moved"].sum() > grains


@pytest.mark.parametrize("p", [0.0, 1.0])
def test_p_0_and_1_keep_mixed_thresholds_until_their_sites_topple(p):
    # a state may hold both thresholds where p makes every new draw certain (an earlier p = 0.5
    # run's final state): each site keeps its own until it topples, in both engines and the oracle
    cfg = held(L=6, W=5, p=p, sigma_1=2, sigma_2=4)
    theta = np.where((np.arange(30).reshape(6, 5) % 2) == 0, 2, 4)
    start = ramp_heights(cfg, 1)[0]
    o = Oracle(cfg, 21, start, thresholds=theta)
    expect = [o.drop() for _ in range(120)]
    for engine in ENGINES:
        with engine(cfg, seed=21, batch=32) as eng:
            eng.set_state(start, thresholds=theta)
            assert as_lists(eng.run(120)) == expect, engine.name
            assert np.array_equal(eng.thresholds()[0], np.array(o.thresholds()))
    assert len(set(np.array(o.thresholds()).ravel())) == 2  # some sites kept the other threshold


# --- the one-dimensional Oslo model (W = 1, periodic) ------------------------------

OSLO = dict(W=1, boundary="periodic", sigma_1=2, sigma_2=3, p=0.5)


def test_oslo_1d_mass_is_the_drop_of_the_potential_on_every_record():
    # potential P = sum_i (L - i) h(i): the grain adds L, each toppling moves one grain one row
    # down (or out from the last row) and lowers P by exactly 1, so mass = P_before + L - P_after
    L = 20
    cfg = held(L=L, **OSLO)
    weight = (L - np.arange(L))
    with FastEngine(cfg, seed=4, batch=16) as eng:
        eng.initialize("empty")
        eng.run(2000)  # near the steady state (the chain holds about 0.87 L^2 = 350 grains)
        P = [int(weight @ eng.heights()[0, :, 0])]
        masses = []
        for _ in range(300):
            masses.append(int(eng.run(1)["mass"][0, 0]))
            P.append(int(weight @ eng.heights()[0, :, 0]))
    assert masses == [P[k] + L - P[k + 1] for k in range(300)]
    assert max(masses) > 2 * L  # avalanches bigger than a walker


def test_oslo_1d_mean_mass_per_grain_is_L():
    # exact in the steady state (each grain crosses L rows, one per toppling).  Tolerance: 3
    # standard errors of the mean over batches of 5000 grains (longer than the correlation time).
    L = 32
    cfg = held(L=L, **OSLO)
    with FastEngine(cfg, replicas=2, seed=6) as eng:
        eng.initialize("empty")
        eng.run(20_000)  # fill (about 0.87 L^2 grains) and relax towards the steady state
        recs = eng.run(200_000)
    m = recs["mass"].astype(np.float64).reshape(-1, 5000).mean(axis=1)
    err = m.std(ddof=1) / np.sqrt(m.size)
    assert abs(m.mean() - L) < 3 * err, (m.mean(), err)
    assert err < 0.02 * L  # the tolerance means something
    J = outflow(recs)
    assert np.all(recs["outflow_side"] == 0) and abs(J.mean() - 1) < 0.01


# --- the command line and the run file ---------------------------------------------

@pytest.fixture
def run_cli():
    yield lambda *args: simulate.main([str(a) for a in args])
    runtime.init("cpu", threads=THREADS)


MODEL = ["--model", "scsm", "--L", "10", "--width", "9", "--sigma-1", "2", "--sigma-2", "3", "--p", "0.4"]
ARGS = [*MODEL, "--init", "ramp", "--transient", "200", "--replicas", "2", "--seed", "5", "--quiet"]


def test_a_run_file_holds_the_thresholds_and_resume_is_exact(tmp_path, run_cli):
    one, cut = tmp_path / "one.h5", tmp_path / "cut.h5"
    assert run_cli(*ARGS, "--grains", "600", "--out", one) == 0
    assert run_cli(*ARGS, "--grains", "250", "--out", cut) == 0
    assert run_cli("--resume", "--out", cut, "--grains", "350", "--quiet") == 0
    a, b = read_run(str(one)), read_run(str(cut))
    assert a.model.redraw == b.model.redraw == "toppling"
    for k in RECORD_FIELDS:
        np.testing.assert_array_equal(a.records[k], b.records[k], err_msg=k)
    for k in ("heights", "thresholds", "grains"):
        np.testing.assert_array_equal(a.state[k], b.state[k], err_msg=k)
    assert set(np.unique(a.state["thresholds"])) == {2, 3}
    with h5py.File(one) as f:
        assert json.loads(f.attrs["config"])["model"]["redraw"] == "toppling"
        assert f["state/threshold"].shape == (2, 10, 9)


def test_init_from_a_file_with_and_without_thresholds(tmp_path, run_cli, capsys):
    src, again, step = tmp_path / "src.h5", tmp_path / "again.h5", tmp_path / "step.h5"
    assert run_cli(*ARGS, "--grains", "300", "--out", src) == 0
    held_src = read_run(str(src)).state
    # with thresholds: kept, and the run continues from them
    assert run_cli(*MODEL, "--init", src, "--transient", "0", "--grains", "0", "--replicas", "2",
                   "--seed", "5", "--quiet", "--out", again) == 0
    assert np.array_equal(read_run(str(again)).state["thresholds"], held_src["thresholds"])
    # without (a file of the first rule): thresholds drawn, the start relaxed, every slope < theta
    assert run_cli(*ARGS, "--redraw", "step", "--grains", "300", "--out", step) == 0
    out = tmp_path / "from_step.h5"
    assert run_cli(*MODEL, "--init", step, "--transient", "0", "--grains", "50", "--replicas", "2",
                   "--seed", "5", "--quiet", "--out", out) == 0
    d = read_run(str(out))
    st = read_run(str(step)).state
    # the run's start: thresholds drawn from its start key, the step file's heights relaxed by the rule
    cfg = held(L=10, W=9, p=0.4, sigma_1=2, sigma_2=3)
    h, theta, _ = relax_start(st["heights"], start_thresholds(cfg, 2, 5), cfg, 5)
    again_start = tmp_path / "start.h5"
    assert run_cli(*MODEL, "--init", step, "--transient", "0", "--grains", "0", "--replicas", "2",
                   "--seed", "5", "--quiet", "--out", again_start) == 0
    s0 = read_run(str(again_start)).state
    assert np.array_equal(s0["heights"], h) and np.array_equal(s0["thresholds"], theta)
    from taichi_slides.lattice import down_heights
    for state in (s0, d.state):  # stable under its thresholds: every slope < theta
        left, right = down_heights(state["heights"], cfg)
        assert np.all(np.maximum(state["heights"] - left, state["heights"] - right) < state["thresholds"])
    capsys.readouterr()
    assert run_cli(*ARGS, "--memory", "3", "--grains", "10", "--out", tmp_path / "bad.h5") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "memory must be inf with redraw = toppling" in err[0]
    assert not (tmp_path / "bad.h5").exists()


def test_the_engine_memory_is_13_bytes_per_site():
    from taichi_slides import memory
    model = held(L=2048, W=2048)
    run = RunConfig(replicas=1, engine="fast")
    tadic = ModelConfig(L=2048, mu0=0.5)
    per_site = memory.engine_bytes(model, run) / model.sites
    assert 13 <= per_site < 13.1 and memory.engine_bytes(tadic, run) / tadic.sites < 12.1
