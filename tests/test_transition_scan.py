"""The transition method on a known transition (directed site percolation) and on a critical
phase with none (issue 32, section 1): `analysis.dp_control`, `analysis.negative_control`,
`analysis.transition_scan`.  Pure NumPy: nothing here needs Taichi."""
import numpy as np
import pytest

from taichi_slides.analysis import dp_control as dp
from taichi_slides.analysis import negative_control as nc
from taichi_slides.analysis import transition_scan as ts
from taichi_slides.config import ModelConfig
from taichi_slides.lattice import build_neighbours


@pytest.mark.parametrize("row", [1, 2])
def test_dp_step_wets_exactly_the_lattice_downward_neighbours(row):
    """One wet site of row - 1 feeds exactly its two downward neighbours of lattice.py."""
    L, W, j0 = 4, 6, 2
    nb = build_neighbours(ModelConfig(L=L, W=W, mu0=0.5, boundary="periodic"))
    T = np.full((1, W), np.inf, np.float32)
    T[0, j0] = 0.0
    out = dp._step(T, row, 1.0, np.random.default_rng(0))
    s = (row - 1) * W + j0
    expected = {int(nb.down_left[s]) - row * W, int(nb.down_right[s]) - row * W}
    assert set(np.flatnonzero(np.isfinite(out[0]))) == expected


def test_dp_two_rows_match_the_exact_survival():
    """L = 2: the seed feeds two sites, so P(length = 2) = 1 - (1 - p)^2 and <mass> = 1 + 2p
    (tolerance 4 sigma of the binomial and of the mean)."""
    p = np.array([0.3, 0.6, 0.9])
    n = 20000
    r = dp.single_seed(2, p, n, seed=3)
    P = 1 - (1 - p) ** 2
    assert np.all(np.abs((r.length == 2).mean(axis=0) - P) < 4 * np.sqrt(P * (1 - P) / n))
    assert np.all(np.abs(r.mass.mean(axis=0) - (1 + 2 * p)) < 4 * np.sqrt(2 * p * (1 - p) / n))


def test_dp_is_a_pure_function_of_the_seed_and_monotone_in_p():
    a = dp.single_seed(16, dp.SEED_GRID, 300, seed=5)
    b = dp.single_seed(16, dp.SEED_GRID, 300, seed=5)
    c = dp.single_seed(16, dp.SEED_GRID, 300, seed=6)
    assert np.array_equal(a.length, b.length) and np.array_equal(a.mass, b.mass)
    assert not np.array_equal(a.mass, c.mass)
    assert np.all(np.diff(a.length, axis=1) >= 0) and np.all(np.diff(a.mass, axis=1) >= 0)  # coupled samples
    w = dp.wet_row(16, dp.ROW_GRID, 50, seed=5)
    assert np.array_equal(w.bulk, dp.wet_row(16, dp.ROW_GRID, 50, seed=5).bulk)
    assert w.rows == (4, 12) and np.all(np.diff(w.bulk, axis=1) >= 0)


def test_dp_spreading_at_p_c_decays_with_delta():
    """P(t) ~ t^-delta, delta = beta / nu_par = 0.1595, at p_c (L = 64, rows 16 .. 63, 6000
    clusters): the fitted slope within 0.03 (about 3 sigma of this sample)."""
    r = dp.single_seed(64, [dp.P_C], 6000, seed=11)
    t = np.arange(16, 64)
    delta = -np.polyfit(np.log(t), np.log(r.survival[16:, 0]), 1)[0]
    assert abs(delta - dp.BETA / dp.NU_PAR) < 0.03


def _analytic_curves(p_c=0.5, inv_nu=0.6, y=0.9, a=0.4, Ls=(16, 32, 64, 128, 256), noise=1e-4, R=100):
    """r_L(p) = tanh((p - p_c - a L^-y) L^inv_nu): crossings drift as L^-y, slopes at p_c grow as
    L^inv_nu; independent normal noise of size `noise` on every point of every replicate."""
    p = np.linspace(0.45, 0.55, 41)
    Ls = np.array(Ls)
    v = np.tanh((p[None] - p_c - a * Ls[:, None] ** -y) * Ls[:, None] ** inv_nu)
    rng = np.random.default_rng(1)
    return ts.Curves("analytic", Ls, p, v, v[None] + noise * rng.standard_normal((R,) + v.shape))


def test_crossings_drift_and_slopes_recover_a_known_scaling_form():
    """Noise-free up to 1e-4: p_c within 2e-3, the drift exponent y = 1/nu + 0.3 within 0.15
    (it is fitted, not assumed), 1/nu within 0.05, and the rule says transition."""
    c = _analytic_curves()
    cr = ts.crossings(c)
    assert all(x["p"] is not None and x["present"] == 1.0 for x in cr)
    d = ts.fit_drift(cr)
    assert abs(d["p_c"].value - 0.5) < 2e-3 and abs(d["y"].value - 0.9) < 0.15 and not d["at_edge"]
    s = ts.slopes_at(c, d["p_c"])
    assert abs(s["inv_nu"].value - 0.6) < 0.05
    v = ts.transition_verdict(c)
    assert v["finding"] == "transition" and abs(v["p_c"]["value"] - 0.5) < 2e-3


