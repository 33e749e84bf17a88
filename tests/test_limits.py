"""MODEL.md's exact limits and extreme parameters."""
import numpy as np
import pytest

from taichi_slides import ModelConfig
from taichi_slides.analysis import conditional_mean, fit_cumulative, fit_scaling
from taichi_slides.engine import FastEngine
from taichi_slides.lattice import slopes_stable


def run(cfg, grains, replicas=2, seed=1, init="random", check=False, batch=4096):
    eng = FastEngine(cfg, replicas=replicas, seed=seed, batch=batch, check_conservation=check)
    eng.initialize(init)
    recs = eng.run(grains)
    return eng, recs


def assert_conserved(eng, recs, before):
    content = eng.take_content()
    previous = np.concatenate([before[:, None], content[:, :-1]], axis=1)
    assert np.array_equal(previous + 1, content + recs["outflow_bottom"] + recs["outflow_side"])


# --- mu0 = 1: the deterministic Dhar-Ramaswamy model ----------------------------------

@pytest.mark.parametrize("boundary", ["open", "periodic"])
def test_dhar_ramaswamy_exact_properties(boundary):
    cfg = ModelConfig(L=32, W=24, mu0=1.0, sigma_c=4, boundary=boundary)
    eng, recs = run(cfg, 20_000)
    assert np.array_equal(recs["size"], recs["mass"])       # each site topples at most once
    assert (eng.totals()["slope_grains"] == 0).all()         # rule (ii) never fires
    assert np.array_equal(recs["grains_moved"], 2 * recs["mass"])
    assert set(np.unique(eng.heights())) <= {0, 1}           # stable heights are 0 or 1
    eng.close()


def _sigma_of_mean(series):
    """Standard error of the mean of (blocks, replicas) block means: replicas independent,
    blocks an AR(1) series with its measured lag-1 correlation r, so the naive error is
    scaled by sqrt((1 + r) / (1 - r))."""
    x = series - series.mean()
    r = (x[1:] * x[:-1]).sum() / (x ** 2).sum()
    return series.std(ddof=1) / np.sqrt(series.size) * np.sqrt((1 + r) / (1 - r)), r


def test_dhar_ramaswamy_mean_height_and_mass_per_grain():
    # From the uniform random start (which *is* the steady state) the mean height stays 1/2,
    # and with periodic sides every grain leaves at the bottom after L rows, two grains per
    # toppling: <mass> = L/2 per grain exactly in the mean.  Each within 4 sigma of the
    # mean of 4 replicas x 50 blocks of 2000 grains (sigma: `_sigma_of_mean`; successive
    # height snapshots are correlated, r ~ 0.6).  In the steady state each site is a fair
    # bit, so one snapshot's mean has the standard deviation 0.5 / sqrt(L W) exactly; the
    # scatter of the 200 snapshots is checked against it (relative error of a sample sd:
    # 1 / sqrt(2 * 199) = 0.05, so 0.2 is 4 sigma).
    L, W = 128, 64
    cfg = ModelConfig(L=L, W=W, mu0=1.0, boundary="periodic")
    eng = FastEngine(cfg, replicas=4, seed=2, batch=4096)
    eng.initialize("random")
    means, masses = [], []
    for _ in range(50):
        recs = eng.run(2000)
        means.append(eng.heights().mean(axis=(1, 2)))
        masses.append(recs["mass"].mean(axis=1))
    eng.close()
    means, masses = np.array(means), np.array(masses)  # (blocks, replicas)
    assert 0.8 < means.std(ddof=1) / (0.5 / np.sqrt(L * W)) < 1.2
    sigma_h, _ = _sigma_of_mean(means)
    assert abs(means.mean() - 0.5) < 4 * sigma_h, (means.mean(), sigma_h)
    sigma_m, _ = _sigma_of_mean(masses)
    assert abs(masses.mean() - L / 2) < 4 * sigma_m, (masses.mean(), sigma_m)
    assert recs["outflow_side"].sum() == 0


