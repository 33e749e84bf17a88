"""Fits and transforms of the analysis layer, on data with known answers."""
import numpy as np
import pytest

from taichi_slides.analysis import (conditional_mean, cumulative, fit_cumulative, fit_power_law,
                                    fit_scaling, log_binned_density, multifractal_spectrum)


def pareto_integers(tau, n, seed=0):
    """Integers with P(X >= k) = k^(1 - tau) exactly (a floored Pareto variable, no cutoff)."""
    u = 1.0 - np.random.default_rng(seed).random(n)
    return np.floor(np.minimum(u ** (-1.0 / (tau - 1.0)), 1e15)).astype(np.int64)


def power_law_sample(tau, n, seed=0, xmax=10**6):
    """Integers with P(X = k) proportional to k^-tau on 1 .. xmax, exactly."""
    cdf = np.cumsum(np.arange(1, xmax + 1, dtype=float) ** -tau)
    return 1 + np.searchsorted(cdf / cdf[-1], np.random.default_rng(seed).random(n))


def test_cumulative_is_the_fraction_at_or_above():
    x, P = cumulative(np.array([1, 1, 2, 5]))
    assert x.tolist() == [1, 2, 5] and P.tolist() == [1.0, 0.5, 0.25]


@pytest.mark.parametrize("tau", [1.25, 1.5, 2.0])
def test_fits_recover_a_known_exponent_within_their_error(tau):
    v = power_law_sample(tau, 200_000, seed=int(tau * 100))
    mle = fit_power_law(v, 5, 500)
    assert abs(mle.tau - tau) < 4 * mle.error and mle.error < 0.02
    cum = fit_cumulative(pareto_integers(tau, 200_000, seed=1), 5, 200)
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
