"""Engine-level statistical checks of the random parts of the rules.

Each test sets up a lattice on which the quantity can be counted exactly from
what the engine returns (records, totals, heights), runs the fast engine (the
dense stepper equals it bit for bit: test_engine.py, test_golden.py), and
compares with the exact probability within a stated number of standard
deviations.  A failure at 4 sigma has probability 6e-5 per check.
"""
import numpy as np
import pytest
from scipy import stats

from taichi_slides import ModelConfig
from taichi_slides.engine import FastEngine

SIGMAS = 4.0
NO_SLOPE = 10**8  # a critical slope no pile here reaches: rule (ii) never fires


@pytest.mark.parametrize("mu0", [0.3, 0.7])
def test_rule_i_fires_with_probability_mu0(mu0):
    # L = W = 1: one site, both downward neighbours the bottom sink.  Each step in
    # which the site holds h >= hc it draws once: success (rule (i)) sends 2 grains
    # out and the avalanche goes on (the site changed, so it is affected again);
    # failure ends the avalanche with h >= hc.  So per grain: successes = mass, and
    # one failure exactly when the height after the grain is >= hc.  The height
    # after each grain follows from the outflow (conservation), starting empty.
    hc = 2
    cfg = ModelConfig(L=1, W=1, mu0=mu0, hc=hc, sigma_c=NO_SLOPE)
    grains = 200_000
    with FastEngine(cfg, replicas=2, seed=31) as eng:
        eng.initialize("empty")
        recs = eng.run(grains)
        totals = eng.totals()
        heights = eng.heights()
    assert totals["slope_grains"].sum() == 0
    assert np.array_equal(totals["diffusion_topplings"], recs["mass"].sum(axis=1))
    h_after = np.cumsum(1 - recs["outflow_bottom"], axis=1)
    assert np.array_equal(h_after[:, -1], heights[:, 0, 0])
    successes = int(recs["mass"].sum())
    draws = successes + int((h_after >= hc).sum())
    sigma = np.sqrt(mu0 * (1 - mu0) / draws)
    assert abs(successes / draws - mu0) < SIGMAS * sigma, (successes / draws, sigma)
    # the threshold is exact: within 1e-3 sigma of the 32-bit probability
    assert abs(cfg.mu0_threshold / 2**32 - mu0) < 1e-3 * sigma


def test_slope_ties_go_left_half_the_time():
    # L = 2, W = 1, open, mu0 = 0, sigma_c = 1.  A grain on the empty (0, 0) gives
    # h = 1 with its left neighbour the side sink (even row, column -1) and its right
    # neighbour (1, 0) at 0: slopes 1 and 1, a tie, so exactly one coin per grain.
    # Left: the grain leaves through the side (outflow_side = 1).  Right: it lands on
    # (1, 0), which drops it into the bottom sink next step (outflow_bottom = 1).
    # Either way the lattice is empty again.
    cfg = ModelConfig(L=2, W=1, mu0=0.0, hc=2, sigma_c=1)
    grains = 100_000
    with FastEngine(cfg, replicas=2, seed=32) as eng:
        eng.initialize("empty")
        recs = eng.run(grains)
        assert not eng.heights().any()
    assert np.all(recs["outflow_side"] + recs["outflow_bottom"] == 1)
    assert np.array_equal(recs["duration"], 1 + recs["outflow_bottom"])
    n = recs["outflow_side"].size
    left = recs["outflow_side"].sum() / n
    sigma = 0.5 / np.sqrt(n)
    assert abs(left - 0.5) < SIGMAS * sigma, (left, sigma)


def test_driven_columns_are_uniform():
    # L = 1, mu0 = 0 and no reachable slope: nothing ever topples, so the final
    # heights count the grains dropped on each column.  W = 37 (not a power of two)
    # exercises the multiply-shift draw.  chi^2 with W - 1 degrees of freedom per
    # replica; the test fails below a p-value of 6e-5 (4 sigma, two-sided tails
    # lumped into the upper one).
    W = 37
    cfg = ModelConfig(L=1, W=W, mu0=0.0, hc=2, sigma_c=NO_SLOPE)
    grains = 185_000
    with FastEngine(cfg, replicas=2, seed=33) as eng:
        eng.initialize("empty")
        recs = eng.run(grains)
        counts = eng.heights()[:, 0, :]
    assert recs["size"].sum() == 0
    assert np.array_equal(counts.sum(axis=1), [grains, grains])
    expected = grains / W
    chi2 = ((counts - expected) ** 2 / expected).sum(axis=1)
    p_values = stats.chi2.sf(chi2, W - 1)
    assert np.all(p_values > stats.norm.sf(SIGMAS) * 2), (chi2, p_values)
    # and not suspiciously uniform either (the lower tail)
    assert np.all(stats.chi2.cdf(chi2, W - 1) > stats.norm.sf(SIGMAS) * 2), (chi2, p_values)