def test_dhar_ramaswamy_heights_are_uncorrelated():
    cfg = ModelConfig(L=64, W=64, mu0=1.0, boundary="periodic")
    eng, _ = run(cfg, 50_000, replicas=2)
    h = eng.heights().astype(float) - 0.5
    eng.close()
    # along a row, and along both downward links ((i, j) -> (i+1, j) and the other diagonal,
    # (i+1, j-1) below even rows and (i+1, j+1) below odd rows): |corr| < 4 / sqrt(n)
    n = h.size
    even, odd = h[:, 0:-1:2, :], h[:, 1:-1:2, :]
    below_even, below_odd = h[:, 1::2, :], h[:, 2::2, :]
    pairs = [(h[:, :, :-1], h[:, :, 1:]), (h[:, :-1, :], h[:, 1:, :]),
             (even[:, :, 1:], below_even[:, :, :-1]), (odd[:, :, :-1], below_odd[:, :, 1:])]
    for a, b in pairs:
        corr = (a * b).mean() / 0.25
        assert abs(corr) < 4 / np.sqrt(n)


def test_dhar_ramaswamy_exponents():
    # MODEL.md: P(t >= x) ~ x^(-1/2), P(s >= x) ~ x^(-1/3), P(length >= x) ~ x^(-1/2),
    # <size | length> ~ length^(3/2), <width | length> ~ length^(1/2).
    # L = 128, periodic sides (no side sinks to cut avalanches), 2 x 400k grains (~5 s).  The
    # cumulative fits stay below the cutoffs (t ~ L, s ~ L^1.5) and above the lattice scale.
    # Tolerance 0.05 on tau, as the issue asks; the bootstrap errors are ~0.005.
    cfg = ModelConfig(L=128, mu0=1.0, boundary="periodic")
    eng, recs = run(cfg, 400_000, replicas=2, batch=50_000)
    eng.close()
    aval = recs["size"] > 0
    t = recs["duration"][aval]
    s = recs["size"][aval]
    length = recs["length"][aval]
    fit_t = fit_cumulative(t, 4, 64)
    fit_s = fit_cumulative(s, 8, 400)
    fit_l = fit_cumulative(length, 4, 64)
    assert abs(fit_t.tau - 1.5) < 0.05, fit_t
    assert abs(fit_s.tau - 4 / 3) < 0.05, fit_s
    assert abs(fit_l.tau - 1.5) < 0.05, fit_l
    x, mean_s, _ = conditional_mean(length, s)
    slope_s, _ = fit_scaling(x, mean_s, 8, 64)
    x, mean_w, _ = conditional_mean(length, recs["width"][aval])
    slope_w, _ = fit_scaling(x, mean_w, 8, 64)
    assert abs(slope_s - 1.5) < 0.05
    assert abs(slope_w - 0.5) < 0.05


def test_steady_state_outflow_is_one_per_grain():
    # MODEL.md: in the steady state the mean of J is 1 per driven grain.  Over 2 x 100k grains
    # J - 1 = -(change of the pile content) / grains, and the content of a 32 x 32 pile at
    # mu0 = 0.7 fluctuates by far less than 1 % of 10^5 grains.
    # Exactly: sum of J = grains - (content after - content before), per replica.
    cfg = ModelConfig(L=32, W=32, mu0=0.7, boundary="periodic")
    eng, _ = run(cfg, 20_000)
    before = eng.heights().sum(axis=(1, 2))
    recs = eng.run(100_000)
    after = eng.heights().sum(axis=(1, 2))
    eng.close()
    J = recs["outflow_bottom"] + recs["outflow_side"]
    assert np.array_equal(J.sum(axis=1), 100_000 - (after - before))
    assert abs(J.mean() - 1) < 0.01
    assert recs["outflow_side"].sum() == 0  # periodic: no side sinks


# --- mu0 = 0: only the slope rule ------------------------------------------------

