"""MEDIA/fss.md and MEDIA/fss.json of the finite-size campaign (issue 19), from
`asym_numbers.analyse`'s data.  fss.json has issue 19's four keys, `exponents` (as
`analyze --fss --json`, with issue 29's `converged` and `last_local` on every D and tau),
`points`, `mu0_star`, `profile`, and issue 29's `bounds` {MU0: [{relation, value, kind,
limit, distance, holds, why}]} and `c_paper` {OBS: E}.
"""
from __future__ import annotations

import json
import math
import time

import numpy as np

from taichi_slides.analysis import BOUND_SIGMAS, CONVERGE_RULE, OMEGA_BRACKET, VERDICT_RULE
from taichi_slides.analysis.state import BLOCK_TAU, STEADY_SIGMA
from taichi_slides.paper.asym_numbers import CONTROL_SIGMAS, DP, DP_SIGMAS
from taichi_slides.paper.asym_run import EXTEND_SCALE
from taichi_slides.paper.results import _jsonable

OBS = ("duration", "size", "mass", "outflow", "length")


def _e(e, digits=3) -> str:
    if e is None or e.get("value") is None:
        return "-"
    f = f"{{:.{digits}f}}"
    return f"{f.format(e['value'])} ± {f.format(e['stat'] or 0)} ± {f.format(e['sys'] or 0)}"


def _err(e) -> float:
    return math.hypot(e.get("stat") or 0.0, e.get("sys") or 0.0)


def _E(est) -> dict:
    """An analysis Estimate (or None) as the {value, stat, sys, error} of the JSON."""
    return None if est is None else (est.to_dict() if hasattr(est, "to_dict") else est)


def star_json(s) -> dict:
    if s is None:
        return {"finding": None, "value": None, "by_L": [], "exponents": {}, "reason": "no star points"}
    f = s["finding"]
    out = {"finding": f["finding"], "value": f.get("value"), "by_L": f.get("by_L", []),
           "exponents": f.get("exponents", {}), "reason": f.get("reason"), "how": f.get("how"),
           "dp": s.get("dp"), "L": s["L"], "mu0": s["mu0"], "per_L": s["per_L"],
           "crossings": [{"L": c["L"], "mu0": _E(c["mu0"]),
                          "slope": None if c["slope"] is None else [_E(x) for x in c["slope"]]}
                         for c in s.get("crossings", [])]}
    return out


def _plain(x):
    """Arrays as lists and estimates as dicts, so that `_jsonable` can finish the job."""
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if hasattr(x, "to_dict") and not isinstance(x, dict):
        return x.to_dict()
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def build_json(data) -> dict:
    cp = data.get("c_paper") or {"c": {}}
    return _jsonable(_plain({"exponents": data["exponents"], "points": data["points"], "mu0_star": star_json(data["mu0_star"]),
                      "profile": data["profile"], "bounds": data.get("bounds", {}),
                      "c_paper": {k: _E(v) for k, v in cp["c"].items()}}))


def _bounds_md(data) -> list:
    L = ["", "## Exact bounds: checks of the error budget (issue 29)", "",
         f"Each relation holds exactly for the L → ∞ values (docs/analysis.md, \"Exact bounds\"). Distance: "
         f"(value - limit) / total error of the relation itself: stat from the bootstrap replicates of the "
         f"combination (the observables share records), sys from the same alternative choice applied to every "
         f"input at once and the inputs' omega brackets taken independently. Holds: within {BOUND_SIGMAS:g} total "
         f"errors on the allowed side. These are the unconstrained values: nothing is imposed in any fit.", "",
         "| mu0 | relation | value | limit | distance (total errors) | holds |", "|---|---|---|---|---|---|"]
    for mu, rows in data.get("bounds", {}).items():
        for b in rows:
            d = b["distance"]
            L.append(f"| {mu} | {b['relation']} | {_e(b['value'])} | {b['kind']} {b['limit']:.4g} | "
                     f"{'-' if d is None else f'{d:+.1f}'} | {'yes' if b['holds'] else '**no**'} |")
    fails = [(mu, b) for mu, rows in data.get("bounds", {}).items() for b in rows if not b["holds"]]
    if fails:
        L += ["", "Failing: " + "; ".join(f"mu0 = {mu}: {b['relation']} ({b['distance']:+.1f})" for mu, b in fails)
              + ". See \"Convergence\" below: a bound that fails on an exponent whose local values have not "
                "settled says the extrapolation's error does not cover the correction still to come."]
    return L


