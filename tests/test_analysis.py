"""The analysis library on data with known answers: estimators, errors, windows, moments, collapse."""
import subprocess
import sys

import numpy as np
import pytest

from taichi_slides import analysis as A
from taichi_slides.analysis import (conditional_mean, cumulative, fit_cumulative, fit_power_law,
                                    fit_scaling, log_binned_density, multifractal_spectrum)
from taichi_slides.analysis.state import _downward_tables
from taichi_slides.config import ModelConfig
from taichi_slides.lattice import build_neighbours


# --- exact samplers -------------------------------------------------------------------

def pareto_integers(tau, n, rng, cap=1e15):
    """Integers with P(X >= k) = k^(1 - tau) exactly (a floored Pareto variable, no cutoff)."""
    u = 1.0 - rng.random(n)
    return np.floor(np.minimum(u ** (-1.0 / (tau - 1.0)), cap)).astype(np.int64)


_CDF = {}


def power_law_sample(tau, n, rng, xmax=10**5, xmin=1):
    """Integers with P(X = k) proportional to k^-tau on xmin .. xmax, exactly."""
    key = (tau, xmin, xmax)
    if key not in _CDF:
        c = np.cumsum(np.arange(xmin, xmax + 1, dtype=float) ** -tau)
        _CDF[key] = c / c[-1]
    return xmin + np.searchsorted(_CDF[key], rng.random(n))


def within_68(hits, n):
    """The fraction inside +-1 sigma is 68.27 % within 3 binomial standard deviations."""
    p = 0.6827
    frac = np.mean(hits)
    return abs(frac - p) <= 3 * np.sqrt(p * (1 - p) / n), frac


# --- the first analysis layer (kept: the figure scripts use it) ----------------------

def test_cumulative_is_the_fraction_at_or_above():
    x, P = cumulative(np.array([1, 1, 2, 5]))
    assert x.tolist() == [1, 2, 5] and P.tolist() == [1.0, 0.5, 0.25]


@pytest.mark.parametrize("tau", [1.25, 1.5, 2.0])
def test_fits_recover_a_known_exponent_within_their_error(tau):
    rng = np.random.default_rng(int(tau * 100))
    mle = fit_power_law(power_law_sample(tau, 200_000, rng), 5, 500)
    assert abs(mle.tau - tau) < 4 * mle.error and mle.error < 0.02
    cum = fit_cumulative(pareto_integers(tau, 200_000, np.random.default_rng(1)), 5, 200)
    assert abs(cum.tau - tau) < max(4 * cum.error, 0.02) and cum.error < 0.03


def test_scaling_fit_and_conditional_mean():
    x = np.repeat(np.arange(1, 101), 3)
    y = 2.0 * x ** 1.5
    keys, mean, counts = conditional_mean(x, y)
    assert counts.tolist() == [3] * 100
    slope, err = fit_scaling(keys, mean, 2, 100)
    assert slope == pytest.approx(1.5, abs=1e-9)


def test_log_binned_density_is_a_density_per_integer():
    c, p = log_binned_density(np.ones(100, int))
    assert c.tolist() == [1.0] and p.tolist() == [1.0]
    v = np.tile(np.arange(1, 1001), 20)  # uniform on 1..1000: P(x) = 1/1000 everywhere
    c, p = log_binned_density(v)
    assert np.allclose(p, 1e-3) and np.all(np.diff(c) > 0)


def test_multifractal_transform_inverts_the_scaling_form():
    L, L0, X0 = 96.0, 0.25, 0.25
    alpha = np.linspace(0.2, 1.2, 11)
    phi = -0.8 * alpha ** 2
    x = X0 * (L / L0) ** alpha
    p = (L / L0) ** phi
    a, f = multifractal_spectrum(x, p, L, L0, X0)
    assert np.allclose(a, alpha) and np.allclose(f, phi)


# --- estimators --------------------------------------------------------------------

