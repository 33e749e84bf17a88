"""Finite-size scaling local in L (analysis.fss), mu0* and the row profile (analysis.criticality),
and `analyze --fss`, on synthetic event lists with known answers.

Statistical tests state their tolerance: "within 2 total errors" is 2 sigma of
error = sqrt(stat^2 + sys^2); the coverage test asks >= 93 % for a nominal 95 %.
"""
import json

import numpy as np
import pytest

from taichi_slides import analyze
from taichi_slides.analysis import (AnalysisError, Estimate, Local, combine, convergence, crossings, exact_bounds,
                                    extrapolate, fit_profile, fss_observable, paper_curvature, scaling_verdict,
                                    transition_finding)
from tests.test_analyze import write_run


def simple_fss(rng, Ls, n, tau=1.4, D=1.6, b=2.0, omega=1.0):
    """P(X, L) = X^-tau exp(-X / s_L) on X >= 1 (floored), s_L = L^D (1 + b L^-omega): simple FSS
    with a correction of known omega on the cutoff (and the normalisation's L^-D(tau - 1))."""
    out = {}
    for L in Ls:
        s = L ** D * (1 + b * L ** -omega)
        got, need = [], n
        while need > 0:
            x = (1 - rng.random(int(need * 1.3) + 100)) ** (-1 / (tau - 1))
            x = x[rng.random(x.size) < np.exp(-x / s)]
            got.append(x[:need])
            need -= got[-1].size
        out[L] = [np.floor(np.concatenate(got))]
    return out


def multifractal(rng, Ls, n, tau=1.2, alpha1=1.0, kappa=0.1):
    """The paper's form P(X, L) ~ L^phi(alpha), alpha = ln X / ln L (L0 = X0 = 1), with
    phi = -tau alpha up to alpha1 and -tau alpha - (alpha - alpha1)^2 / (2 kappa) beyond, strictly
    concave there: sigma(q) = max_alpha [phi + (q + 1) alpha] = alpha1 u + kappa u^2 / 2 with
    u = q + 1 - tau, at every L (curvature kappa / 2).  Drawn in alpha by the inverse CDF of
    L^(phi + alpha) (the density in alpha carries the Jacobian X)."""
    a = np.linspace(0, alpha1 + 12 * np.sqrt(kappa), 40001)
    out = {}
    for L in Ls:
        e = np.log(L) * (-tau * a - np.where(a > alpha1, (a - alpha1) ** 2 / (2 * kappa), 0) + a)
        cdf = np.cumsum(np.exp(e - e.max()))
        out[L] = [np.floor(L ** np.interp(rng.random(n), cdf / cdf[-1], a))]
    return out


def within(e, truth, k=2.0):
    return abs(e.value - truth) <= k * e.error


def test_simple_fss_with_a_correction_is_simple_and_extrapolates_to_the_true_D_and_tau():
    data = simple_fss(np.random.default_rng(5), [16, 32, 64, 128, 256], 200_000)
    # the equivalence test (issue 29): simple FSS only where |c_inf| + 2 errors < |c_paper| / 2.  These
    # 200 000 events per L resolve c to about 0.08, so a paper effect of 0.5 is shown absent ...
    r = fss_observable(data, c_paper=Estimate(0.5, 0.01, 0.0))
    assert r.verdict == "simple FSS", r.reason
    # ... and one of 0.05 (the multifractal family's below) is not: failing to reject is no verdict
    small = fss_observable(data, c_paper=Estimate(0.05, 0.001, 0.0), cutoff=False)
    assert small.verdict == "undecided" and "|c_paper| / 2 = 0.025" in small.reason, small.reason
    assert within(r.D.value, 1.6) and within(r.tau.value, 1.4), (r.D.value, r.tau.value)   # 2 sigma
    assert len(r.local) == 4 + 3 and [x.L for x in r.local][:2] == [(16, 32), (32, 64)]
    # the correction is visible: the smallest pair lies below the true D by more than its error
    assert r.local[0].D.value < 1.6 - r.local[0].D.error
    for e in (r.D.value, r.tau.value, r.curvature.value):
        assert e.stat > 0 and e.sys > 0       # the omega bracket always spreads