def test_mu0_zero_only_the_slope_rule_moves_grains():
    cfg = ModelConfig(L=16, W=16, mu0=0.0, sigma_c=3)
    eng, recs = run(cfg, 20_000, check=True)
    t = eng.totals()
    assert (t["diffusion_topplings"] == 0).all()
    assert (t["slope_grains"] > 0).all()
    assert np.array_equal(t["grains_moved"], t["slope_grains"])
    # the pile builds to the critical slope: mean slope approaches sigma_c (MODEL.md, mu0 -> 0)
    h = eng.heights().mean(axis=(0, 2))
    assert h[0] > h[-1] and h[0] > 0.25 * 3 * 16
    eng.close()


# --- extreme parameters: they finish and conserve grains -------------------------

SLOW = pytest.mark.slow  # each new lattice shape costs a compile: the rest run in the slow tier


@pytest.mark.parametrize("L,W,boundary", [(1, 1, "open"), (1, 1, "periodic"), (2, 2, "periodic"),
                                          pytest.param(1, 7, "open", marks=SLOW),
                                          pytest.param(9, 1, "open", marks=SLOW),
                                          pytest.param(9, 1, "periodic", marks=SLOW),
                                          pytest.param(2, 9, "open", marks=SLOW)])
def test_tiny_lattices(L, W, boundary):
    cfg = ModelConfig(L=L, W=W, mu0=0.5, sigma_c=2, boundary=boundary)
    eng = FastEngine(cfg, replicas=2, seed=3, batch=500, check_conservation=True)
    eng.initialize("random")
    before = eng.heights().reshape(2, -1).sum(1)
    recs = eng.run(2000)
    assert_conserved(eng, recs, before)
    assert slopes_stable(eng.heights(), cfg)
    eng.close()


@pytest.mark.parametrize("cfg", [
    pytest.param(ModelConfig(L=24, W=24, mu0=0.5, sigma_c=1), marks=SLOW),
    ModelConfig(L=24, W=24, mu0=0.5, hc=1000, sigma_c=8),
    ModelConfig(L=24, W=24, mu0=0.5, hc=7, sigma_c=2, memory=1),
], ids=["sigma_c=1", "hc=1000", "hc>sigma_c,memory=1"])
def test_stiff_parameters_finish_and_conserve(cfg):
    eng = FastEngine(cfg, replicas=2, seed=4, batch=2000, check_conservation=True)
    eng.initialize("random")
    before = eng.heights().reshape(2, -1).sum(1)
    recs = eng.run(6000)
    assert_conserved(eng, recs, before)
    assert slopes_stable(eng.heights(), cfg)   # after every avalanche all slopes < sigma_c
    if cfg.hc == 1000:
        assert (eng.totals()["diffusion_topplings"] == 0).all()  # heights never reach hc
    eng.close()


@pytest.mark.slow
def test_tiny_mu0_builds_up_a_slope_limited_pile():
    # mu0 = 1e-6: diffusion is almost never accepted; from empty the pile builds up (about 10^4
    # grains on 16 x 16) until the slope rule alone carries the grains out.  Measured: mean
    # height ~41 (sigma_c = 8), top row ~60, the bottom row ~7 < sigma_c.
    cfg = ModelConfig(L=16, W=16, mu0=1e-6, sigma_c=8)
    eng = FastEngine(cfg, replicas=2, seed=5, batch=5000, check_conservation=True)
    eng.initialize("empty")
    recs = eng.run(80_000)
    assert_conserved(eng, recs, np.zeros(2, np.int64))
    J = recs["outflow_bottom"] + recs["outflow_side"]
    assert J[:, :5000].mean() < 0.7                # build-up: grains stay in the pile
    assert abs(J[:, 60_000:].mean() - 1) < 0.02      # then the outflow balances the input
    rows = eng.heights().mean(axis=(0, 2))
    assert rows.mean() > 0.25 * 8 * 16 and rows[0] > rows[-1]
    assert rows[-1] < 8                               # bottom slope to the sink < sigma_c
    eng.close()