def _convergence_md(data) -> list:
    L = ["", "## Convergence of every extrapolated exponent", "",
         f"Rule: {CONVERGE_RULE}.", "",
         "| mu0 | observable | exponent | L → ∞ | converged | quoted as | last local (pair) | why |",
         "|---|---|---|---|---|---|---|---|"]
    for mu, per in data["exponents"].items():
        for o in OBS:
            if o not in per:
                continue
            for name in ("D", "tau"):
                e = per[o][name]
                if "converged" not in e:
                    continue
                L.append(f"| {mu} | {o} | {name} | {_e(e)} | {'yes' if e['converged'] else '**no**'} | "
                         f"{e['report']} | {_e(e['last_local'])} | {e['convergence']} |")
    return L


def _c_paper_md(data) -> list:
    cp = data.get("c_paper") or {"c": {}, "note": "not measured"}
    L = ["", "## c_paper: the curvature the paper's own sizes show", "",
         "The margin of the scaling verdict: one fit of ln <X^q> against ln L over the paper's sizes "
         "(L = 12 .. 192 at mu0 = 0.7, the runs of Figs. 4, 5 and 7), its q^2 coefficient on q >= 1.5 "
         "(`analysis.paper_curvature`; sys: the other q ranges and without the smallest L). Every mu0's "
         "verdict is measured against it.", ""]
    if not cp["c"]:
        L.append(f"**Not measured:** {cp.get('note', '')}. Without it no observable can be shown to be simple FSS: "
                 "every verdict below is multifractal (sign unchecked) or undecided.")
        return L
    L += [f"From {cp['source']}, L = {', '.join(map(str, cp['L']))}.", "",
          "| observable | c_paper | |c_paper| / 2 |", "|---|---|---|"]
    for k, e in cp["c"].items():
        d = _E(e)
        L.append(f"| {k} | {_e(d, 4)} | {abs(d['value']) / 2:.4f} |")
    return L


def _cross_check(r) -> str:
    D = r["D"]
    parts = []
    sc = r.get("cutoff_scaled")
    if sc is not None and not (sc["D"]["stat"] or sc["D"]["sys"]):
        parts.append(f"scaled quantile {_e(sc['D'])}: sits at the lattice bound (x <= L), no check")
    elif sc is not None:
        d = sc["D"]
        z = abs(d["value"] - D["value"]) / max(math.hypot(_err(d), _err(D)), 1e-300)
        parts.append(f"scaled quantile {_e(d)} ({'agrees' if z <= 2 else 'disagrees'}, {z:.1f} σ)")
    fx = r.get("cutoff")
    if fx is not None:
        parts.append(f"fixed-p quantile {_e(fx['D'])} (biased: slides along the cutoff; not a check)")
    c = r.get("collapse")
    if c is not None and c.get("fss", {}).get("D") is not None:
        parts.append(f"collapse D {c['fss']['D']:.3f} (no error; supporting only)")
    return "; ".join(parts) or "-"