def test_identical_curves_are_no_transition():
    """Curves that coincide (up to noise) cross only by noise: rule (1) says no transition."""
    c = _analytic_curves(inv_nu=0.0, a=0.0, noise=1e-2)
    c = ts.Curves("flat", c.Ls, c.p, np.repeat(c.value[:1], c.Ls.size, 0) + 0 * c.value, c.boot)
    v = ts.transition_verdict(c)
    assert v["finding"] == "no transition" and v["reason"].startswith("(1)")


def test_estimators_are_block_bootstraps_of_the_samples():
    """The survival ratio of coupled and of independent samples is the plain ratio of counts,
    and its bootstrap error is that of a binomial ratio within 25 % (300 replicates)."""
    rng = np.random.default_rng(2)
    x = rng.integers(1, 17, (4000, 3))
    p = [0.1, 0.2, 0.3]
    c = ts.survival_ratio({16: x}, p)
    d = ts.survival_ratio({16: [x[:, k] for k in range(3)]}, p)
    exact = (x >= 16).sum(0) / (x >= 8).sum(0)
    assert np.allclose(c.value[0], exact) and np.allclose(d.value[0], exact)
    n = (x >= 8).sum(0)
    assert np.all(np.abs(c.stat[0] / np.sqrt(exact * (1 - exact) / n) - 1) < 0.25)


def test_negative_control_finds_no_transition():
    """A critical phase (tau_l from 1.25 to 1.5 over p in [0.7, 1], L = 16 .. 128, 20000
    avalanches per point): the survival ratio, the moment ratio and the susceptibility (with an
    L-independent peak at 0.85) all say no transition."""
    p = np.round(np.linspace(nc.P_LO, nc.P_HI, 13), 4)
    lengths, bulk = nc.critical_phase([16, 32, 64, 128], p, 20000, seed=4)
    for c in (ts.survival_ratio(lengths, p), ts.moment_ratio(lengths, p)):
        assert ts.transition_verdict(c)["finding"] == "no transition", c.name
    chi = ts.peak_drift(ts.susceptibility(bulk, p, lambda L: L * L / 2))
    assert chi["finding"] == "no transition" and chi["reason"] == "the peak does not grow with L"
    assert all(abs(q["p"]["value"] - nc.P_PEAK) < 0.01 for q in chi["peaks"])   # a peak is there


def test_dp_control_small_lattices_cross_near_p_c():
    """L = 16, 32, 64 (a few seconds; two pairs, too few for the drift fit, which the slow test
    does): both crossings of the survival ratio within 3 errors and 0.01 of 0.705489, the
    slopes at p_c growing as L^(1/nu_par) with 1/nu_par within 0.15 (3 sigma here) of 0.577,
    and the susceptibility's peak growing."""
    Ls = [16, 32, 64]
    out = dp.control_study(Ls, 16000, 300, seed=2)
    cr = ts.crossings(out["curves"])
    for x in cr:
        assert abs(x["p"].value - dp.P_C) < min(0.01, 3 * x["p"].error), x
    s = ts.slopes_at(out["curves"], ts.Estimate(dp.P_C, 0.0, 0.0))
    assert abs(s["inv_nu"].value - 1 / dp.NU_PAR) < 0.15
    assert out["ratio"]["finding"] == "no transition" and out["ratio"]["reason"].startswith("(1) 2 pair(s)")
    assert out["susceptibility"]["growth"]["value"] > 0.5


@pytest.mark.slow
def test_dp_control_locates_p_c_and_nu_par():
    """The full control (L = 16 .. 512): p_c within 0.003 of 0.705489 and within 3 total errors,
    nu_par within 10 % of 1.7338, the drift exponent fitted inside its scan (not at an edge)."""
    Ls = [16, 32, 64, 128, 256, 512]
    n = {L: 64000 if L <= 256 else 32000 for L in Ls}       # crossing errors 0.001 .. 0.002
    m = {L: int(min(8000, 8000 * 64 / L)) for L in Ls}
    out = dp.control_study(Ls, n, m, seed=1)
    r = out["ratio"]
    assert r["finding"] == "transition", r["reason"]
    pc = r["p_c"]
    assert abs(pc["value"] - dp.P_C) < 0.003 and abs(pc["value"] - dp.P_C) < 3 * pc["error"]
    assert abs(r["exponents"]["nu"]["value"] - dp.NU_PAR) < 0.1 * dp.NU_PAR
    assert not r["drift"]["at_edge"]
    assert out["susceptibility"]["finding"] == "transition"
