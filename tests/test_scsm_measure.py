"""The scsm measurements (taichi_slides.paper.scsm, scsm_numbers, scsm_report): the plan's
points, the steady-state check and the slope per row on known input, the verdicts; and
(slow tier) one `reproduce.py --scsm --smoke` call that writes every output."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from taichi_slides import ModelConfig
from taichi_slides.analysis import time_mean_height
from taichi_slides.paper import campaign, cli, scsm, scsm_draw, scsm_numbers, scsm_report
from taichi_slides.state import ramp_heights

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# --- the plan --------------------------------------------------------------------

def test_full_plan_covers_the_issue_s_grid_from_the_ramp():
    grid = scsm.PLANS["full"]
    for p in (0.1, 0.3, 0.5, 0.7, 0.9):
        assert {L for pp, s2, L in grid if pp == p and s2 == 4} >= {32, 64, 128, 256}
    for s2 in (3, 4, 6):
        assert {L for pp, ss, L in grid if pp == 0.5 and ss == s2} >= {32, 64, 128, 256}
    assert (0.5, 4, 512) in grid
    runs = scsm.plan_runs("full")
    assert len({r.flags[r.flags.index("--seed") + 1] for r in runs}) == len(runs)   # no shared stream
    for r in runs:
        f = r.flags
        L = int(f[f.index("--L") + 1])
        assert r.scene == "scsm" and f[f.index("--init") + 1] == "ramp"
        assert int(f[f.index("--transient") + 1]) == round(scsm.TRANSIENT_L2 * L * L)
    # small L first: the cheap runs finish first
    assert [r.key["L"] for r in runs] == sorted(r.key["L"] for r in runs)


def test_smoke_plan_has_three_sizes_in_ratio_two_for_the_local_analysis():
    for p, s2 in scsm.configurations("smoke"):
        Ls = sorted(L for pp, ss, L in scsm.PLANS["smoke"] if (pp, ss) == (p, s2))
        assert len(Ls) >= 3 and all(b == 2 * a for a, b in zip(Ls, Ls[1:]))


def test_scsm_flag_defaults_to_its_own_runs_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    a = cli.parse_args(["--scsm"])
    assert a.scsm and a.runs_dir == campaign.REPO / "runs" / "scsm" and a.media_dir == campaign.REPO / "media"
    s = cli.parse_args(["--scsm", "--smoke"])
    assert s.runs_dir == campaign.REPO / "runs" / "scsm-smoke" and s.media_dir == s.runs_dir / "media"


# --- the steady-state check -------------------------------------------------------

def test_height_series_is_conservation_and_agrees_with_the_analysis():
    rng = np.random.default_rng(3)
    J = rng.poisson(1.0, 4000)
    final = rng.integers(0, 5, (16, 16))
    s = scsm_numbers.height_series(J, final)
    assert s[-1] == pytest.approx(final.mean())                  # after the last grain: the final state
    # one grain in, J out between grain g and g + 1
    assert np.allclose(np.diff(s) * final.size, 1 - J[1:])
    assert s.mean() == pytest.approx(time_mean_height([J], final[None]).value)


def test_steady_state_passes_a_stationary_run_and_fails_a_filling_one():
    rng = np.random.default_rng(5)
    final = np.full((2, 16, 16), 3)
    stationary = [rng.poisson(1.0, 20000) for _ in range(2)]
    ok = scsm_numbers.steady_state(stationary, final)
    assert ok["ok"] and ok["height_ok"] and ok["J_ok"]
    # first half keeps every grain (J = 0): the pile fills by 10000 / 256 grains per site
    filling = [np.concatenate([np.zeros(10000, int), rng.poisson(1.0, 10000)]) for _ in range(2)]
    bad = scsm_numbers.steady_state(filling, final)
    assert not bad["height_ok"] and not bad["J_ok"] and not bad["ok"]
    assert bad["drift"] > 0


def test_late_part_drops_the_first_share_of_every_chain_and_keeps_the_final_state():
    from taichi_slides.analysis import Pool
    chains = tuple({"size": np.arange(10) + 100 * k, "outflow_bottom": np.ones(10, int)} for k in range(2))
    pool = Pool(None, chains, np.zeros((2, 4, 4)), ("a", "a"), ("size", "outflow_bottom"))
    late = scsm_numbers.late_part(pool, 0.5)
    assert [list(c["size"]) for c in late.chains] == [list(range(5, 10)), list(range(105, 110))]
    assert late.heights is pool.heights and late.fields == pool.fields
    with pytest.raises(ValueError, match="discard"):
        scsm_numbers.late_part(pool, 1.0)


# --- the profile ---------------------------------------------------------------------

def test_row_slopes_of_the_periodic_ramp_are_sigma_1_minus_1_everywhere():
    cfg = ModelConfig(L=12, model="scsm", sigma_1=3, sigma_2=5, p=0.5, boundary="periodic")
    h = ramp_heights(cfg, 2)                                         # h = 2 d, d = rows to the sink
    mean, larger = scsm_numbers.row_slopes(h, periodic=True)
    assert mean.shape == (2, 12) and np.allclose(mean, 2) and np.allclose(larger, 2)


def test_row_slopes_on_open_sides_count_the_side_sinks():
    h = np.zeros((1, 2, 3))
    h[0, 0] = [4, 4, 4]                  # top row 4, bottom row 0
    mean, larger = scsm_numbers.row_slopes(h, periodic=False)
    # row 0 (even): neighbours (1, j-1) and (1, j): j = 0 reads a side sink (0), all others 0 too
    assert np.allclose(mean[0], [4, 0]) and np.allclose(larger[0], [4, 0])
    h[0, 1] = [1, 2, 3]
    mean, larger = scsm_numbers.row_slopes(h, periodic=False)
    # row 0: slopes to (1, j-1), (1, j): j=0: (4-0, 4-1), j=1: (4-1, 4-2), j=2: (4-2, 4-3)
    assert mean[0, 0] == pytest.approx(np.mean([4, 3, 3, 2, 2, 1]))
    assert larger[0, 0] == pytest.approx(np.mean([4, 3, 2]))
    assert mean[0, 1] == pytest.approx(2.0)                          # bottom row: h - 0 against the sinks


def test_profile_bulk_slope_of_final_states_with_errors_between_replicas():
    cfg = ModelConfig(L=16, model="scsm", sigma_1=2, sigma_2=4, p=0.5, boundary="periodic")
    h = ramp_heights(cfg, 3).astype(float)
    h[1] += 1                                                          # a shift leaves every slope but the last row's
    pr = scsm_numbers.profile(h, periodic=True)
    assert pr["bulk_slope"]["value"] == pytest.approx(1.0) and pr["bulk_slope"]["stat"] == pytest.approx(0)
    assert pr["height_err"][0] > 0 and len(pr["slope"]) == 16


# --- verdicts and the text --------------------------------------------------------------

def _est(v, e):
    return {"value": v, "stat": e, "sys": 0.0, "error": e}


def _cfg(D, err, plateau, minima=(1.30, 1.29)):
    return {"moments": {"size": {"D": _est(D, err)}},
            "per_L": {32: {"exponents": {"size": {"plateau": False}},
                           "tau_eff_min": {"size": {"tau": minima[0], "stat": 0.01, "x": 10}}},
                      64: {"exponents": {"size": {"plateau": plateau}},
                           "tau_eff_min": {"size": {"tau": minima[1], "stat": 0.01, "x": 20}}}}}


def test_critical_verdict_follows_its_rule():
    assert scsm_numbers.critical_verdict(_cfg(1.5, 0.1, True))["verdict"] == "critical"
    no_exp = "cutoff grows, no L-independent exponent"
    assert scsm_numbers.critical_verdict(_cfg(1.5, 0.1, False))["verdict"] == no_exp
    assert scsm_numbers.critical_verdict(_cfg(1.5, 0.1, True, (1.40, 1.30)))["verdict"] == no_exp  # drifting
    assert scsm_numbers.critical_verdict(_cfg(0.1, 0.1, True))["verdict"] == "not critical"
    r = scsm_numbers.critical_verdict(_cfg(1.5, 0.1, True))
    assert r["L"] == 64 and r["drift"] == pytest.approx(-0.01)     # the plateau at the largest L


def test_consistency_uses_the_combined_total_errors():
    vals = {"a": _est(1.0, 0.03), "b": _est(1.09, 0.04), "c": _est(1.2, 0.04)}
    r = scsm_numbers.consistency(vals, "a")
    assert r["each"]["b"]["z"] == pytest.approx(1.8) and r["each"]["b"]["same"]
    assert not r["each"]["c"]["same"] and not r["all_same"]


def test_pm_writes_value_stat_sys():
    assert scsm_report.pm({"value": 1.23456, "stat": 0.0123, "sys": 0.2}) == "1.235 ± 0.012 ± 0.200"
    assert scsm_report.pm(None) == "-"


# --- the smoke call (slow tier) --------------------------------------------------------

@pytest.mark.slow
def test_scsm_smoke_call_writes_every_output(tmp_path):
    runs, media = tmp_path / "runs", tmp_path / "media"
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "reproduce.py"), "--scsm", "--smoke", "--quiet",
           "--runs", str(runs), "--media", str(media)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1200, cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in scsm_draw.FIGURES + ("scsm.md", "scsm.json"):
        assert (media / name).stat().st_size > 1000, name
    data = json.loads((media / "scsm.json").read_text())
    assert set(data["configs"]) == {f"p={p},sigma_2={s2}" for p, s2 in scsm.configurations("smoke")}
    for c in data["configs"].values():
        assert set(c["moments"]) == set(scsm_numbers.OBSERVABLES)
        assert set(c["fss"]) == set(scsm_numbers.OBSERVABLES)
        for d in c["per_L"].values():
            assert d["steady"]["J"]["value"] == pytest.approx(1, abs=0.2)
    text = (media / "scsm.md").read_text()
    assert "Beyond the paper: the stochastic critical-slope model" in text and " ± " in text
    # a second call reuses every run: the sweep finds them complete
    proc2 = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=str(tmp_path))
    assert proc2.returncode == 0
    idx = json.loads((runs / "index.json").read_text())
    assert idx["sweep"]["counts"]["done"] == len(scsm.PLANS["smoke"])


def test_to_json_names_configurations_and_drops_nan():
    out = scsm_numbers.to_json({"configs": {(0.5, 4): {"x": np.float64(1.23456789), "y": float("nan"),
                                                     "per_L": {32: [np.int64(3)]}}}})
    c = out["configs"]["p=0.5,sigma_2=4"]
    assert c["x"] == 1.23457 and c["y"] is None and c["per_L"]["32"] == [3]
    json.dumps(out)   # plain JSON


def test_results_table_takes_the_scsm_section_written_for_it(tmp_path):
    from taichi_slides.paper.results import scsm_section
    assert scsm_section(tmp_path) is None                     # no --scsm run: no section
    body = "## Beyond the paper: the stochastic critical-slope model\n\n- a line\n"
    (tmp_path / "scsm.md").write_text("# scsm\n\n```markdown\nnot this\n```\n\n## Section for media/results.md\n\n"
                                      f"```markdown\n{body}```\n")
    assert scsm_section(tmp_path) == body