def test_mle_solves_the_likelihood_equation_exactly():
    # E_tau[log x] on [lo, hi] computed by brute force equals the mean log it was solved for
    for lo, hi, tau in [(1, 10, 0.7), (3, 5000, 1.4), (20, 300, 2.6), (1, 10**6, 1.2)]:
        k = np.arange(lo, hi + 1, dtype=float)
        w = k ** -tau
        m = (w * np.log(k)).sum() / w.sum()
        assert A.mle_tau(np.array([m]), np.array([lo]), np.array([hi]))[0] == pytest.approx(tau, abs=2e-4)


def test_binned_mle_equals_the_exact_mle_on_single_integer_bins_and_ignores_parity():
    rng = np.random.default_rng(3)
    v = power_law_sample(1.6, 20_000, rng, xmax=40)
    edges = np.arange(1, 42)
    counts = np.bincount(v, minlength=42)[1:41].astype(float)
    exact = A.mle_tau(np.array([np.log(v).mean()]), np.array([1]), np.array([40]))
    binned = A.binned_mle_tau(counts[None], edges, np.array([0]), np.array([40]), exact)
    assert binned[0] == pytest.approx(exact[0], abs=1e-8)
    # only even values (as outflows at mu0 = 1): 2 X has the exponent of X; the fit on even
    # bin edges reads it, the unbinned MLE over all integers does not
    v = 2 * power_law_sample(1.5, 200_000, rng, xmax=10**4)
    fit = A.window_estimate(v, (10, 2000))
    assert abs(fit.estimators["mle"] - 1.5) < 4 * fit.estimators["mle_stat"] + 0.01
    unbinned = A.mle_tau(np.array([np.log(v[(v >= 10) & (v <= 2000)]).mean()]), np.array([10]), np.array([2000]))
    assert abs(unbinned[0] - 1.5) > 5 * fit.estimators["mle_stat"]


def _coverage(draw, window, n_samples, estimator, seed):
    rng = np.random.default_rng(seed)
    hits = []
    for _ in range(n_samples):
        tau, v = draw(rng)
        f = A.window_estimate(v, window, replicates=100, seed=int(rng.integers(1 << 30)),
                              mle=estimator == "mle")
        est, err = f.estimators[estimator], f.estimators[estimator + "_stat"]
        hits.append(abs(est - tau) <= err)
    return hits


def test_coverage_of_the_mle_error_on_exact_truncated_and_two_scale_power_laws():
    # 1000 samples of 2000 events: P(x) ~ x^-tau exactly on 1 .. 10^5 or truncated at 300, or
    # a two-scale mixture whose steep part (tau = 2.5) lives below the window only.
    def draw(rng):
        kind = rng.integers(3)
        tau = float(rng.choice([1.3, 1.6, 2.0]))
        if kind == 0:
            return tau, power_law_sample(tau, 2000, rng)
        if kind == 1:
            return tau, power_law_sample(tau, 2000, rng, xmax=300)
        steep = power_law_sample(2.5, 1000, rng, xmax=7)
        return tau, np.concatenate([steep, power_law_sample(tau, 1000, rng)])[rng.permutation(2000)]
    hits = _coverage(draw, (8, 300), 1000, "mle", seed=11)
    ok, frac = within_68(hits, len(hits))
    assert ok, frac


def test_coverage_of_the_cumulative_error_on_exact_and_two_scale_power_laws():
    # P(X >= x) = x^(1 - tau) exactly (floored Pareto), alone or mixed with a steep part
    # confined below the window (above it the cumulative stays an exact power law).
    def draw(rng):
        tau = float(rng.choice([1.3, 1.6, 2.0]))
        v = pareto_integers(tau, 2000, rng)
        if rng.integers(2):
            v[:1000] = power_law_sample(2.5, 1000, rng, xmax=7)
            v = v[rng.permutation(2000)]
        return tau, v
    hits = _coverage(draw, (8, 100), 1000, "cumulative", seed=12)
    ok, frac = within_68(hits, len(hits))
    assert ok, frac


