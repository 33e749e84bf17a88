"""The finite-size campaign (`scripts/reproduce.py --asymptotics`, issue 19): the steady-state
check on synthetic series, the extension logic, the scaled-quantile cross-check of D, and
(slow tier) the smoke campaign writing every output with its mu0 = 1 control."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.signal import lfilter

from taichi_slides import analysis as A
from taichi_slides.analysis.state import steady_state_check
from taichi_slides.paper import asym_run
from taichi_slides.paper import asymptotics as plan

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _ar1(rng, n, a):
    """A stationary AR(1) series: integrated time (1 + a) / (2 (1 - a)) (19.5 at a = 0.95)."""
    x = lfilter([1], [1, -a], rng.standard_normal(n + 2000))
    return x[2000:]


def test_a_stationary_series_passes_at_the_stated_rate():
    # 3 sigma: nominally 0.27 % fail; the bootstrap error of 20 blocks is itself noisy
    # (about t with 19 degrees of freedom: 0.7 %).  Over 150 pairs of chains, at most 5
    # fails (measured: 2 of 200).
    rng = np.random.default_rng(11)
    res = [steady_state_check([_ar1(rng, 20000, 0.95), _ar1(rng, 20000, 0.95)], replicates=200)
           for _ in range(150)]
    status = [r["status"] for r in res]
    assert status.count("fail") <= 5
    taus = np.array([r["tau_int"] for r in res])
    assert 14 < np.median(taus) < 26          # blocking reads the true 19.5
    assert all(r["blocks_per_chain"] == 10 for r in res)


def test_a_drifting_series_fails():
    rng = np.random.default_rng(12)
    # a relaxation still under way: the mean rises by 3 standard deviations of x over the record
    sd = np.sqrt(1 / (1 - 0.95 ** 2))
    res = [steady_state_check([_ar1(rng, 20000, 0.95) + 3 * sd * (1 - np.exp(-np.arange(20000) / 8000))
                               for _ in range(2)], replicates=200) for _ in range(20)]
    assert all(r["status"] == "fail" for r in res), [r["z"] for r in res]


def test_a_record_shorter_than_its_correlation_time_fails_rather_than_passes():
    # a = 0.9995: tau = 2000 against 3000 grains per chain; blocking reads tau low, the
    # error is too small, so the check is stricter: it fails far more often than a
    # well-resolved one (0.7 %); measured 10 of 40
    rng = np.random.default_rng(13)
    res = [steady_state_check([_ar1(rng, 3000, 0.9995) for _ in range(2)], replicates=100)["status"]
           for _ in range(40)]
    assert res.count("fail") >= 6
    assert set(res) <= {"pass", "fail"}


def _checked(group, mu0, L, status, extension=False):
    return asym_run.Checked(group, mu0, L, plan.label(group, mu0, L, 4.0 if extension else 1.0), "f.h5", 10, 2, 1.0,
                            1.0, {"status": status, "reason": "r", "tau_int": 100.0},
                            extension_of=plan.label(group, mu0, L) if extension else None)


def test_a_failed_point_is_extended_once_then_used_or_refused():
    pts = [_checked("fss", 1.0, 32, "pass"), _checked("fss", 0.7, 32, "fail")]
    extend = asym_run.judge(pts)
    assert extend == {("fss", 0.7, 32): asym_run.EXTEND_SCALE}
    assert [p.used for p in pts] == [True, False] and pts[1].refused.startswith("drift: extended")
    # the extension: its own label, a longer transient, and the same seed and grains otherwise
    ext = [p for p in plan.asymptotics_points("full", extended=extend) if "transient-x" in p.label]
    assert [p.label for p in ext] == ["fss_mu0-0.7_L-32_transient-x4"]
    orig = next(p for p in plan.asymptotics_points("full") if p.label == "fss_mu0-0.7_L-32")
    t = ext[0].argv.index("--transient")
    assert int(ext[0].argv[t + 1]) == 4 * int(orig.argv[t + 1])
    assert [a for i, a in enumerate(ext[0].argv) if i != t + 1] == [a for i, a in enumerate(orig.argv) if i != t + 1]
    for status, used in (("pass", True), ("fail", False)):
        both = pts[:2] + [_checked("fss", 0.7, 32, status, extension=True)]
        assert asym_run.judge(both) == {}                              # never extended twice
        assert both[2].used is used and both[1].used is False
        assert (both[2].refused is None) is used


def test_the_profile_cache_key_follows_every_sampler_argument(tmp_path):
    a = asym_run.profile_args("full", 0.7)
    assert a["samples"] // a["batches"] * a["every"] >= 8 * a["L"] ** 2     # the sampler's batch rule
    p = asym_run.profile_path(tmp_path, a)
    assert p.parent.name == "profile" and asym_run.profile_path(tmp_path, {**a, "samples": 64}) != p


def _family(rng, L, tau, D, n):
    """Events of P(x) ~ x^-tau exp(-x / L^D) on x >= 1 (inverse transform of a Pareto, thinned)."""
    out = []
    while sum(o.size for o in out) < n:
        x = rng.uniform(size=4 * n) ** (-1 / (tau - 1))
        out.append(x[rng.uniform(size=x.size) < np.exp(-x / L ** D)])
    return np.floor(np.concatenate(out)[:n])


def test_the_scaled_quantile_reads_D_where_the_fixed_one_reads_low():
    rng = np.random.default_rng(14)
    tau, D = 1.4, 1.6
    chains = {L: [_family(rng, L, tau, D, 200_000) for _ in range(2)] for L in (16, 32, 64, 128)}
    kappa = A.Estimate(D * (tau - 1), 0.02, 0.0)
    scaled = A.scaled_quantile_growth(chains, kappa)["D"]
    fixed = A.quantile_growth(chains)["D"]
    assert abs(scaled["value"] - D) <= 2 * scaled["error"]
    assert fixed["value"] < scaled["value"]


@pytest.mark.slow
def test_smoke_campaign_writes_every_output_and_its_control_holds(tmp_path):
    runs, media = tmp_path / "runs", tmp_path / "media"
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "reproduce.py"), "--asymptotics", "--smoke", "--quiet",
           "--workers", "0", "--runs", str(runs), "--media", str(media)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1500, cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("fss.md", "fss.json", "fss_local.png", "fss_curvature.png", "fss_collapse.png", "mu0_star.png",
                 "profile.png"):
        assert (media / name).stat().st_size > 1000, name
    res = json.loads((media / "fss.json").read_text())
    assert set(res) == {"exponents", "points", "mu0_star", "profile", "bounds", "c_paper"}
    assert len(res["points"]) >= len(plan.asymptotics_points("smoke"))
    assert all({"mu0", "L", "grains", "transient", "wall_seconds", "steady_state"} <= set(p) for p in res["points"])
    assert set(res["profile"]) == {str(m) for m in asym_run.PROFILE["smoke"]["mu0"]}
    assert res["mu0_star"]["finding"] in ("transition", "crossover")
    one = res["exponents"]["1.0"]
    # The control at smoke size (2 x 20 000 grains at L = 16, 32, 64: two pairs, omega bracketed):
    # the extrapolation's own total error, which carries the whole omega bracket, is the
    # tolerance; within 3 of them (the campaign's rule is 2 at full size).
    for obs, name, exact in (("duration", "D", 1.0), ("duration", "tau", 1.5), ("size", "D", 1.5),
                             ("size", "tau", 4 / 3)):
        e = one[obs][name]
        assert abs(e["value"] - exact) <= 3 * e["error"], (obs, name, e)
        assert e["error"] < 0.25, (obs, name, e)     # and the tolerance is not vacuous
    md = (media / "fss.md").read_text()
    assert "## The control" in md and "## The transition at mu0*" in md and "## The density profile" in md


def test_the_full_plan_is_issue_29s_grid_with_sizes_from_the_measured_errors_and_times():
    fss = plan.PLANS["full"]["fss"]
    Ls = (32, 64, 128, 256, 512, 1024, 2048, 4096)
    want = {(m, L) for m in (1.0, 0.85, 0.7, 0.55, 0.4) for L in Ls} | {(0.7, 8192), (0.4, 8192)}
    assert set(fss) == want
    for (mu0, L), s in fss.items():
        target = 0.01 if L <= 4096 else 0.015
        assert plan.q4_error(mu0, L, s.grains * s.replicas) <= target, (mu0, L, s)
        assert s.grains >= 2_000_000 and s.replicas == 2
        assert s.transient_l2 >= max(0.1, 10 * plan.tau_l2(mu0, L) - 1e-3), (mu0, L, s)
    assert fss[(0.7, 8192)].transient_l2 == fss[(0.4, 4096)].transient_l2 == 0.1     # the floor decides at large L
    assert fss[(1.0, 32)].transient_l2 > 10                                            # 10 tau, tau = 1.26 L^2
    # the calibration reproduces its own measurement, and an unmeasured mu0 takes the worse neighbour
    assert plan.q4_error(1.0, 1024, 8_000_000) == pytest.approx(0.0093)
    assert plan.q4_error(0.85, 2048, 10 ** 7) == plan.q4_error(1.0, 2048, 10 ** 7)
    assert plan.tau_l2(0.85, 2048) == plan.TAU_L2[1.0][1024]                           # held beyond the measured L
    # the star group is issue 19's, unchanged
    star = plan.PLANS["full"]["star"]
    assert len(star) == 11 * 5 and set(star.values()) == {plan.Size(500_000, 2, 4.0)}
    # the cost docs/reproducing.md quotes: 3.6 x 10^11 topplings (fss) + 1.2 x 10^10 (star)
    cost = plan.topplings("full")
    assert 3.5e11 < cost["fss"] < 3.7e11 and 1.1e10 < cost["star"] < 1.3e10
    pts = plan.asymptotics_points("full")
    assert len(pts) == len(fss) + len(star) and [p.grid["L"] for p in pts] == sorted(p.grid["L"] for p in pts)