def test_a_multifractal_family_is_multifractal():
    data = multifractal(np.random.default_rng(3), [16, 32, 64, 128, 256], 3_000_000)
    r = fss_observable(data, cutoff=False, c_paper=Estimate(0.05, 0.005, 0.0))
    assert r.verdict == "multifractal", r.reason
    assert within(r.curvature.value, 0.05, 3)          # true curvature kappa / 2, 3 sigma
    # the paper's curvature of this family, one fit over all its L, sees the effect (0.043: the floor of
    # X at the small L pulls it below the true 0.05)
    pc = paper_curvature(data)
    assert pc.value > 5 * pc.error and abs(pc.value - 0.05) < 0.01, pc
    # against a c_paper of the other sign it is not the paper's effect: undecided
    assert scaling_verdict(r.curvature.value, [x for x in r.local if len(x.L) == 2],
                           Estimate(-0.05, 0.005, 0.0))[0] == "undecided"


def _coverage(samples, n, replicates):
    hits, widths = [], []
    for s in range(samples):
        r = fss_observable(simple_fss(np.random.default_rng(1000 + s), [16, 32, 64, 128], n),
                           replicates=replicates, cutoff=False)
        for e, t in ((r.D.value, 1.6), (r.tau.value, 1.4)):
            hits.append(within(e, t))
            widths.append(4 * e.error)
    cov, width = float(np.mean(hits)), float(np.median(widths))
    print(f"coverage of 2 total errors over {samples} samples (D and tau): {cov:.3f}, median width {width:.3f}")
    return cov, width


def test_the_interval_of_two_total_errors_covers_the_truth_small():
    cov, width = _coverage(40, 50_000, 100)
    assert cov >= 0.93 and width < 2.0


@pytest.mark.slow
def test_the_interval_of_two_total_errors_covers_the_truth_over_200_samples():
    cov, width = _coverage(200, 400_000, 300)
    assert cov >= 0.93


def test_fss_needs_three_sizes_in_ratio_two():
    data = simple_fss(np.random.default_rng(0), [16, 32, 48], 1000)
    with pytest.raises(AnalysisError, match="ratio 2"):
        fss_observable(data)
    with pytest.raises(AnalysisError, match="three or more L"):
        fss_observable({16: data[16], 32: data[32]})


def _family(mu, Ls, mu_c=0.4, nu=1.1, width=2.0, corr=0.03, beta_nu=0.25, noise=2e-3, seed=0):
    """f = logistic(-(mu0 - mu_c) L^(1/nu) / width) + corr L^-1/2 (crossings drift as L^-(1/nu + 1/2));
    m = L^-beta_nu exp(-(mu0 - mu_c) L^(1/nu))."""
    rng = np.random.default_rng(seed)
    x = (mu[None] - mu_c) * np.array(Ls, float)[:, None] ** (1 / nu)
    f = 1 / (1 + np.exp(x / width)) + corr * np.array(Ls, float)[:, None] ** -0.5
    m = np.array(Ls, float)[:, None] ** -beta_nu * np.exp(-x)
    err = np.full(f.shape, noise)
    return f + noise * rng.standard_normal(f.shape), err, m * (1 + noise * rng.standard_normal(f.shape)), m * noise


def test_crossings_give_the_known_mu0_star_nu_and_beta_over_nu():
    mu, Ls = np.round(np.arange(0.20, 0.601, 0.01), 3), [16, 32, 64, 128, 256]
    f, fe, m, me = _family(mu, Ls)
    cr = crossings(mu, Ls, f, fe)
    assert all(c["mu0"] is not None for c in cr)
    out = transition_finding(cr, mu, Ls, m, me)
    assert out["finding"] == "transition", out["reason"]
    star, nu, bn = (out["value"], out["exponents"]["nu"], out["exponents"]["beta_over_nu"])
    for e, t in ((star, 0.4), (nu, 1.1), (bn, 0.25)):       # 2 sigma each
        assert abs(e["value"] - t) <= 2 * e["error"], (e, t)
    assert json.loads(json.dumps(out)) == out


def test_curves_that_do_not_cross_are_a_crossover():
    mu, Ls = np.round(np.arange(0.30, 0.501, 0.01), 3), [16, 32, 64, 128]
    f = np.array([1 / (1 + np.exp((mu - 0.4 - 0.05 * np.log2(L)) / 0.05)) for L in Ls])   # shifted, never cross
    f = f + 0.2 * np.arange(len(Ls))[:, None]
    out = transition_finding(crossings(mu, Ls, f, np.full(f.shape, 1e-3)))
    assert out["finding"] == "crossover" and out["value"] is None


