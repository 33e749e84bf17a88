"""The campaigns of the held-threshold rule (issue 30): `--oslo` (the 1D control) and
`--scsm-held` (the 2D model).  Fast: their plans and numbers on known input; slow: both
smoke campaigns end to end."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_slides.config import ModelConfig, RunConfig, ramp_slope
from taichi_slides.paper import oslo, oslo_numbers, scsm_held
from taichi_slides.paper.scsm_held_report import summary

REPO = Path(__file__).resolve().parents[1]


def test_oslo_plan_is_the_chain_at_every_L():
    for mode, plan in oslo.PLANS.items():
        Ls = sorted(plan)
        assert all(b == 2 * a for a, b in zip(Ls, Ls[1:])) and len(Ls) >= 3  # an FSS family
    cfg = oslo.chain_config(64)
    assert (cfg.W, cfg.boundary, cfg.sigma_1, cfg.sigma_2, cfg.p, cfg.redraw) == (1, "periodic", 2, 3, 0.5, "toppling")
    flags = oslo.run_flags(64, oslo.PLANS["full"][64])
    assert flags[flags.index("--transient") + 1] == str(4 * 64 * 64)


def test_every_held_configuration_starts_from_a_stable_ramp_of_its_own():
    for p, s2, b in scsm_held.configurations("full"):
        flags = scsm_held.run_flags(p, s2, b, 64, scsm_held.Size(1000, 2))
        init = flags[flags.index("--init") + 1]
        slope = ramp_slope(init)
        assert slope == scsm_held.STEADY_SLOPE[(p, s2, b)] and np.ceil(slope) < s2
        assert flags[flags.index("--redraw") + 1] == "toppling"
        RunConfig(init=init)  # a valid init
        ModelConfig(L=64, model="scsm", sigma_1=2, sigma_2=s2, p=p, boundary=b)
    keys = scsm_held.PLANS["full"]
    assert (0.5, 4, "open", 512) in keys and len({k[:3] for k in keys}) == 8


def test_integrated_time_of_an_ar1_series():
    # AR(1) with coefficient a: tau_int = (1 + a) / (2 (1 - a)) = 4.5 at a = 0.8.  Tolerance: the
    # estimator's spread over 200 000 samples is about 3 % (here 10 %: the cut adds a small bias)
    rng = np.random.default_rng(1)
    a, n = 0.8, 200_000
    x = np.empty(n)
    x[0] = 0
    noise = rng.normal(size=n)
    for i in range(1, n):
        x[i] = a * x[i - 1] + noise[i]
    assert abs(oslo_numbers.integrated_time(x) - 4.5) < 0.45
    assert abs(oslo_numbers.integrated_time(rng.normal(size=20_000)) - 0.5) < 0.1  # white noise


def test_slope_estimate_and_its_extrapolation_recover_a_known_trend():
    # z(L) = 1.733 - 0.5 L^-0.6 with independent noise of a known size per L
    rng = np.random.default_rng(2)
    rows = []
    for L in (32, 64, 128, 256, 512):
        z = 1.733 - 0.5 * L ** -0.6
        top = np.round((z + 0.002 * rng.normal(size=(2, 400))) * L)
        rows.append(oslo_numbers.slope_estimate({"L": L, "top": top, "every": L * L, "identity_grains": 10,
                                                 "identity_broken": 0, "wall_seconds": 1.0}))
    for r in rows:
        assert abs(r["slope"]["value"] - (1.733 - 0.5 * r["L"] ** -0.6)) < 4 * r["slope"]["stat"] + 1 / r["L"]
    t = oslo_numbers.slope_extrapolation(rows)
    assert abs(t["z_inf"]["value"] - 1.733) < 3 * np.hypot(t["z_inf"]["stat"], t["z_inf"]["sys"]) + 0.002
    a = oslo_numbers.agreement(t["z_inf"], 1.733)
    assert a["agrees"]
    assert not oslo_numbers.agreement({"value": 1.8, "stat": 0.001, "sys": 0.0}, 1.733)["agrees"]


def _fake_config(D_mass, err):
    e = lambda v: {"value": v, "stat": err, "sys": 0.0, "error": err}  # noqa: E731
    fss = {obs: {"D": e(D_mass), "tau": e(1.5)} for obs in ("duration", "size", "mass")}
    per_L = {L: {"exponents": {"size": {"plateau": True}}, "tau_eff_min": {"size": {"tau": 1.5}}} for L in (32, 64)}
    return {"fss": fss, "moments": {"size": {"D": e(2.0)}}, "per_L": per_L}


def test_held_summary_compares_along_p_and_the_gap():
    cfgs = {(0.5, 4, "open"): _fake_config(2.2, 0.05), (0.1, 4, "open"): _fake_config(2.21, 0.05),
            (0.9, 4, "open"): _fake_config(2.6, 0.05), (0.5, 6, "open"): _fake_config(2.25, 0.05)}
    s = summary({"configs": cfgs})
    assert not s["p"]["mass"]["D"]["all_same"]          # 0.9 differs by 5.7 combined errors
    assert s["gap"]["mass"]["D"]["all_same"]            # 0.7 combined errors
    assert all(v["verdict"] == "critical" for v in s["verdicts"].values())


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["--oslo", "--scsm-held"])
def test_a_held_smoke_campaign_end_to_end(tmp_path, mode):
    runs, media = tmp_path / "runs", tmp_path / "media"
    cmd = [sys.executable, str(REPO / "scripts" / "reproduce.py"), mode, "--smoke", "--workers", "0", "--quiet",
           "--runs", str(runs), "--media", str(media)]
    assert subprocess.run(cmd, capture_output=True, text=True, timeout=1200).returncode == 0
    name = "oslo" if mode == "--oslo" else "scsm_held"
    data = json.loads((media / f"{name}.json").read_text())
    text = (media / f"{name}.md").read_text()
    if name == "oslo":
        assert all(r["side_outflow"] == 0 for r in data["checks"])
        assert all(abs(r["mass_over_L_z"]) < 4 for r in data["checks"])  # mean mass = L, exact
        assert all(r["identity_broken"] == 0 for r in data["slope"])
        assert "it held on every one" in text
    else:
        assert len(data["configs"]) == 3 and "## Section for media/results.md" in text
    for png in media.glob("*.png"):
        assert png.stat().st_size > 5000
    # a second call reuses every run (the sweep's cache) and only analyses
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0


def test_moment_error_of_iid_samples_is_the_standard_error():
    # exponential(1): <x^4> = 24, <x^8> = 8! = 40320, so the relative standard error of the mean of
    # x^4 over n samples is sqrt(40320 - 576) / 24 / sqrt(n).  Tolerance 35 %: 40 batch means of a
    # heavy-tailed x^4 estimate their spread to about 15-25 %.
    from taichi_slides.paper.scsm_numbers import moment_error
    rng = np.random.default_rng(3)
    chains = [rng.exponential(size=200_000) for _ in range(2)]
    want = np.sqrt(40320 - 576) / 24 / np.sqrt(400_000)
    assert abs(moment_error(chains) / want - 1) < 0.35
