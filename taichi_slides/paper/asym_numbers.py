"""The numbers of the finite-size campaign (`media/fss.md`, `media/fss.json`, issue 19):
reads the used points' run files and the profiles, and hands every array to
`taichi_slides.analysis` (this module fits nothing itself).

`analyse(campaign)` returns one dict: "points" (every run with its steady-state check),
"exponents" (`analysis.fss_pools` per mu0, as `analyze --fss --json` gives it), "fss"
(the ObservableFSS objects, for the figures), "control" (mu0 = 1 against the exact
values), "stats" (the q = 4 moment's relative error at the largest L), "collapse"
(log-binned densities per L), "mu0_star" (crossings, finding, exponents, the DP
comparison) and "profile" (per mu0 the rows and the fit).
"""
from __future__ import annotations

import math
import time

import numpy as np

from taichi_slides import analysis as A
from taichi_slides.recorder import read_run

# The exact values of the control (Dhar-Ramaswamy, mu0 = 1), docs/MODEL.md
EXACT = {("duration", "D"): 1.0, ("duration", "tau"): 1.5, ("size", "D"): 1.5, ("size", "tau"): 4 / 3}
CONTROL_SIGMAS = 2.0
# 1+1 d directed percolation (the absorbing transition of sticky-grain directed sandpiles,
# Tadic and Dhar): nu_par, nu_perp, beta
DP = {"nu_par": 1.734, "nu_perp": 1.097, "beta": 0.276}
DP_SIGMAS = 2.0


def _err(e: dict) -> float:
    return math.hypot(e.get("stat") or 0.0, e.get("sys") or 0.0)


def doubling_run(Ls) -> list:
    """The longest run of successive sizes in ratio 2 (the larger one on a tie)."""
    Ls = sorted(set(int(x) for x in Ls))
    best, cur = [], []
    for L in Ls:
        cur = cur + [L] if cur and L == 2 * cur[-1] else [L]
        if len(cur) >= len(best):
            best = list(cur)
    return best


def _pools(points) -> dict:
    return A.group_runs([read_run(p.file) for p in points])


# c_paper (issue 29, §4): the curvature the paper's own sizes show, measured by `analysis.paper_curvature`
# on the runs behind Figs. 4, 5 and 7 (L = 12 .. 192 at mu0 = 0.7, open, the fss group of
# `reproduce.py --quick` or `--full`).  Those runs are not part of this campaign: they are read from
# PAPER_RUNS (the reproduction's own runs folder) where they exist.
PAPER_MU0 = 0.7
PAPER_OBS = ("duration", "size", "mass", "outflow", "length")


def paper_runs(folder) -> list:
    """The run files of the paper's FSS group in `folder` (mu0 = 0.7, open sides, sigma_c = 8, hc = 2,
    L in numbers.FIG4_L): every *.h5 there whose model matches; [] where there are none."""
    from pathlib import Path
    from taichi_slides.paper.numbers import FIG4_L
    out = []
    if folder is None or not Path(folder).is_dir():
        return out
    for f in sorted(Path(folder).rglob("*.h5")):
        try:
            r = read_run(str(f))
        except Exception:            # a partial or foreign file: not one of these runs
            continue
        m = r.model
        if (m.model == "tadic" and abs(float(m.mu0) - PAPER_MU0) < 1e-9 and int(m.L) in FIG4_L
                and m.boundary == "open" and int(m.sigma_c) == 8 and int(m.hc) == 2):
            out.append(r)
    return out


def c_paper(folder) -> dict:
    """{"c": {OBS: Estimate}, "L": [...], "source": ..., "note": ...}: `analysis.paper_curvature`
    per observable on the paper's runs in `folder` (empty "c" and a note where they are missing)."""
    runs = paper_runs(folder)
    Ls = doubling_run({int(r.model.L) for r in runs})
    if len(Ls) < 3:
        return {"c": {}, "L": Ls, "source": str(folder),
                "note": ("the paper's runs (L = 12 .. 192 at mu0 = 0.7, Figs. 4, 5, 7) are not in "
                         f"{folder}: make them with `python scripts/reproduce.py --quick --only fig4 --runs DIR` "
                         "(2 x 400 000 grains per L, about 2e8 topplings, minutes on 2 cores) or --full "
                         "(4 x 4 000 000, about 3e9 topplings, under an hour) and pass --paper-runs DIR")}
    pools = A.group_runs([r for r in runs if int(r.model.L) in Ls])
    out = {}
    for k in PAPER_OBS:
        if all(p.has(k) for p in pools.values()):
            out[k] = A.paper_curvature({L: p.tally(k) for L, p in pools.items()})
    return {"c": out, "L": Ls, "source": str(folder), "note": ""}