@pytest.mark.slow
def test_large_lattice_512():
    cfg = ModelConfig(L=512, W=512, mu0=0.7)
    eng = FastEngine(cfg, replicas=1, seed=6, batch=2000, check_conservation=True)
    eng.initialize("random")
    before = eng.heights().reshape(1, -1).sum(1)
    recs = eng.run(4000)
    assert_conserved(eng, recs, before)
    assert 256 < recs["length"].max() <= 512  # some avalanches run deep into the lattice
    eng.close()


@pytest.mark.parametrize("engine", ["fast", "dense"])
@pytest.mark.parametrize("mu0,sigma_c", [(1.0, 8), (0.5, 3), (0.2, 1)])
def test_every_grain_moved_lowers_the_potential_by_one(engine, mu0, sigma_c):
    # With periodic sides every move goes one row down (or from the last row into the bottom
    # sink).  With Phi = sum (L - i) h(i, j), dropping a grain adds L and each grain moved
    # lowers Phi by 1: Phi_after = Phi_before + L - grains_moved, exactly, for every record.
    from taichi_slides.dense import DenseEngine
    cfg = ModelConfig(L=9, W=6, mu0=mu0, sigma_c=sigma_c, boundary="periodic")
    weight = (cfg.L - np.arange(cfg.L))[None, :, None]
    cls = FastEngine if engine == "fast" else DenseEngine
    with cls(cfg, replicas=2, seed=11, batch=1, check_conservation=True) as eng:
        eng.initialize("random")
        phi = (weight * eng.heights()).sum(axis=(1, 2))
        for _ in range(150):
            h_before = eng.heights().reshape(2, -1).sum(1)
            rec = eng.run(1)
            new_phi = (weight * eng.heights()).sum(axis=(1, 2))
            assert np.array_equal(new_phi, phi + cfg.L - rec["grains_moved"][:, 0])
            assert np.array_equal(eng.heights().reshape(2, -1).sum(1) + rec["outflow_bottom"][:, 0],
                                  h_before + 1)
            phi = new_phi


# --- slow: longer, larger runs (python -m pytest -m slow) ---------------------------

@pytest.mark.slow
def test_dhar_ramaswamy_exponents_at_L256():
    # 2 x 1M grains at L = 256, periodic (~10 s).  Measured: tau_t = 1.495 +- 0.002 on [8, 128],
    # tau_s = 1.34 on [16, 500]; the remaining offsets are corrections to scaling, hence 0.03.
    cfg = ModelConfig(L=256, mu0=1.0, boundary="periodic")
    eng, recs = run(cfg, 1_000_000, replicas=2, batch=50_000)
    eng.close()
    aval = recs["size"] > 0
    fit_t = fit_cumulative(recs["duration"][aval], 8, 128)
    fit_s = fit_cumulative(recs["size"][aval], 16, 500)
    assert abs(fit_t.tau - 1.5) < 0.03, fit_t
    assert abs(fit_s.tau - 4 / 3) < 0.03, fit_s
    assert np.array_equal(recs["size"], recs["mass"])


@pytest.mark.slow
def test_long_build_up_at_tiny_mu0_on_48x48():
    # mu0 = 1e-6 from empty: ~1.6 M grains fill a 48 x 48 pile to its slope limit (mean height
    # ~115, measured); the totals stay exact (64-bit) and the outflow then balances the input.
    cfg = ModelConfig(L=48, W=48, mu0=1e-6)
    eng = FastEngine(cfg, replicas=2, seed=8, batch=20_000)
    eng.initialize("empty")
    recs = eng.run(2_000_000)
    t = eng.totals()
    content = eng.heights().reshape(2, -1).sum(1)
    assert np.array_equal(content + t["outflow_bottom"] + t["outflow_side"], t["grains"])
    J = recs["outflow_bottom"] + recs["outflow_side"]
    assert J[:, :100_000].mean() < 0.5
    assert abs(J[:, -300_000:].mean() - 1) < 0.01
    assert slopes_stable(eng.heights(), cfg)
    eng.close()
