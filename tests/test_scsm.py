"""The second model, the stochastic critical-slope model (docs/MODEL.md, "A second model"):
its validation, its exact checks on both engines, and the oracle.

Every check runs the engines (and, where said, the pure-Python oracle, written from
docs/MODEL.md, not from rules.py).
"""
from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from taichi_slides import ConfigError, ModelConfig, RunConfig, rng, runtime, simulate
from taichi_slides.dense import DenseEngine
from taichi_slides.engine import FastEngine
from taichi_slides.lattice import down_heights, sink_distance
from taichi_slides.recorder import MODEL_NAMES, read_run
from taichi_slides.schema import RECORD_FIELDS
from taichi_slides.state import check_heights, ramp_heights, random_heights
from taichi_slides.sweep import _canonical, config_hash

from .conftest import THREADS
from .oracle import Oracle

ENGINES = [FastEngine, DenseEngine]


def scsm(L=8, W=None, p=0.5, sigma_1=2, sigma_2=4, redraw="step", **kw) -> ModelConfig:
    """The first rule (redraw = step), named explicitly: this file tests it; the held
    thresholds of redraw = toppling are tests/test_oslo.py's."""
    return ModelConfig(L=L, W=W, model="scsm", sigma_1=sigma_1, sigma_2=sigma_2, p=p, redraw=redraw, **kw)


def as_lists(records, replica=0):
    return [{k: int(records[k][replica, g]) for k in RECORD_FIELDS} for g in range(records["size"].shape[1])]


def outflow(records):
    return records["outflow_bottom"] + records["outflow_side"]


# --- the configuration ----------------------------------------------------------

def test_scsm_config_stores_only_its_own_parameters():
    c = scsm()
    assert (c.mu0, c.hc, c.sigma_c) == (None, None, None)
    d = c.to_dict()
    assert d["model"] == "scsm" and (d["sigma_1"], d["sigma_2"], d["p"]) == (2, 4, 0.5)
    assert not {"mu0", "hc", "sigma_c"} & set(d)
    assert "redraw" not in d and ModelConfig.from_stored(d) == c  # step is stored as files before it were
    t = ModelConfig(L=8, mu0=0.5)
    assert not {"sigma_1", "sigma_2", "p"} & set(t.to_dict()) and t.to_dict()["model"] == "tadic"
    # a stored config without `model` (every file before scsm) is tadic
    old = {k: v for k, v in t.to_dict().items() if k != "model"}
    assert ModelConfig.from_dict(old) == t


@pytest.mark.parametrize("kw,word", [
    (dict(sigma_1=3, sigma_2=3), "sigma_2 must be > sigma_1"),
    (dict(sigma_1=4, sigma_2=2), "sigma_2 must be > sigma_1"),
    (dict(sigma_1=0), "sigma_1 must be >= 1"),
    (dict(sigma_1=1.5), "sigma_1 must be an integer"),
    (dict(p=1.5), "p must be in [0, 1]"),
    (dict(p=-0.1), "p must be in [0, 1]"),
    (dict(p="0.5"), "p must be a number"),
    (dict(sigma_2=10**8), "sigma_2 must be <"),       # the height bound, sigma_2 for sigma_c
    (dict(mu0=0.5), "mu0 does not apply to model scsm"),
    (dict(hc=2), "hc does not apply to model scsm"),
    (dict(sigma_c=8), "sigma_c does not apply to model scsm"),
])
def test_bad_scsm_parameters_are_refused(kw, word):
    base = dict(L=16, model="scsm")
    with pytest.raises(ConfigError, match=None) as exc:
        ModelConfig(**{**base, **kw})
    assert word in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize("name", ["sigma_1", "sigma_2", "p"])
def test_scsm_parameters_are_refused_with_tadic(name):
    with pytest.raises(ConfigError, match=f"{name} does not apply to model tadic"):
        ModelConfig(L=8, mu0=0.5, **{name: 1})