def exponents(camp, progress=None, cp: dict | None = None, bracket=None) -> tuple[dict, dict, dict, dict]:
    """Per mu0 of the fss group: fss_pools on the used L (the verdict against c_paper `cp`), the
    collapse curves and the q = 4 check."""
    out, objs, curves, stats = {}, {}, {}, {}
    kw = {} if bracket is None else {"bracket": bracket}
    used = camp.used("fss")
    for mu0 in sorted({p.mu0 for p in used}, reverse=True):
        pts = [p for p in used if p.mu0 == mu0]
        Ls = doubling_run([p.L for p in pts])
        if len(Ls) < 3:
            stats[str(mu0)] = {"L": Ls, "note": f"fewer than 3 used L in ratio 2 (have {sorted(p.L for p in pts)})"}
            continue
        if progress is not None:
            progress.note(f"fss mu0 = {mu0}")
        pools = _pools([p for p in pts if p.L in Ls])
        t0 = time.perf_counter()
        res = A.fss_pools(pools, c_paper=(cp or {}).get("c"), **kw)
        seconds = time.perf_counter() - t0
        objs[str(mu0)] = res
        out[str(mu0)] = {k: v.to_dict() for k, v in res.items()}
        curves[str(mu0)] = {k: {L: A.log_binned_density(np.concatenate(pool.values(k))) for L, pool in pools.items()}
                            for k in ("duration", "size") if k in res}
        _, logm, boot = A.log_moments({L: pools[L].values("size") for L in Ls}, [4.0])
        rel = float(np.nanstd(boot[-1, :, 0], ddof=1))      # stat of ln <s^4>: its relative error
        stats[str(mu0)] = {"L": Ls, "q4_rel_stat_at_Lmax": rel, "Lmax": Ls[-1], "fss_seconds": seconds}
        if progress is not None:
            progress.step(f"fss mu0 = {mu0}")
    return out, objs, curves, stats


def control(exps: dict) -> list:
    """mu0 = 1 against D_t = 1, tau_t = 3/2, D_s = 3/2, tau_s = 4/3, within CONTROL_SIGMAS total errors."""
    one = exps.get("1.0")
    rows = []
    for (obs, name), exact in EXACT.items():
        if one is None or obs not in one:
            rows.append({"observable": obs, "exponent": name, "exact": exact, "ours": None, "ok": None})
            continue
        e = one[obs][name]
        z = abs(e["value"] - exact) / max(_err(e), 1e-300)
        rows.append({"observable": obs, "exponent": name, "exact": exact, "ours": e, "sigmas": z,
                     "ok": bool(z <= CONTROL_SIGMAS)})
    return rows


