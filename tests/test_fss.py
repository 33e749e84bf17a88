"""Finite-size scaling local in L (analysis.fss), mu0* and the row profile (analysis.criticality),
and `analyze --fss`, on synthetic event lists with known answers.

Statistical tests state their tolerance: "within 2 total errors" is 2 sigma of
error = sqrt(stat^2 + sys^2); the coverage test asks >= 93 % for a nominal 95 %.
"""
import json

import numpy as np
import pytest

from taichi_slides import analyze
from taichi_slides.analysis import AnalysisError, crossings, fit_profile, fss_observable, transition_finding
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
    r = fss_observable(simple_fss(np.random.default_rng(5), [16, 32, 64, 128, 256], 200_000))
    assert r.verdict == "simple FSS", r.reason
    assert within(r.D.value, 1.6) and within(r.tau.value, 1.4), (r.D.value, r.tau.value)   # 2 sigma
    assert len(r.local) == 4 + 3 and [x.L for x in r.local][:2] == [(16, 32), (32, 64)]
    # the correction is visible: the smallest pair lies below the true D by more than its error
    assert r.local[0].D.value < 1.6 - r.local[0].D.error
    for e in (r.D.value, r.tau.value, r.curvature.value):
        assert e.stat > 0 and e.sys > 0       # the omega bracket always spreads


def test_a_multifractal_family_is_multifractal():
    r = fss_observable(multifractal(np.random.default_rng(3), [16, 32, 64, 128, 256], 3_000_000),
                       cutoff=False)
    assert r.verdict == "multifractal", r.reason
    assert within(r.curvature.value, 0.05, 3)          # true curvature kappa / 2, 3 sigma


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
    assert list(out) == ["exponents"] and list(out["exponents"]) == ["0.7"]
    size = out["exponents"]["0.7"]["size"]
    assert size["L"] == [16, 32, 64] and size["verdict"] in ("simple FSS", "multifractal", "undecided")
    for k in ("D", "tau", "curvature"):
        assert set(size[k]) == {"value", "stat", "sys", "error"}
    assert [x["L"] for x in size["local"]] == [[16, 32], [32, 64], [16, 32, 64]]
    assert "collapse" in size and "collapse" not in out["exponents"]["0.7"]["mass"]