def test_a_tadic_sweep_point_keeps_its_hash():
    # computed before scsm existed (commit 9a7a57b): cached tadic runs keep their file names
    for model, want in [(dict(L=64, mu0=0.7), "9ac76014"),
                        (dict(L=12, mu0=0.4, sigma_c=4, boundary="periodic", memory=3, disorder="global"),
                         "4a459dca")]:
        cfg = _canonical(ModelConfig(**model).to_dict(), RunConfig(grains=1000, seed=3).to_dict())
        assert config_hash(cfg) == want
    assert "model" in _canonical(scsm().to_dict(), RunConfig().to_dict())["model"]


# --- the starts -----------------------------------------------------------------

def test_random_start_is_iid_below_sigma_1():
    h = random_heights(scsm(L=32, sigma_1=3, sigma_2=5), 2, 7)
    assert set(np.unique(h)) == {0, 1, 2}


@pytest.mark.parametrize("boundary", ["open", "periodic"])
def test_ramp_is_the_stable_pile_at_the_loose_angle(boundary):
    cfg = scsm(L=9, W=7, sigma_1=3, sigma_2=5, boundary=boundary)
    d = sink_distance(cfg)
    if boundary == "periodic":
        assert np.array_equal(d, np.repeat(np.arange(9, 0, -1)[:, None], 7, axis=1))  # a plane
    else:  # a roof: side sinks read 0, so the edge columns are one step from a sink
        assert d[0, 0] == 1 and d[8].tolist() == [1] * 7 and d.max() < 9
    h = ramp_heights(cfg, 2)
    assert np.array_equal(h[0], 2 * d) and np.array_equal(h[1], h[0])
    left, right = down_heights(h[0], cfg)
    assert max((h[0] - left).max(), (h[0] - right).max()) == cfg.sigma_1 - 1
    check_heights(h, cfg, 2)  # stable: every slope < sigma_2


def test_init_must_have_every_slope_below_sigma_2():
    cfg = scsm(L=4, W=1)
    h = np.zeros((4, 1), np.int32)
    h[3, 0] = 4  # slope 4 to the bottom sink
    with pytest.raises(ConfigError, match="every slope < sigma_2 = 4"):
        check_heights(h, cfg, 1)
    h[3, 0] = 3
    check_heights(h, cfg, 1)


# --- exact checks on the engines ----------------------------------------------

@pytest.mark.parametrize("engine", ENGINES, ids=lambda e: e.name)
@pytest.mark.parametrize("kw", [dict(p=0.5), dict(p=0.2, boundary="periodic", memory=2),
                                dict(p=0.8, disorder="global", sigma_1=1, sigma_2=3)], ids=str)
def test_conservation_on_every_record(engine, kw):
    cfg = scsm(L=10, W=8, **kw)
    grains = 400 if engine is FastEngine else 60
    with engine(cfg, replicas=2, seed=3, batch=64, check_conservation=True) as eng:
        eng.initialize("ramp")
        before = eng.heights().reshape(2, -1).sum(axis=1)
        recs = eng.run(grains)
        after = eng.take_content()
    prev = np.concatenate([before[:, None], after[:, :-1]], axis=1)
    np.testing.assert_array_equal(prev + 1, after + outflow(recs))
    assert recs["size"].sum() > 0


def test_mean_outflow_is_one_in_the_steady_state():
    # <J> - 1 = (content before - content after) / grains: it vanishes once the pile has
    # settled.  Tolerance: 5 standard errors of the mean of J over batches of 2000 grains.
    cfg = scsm(L=16, p=0.5)
    with FastEngine(cfg, replicas=2, seed=4) as eng:
        eng.initialize("ramp")
        eng.run(60_000)  # transient: from the loose ramp towards the steady slope
        J = outflow(eng.run(100_000)).astype(np.float64)
    means = J.reshape(-1, 2000).mean(axis=1)
    sigma = means.std(ddof=1) / np.sqrt(means.size)
    assert abs(J.mean() - 1) < 5 * sigma, (J.mean(), sigma)
    assert sigma < 0.02  # the tolerance means something


