"""scripts/reproduce.py (taichi_slides.paper): every output from one smoke call, with the data each figure
should show; and a row in the committed results table for every number the paper
states (issue 7's list)."""
import json
import os
import subprocess
import sys

import pytest

from taichi_slides.paper import campaign as reproduce
from taichi_slides.paper import cli
from taichi_slides.paper import numbers as paper

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

OUTPUTS = ["fig1.png", "fig2.png", "fig3.png", "fig4.png", "fig5.png", "fig6.png", "fig7.png", "fig8.png",
           "slope_vs_mu0.png", "convergence.png", "results.md", "results.json"]

# One row per number the paper states (the list).
PAPER_ROWS = (
    [f"{s}@0.4" for s in ("tau_t", "tau_s", "tau_n", "tau_l", "D_par", "zeta")]
    + [f"{s}^s@mu0*" for s in ("tau_t", "tau_s", "tau_n")]
    + [f"mu0*:{s}" for s in ("plateau", "spanning", "interval")]
    + [f"trend:{s}" for s in ("tau_t", "tau_s", "tau_n")]
    + ["himalaya"]
    + [f"fig8:{k}:{m}" for m in paper.FIG8_MU0 for k in ("mean", "slope")]
    + ["fig6:rate:sigma_c=8", "fig6:rate:sigma_c=4", "slope:below0.2", "slope:mu0=0"]
    + [f"{k}:{o}" for k in ("collapse", "moments") for o in ("duration", "size", "outflow")]
    + [f"exact:{k}" for k in ("duration", "size", "D_par", "zeta", "mean_height")]
)


def _labels(axes_summary):
    return [ln["label"] for ln in axes_summary["lines"]]


@pytest.mark.slow
def test_smoke_call_writes_every_output_with_the_data_of_each_figure(tmp_path):
    runs, media = tmp_path / "runs", tmp_path / "media"
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "reproduce.py"), "--smoke", "--quiet",
           "--runs", str(runs), "--media", str(media)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1200, cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in OUTPUTS:
        assert (media / name).stat().st_size > 1000, name
    res = json.loads((media / "results.json").read_text())
    fig = res["figures"]
    S = reproduce.SIZES["smoke"]
    mus = sorted(S["dist"]["mu0"], reverse=True)
    fig2_mus = [m for m in mus if m in paper.FIG2_MU0 or m == paper.MU0_STAR]
    main2 = fig["fig2.png"][0]
    assert [f"mu0 = {m}" for m in fig2_mus] == _labels(main2)[:len(fig2_mus)]
    ours = next(ln for ln in main2["insets"][0]["lines"] if ln["label"] == "ours")
    assert ours["points"] == sum(m >= paper.MU0_STAR for m in mus)       # tau_t - 1 against mu0
    assert "L = 24" in main2["title"] and "open" in main2["title"]
    assert len(fig["fig3.png"]) == 2 and all("insets" in a for a in fig["fig3.png"])
    for name in ("fig4.png", "fig5.png", "fig7.png"):
        assert _labels(fig[name][0]) == [f"L = {L}" for L in S["fss"]["L"]]
        assert len(fig[name][0]["insets"][0]["lines"]) == len(S["fss"]["L"])   # one phi(alpha) per L
    six = fig["fig6.png"][0]
    assert _labels(six) == [f"mu0 = {m}" for m in sorted(S["fig6"]["mu0"], reverse=True) if m in paper.FIG6_MU0]
    inset = _labels(six["insets"][0])
    assert {"sigma_c = 8", "sigma_c = 4"} <= set(inset) and sum(l.startswith("exp fit") for l in inset) == 2
    eight = fig["fig8.png"]
    assert len(eight) == len(S["fig8"]["mu0"])
    assert [a["title"].split(":")[0] for a in eight] == [f"mu0 = {m}" for m in sorted(S["fig8"]["mu0"])]
    assert all(any(l.startswith("fit for t > 40") for l in _labels(a)) for a in eight)
    assert fig["slope_vs_mu0.png"][0]["lines"][-1]["points"] == len(S["slope"]["mu0"])
    conv = fig["convergence.png"]
    assert len(conv) == 5 and all(f"L = {L}: |estimate - exact|" in _labels(conv[0]) for L in S["conv"]["L"])
    assert fig["fig1.png"][0]["images"] == 1 and len(fig["fig1.png"]) == 2
    ids = {r["id"] for r in res["rows"]}
    expected = [r for r in PAPER_ROWS if not r.startswith("fig8:") or
                float(r.split(":")[2]) in S["fig8"]["mu0"]]
    assert not [r for r in expected if r not in ids]
    assert all(r["verdict"] in ("agrees", "disagrees", "not measured") for r in res["rows"])
    assert any(s["id"].startswith("rule:") for s in res["study"])
    # a second call finds every run complete and only analyses and redraws
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=1200, cwd=str(tmp_path))
    assert again.returncode == 0, again.stderr[-3000:]
    index = json.loads((runs / "index.json").read_text())
    assert all(p["status"] == "done" for p in index["points"])
    assert sorted(p.name for p in runs.glob("*.h5")) == sorted(os.path.basename(p["file"]) for p in index["points"])


def test_committed_results_have_a_row_for_every_paper_number():
    res = json.loads(open(os.path.join(ROOT, "media", "results.json")).read())
    ids = {r["id"] for r in res["rows"]}
    assert [r for r in PAPER_ROWS if r not in ids] == []
    md = open(os.path.join(ROOT, "media", "results.md")).read()
    table = [line for line in md.splitlines() if line.startswith("| ")]
    assert len(table) >= len(PAPER_ROWS) + 2     # + the header rows of the two tables
    for r in res["rows"]:
        assert f"**{r['verdict']}**" in md


def test_bad_only_is_refused_in_one_line():
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "reproduce.py"), "--only", "fig9"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "--only" in proc.stderr


def test_default_paths_are_the_repository_s_not_the_current_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    a = cli.parse_args(["--quick"])
    assert a.runs_dir == reproduce.REPO / "runs" / "quick" and a.media_dir == reproduce.REPO / "media"
    s = cli.parse_args(["--smoke"])
    assert s.media_dir == reproduce.REPO / "runs" / "smoke" / "media"   # never the committed media/