def mu0_star(camp, progress=None) -> dict | None:
    """Order parameter and spanning ratio per (L, mu0) of the used star points; crossings of
    successive L (`analysis.crossings`, on the mu0 both sizes have), the finding
    (`analysis.transition_finding`; beta/nu on the grid common to every L) and the DP comparison."""
    used = camp.used("star")
    if not used:
        return None
    Ls = doubling_run({p.L for p in used})
    per = {L: {} for L in Ls}
    for L in Ls:
        for m in sorted({p.mu0 for p in used if p.L == L}):
            if progress is not None:
                progress.note(f"mu0* L = {L}, mu0 = {m}")
            pool = A.pool_runs([read_run(p.file) for p in used if p.L == L and p.mu0 == m])
            q = A.order_and_ratio(pool)
            per[L][m] = (q["order"].value, q["order"].error, q["ratio"].value, q["ratio"].error)
    grid = sorted(set.intersection(*[set(per[L]) for L in Ls]))
    out = {"L": Ls, "mu0": grid, "per_L": {L: {"mu0": sorted(v), "order": [v[m][0] for m in sorted(v)],
                                               "order_err": [v[m][1] for m in sorted(v)],
                                               "ratio": [v[m][2] for m in sorted(v)],
                                               "ratio_err": [v[m][3] for m in sorted(v)]} for L, v in per.items()}}
    cross = []
    for L1, L2 in zip(Ls, Ls[1:]):
        g = sorted(set(per[L1]) & set(per[L2]))
        if len(g) < 3:
            cross.append({"L": [L1, L2], "mu0": None, "slope": None})
            continue
        val = np.array([[per[L][m][2] for m in g] for L in (L1, L2)])
        err = np.array([[per[L][m][3] for m in g] for L in (L1, L2)])
        cross += A.crossings(g, [L1, L2], val, err)
    out["crossings"] = cross
    if len(grid) >= 3:
        order = np.array([[per[L][m][0] for m in grid] for L in Ls])
        order_err = np.array([[per[L][m][1] for m in grid] for L in Ls])
        out["finding"] = A.transition_finding(cross, grid, Ls, order, order_err)
    else:
        out["finding"] = A.transition_finding(cross)
    out["dp"] = dp_comparison(out["finding"])
    return out


def dp_comparison(finding: dict) -> dict:
    """nu against nu_par and nu_perp, beta/nu against beta/nu_par and beta/nu_perp of 1+1 d DP:
    "consistent" within DP_SIGMAS total errors (the DP values taken as exact)."""
    exps = finding.get("exponents", {})
    rows = {}
    refs = {"nu": {"nu_par": DP["nu_par"], "nu_perp": DP["nu_perp"]},
            "beta_over_nu": {"beta/nu_par": DP["beta"] / DP["nu_par"], "beta/nu_perp": DP["beta"] / DP["nu_perp"]}}
    for name, ref in refs.items():
        e = exps.get(name)
        if e is None or e.get("value") is None:
            continue
        rows[name] = {k: {"dp": v, "sigmas": abs(e["value"] - v) / max(_err(e), 1e-300),
                          "consistent": bool(abs(e["value"] - v) <= DP_SIGMAS * _err(e))} for k, v in ref.items()}
    if not rows:
        verdict = "not measured (no transition exponent)"
    elif all(any(c["consistent"] for c in r.values()) for r in rows.values()):
        verdict = "consistent with 1+1 d directed percolation"
    else:
        verdict = "not the 1+1 d directed-percolation class"
    return {"rows": rows, "verdict": verdict, "rule": f"consistent when within {DP_SIGMAS:g} total errors"}


def profile(camp) -> dict:
    out = {}
    for mu0, p in sorted(camp.profiles.items(), reverse=True):
        i = np.asarray(p["rows"], float) + 1
        try:
            fit = A.fit_profile(p["h"], p["h_err"], i)
        except A.AnalysisError as exc:
            fit = {"model": "not fitted", "reason": str(exc)}
        out[str(mu0)] = {"L": int(p["L"]), "rows": [int(r) for r in p["rows"]], "h": [float(x) for x in p["h"]],
                         "h_err": [float(x) for x in p["h_err"]], "fit": fit, "wall_seconds": p["wall_seconds"],
                         "args": p["args"]}
    return out


def bounds(objs: dict) -> dict:
    """{mu0: [Bound.to_dict()]}: `analysis.exact_bounds` of every mu0's ObservableFSS."""
    return {mu: [b.to_dict() for b in A.exact_bounds(res, float(mu))] for mu, res in objs.items()}


def analyse(camp, progress=None, paper_runs_dir=None) -> dict:
    cp = c_paper(paper_runs_dir)
    exps, objs, curves, stats = exponents(camp, progress, cp)
    return {"mode": camp.mode, "points": [p.to_dict() for p in camp.points], "exponents": exps, "fss": objs,
            "collapse": curves, "stats": stats, "control": control(exps), "mu0_star": mu0_star(camp, progress),
            "profile": profile(camp), "bounds": bounds(objs), "c_paper": cp}