def _same_start(cfg, seed):
    return random_heights(cfg.replace(sigma_1=cfg.sigma_2 - 1), 1, seed)[0]  # slopes < sigma_2, not trivial


@pytest.mark.parametrize("engine", ENGINES, ids=lambda e: e.name)
@pytest.mark.parametrize("boundary", ["open", "periodic"])
@pytest.mark.parametrize("p,which", [(0.0, "sigma_2"), (1.0, "sigma_1")])
@pytest.mark.parametrize("disorder", ["site", "global"])
def test_p_0_and_1_are_the_tadic_model_at_mu0_0(engine, boundary, p, which, disorder):
    # MODEL.md, "Draws": same seed and start give records bit-identical to tadic at mu0 = 0 with
    # sigma_c = sigma_2 (p = 0) or sigma_1 (p = 1), tie coins included
    cfg = scsm(L=9, W=7, p=p, sigma_1=2, sigma_2=5, boundary=boundary, disorder=disorder)
    tadic = ModelConfig(L=9, W=7, mu0=0.0, sigma_c=getattr(cfg, which), boundary=boundary, disorder=disorder)
    start = _same_start(cfg, 5)
    if p == 1.0:
        start = np.minimum(start, cfg.sigma_1 - 1)  # a start stable for sigma_c = sigma_1 too
    grains = 300 if engine is FastEngine else 50
    out = []
    for c in (cfg, tadic):
        with engine(c, seed=9, batch=64) as eng:
            eng.set_state(start)
            out.append((eng.run(grains), eng.heights()))
    for k in RECORD_FIELDS:
        np.testing.assert_array_equal(out[0][0][k], out[1][0][k], err_msg=k)
    np.testing.assert_array_equal(out[0][1], out[1][1])
    assert out[0][0]["grains_moved"].sum() > 0


@pytest.mark.parametrize("p", [0.0, 1.0])
@pytest.mark.parametrize("start", ["ramp", "random", "steep"])
def test_deterministic_limits_move_one_grain_per_toppling(p, start):
    # p = 0 or 1: each avalanche is a single walker, one grain per toppling, from any stable start
    cfg = scsm(L=12, W=10, p=p, sigma_1=2, sigma_2=4, boundary="periodic" if start == "random" else "open")
    with FastEngine(cfg, replicas=2, seed=6) as eng:
        if start == "steep":  # slopes up to sigma_2 - 1 = 3, above the loose angle
            eng.set_state(_same_start(cfg, 6) if p == 0.0 else np.minimum(_same_start(cfg, 6), 1))
        else:
            eng.initialize(start)
        recs = eng.run(5000)
    assert np.array_equal(recs["size"], recs["mass"]) and np.array_equal(recs["mass"], recs["grains_moved"])
    assert recs["size"].max() >= 5  # walkers that travel


@pytest.mark.parametrize("p", [0.0, 1.0])
def test_deterministic_limits_give_J_1_on_every_record_in_the_steady_state(p):
    # MODEL.md: 2 x 10^5 grains at L = 32, sigma_1 = 2, sigma_2 = 4, after the fill from the
    # ramp (p = 0 settles after about 1.4 x 10^5 grains; p = 1 starts at its steady state)
    cfg = scsm(L=32, p=p, sigma_1=2, sigma_2=4)
    with FastEngine(cfg, seed=2) as eng:
        eng.initialize("ramp")
        eng.run(200_000)
        recs = eng.run(200_000)
    assert np.all(outflow(recs) == 1)
    assert np.array_equal(recs["size"], recs["grains_moved"])


# --- hand-worked: one loose and one firm draw -----------------------------------

def _loose(seed, step):
    """The draw of site 0 at `step` of grain 0, replica 0, computed with rng's NumPy twins."""
    gk = rng.grain_key_py(seed, 0, 0)
    return (rng.site_draw_py(rng.step_key_py(gk, step), 0, 0) >> 32) < scsm(p=0.5).p_threshold