def markdown(data, made: str, machine: str, partial: str) -> str:
    L = []
    exps = data["exponents"]
    L += ["# Finite-size scaling beyond L = 192 (issue 19)", "",
          f"Made {made} on {machine} by `scripts/reproduce.py --asymptotics` (mode `{data['mode']}`). "
          "Every number: value ± stat (block bootstrap) ± sys (docs/analysis.md, \"Finite-size scaling\").", ""]
    if partial:
        L += [f"**Partial:** {partial}", ""]
    # control
    L += ["## The control: mu0 = 1 against the exact values", "",
          f"Rule: the extrapolated value contains the exact one within {CONTROL_SIGMAS:g} total errors.", "",
          "| observable | exponent | exact | ours, L → ∞ | distance (total errors) | holds |", "|---|---|---|---|---|---|"]
    for c in data["control"]:
        if c["ours"] is None:
            L.append(f"| {c['observable']} | {c['exponent']} | {c['exact']:.4g} | not measured | - | - |")
        else:
            L.append(f"| {c['observable']} | {c['exponent']} | {c['exact']:.4g} | {_e(c['ours'])} | "
                     f"{c['sigmas']:.1f} | {'yes' if c['ok'] else '**no**'} |")
    # exponents
    L += ["", "## Exponents at L → ∞ and the scaling verdict", "",
          f"Verdict rule: {VERDICT_RULE}. omega is fitted where >= 4 pairs fix it, else bracketed over "
          f"[{OMEGA_BRACKET[0]}, {OMEGA_BRACKET[1]}] (half the spread in sys).", "",
          "| mu0 | observable | L used | D | tau | curvature c | verdict | why | cross-check of D |",
          "|---|---|---|---|---|---|---|---|---|"]
    for mu, per in exps.items():
        for o in OBS:
            if o not in per:
                continue
            r = per[o]
            L.append(f"| {mu} | {o} | {', '.join(map(str, r['L']))} | {_e(r['D'])} | {_e(r['tau'])} | "
                     f"{_e(r['curvature'], 4)} | **{r['verdict']}** | {r['reason']} | {_cross_check(r)} |")
    L += ["", "The cross-check of D: the quantile x_p with P(X >= x_p) = p0 (L / L_min)^-kappa, kappa = D (tau - 1) "
          "(`analysis.scaled_quantile_growth`), sits at one point of the scaling function at every L, so its local "
          "slopes extrapolate to D. The fixed-p quantile (P = 10^-3 at every L) slides along the cutoff as L grows "
          "and reads low (in the limit it stops growing); it is listed, never counted as a confirmation.", ""]
    L += _c_paper_md(data) + _bounds_md(data) + _convergence_md(data) + [""]
    L += ["### Local values (pairs, then triples)", "",
          "tau: each subset's own fit; tau at D_inf: its line read at the extrapolated D, the values that "
          "tau_inf extrapolates (docs/analysis.md).", "",
          "| mu0 | observable | L | D | tau | tau at D_inf | c |", "|---|---|---|---|---|---|---|"]
    for mu, per in exps.items():
        for o in OBS:
            if o not in per:
                continue
            for x in per[o]["local"]:
                at_D = _e(x["tau_at_D"]) if "tau_at_D" in x else "-"
                L.append(f"| {mu} | {o} | {', '.join(map(str, x['L']))} | {_e(x['D'])} | {_e(x['tau'])} | "
                         f"{at_D} | {_e(x['curvature'], 4)} |")
    L += ["", "### Statistics", "",
          "Target: relative stat error of the q = 4 moment of size at the largest L <= 1 %.", "",
          "| mu0 | L used | largest L | rel. stat error of <s^4> | analysis s |", "|---|---|---|---|---|"]
    for mu, s in data["stats"].items():
        if "q4_rel_stat_at_Lmax" in s:
            L.append(f"| {mu} | {', '.join(map(str, s['L']))} | {s['Lmax']} | {100 * s['q4_rel_stat_at_Lmax']:.2f} % "
                     f"| {s['fss_seconds']:.1f} |")
        else:
            L.append(f"| {mu} | {', '.join(map(str, s['L']))} | - | {s['note']} | - |")
    # points
    L += ["", "## Every run and its steady state", "",
          f"Check: the mean height (exact from the outflow and the final state) of the first half of the record "
          f"against the second half; each half's error a block bootstrap with blocks of >= {BLOCK_TAU:g} "
          f"integrated correlation times (blocking estimate) where they fit; pass within {STEADY_SIGMA:g} errors of "
          f"the difference. A fail is rerun once with a transient x{EXTEND_SCALE:g} (a new, independent run); "
          f"failing again, it is refused. Where blocks of {BLOCK_TAU:g} tau do not fit (at least 2 per chain and half "
          "are used), the error is too small and the check stricter. Transients in units of L^2 grains per replica; grains: all "
          "replicas; wall: seconds of the run on this machine (shared host).", "",
          "| group | mu0 | L | grains | transient (L^2) | wall s | tau_int (L^2) | check | z | used |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for p in data["points"]:
        ck = p["steady_state"]
        z = "-" if ck.get("z") is None else f"{ck['z']:+.2f}"
        used = "yes" if p["used"] else f"no: {p['refused']}"
        wall = "-" if p["wall_seconds"] is None else f"{p['wall_seconds']:.0f}"
        L.append(f"| {p['group']} | {p['mu0']} | {p['L']} | {p['grains']} | {p['transient']['L2']:g} | {wall} | "
                 f"{ck['tau_int'] / p['L'] ** 2:.3f} | {ck['status']} | {z} | {used} |")
    # mu0*
    s = data["mu0_star"]
    L += ["", "## The transition at mu0*", ""]
    if s is None:
        L.append("No star points.")
    else:
        f = s["finding"]
        L += ["Order parameter m = <h> - 1/2 (time mean of the height, exact from the outflow); ratio: the spanning "
              "fraction P(length = L), dimensionless, so at a critical point the curves of different L cross. "
              f"L = {', '.join(map(str, s['L']))}; mu0 used per L: "
              + "; ".join(f"L = {L}: {', '.join(map(str, d['mu0']))}" for L, d in s["per_L"].items())
              + " (figure mu0_star.png).", ""]
        if s.get("crossings"):
            L += ["| L | crossing mu0*(L) |", "|---|---|"]
            for c in s["crossings"]:
                L.append(f"| {c['L'][0]}, {c['L'][1]} | {_e(_E(c['mu0'])) if c['mu0'] is not None else 'no crossing'} |")
            L.append("")
        if f["finding"] == "transition":
            L.append(f"**Finding: transition** at mu0* = {_e(f['value'])} ({f.get('how', '')}; {f.get('reason', '')}).")
        else:
            L.append(f"**Finding: crossover**, no sharp transition on this grid: {f.get('reason', '')}.")
        ex = f.get("exponents", {})
        for name in ("nu", "beta_over_nu"):
            if name in ex:
                L.append(f"- {name}: {_e(ex[name])}")
        dp = s.get("dp")
        if dp:
            L += ["", f"Against 1+1 d directed percolation (nu_par = {DP['nu_par']}, nu_perp = {DP['nu_perp']}, "
                      f"beta = {DP['beta']}; consistent within {DP_SIGMAS:g} total errors): **{dp['verdict']}**."]
            for name, rows in dp["rows"].items():
                for k, c in rows.items():
                    L.append(f"- {name} vs {k} = {c['dp']:.3f}: {c['sigmas']:.1f} total errors "
                             f"({'consistent' if c['consistent'] else 'not consistent'})")
    # profile
    L += ["", "## The density profile <h>(i)", ""]
    if not data["profile"]:
        L.append("Not sampled.")
    else:
        L += ["Sampled by `paper/profile.py` (row means of the heights every `every` grains after the transient; "
              "errors from batch means of >= 8 L^2 grains). Fit (`analysis.fit_profile`): a constant against "
              "h_inf + A i^-kappa (figure profile.png).", "",
              "| mu0 | L | replicas x samples x every | transient | wall s | model | h_inf | kappa | chi2 / dof (constant) |",
              "|---|---|---|---|---|---|---|---|---|"]
        for mu, p in data["profile"].items():
            a, fit = p["args"], p["fit"]
            kap = _e(fit["tail"]["kappa"]) if fit.get("model") == "power-law tail" else "-"
            c = fit.get("constant", {})
            L.append(f"| {mu} | {p['L']} | {a['replicas']} x {a['samples']} x {a['every']} | {a['transient']} | "
                     f"{p['wall_seconds']:.0f} | {fit.get('model')} | {_e(fit.get('h_inf'), 4)} | {kap} | "
                     f"{c.get('chi2', float('nan')):.1f} / {c.get('dof', '-')} |")
        for mu, p in data["profile"].items():
            c = p["fit"].get("constant", {})
            dof = c.get("dof") or 0
            if dof and c["chi2"] > dof + 3 * math.sqrt(2 * dof):
                L.append(f"- mu0 = {mu}: chi2 / dof of the constant = {c['chi2'] / dof:.2f}, beyond 3 sigma of 1: the "
                         f"batch errors are too small by about {math.sqrt(c['chi2'] / dof):.1f} (batches of 8 L^2 are "
                         f"short against the slowest rows), so the quoted h_inf errors are too.")
        one = data["profile"].get("1.0")
        if one is not None:
            ok = one["fit"].get("model") == "constant 1/2"
            L += ["", f"Control: at mu0 = 1 the profile is {'' if ok else 'NOT '}1/2 in every row "
                      f"(model '{one['fit'].get('model')}')."]
    L.append("")
    return "\n".join(L)


def write(data, media_dir, machine: str, partial: str = "") -> None:
    made = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    media_dir.mkdir(parents=True, exist_ok=True)
    for name, text in (("fss.json", json.dumps(build_json(data), indent=1) + "\n"),
                       ("fss.md", markdown(data, made, machine, partial))):
        tmp = media_dir / (name + ".tmp")
        tmp.write_text(text)
        tmp.replace(media_dir / name)