def test_profile_fit_says_constant_half_on_a_flat_profile_and_finds_a_planted_tail():
    rng = np.random.default_rng(4)
    i = np.arange(1, 129)
    err = np.full(i.size, 0.004)
    flat = fit_profile(0.5 + err * rng.standard_normal(i.size), err)
    assert flat["model"] == "constant 1/2"
    tail = fit_profile(0.6 + 0.3 * i ** -0.7 + err * rng.standard_normal(i.size), err)
    assert tail["model"] == "power-law tail"
    assert abs(tail["tail"]["kappa"]["value"] - 0.7) <= 3 * tail["tail"]["kappa"]["error"]      # 3 sigma
    assert abs(tail["h_inf"]["value"] - 0.6) <= 3 * tail["h_inf"]["error"]


@pytest.fixture(scope="module")
def fss_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("fss")
    return {L: write_run(d / f"L{L}.h5", L=L, seed=L, grains=20_000) for L in (16, 24, 32, 64)}


@pytest.mark.parametrize("which, extra, word", [
    ((16, 32), [], "three or more L"),
    ((16, 24, 32), [], "ratio 2"),
    ((16, 32, 64), ["--mu0-star"], "different analyses"),
    ((16, 32, 64), ["--window", "size=2:50"], "no --window"),
])
def test_fss_refusals_are_one_line_and_exit_2(fss_files, capsys, which, extra, word):
    assert analyze.main(["--fss", *[fss_files[L] for L in which], *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and word in err, err


def test_fss_json_has_the_exponents_shape(fss_files, capsys):
    assert analyze.main(["--fss", *[fss_files[L] for L in (16, 32, 64)], "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) <= {"exponents", "parameter"} and list(out["exponents"]) == ["0.7"]
    size = out["exponents"]["0.7"]["size"]
    assert size["L"] == [16, 32, 64] and size["verdict"] in ("simple FSS", "multifractal", "undecided")
    assert set(size["curvature"]) == {"value", "stat", "sys", "error"}
    for k in ("D", "tau"):   # issue 29: every extrapolated D and tau says whether it converged
        assert {"value", "stat", "sys", "error", "converged", "last_local", "report"} <= set(size[k])
        assert isinstance(size[k]["converged"], bool) and set(size[k]["last_local"]) == {"value", "stat", "sys",
                                                                                         "error"}
    assert [x["L"] for x in size["local"]] == [[16, 32], [32, 64], [16, 32, 64]]
    assert "collapse" in size and "collapse" not in out["exponents"]["0.7"]["mass"]


# --- issue 29: convergence, the equivalence verdict, exact bounds -----------------------------------

def crossover_fss(rng, Ls, n, tau=1.1, D1=1.2, D2=1.8, Lx=256, k=2.0):
    """Two scaling regimes: s_L = L^D1 (1 + (L / Lx)^k)^((D2 - D1) / k), so the local D runs from D1
    (L << Lx) to D2 (L >> Lx) with the crossover at the largest L: the steps grow to the end."""
    out = {}
    for L in Ls:
        s = L ** D1 * (1 + (L / Lx) ** k) ** ((D2 - D1) / k)
        got, need = [], n
        while need > 0:
            x = (1 - rng.random(int(need * 2.5) + 100)) ** (-1 / (tau - 1))
            x = x[rng.random(x.size) < np.exp(-x / s)]
            got.append(x[:need])
            need -= got[-1].size
        out[L] = [np.floor(np.concatenate(got))]
    return out


def test_a_slow_crossover_near_the_largest_L_is_not_converged_and_its_bound_is_true():
    r = fss_observable(crossover_fss(np.random.default_rng(2), [16, 32, 64, 128, 256], 600_000), cutoff=False)
    c = r.convergence["D"]
    assert not c.converged, c
    # quoted as a bound in the trend's direction, which the true D (1.8) respects
    assert c.direction == +1 and c.bound is not None and c.bound <= 1.8 and "still rising" in c.report, c
    assert c.last_local.value == r.local[3].D.value


def _rows(values, noise, R=300, seed=0):
    rng = np.random.default_rng(seed)
    v = np.asarray(values, float)
    return np.concatenate([v[None], v[None] + noise * rng.standard_normal((R, v.size))])


def test_convergence_rule_on_local_values_with_known_trends():
    L = np.array([32, 64, 128, 256, 512], float) * np.sqrt(2)
    good = _rows(1.5 - 0.3 * L ** -1.0, 1e-4)                       # a correction L^-1: settles
    ext = extrapolate(L, good, [1e-4] * 5)
    c = convergence(good, Estimate(good[0, -1], 1e-4), ext, 0.5, "D")
    assert c.converged and abs(ext.value.value - 1.5) < 3 * ext.value.error, (c, ext.value)
    rising = _rows([1.294, 1.296, 1.315, 1.351, 1.383], 0.003)      # issue 29's D_s at mu0 = 0.4
    ext = extrapolate(L, rising, [0.004] * 5)
    c = convergence(rising, Estimate(1.383, 0.004), ext, 0.5, "D_s")
    assert not c.converged and c.report.startswith("D_s >= 1.383") and "still rising" in c.report, c
    zigzag = _rows([1.30, 1.40, 1.30, 1.40, 1.30], 0.003)
    c = convergence(zigzag, Estimate(1.30, 0.003), extrapolate(L, zigzag, [0.003] * 5), 0.5, "D")
    assert not c.converged and c.range == (1.3, 1.4) and c.direction == 0, c
    two = _rows([1.0, 1.1], 0.001)
    c = convergence(two, Estimate(1.1, 0.001), extrapolate(L[:2], two, [0.001] * 2), 0.5, "D")
    assert not c.converged and c.bound == 1.1, c                      # one step shows no settling


def _pairs(cs, err=0.001):
    return [Local((16 * 2 ** i, 32 * 2 ** i), Estimate(1, 0), Estimate(1, 0), Estimate(c, err)) for i, c in
            enumerate(cs)]


def test_scaling_verdict_is_an_equivalence_test():
    cp = Estimate(0.02, 0.001)
    pairs = _pairs([0.004, 0.002, 0.001])
    assert scaling_verdict(Estimate(0.001, 0.002), pairs, cp)[0] == "simple FSS"     # 0.005 < 0.01
    v, why = scaling_verdict(Estimate(0.004, 0.004), pairs, cp)                       # 0.012 > 0.01
    assert v == "undecided" and "0.012 against |c_paper| / 2 = 0.01" in why, why
    assert scaling_verdict(Estimate(0.001, 0.002), pairs, None)[0] == "undecided"    # no margin, no claim
    flat = _pairs([0.02, 0.02, 0.02])
    assert scaling_verdict(Estimate(0.02, 0.002), flat, cp)[0] == "multifractal"
    assert scaling_verdict(Estimate(-0.02, 0.002), _pairs([-0.02] * 3), cp)[0] == "undecided"   # wrong sign
    falling = _pairs([0.05, 0.03, 0.02])
    assert scaling_verdict(Estimate(0.02, 0.002), falling, cp)[0] == "undecided"
    # the L that decides it, at the measured rate: c falls 0.01 per doubling from 0.012 to 0.005 (= |c_paper| / 4)
    rows = _rows([0.03, 0.02, 0.012], 1e-4)
    why = scaling_verdict(Estimate(0.01, 0.004), _pairs([0.03, 0.02, 0.012]), cp, rows)[1]
    assert "L ~" in why, why


def test_bounds_take_their_errors_from_the_combination():
    data = simple_fss(np.random.default_rng(8), [16, 32, 64], 100_000)
    r = fss_observable(data, cutoff=False)
    # one exponent against itself: the difference of shared replicates is exactly 0, no error
    zero = combine(lambda a, b: a - b, [r.D, r.D])
    assert zero.value == 0 and zero.stat == 0 and zero.sys == 0
    # the same records as size and mass: D_mass >= D_size holds at distance 0, not at the quadrature's
    res = {"size": r, "mass": r, "duration": r}
    rows = {b.relation: b for b in exact_bounds(res, 0.7)}
    assert rows["D_mass - D_size >= 0"].distance == 0 and rows["D_mass - D_size >= 0"].holds
    d2 = rows["D_mass (2 - tau_mass) = 1"]
    assert d2.value.value == pytest.approx(r.D.value.value * (2 - r.tau.value.value))
    assert d2.value.stat > 0 and d2.value.sys > 0
    assert "gamma_mass = 1 (mean mass per grain)" in rows
    # the mu0 = 1 rows appear at mu0 = 1 only
    assert not any("exact" in k for k in rows)
    assert any("exact" in b.relation for b in exact_bounds(res, 1.0))