# L = 2, W = 1, open, sigma_1 = 2, sigma_2 = 4, p = 0.5; heights (top, bottom) = (3, 1), stable.
# The top site's left neighbour is a side sink (column -1), its right one the bottom site; the
# grain lands on the top: h = 4, slopes 4 (sink) and 3, so it draws at step 0.
#   loose (sigma = 2): 4-0 > 4-1: left, h 3; 3 > 2: left, h 2; 2 >= 2: left, h 1; 1 < 2: stop.
#     3 grains to the side sink; at step 1 the top (h = 1, slopes < sigma_1) draws nothing.
#   firm (sigma = 4): 4 >= 4: left, h 3; 3 < 4: stop.  One grain to the side sink; at step 1
#     the top (slopes 3, 2 >= sigma_1) draws again: firm: nothing moves (duration 1);
#     loose: left, left (3 -> 1), 2 more grains (duration 2, mass 2).
HAND = {
    # seed: (draws at steps 0, 1), record, final heights
    0: ((True, True), dict(duration=1, size=1, mass=1, grains_moved=3, outflow_bottom=0, outflow_side=3,
                           length=1, width=1), [1, 1]),
    3: ((False, False), dict(duration=1, size=1, mass=1, grains_moved=1, outflow_bottom=0, outflow_side=1,
                             length=1, width=1), [3, 1]),
    4: ((False, True), dict(duration=2, size=1, mass=2, grains_moved=3, outflow_bottom=0, outflow_side=3,
                            length=1, width=1), [1, 1]),
}


@pytest.mark.parametrize("seed", sorted(HAND))
def test_hand_worked_loose_and_firm_draws(seed):
    draws, want, heights = HAND[seed]
    assert (_loose(seed, 0), _loose(seed, 1)) == draws  # the cases are what the comment says
    cfg = scsm(L=2, W=1, p=0.5)
    start = np.array([[3], [1]])
    for engine in ENGINES:
        with engine(cfg, seed=seed, batch=8) as eng:
            eng.set_state(start)
            assert as_lists(eng.run(1)) == [want], engine.name
            assert eng.heights()[0, :, 0].tolist() == heights
    o = Oracle(cfg, seed, start)
    assert o.drop() == want and [h[0] for h in o.heights()] == heights


# --- the engines against each other and against the oracle ------------------------

CONFIGS = [
    dict(p=0.5),
    dict(p=0.3, boundary="periodic"),
    dict(p=0.7, memory=1),
    dict(p=0.5, memory=3, boundary="periodic", disorder="global"),
    dict(p=0.6, disorder="global", sigma_1=1, sigma_2=3),
    dict(p=0.4, sigma_1=3, sigma_2=7, memory=2),
]


@pytest.mark.parametrize("kw", CONFIGS, ids=str)
def test_dense_equals_fast_on_every_record(kw):
    cfg = scsm(L=11, W=9, **kw)
    out = []
    for engine in ENGINES:
        with engine(cfg, replicas=3, seed=8, batch=50) as eng:
            eng.initialize("ramp")
            out.append((eng.run(120), eng.heights(), eng.totals()))
    for k in RECORD_FIELDS:
        np.testing.assert_array_equal(out[0][0][k], out[1][0][k], err_msg=k)
    np.testing.assert_array_equal(out[0][1], out[1][1])
    for k in out[0][2]:
        np.testing.assert_array_equal(out[0][2][k], out[1][2][k], err_msg=k)
    assert out[0][0]["mass"].sum() > 50


@pytest.mark.parametrize("kw", CONFIGS, ids=str)
def test_the_oracle_agrees_with_both_engines(kw):
    cfg = scsm(L=6, W=5, **kw)
    seed, grains = 13, 150
    start = _same_start(cfg, seed)
    o = Oracle(cfg, seed, start)
    expect = [o.drop() for _ in range(grains)]
    for engine in ENGINES:
        with engine(cfg, seed=seed, batch=64) as eng:
            eng.set_state(start)
            assert as_lists(eng.run(grains)) == expect, engine.name
            assert np.array_equal(eng.heights()[0], np.array(o.heights()))
    assert sum(r["grains_moved"] for r in expect) > 20


# --- the command line -------------------------------------------------------------