def test_block_bootstrap_covers_correlated_samples_where_independent_errors_do_not():
    # Each draw repeated 20 times in a row (successive avalanches are correlated): the block
    # bootstrap of the quoted (cumulative) tau still covers 68 %; a bootstrap over single
    # events, which treats them as independent, covers far less.
    rng = np.random.default_rng(13)
    hits, naive = [], []
    for _ in range(1000):
        v = np.repeat(pareto_integers(1.5, 150, rng), 20)
        s = int(rng.integers(1 << 30))
        f = A.window_estimate(v, (4, 100), replicates=100, seed=s, mle=False)
        hits.append(abs(f.tau - 1.5) <= f.stat)
        if len(naive) < 200:  # blocks of 5 events, shorter than the correlation: nearly independent
            g = A.window_estimate(v, (4, 100), blocks=v.size // 5, replicates=100, seed=s, mle=False)
            naive.append(abs(g.tau - 1.5) <= g.stat)
    ok, frac = within_68(hits, len(hits))
    assert ok, frac
    assert np.mean(naive) < 0.45


def test_systematic_ignores_deviations_within_their_noise():
    boot = np.random.default_rng(0).normal(size=(300, 3)) * [0.01, 0.01, 0.01]
    assert A.systematic(np.array([1.0, 1.001, 0.999]), boot) == 0.0
    assert A.systematic(np.array([1.0, 1.1, 1.0]), boot) == pytest.approx(np.sqrt(0.1 ** 2 - np.std(
        boot[:, 1] - boot[:, 0], ddof=1) ** 2), rel=1e-9)


# --- windows -------------------------------------------------------------------------

def test_rule_on_a_pure_power_law_finds_one_plateau_and_no_crossover():
    v = pareto_integers(1.5, 200_000, np.random.default_rng(4), cap=10**7)
    f = A.fit_exponent(v, name="x")
    assert f.crossover is None and f.small is None and f.plateau
    assert abs(f.tau - 1.5) <= 3 * f.error and f.error < 0.05
    assert f.xmin >= A.LARGE_XMIN and f.xmax / f.xmin >= 4


def test_rule_on_a_two_scale_law_reports_the_crossover_and_both_exponents():
    # steep (tau = 2.2) up to x ~ 20, flat (tau = 1.3) above: P(X >= x) = x^-1.2 below 20 and
    # 20^-1.2 (x / 20)^-0.3 above, exactly (a floored broken Pareto variable)
    rng = np.random.default_rng(5)
    u = 1.0 - rng.random(300_000)
    xc = 20.0
    x = np.where(u > xc ** -1.2, u ** (-1 / 1.2), xc * (u / xc ** -1.2) ** (-1 / 0.3))
    v = np.floor(np.minimum(x, 1e9)).astype(np.int64)
    f = A.fit_exponent(v, name="x")
    assert f.crossover is not None and 8 < f.crossover < 50
    assert abs(f.tau - 1.3) <= 3 * f.error
    assert f.small is not None and f.small.xmax <= f.crossover
    assert abs(f.small.tau - 2.2) <= 3 * f.small.error
    # a given window overrides the rule, and its family stays around it
    g = A.fit_exponent(v, window=(100, 10_000), name="x")
    assert (g.xmin, g.xmax) == (100, 10_000) and not g.auto and abs(g.tau - 1.3) <= 3 * g.error
    with pytest.raises(A.AnalysisError, match="outside the data"):
        A.fit_exponent(v, window=(10, 10**12), name="x")


def test_coverage_of_the_automatic_window_and_its_systematic_error():
    """200 samples of 20,000 events with an exponential cutoff at 200^1.5 ~ 2800 (`fss_sample`,
    tau = 1.3 or 1.5): the rule picks each window itself, the cutoff bends the cumulative
    there, and stat alone covers the true tau in under half of them (over 400 samples: 0 %).
    The quoted error sqrt(stat^2 + sys^2) must cover it at least 68.27 % of the time, less
    3 binomial standard deviations (over 400 samples: 69 %)."""
    rng = np.random.default_rng(22)
    hits, stat_hits = [], []
    for _ in range(200):
        tau = float(rng.choice([1.3, 1.5]))
        f = A.fit_exponent(fss_sample(tau, 1.5, 200, 20_000, rng), name="x", replicates=100)
        hits.append(abs(f.tau - tau) <= f.error)
        stat_hits.append(abs(f.tau - tau) <= f.stat)
    p = 0.6827
    assert np.mean(hits) >= p - 3 * np.sqrt(p * (1 - p) / len(hits)), np.mean(hits)
    assert np.mean(stat_hits) < 0.5


def test_effective_exponents_of_an_exact_cumulative_are_flat():
    v = pareto_integers(1.7, 100_000, np.random.default_rng(6), cap=10**9)
    eff = A.effective_exponents(A.block_histogram([v]))
    assert np.all(np.abs(eff.value - 1.7) <= np.maximum(4 * eff.stat, 0.02))


# --- geometry ------------------------------------------------------------------------

def test_conditional_scaling_recovers_the_exponent_and_its_relation_enters_sys():
    rng = np.random.default_rng(7)
    length = pareto_integers(1.5, 200_000, rng, cap=400)
    length = length[length < 400]
    y = np.maximum(1, np.round(length ** 1.5 * rng.lognormal(0, 0.3, length.size))).astype(np.int64)
    g = A.fit_conditional([length], [y], x_limit=399)
    assert abs(g.estimate.value - 1.5) <= 3 * g.estimate.error and g.estimate.error < 0.05
    reps = g.boot.size
    h = A.fit_conditional([length], [y], x_limit=399, relation=(1.7, np.full(reps, 1.7)))
    assert h.estimate.sys >= 0.15   # a scaling relation that disagrees by 0.2 is a systematic


# --- outflow and state ---------------------------------------------------------------

def test_mean_interval_and_current_by_hand():
    J = np.zeros(100, np.int64)
    J[[3, 7, 17, 47]] = [1, 2, 1, 4]            # intervals 4, 10, 30
    e = A.mean_interval([J], blocks=1)
    assert e.value == pytest.approx(44 / 3)
    ramp = [1.0 + 1e-4 * np.arange(50_000), 2.0 + 1e-4 * np.arange(50_000)]
    s = A.current_series(ramp, window=1000)
    assert s.slope.value == pytest.approx(1e-4, rel=1e-9)
    assert s.mean.value == pytest.approx(np.mean(np.concatenate(ramp)), rel=1e-12)
    assert s.J.size == 100 and s.t[0] == 500


@pytest.mark.parametrize("boundary,W", [("open", 7), ("periodic", 7), ("periodic", 1), ("open", 1)])
def test_downward_tables_are_the_lattice_tables(boundary, W):
    nb = build_neighbours(ModelConfig(L=6, W=W, mu0=0.5, boundary=boundary))
    left, right = _downward_tables(6, W, boundary == "periodic")
    assert np.array_equal(left, np.where(nb.down_left < 0, -1, nb.down_left))
    assert np.array_equal(right, np.where(nb.down_right < 0, -1, nb.down_right))


def test_state_means_by_hand():
    # 2 x 2, open: row 0 even: neighbours (1, j-1), (1, j); row 1 drains into the bottom sink.
    h = np.array([[[3, 1], [2, 0]]])
    height, slope = A.state_means(h, periodic=False)
    assert height.value == pytest.approx(1.5)
    # site (0,0): (3 - side 0) + (3 - 2); (0,1): (1 - 2) + (1 - 0); (1,0): 2 + 2; (1,1): 0 + 0
    assert slope.value == pytest.approx((3 + 1 - 1 + 1 + 4 + 0) / 8)
    height, slope = A.state_means(h, periodic=True)
    # periodic: (0,0) -> (1,1), (1,0): (3 - 0) + (3 - 2)
    assert slope.value == pytest.approx((3 + 1 - 1 + 1 + 4 + 0) / 8)


# --- moments and collapse ------------------------------------------------------------

def fss_sample(tau, D, L, n, rng):
    """Integers with P(k) = a k^-tau G(k / L^D) exactly for k >= 2, a independent of L.

    Continuous s >= 1 from s^-tau exp(-s / L^D) (thinning a Pareto sample), floored; its
    normalisation N_L on s >= 1 grows with L towards 1 / (tau - 1), so a fraction
    1 - N_L (tau - 1) of the events is put at k = 1, which keeps a = tau - 1 for every L
    (the lower cutoff absorbs the normalisation, as in real finite-size scaling).
    """
    from scipy.integrate import quad
    N_L = quad(lambda s: s ** -tau * np.exp(-s / L ** D), 1, np.inf, limit=200)[0]
    spike = rng.random(n) < 1 - N_L * (tau - 1)
    out = []
    while sum(map(len, out)) < n:
        s = (1.0 - rng.random(4 * n)) ** (-1.0 / (tau - 1.0))
        out.append(s[rng.random(s.size) < np.exp(-s / L ** D)])
    v = np.floor(np.concatenate(out)[:n]).astype(np.int64)
    v[spike] = 1
    return v


def fss_moments(tau, D, L, q):
    """<X^q> of `fss_sample` exactly, from `fss_pmf`."""
    k, pk = fss_pmf(tau, D, L)
    assert abs(pk.sum() - 1) < 1e-8
    return (pk * k.astype(float) ** np.asarray(q, float)[:, None]).sum(axis=1)


def test_moment_analysis_recovers_tau_and_D_of_exact_fss_and_calls_it_linear():
    rng = np.random.default_rng(8)
    tau, D = 1.4, 1.5
    Ls = (16, 32, 64, 128)
    data = {L: [fss_sample(tau, D, L, 100_000, rng)] for L in Ls}
    m = A.moment_analysis(data)
    # What the estimator must give on these L is the slope of the exact moments, not D and
    # tau themselves: the lower cutoff and the floor add corrections ~ L^-D(q + 1 - tau).
    # Computed, they move D by -0.004 and tau by -0.011 (a bias, no noise); the sample must
    # then agree with the exact-moment values within 3 of its bootstrap standard errors.
    sig = np.polyfit(np.log(Ls), np.log(np.array([fss_moments(tau, D, L, m.q) for L in Ls])), 1)[0]
    q = m.q >= A.LINEAR_Q_MIN - 1e-9
    slope, icpt = np.polyfit(m.q[q], sig[q], 1)
    D_L, tau_L = slope, 1 - icpt / slope
    assert abs(D_L - D) < 0.005 and abs(tau_L - tau) < 0.015, (D_L, tau_L)
    assert abs(m.D.value - D_L) <= 3 * m.D.stat, (m.D, D_L)
    assert abs(m.tau.value - tau_L) <= 3 * m.tau.stat, (m.tau, tau_L)
    assert np.all(np.abs(m.sigma[q] - sig[q]) <= 3 * m.sigma_stat[q])
    assert m.linear, m.curvature


def test_moment_analysis_reports_curvature_of_data_without_simple_scaling():
    # a log-normal cascade, ln X = ln L (mu + sqrt(v / ln L) Z): <X^q> = L^(mu q + v q^2 / 2)
    # exactly, a sigma(q) with curvature v / 2 that no simple scaling form has
    rng = np.random.default_rng(9)
    mu, v = 0.5, 0.1
    data = {L: [np.exp(np.log(L) * mu + np.sqrt(v * np.log(L)) * rng.standard_normal(200_000))]
            for L in (16, 32, 64, 128, 256)}
    m = A.moment_analysis(data, q=np.arange(0.5, 2.51, 0.25))
    assert not m.linear and abs(m.curvature.value - v / 2) < 4 * m.curvature.stat + 0.005


def fss_pmf(tau, D, L):
    """P(X = k) of `fss_sample`, k = 1 .. 60 L^D (as in `fss_moments`)."""
    from scipy.integrate import quad
    c = L ** D
    N_L = quad(lambda s: s ** -tau * np.exp(-s / c), 1, np.inf, limit=200)[0]
    k = np.arange(1, int(60 * c) + 11, dtype=float)
    xg, wg = np.polynomial.legendre.leggauss(6)
    s = k[:, None] + (xg + 1) / 2
    pk = (tau - 1) * (s ** -tau * np.exp(-s / c) * wg / 2).sum(axis=1)
    pk[0] += 1 - N_L * (tau - 1)
    return k.astype(np.int64), pk


def noise_free_sample(tau, D, L, n):
    """The n quantiles (i + 1/2) / n of `fss_sample`'s law: a sample without noise."""
    k, pk = fss_pmf(tau, D, L)
    return k[np.minimum(np.searchsorted(np.cumsum(pk), (np.arange(n) + 0.5) / n), k.size - 1)]


# Seed-to-seed standard deviations of the collapse on `fss_sample` data (tau = 1.4, D = 1.2,
# L = 32 .. 256, 400k events each), measured over seeds 10 .. 14: the collapse has no error
# bar of its own.  Their means (D 1.189, beta 1.761) match the noise-free values (1.186, 1.758).
COLLAPSE_SD = {"D": 0.022, "beta": 0.042, "phi_slope": 0.007}


def test_collapse_of_exact_fss_data():
    # P(X, L) = a X^-tau G(X / L^D): the FSS collapse finds beta = tau D and D and beats the
    # multifractal form; the multifractal transform gives phi(alpha) with slope -tau for
    # alpha < D (plus log(a) / log(L / L0)), as the theory of the transform predicts.
    # On these L the estimators have a bias of their own (log bins, the floor, the lower
    # cutoff): computed on a noise-free sample it is -0.014 for D, +0.078 for beta and
    # at most 0.026 for the slopes of phi.  The sample must agree with the noise-free values
    # within 3 seed-to-seed standard deviations.
    rng = np.random.default_rng(10)
    tau, D = 1.4, 1.2
    Ls = (32, 64, 128, 256)
    data = {L: fss_sample(tau, D, L, 400_000, rng) for L in Ls}
    c = A.collapse({L: v[v >= 2] for L, v in data.items()}, beta0=1.5, D0=1.0)
    exact = {L: noise_free_sample(tau, D, L, 400_000) for L in Ls}
    c0 = A.collapse({L: v[v >= 2] for L, v in exact.items()}, beta0=1.5, D0=1.0)
    assert abs(c0.D - D) < 0.02 and abs(c0.beta - tau * D) < 0.09, (c0.beta, c0.D)
    assert abs(c.D - c0.D) <= 3 * COLLAPSE_SD["D"], (c.D, c0.D)
    assert abs(c.beta - c0.beta) <= 3 * COLLAPSE_SD["beta"], (c.beta, c0.beta)
    assert c.fss < c.multifractal / 3

    def phi_slopes(col):
        out = {}
        for L, (x, p) in col.curves.items():
            a, f = multifractal_spectrum(x, p, L)
            sel = (a > 0.35) & (a < 0.7 * D)
            out[L] = np.polyfit(a[sel], f[sel], 1)[0]
        return out
    got, want = phi_slopes(c), phi_slopes(c0)
    for L in Ls:
        assert abs(want[L] + tau) < 0.03, (L, want[L])
        assert abs(got[L] - want[L]) <= 3 * COLLAPSE_SD["phi_slope"], (L, got[L], want[L])


# --- pools, mu0*, and the Taichi-free import --------------------------------------------

class FakeRun:
    def __init__(self, path, seed, L=8, mu0=0.5, grains=100):
        self.path, self.model, self.run = path, ModelConfig(L=L, mu0=mu0), {"seed": seed}
        rng = np.random.default_rng(seed)
        self.records = {"size": rng.integers(0, 5, (2, grains)), "length": rng.integers(0, 3, (2, grains))}
        self.state = {"heights": rng.integers(0, 2, (2, L, L))}


def test_pools_keep_chains_apart_and_refuse_mixtures():
    p = A.pool_runs([FakeRun("a", 1), FakeRun("b", 2)])
    assert len(p.chains) == 4 and p.sources == ("a", "a", "b", "b") and p.heights.shape == (4, 8, 8)
    b_size = FakeRun("b", 2).records["size"][0]
    assert np.array_equal(p.values("size")[2], b_size[b_size > 0])   # chain 2 = replica 0 of b, avalanches
    with pytest.raises(A.AnalysisError, match="mu0"):
        A.pool_runs([FakeRun("a", 1), FakeRun("b", 2, mu0=0.6)])
    with pytest.raises(A.AnalysisError, match="same seed"):
        A.pool_runs([FakeRun("a", 1), FakeRun("b", 1)])
    groups = A.group_runs([FakeRun("a", 1), FakeRun("b", 2, L=16), FakeRun("c", 3)])
    assert sorted(groups) == [8, 16] and len(groups[8].chains) == 4
    with pytest.raises(A.AnalysisError, match="only L may differ"):
        A.group_runs([FakeRun("a", 1), FakeRun("b", 2, L=16, mu0=0.7)])


def test_mu0_star_signatures_on_constructed_curves():
    mu = [1.0, 0.8, 0.6, 0.5, 0.4, 0.3]
    plateau = [1.35, 1.30, 1.25, 1.20, 1.04, 0.9]        # falls to 1.05 between 0.5 and 0.4
    spanning = [0.1, 0.09, 0.08, 0.07, 0.02, 0.015]      # jumps between 0.5 and 0.4
    interval = np.exp([2.0, 2.2, 2.4, 2.5, 3.0, 4.0])    # slope 1 per unit, then 5 between 0.5 and 0.4
    out = A.mu0_star(mu, plateau, spanning, interval)
    for k in ("plateau", "spanning", "interval"):
        assert out[k]["value"] == pytest.approx(0.45) and out[k]["error"] == pytest.approx(0.05), k
        assert out[k]["criterion"]
    # a steady decline is no jump, and a constant rate of growth is exponential, not faster
    steady = A.mu0_star(mu, spanning=np.exp(-np.array(mu) * -2), interval=np.exp(-2 * np.array(mu)))
    assert steady["spanning"]["value"] is None and steady["interval"]["value"] is None
    with pytest.raises(A.AnalysisError, match="three or more"):
        A.mu0_star([1.0, 0.5], [1.3, 1.2])


def test_the_analysis_imports_no_taichi():
    # a fresh interpreter: the library and the command load NumPy, SciPy and h5py only
    code = ("import sys, taichi_slides.analysis, taichi_slides.analyze; "
            "print('taichi' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_mle_agrees_with_the_powerlaw_package():
    # an independent implementation of the discrete, truncated MLE (Alstott et al. 2014), when installed
    powerlaw = pytest.importorskip("powerlaw")
    v = power_law_sample(1.7, 50_000, np.random.default_rng(14))
    fit = powerlaw.Fit(v, xmin=5, xmax=500, discrete=True, verbose=False)
    ours = A.mle_tau(np.array([np.log(v[(v >= 5) & (v <= 500)]).mean()]), np.array([5]), np.array([500]))[0]
    assert ours == pytest.approx(fit.power_law.alpha, abs=2e-3)