@pytest.fixture
def run_cli():
    """simulate.main in-process; it re-inits Taichi, so the session's runtime is restored after
    (cli_helpers' fixture does it for a whole module: here only the command-line tests need it)."""
    yield lambda *args: simulate.main([str(a) for a in args])
    runtime.init("cpu", threads=THREADS)


BAD = [
    (["--model", "scsm", "--sigma-1", "3", "--sigma-2", "3"], "sigma_2 must be > sigma_1"),
    (["--model", "scsm", "--sigma-1", "4", "--sigma-2", "2"], "sigma_2 must be > sigma_1"),
    (["--model", "scsm", "--p", "1.5"], "p must be in [0, 1]"),
    (["--model", "scsm", "--p", "-0.5"], "p must be in [0, 1]"),
    (["--model", "scsm", "--mu0", "0.5"], "mu0 does not apply to model scsm"),
    (["--model", "scsm", "--hc", "2"], "hc does not apply to model scsm"),
    (["--model", "scsm", "--sigma-c", "8"], "sigma_c does not apply to model scsm"),
    (["--scene", "fig2", "--model", "scsm"], "mu0 does not apply to model scsm"),  # a scene value
    (["--sigma-1", "2"], "sigma_1 does not apply to model tadic"),
    (["--model", "tadic", "--sigma-2", "4"], "sigma_2 does not apply to model tadic"),
    (["--p", "0.5"], "p does not apply to model tadic"),
    (["--scene", "scsm", "--model", "tadic"], "does not apply to model tadic"),
    (["--model", "oslo"], "model"),
]


@pytest.mark.parametrize("args,word", BAD, ids=[" ".join(b[0]) for b in BAD])
def test_bad_scsm_input_is_refused_in_one_line(tmp_path, capsys, run_cli, args, word):
    out = tmp_path / "x.h5"
    code = run_cli(*args, "--L", "8", "--grains", "10", "--out", out, "--quiet")
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and word in err[0] and "Traceback" not in err[0], err
    assert not list(tmp_path.iterdir())


def test_a_config_file_value_of_the_other_model_is_refused(tmp_path, capsys, run_cli):
    toml = tmp_path / "c.toml"
    toml.write_text('model = "scsm"\nsigma-1 = 2\nmu0 = 0.4\n')
    assert run_cli("--config", toml, "--out", tmp_path / "x.h5", "--quiet") == 2
    assert "mu0 does not apply to model scsm" in capsys.readouterr().err


def test_a_scsm_run_file_names_its_model_and_resume_keeps_it(tmp_path, capsys, run_cli):
    out = tmp_path / "s.h5"
    assert run_cli("--model", "scsm", "--L", "10", "--sigma-1", "2", "--sigma-2", "5", "--p", "0.25",
                   "--redraw", "step", "--init", "ramp", "--transient", "100", "--grains", "300", "--replicas", "1",
                   "--out", out, "--quiet") == 0  # the default scene's mu0 = 0.7 is simply not used
    with h5py.File(out) as f:
        assert f.attrs["model"] == MODEL_NAMES["scsm"] == "scsm-landslide"
        model = json.loads(f.attrs["config"])["model"]
    assert model["model"] == "scsm" and (model["sigma_1"], model["sigma_2"], model["p"]) == (2, 5, 0.25)
    assert not {"mu0", "hc", "sigma_c", "redraw"} & set(model)  # step is stored as files before the key
    d = read_run(str(out))
    assert d.model == scsm(L=10, sigma_1=2, sigma_2=5, p=0.25)
    assert np.all(d.records["size"] <= d.records["mass"])
    capsys.readouterr()
    for args, word in [(["--model", "tadic"], "model"), (["--mu0", "0.5"], "mu0 does not apply"),
                       (["--p", "0.5"], "p=0.25")]:
        assert run_cli("--resume", "--out", out, "--grains", "10", "--quiet", *args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0], err
    assert run_cli("--resume", "--out", out, "--grains", "50", "--quiet") == 0
    assert read_run(str(out), records=False).state["recorded"] == 350
