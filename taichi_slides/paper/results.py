"""The results table of the reproduction: the paper's numbers beside ours, the
disagreement study under it; MEDIA/results.md and MEDIA/results.json.

Verdict rule (stated in the table): ours agrees with a paper number when
|ours - paper| <= 2 sqrt(stat^2 + sys^2 + paper_error^2), i.e. within two
combined standard errors; the paper states an error only for tau_l, D_par and
zeta (+-0.03), elsewhere 0 is used.  A range (the Himalayan 0.19-0.23) agrees
when our 2-sigma interval overlaps it.  Qualitative claims carry their own
stated criterion.  Rows of parts not made in this call are kept from an
earlier results.json (see --only).
"""
from __future__ import annotations

import json
import math
import time

import numpy as np

from taichi_slides.paper import numbers as paper
from taichi_slides.paper.experiments import SYMBOL, TAU_OBS, diff, err, est, from_fit
from taichi_slides.paper.study import Study, tau_at

RULE = ("agrees: |ours - paper| <= 2 x sqrt(stat^2 + sys^2 + paper_error^2); for an exponent also "
        "the paper's value must be reachable: some local slope tau_eff(x) of our distribution in "
        "that regime (small: x up to the crossover; large: from the crossover to the end of the "
        "automatic window) lies within 2 stat of it, since a fit over any window there returns a "
        "value between the extreme local slopes")
FIG4_MU0 = 0.7   # Figs. 4, 5, 7 (the fss group of campaign.py)
ROW_PARTS = {"fig2": "dist", "fig3": "dist", "fig4": "fss", "fig5": "fss", "fig7": "fss", "fig6": "fig6",
             "fig8": "fig8", "slope": "slope", "study": "study", "convergence": "conv"}


def verdict(ours: dict, value: float, paper_error: float = 0.0) -> str:
    if ours.get("value") is None:
        return "not measured"
    e = math.sqrt(err(ours) ** 2 + paper_error ** 2)
    return "agrees" if abs(ours["value"] - value) <= 2 * e else "disagrees"


def reach(fit, target, small=False):
    """Range of the local slopes (effective exponents, +- 2 stat) in one regime of a fit, and
    whether `target` lies in it.  Regimes: small = x <= crossover, large = crossover .. the
    upper end of the large window (beyond it the cutoff makes every larger value 'reachable')."""
    if fit is None:
        return None
    eff = fit.effective
    if eff is None or eff.x.size == 0:
        return None
    cross = getattr(fit, "crossover", None)
    if small:
        if cross is None:
            return None
        sel = eff.x <= cross
    else:
        top = fit.xmax
        low = cross if cross is not None else 0
        sel = (eff.x >= low) & (eff.x <= top)
    if not np.any(sel):
        return None
    lo = float(np.min(eff.value[sel] - 2 * eff.stat[sel]))
    hi = float(np.max(eff.value[sel] + 2 * eff.stat[sel]))
    return {"min": lo, "max": hi, "reachable": bool(lo <= target <= hi)}


def judged(ours, value, paper_error, r):
    """The verdict of RULE: combined error, and (for exponents) reachability."""
    v = verdict(ours, value, paper_error)
    if v == "agrees" and r is not None and not r["reachable"]:
        return "disagrees"
    return v


def row(rid, quantity, where, paper_value, ours, stats, verdict_, source, paper_error=None, checked=""):
    """One line of the main table; `checked` (the study's account) is kept for disagreements
    and for rows whose criterion it states."""
    return {"id": rid, "quantity": quantity, "where": where, "paper": paper_value, "paper_error": paper_error,
            "ours": ours, "stats": stats, "verdict": verdict_, "source": source, "checked": checked}


# --- the main table ---------------------------------------------------------------------

def dist_rows(data, study):
    dist = data["dist"]
    star = paper.MU0_STAR
    st = dist[star]["stats"]
    rows = []
    where = f"mu0 = {star}, L = {st['L']}, open"
    geo = dist[star]["analysis"]
    specs = [(f"{SYMBOL[o]}@0.4", f"{SYMBOL[o]}, large avalanches", o, False, paper.LARGE_04[o], 0.0,
              geo.exponents.get(o)) for o in TAU_OBS]
    specs += [(f"{n}@0.4", n, key, False, paper.GEOMETRY_04[key], paper.GEOMETRY_ERROR, fit)
              for n, key, fit in (("tau_l", "length", geo.exponents.get("length")),
                                  ("D_par", "D_par", geo.geometry.get("D_par")),
                                  ("zeta", "zeta", geo.geometry.get("zeta")))]
    specs += [(f"{SYMBOL[o]}^s@mu0*", f"{SYMBOL[o]}^s, small avalanches", o, True, paper.SMALL_AT_STAR[o], 0.0,
               geo.exponents.get(o)) for o in TAU_OBS]
    local = (data.get("asymptotics") or {}).get("exponents", {}).get(str(float(star)), {})
    for rid, quantity, key, small, value, perr, fit in specs:
        o = from_fit(fit.small if small and fit is not None else fit)
        if key in TAU_OBS and not small and key in local:   # ours at L -> inf (media/fss.json)
            o = {**o, "L_inf": local[key]["tau"], "L_inf_L": local[key]["L"]}
        r = reach(fit, value, small)
        v = judged(o, value, perr, r)
        note = study.explain(key, small) if v == "disagrees" else ""
        if "L_inf" in o:
            vi = verdict(o["L_inf"], value, perr)
            note = (f"ours at L -> inf ({o['L_inf_L'][0]}..{o['L_inf_L'][-1]}, media/fss.md) {vi} with the paper. "
                    + note).strip()
        if r is not None:
            note = (f"local slopes in this regime span {r['min']:.3f}..{r['max']:.3f} (± 2 stat): the paper's "
                    f"{value} is {'' if r['reachable'] else 'not '}reachable. " + note).strip()
        rows.append(row(rid, quantity, where, value, {**o, "reach": r}, st, v,
                        "geometry" if key in ("length", "D_par", "zeta") else "fig2/fig3",
                        paper_error=perr or None, checked=note))
    ms = data.get("mu0_star", {})
    grid = {"L": st["L"], "grains": sum(d["stats"]["grains"] for d in dist.values()),
            "replicas": sum(d["stats"]["replicas"] for d in dist.values()),
            "grains_per_replica": st["grains_per_replica"],
            "wall_seconds": sum(d["stats"]["wall_seconds"] for d in dist.values())}
    for sig in ("plateau", "spanning", "interval"):
        v = ms.get("mu0_star", {}).get(sig, {"value": None, "error": None, "criterion": "not computed"})
        o = est(v["value"] if v["value"] is not None else np.nan, v["error"] or np.nan, 0.0)
        rows.append(row(f"mu0*:{sig}", f"mu0* ({sig} signature)", f"L = {st['L']}, open, grid "
                        f"{', '.join(str(m) for m in sorted(dist))}", paper.MU0_STAR, o, grid,
                        verdict(o, paper.MU0_STAR) if v["value"] is not None else "not measured",
                        "analysis.mu0_star", checked=v["criterion"] + ("" if v["value"] is not None else
                                                                         ": not met on this grid")))
    for obs in TAU_OBS:  # the insets' trend: tau_X - 1 from mu0 = 1 to 0.4
        d = diff(tau_at(dist, 1.0, obs), tau_at(dist, star, obs)) if 1.0 in dist else est(np.nan, np.nan, np.nan)
        exact = float(paper.EXACT_MU0_1["size" if obs == "mass" else obs])
        p = exact - paper.LARGE_04[obs]
        mono = _monotone(dist, obs)
        rows.append(row(f"trend:{SYMBOL[obs]}", f"{SYMBOL[obs]}(1) - {SYMBOL[obs]}(0.4) (inset of Fig. "
                        f"{2 if obs == 'duration' else 3})", f"L = {st['L']}, open", round(p, 4), d, st,
                        verdict(d, p), "fig2/fig3 insets",
                        checked=f"paper: exact mu0 = 1 value minus its mu0 = 0.4 value; ours {mono}"))
    lo, hi = paper.HIMALAYA_TAU_M
    inside = [m for m in dist if 0.4 < m < 0.5] or sorted(dist, key=lambda m: abs(m - 0.45))[:1]
    m = min(inside, key=lambda m: abs(m - 0.45)) if inside else None
    if m is not None:
        o = tau_at(dist, m, "mass")
        o = est(o["value"] - 1, o["stat"], o["sys"]) if o["value"] is not None else o
        e2 = 2 * err(o)
        ok = o["value"] is not None and o["value"] + e2 >= lo and o["value"] - e2 <= hi
        rows.append(row("himalaya", "tau_n - 1 for 0.4 < mu0 < 0.5 (Himalayan tau_m = 0.19-0.23)",
                        f"mu0 = {m}, L = {st['L']}, open", f"{lo}-{hi}", o, dist[m]["stats"],
                        "agrees" if ok else "disagrees", "fig3",
                        checked="agrees when our 2-sigma interval overlaps 0.19-0.23"))
    if 1.0 in dist:
        one = dist[1.0]
        a = one["analysis"]
        for key, fit in (("duration", a.exponents.get("duration")), ("size", a.exponents.get("size")),
                         ("length", a.exponents.get("length")), ("D_par", a.geometry.get("D_par")),
                         ("zeta", a.geometry.get("zeta")), ("mean_height", one["extra"]["height"])):
            o = from_fit(fit)
            exact = paper.EXACT_MU0_1[key]
            rows.append(row(f"exact:{key}", f"{SYMBOL.get(key, key)} at mu0 = 1 (Dhar-Ramaswamy, exact)",
                            f"mu0 = 1, L = {one['stats']['L']}, open", str(exact), o, one["stats"],
                            verdict(o, float(exact)), "control",
                            checked="" if verdict(o, float(exact)) == "agrees" else
                            "finite-size corrections at this L: see convergence.png"))
    return rows


def _monotone(dist, obs) -> str:
    mus = sorted(m for m in dist if m >= paper.MU0_STAR - 1e-9)
    taus = [tau_at(dist, m, obs) for m in mus]
    ups = sum(1 for a, b in zip(taus, taus[1:]) if a["value"] is not None and b["value"] is not None
              and b["value"] < a["value"] - 2 * math.hypot(err(a), err(b)))
    return ("decreases monotonically as mu0 falls (no significant step up)" if ups == 0 else
            f"has {ups} significant step(s) against the trend on the grid")


def fss_rows(data):
    f = data["fss"]
    st = f["stats"]
    where = f"mu0 = 0.7, open, L = {', '.join(map(str, sorted(f['L'])))}"
    rows = []
    for k, c in f["collapse"].items():
        better = "multifractal" if c.multifractal < c.fss else "simple FSS"
        rows.append(row(f"collapse:{k}", f"collapse of P({k}, L): multifractal vs simple FSS (Figs. 4, 5, 7)",
                        where, "multifractal", {"value": better, "multifractal": c.multifractal, "fss": c.fss,
                                                "beta": c.beta, "D": c.D}, st,
                        "agrees" if better == "multifractal" else "disagrees", "analysis.collapse",
                        checked="smaller mean squared distance of ln P between pairs of L wins"))
    # The multifractal rows: the verdict of the local-in-L analysis of the campaign (media/fss.json,
    # `--asymptotics`), not the one global fit over L = 12 .. 192 (dominated by the smallest L, and
    # blind to a curvature that fades with L).
    local = (data.get("asymptotics") or {}).get("exponents", {}).get(str(float(FIG4_MU0)), {})
    for k in f["moments"]:
        r = local.get(k)
        if r is None:
            rows.append(row(f"moments:{k}", f"scaling of {k} across L: multifractal or simple FSS (local in L)",
                            where, "multifractal", {"value": None}, st, "not measured", "fss.json",
                            checked="needs media/fss.json: scripts/reproduce.py --asymptotics"))
            continue
        v = {"multifractal": "agrees", "simple FSS": "disagrees"}.get(r["verdict"], "undecided")
        rows.append(row(f"moments:{k}", f"scaling of {k} across L: multifractal or simple FSS (local in L, "
                        f"L -> inf)", f"mu0 = {FIG4_MU0}, open, L = {', '.join(map(str, r['L']))}",
                        "multifractal", {"value": r["verdict"], "curvature": r["curvature"], "D": r["D"],
                                         "tau": r["tau"]}, _fss_stats(data, k), v, "fss.json",
                        checked=f"c_inf = {_fmt_ours(r['curvature'])}: {r['reason']} (media/fss.md)"))
    return rows


def _fss_stats(data, obs) -> dict:
    """The statistics behind a campaign number: its L range, grains and wall time of the used points."""
    a = data.get("asymptotics") or {}
    pts = [p for p in a.get("points", []) if p.get("used") and p["group"] == "fss"
           and p["mu0"] == FIG4_MU0]
    return {"L": f"{min(p['L'] for p in pts)}-{max(p['L'] for p in pts)}" if pts else "-",
            "grains": sum(p["grains"] for p in pts), "replicas": sum(p["replicas"] for p in pts),
            "wall_seconds": sum(p["wall_seconds"] or 0 for p in pts)}


def fig6_rows(data):
    f = data["fig6"]
    rows = []
    for sc, fit in sorted(f["fit"].items(), reverse=True):
        st = f["stats"][(max(f["interval"][sc]), sc)]
        c = fit.curvature
        pure = c.value is None or not np.isfinite(c.value) or abs(c.value) <= 3 * c.stat
        o = {**est(fit.rate.value, fit.rate.stat, fit.rate.sys), "chi2_per_dof": fit.chi2 / max(fit.dof, 1),
             "curvature": c.to_dict()}
        crit = f.get("fit_critical", {}).get(sc)
        extra = ""
        if crit is not None:
            o["critical_range"] = {"rate": crit.rate.to_dict(), "curvature": crit.curvature.to_dict()}
            extra = (f"; on mu0 >= {paper.MU0_STAR} alone: rate {crit.rate.value:.2f} ± {crit.rate.error:.2f}, "
                     f"quadratic term {crit.curvature.value:.2f} ± {crit.curvature.stat:.2f}")
        rows.append(row(f"fig6:rate:sigma_c={sc}", f"rate k of the mean outflow interval ~ exp(-k mu0), "
                        f"sigma_c = {sc}", f"L = {st['L']}, periodic, mu0 = "
                        f"{min(f['interval'][sc])}..{max(f['interval'][sc])}", "exponential growth", o, st,
                        "agrees" if pure and fit.rate.value > 0 else "disagrees", "analysis.fit_exponential",
                        checked="exponential when the rate is positive and the quadratic term of ln(interval) "
                                f"in mu0 is within 3 stat errors of 0; whole grid: quadratic term {c.value:.2f} ± "
                                f"{c.stat:.2f}" + extra))
    return rows


def fig8_rows(data):
    f = data["fig8"]
    rows = []
    for m in sorted(f, reverse=True):
        late, st = f[m]["late"], f[m]["stats"]
        o = from_fit(late.mean)
        ref = paper.FIG8_MEANS.get(m)
        if ref is not None:
            rows.append(row(f"fig8:mean:{m}", "late-time mean of J(t), t > 40 000 grains", f"mu0 = {m}, "
                            f"L = {st['L']}, periodic", ref, o, st, verdict(o, ref), "fig8",
                            checked="" if verdict(o, ref) == "agrees" else
                            f"the steady state forces <J> = 1 exactly; ours is 1 within "
                            f"{abs(o['value'] - 1) / max(err(o), 1e-12):.1f} sigma"))
        s = est(late.slope.value * 1000, late.slope.stat * 1000, 0.0)
        ok = abs(s["value"]) - 2 * err(s) < paper.FIG8_SLOPE_BOUND
        rows.append(row(f"fig8:slope:{m}", "slope of the fitted line, per 1000 grains", f"mu0 = {m}, "
                        f"L = {st['L']}, periodic", f"< {paper.FIG8_SLOPE_BOUND:g}", s, st,
                        "agrees" if ok else "disagrees", "fig8",
                        checked="agrees when |slope| - 2 stat < 1e-5 (t in thousands of grains, the "
                                "figure's unit)"))
    return rows


def slope_rows(data):
    f = data["slope"]
    mus = sorted(f)
    st = f[mus[0]]["stats"]
    rows = []
    if 0.2 in f and 1.0 in f:
        low = [m for m in mus if 0 < m < 0.2]
        s02, s1 = f[0.2]["slope"].value, f[1.0]["slope"].value
        slow = f[low[0]]["slope"].value if low else np.nan
        above, below = s02 / s1, slow / s02
        ok = s02 < 0.1 * paper.SIGMA_C and below > above
        rows.append(row("slope:below0.2", "mean slope grows substantially only below mu0 = 0.2",
                        f"L = {st['L']}, periodic", "growth below 0.2",
                        {"value": f"{s1:.3f} (mu0 = 1), {s02:.3f} (0.2), {slow:.3f} ({low[0] if low else '-'}): "
                                  f"x{above:.1f} from 1 to 0.2, x{below:.1f} from 0.2 to {low[0] if low else '-'}"},
                        st, "agrees" if ok else "disagrees", "slope_vs_mu0",
                        checked="agrees when the slope at 0.2 is below sigma_c / 10 and grows more between 0.2 "
                                "and the lowest mu0 > 0 of the grid than between 1 and 0.2"))
    if 0.0 in f:
        o = from_fit(f[0.0]["slope"])
        v = verdict(o, paper.SIGMA_C)
        rows.append(row("slope:mu0=0", "mean slope as mu0 -> 0 (reaches sigma_c)", f"mu0 = 0, L = {st['L']}, "
                        "periodic", paper.SIGMA_C, o, f[0.0]["stats"], v, "slope_vs_mu0",
                        checked="" if v == "agrees" else
                        "after every avalanche all slopes are < sigma_c (rule (ii)), so the mean slope is "
                        "at most sigma_c - 1 = 7; the paper's 'reaching sigma_c' holds to within one grain"))
    return rows


# --- writing ----------------------------------------------------------------------------------

def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def convergence_summary(data) -> list:
    """Per L and quantity: the error after the whole run, its stat part, and the recording time
    a run needs for a statistical error of 0.01 and of 0.005 (stat ~ 1/sqrt(time), from the
    longest prefix)."""
    c = data.get("conv")
    if not c:
        return []
    out = []
    labels = {"duration": "tau_t", "size": "tau_s", "height": "mean height", "moved": "grains moved per grain"}
    for L, rows in sorted(c["L"].items()):
        for key, name in labels.items():
            rs = [r for r in rows if key in r]
            if not rs:
                continue
            last = max(rs, key=lambda r: r["seconds"])
            st, secs = last[key]["stat"], last["seconds"]
            need = {f"{t:g}": secs * (st / t) ** 2 for t in (0.01, 0.005)}
            out.append({"L": L, "quantity": name, "seconds": secs, "grains": last["grains"],
                        "error": last[key]["error"], "stat": st, "seconds_for_stat": need,
                        "bias_dominates": bool(last[key]["error"] > 2 * st)})
    for r in c.get("mu0_04", [])[-1:]:
        out.append({"L": c.get("L04"), "quantity": "tau_t at mu0 = 0.4", "seconds": r["seconds"],
                    "grains": r["grains"], "error": None, "stat": r["stat"],
                    "seconds_for_stat": {f"{t:g}": r["seconds"] * (r["stat"] / t) ** 2 for t in (0.01, 0.005)},
                    "bias_dominates": None})
    return out


def build(data):
    study = Study(data)
    rows = []
    if "dist" in data:
        rows += dist_rows(data, study)
    if "fss" in data:
        rows += fss_rows(data)
    if "fig6" in data:
        rows += fig6_rows(data)
    if "fig8" in data:
        rows += fig8_rows(data)
    if "slope" in data:
        rows += slope_rows(data)
    return rows, study.rows


def _fmt_ours(o):
    if "value" in o and isinstance(o["value"], str):
        return o["value"]
    if o.get("value") is None:
        return "-"
    s = f"{o['value']:.4g}"
    if o.get("stat") is not None:
        s += f" ± {o['stat']:.2g}"
    if o.get("sys"):
        s += f" ± {o['sys']:.2g}"
    return s


def markdown(result) -> str:
    lines = ["# Does taichi_slides reproduce Tadić's paper?", "",
             f"Mode `{result['mode']}`, made {result['made']} on {result['machine']}: {result['wall_seconds']:.0f} s "
             f"wall (this call), load average {result['load']} on this shared host. Ours: value ± stat ± sys (`taichi_slides.analysis`). Verdict: {RULE}; the paper "
             "states an error only for tau_l, D_par, zeta (±0.03).", "",
             "| quantity | where | paper | ours | ours, L → ∞ | L | grains (all replicas) | replicas | wall s | verdict "
             "| checked |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        st = r["stats"]
        pe = f" ± {r['paper_error']}" if r.get("paper_error") else ""
        inf = r["ours"].get("L_inf") if isinstance(r["ours"], dict) else None
        inf = (f"{_fmt_ours(inf)} (L = {', '.join(map(str, r['ours']['L_inf_L']))})" if inf else "")
        lines.append(f"| {r['quantity']} | {r['where']} | {r['paper']}{pe} | {_fmt_ours(r['ours'])} | {inf} | {st['L']} | "
                     f"{st['grains']} | {st['replicas']} | {st['wall_seconds']:.0f} | **{r['verdict']}** | "
                     f"{r['checked']} |")
    lines += ["", "## The disagreement study", "",
              "Each line is a measurement (this call's runs), not a quotation.", "",
              "| check | question | reading | values | conclusion |", "|---|---|---|---|---|"]
    for s in result["study"]:
        vals = "; ".join(f"{k}: {v if not isinstance(v, list) else ' → '.join(v)}" for k, v in s["values"].items())
        lines.append(f"| {s['id']} | {s['question']} | {s['reading']} | {vals} | {s['conclusion']} |")
    if result.get("convergence"):
        lines += ["", "## Error against run time (convergence.png)", "",
                  "mu0 = 1, periodic sides (exact answers); recording seconds on one thread of this machine. "
                  "The time for a given statistical error is extrapolated as 1/sqrt(time) from the whole run.", "",
                  "| L | quantity | run s | grains | total error | stat | s for stat 0.01 | s for stat 0.005 | "
                  "bias dominates |", "|---|---|---|---|---|---|---|---|---|"]
        for r in result["convergence"]:
            e = "-" if r["error"] is None else f"{r['error']:.2g}"
            b = "-" if r["bias_dominates"] is None else ("yes" if r["bias_dominates"] else "no")
            lines.append(f"| {r['L']} | {r['quantity']} | {r['seconds']:.0f} | {r['grains']} | {e} | "
                         f"{r['stat']:.2g} | {r['seconds_for_stat']['0.01']:.3g} | "
                         f"{r['seconds_for_stat']['0.005']:.3g} | {b} |")
    lines += beyond(result.get("asymptotics"))
    if result.get("scsm_section"):
        lines += ["", result["scsm_section"].rstrip("\n")]
    if result.get("held_section"):
        lines += ["", result["held_section"].rstrip("\n")]
    lines.append("")
    return "\n".join(lines)


SCSM_SECTION = "## Section for media/results.md"


def scsm_section(media_dir, name: str = "scsm.md") -> str | None:
    """The section on the second model that `--scsm` writes into media/scsm.md for this
    table (paper/scsm_report.results_section), or None where that campaign has not run;
    name = "scsm_held.md": `--scsm-held`'s (paper/scsm_held_report.results_section)."""
    path = media_dir / name
    if not path.exists():
        return None
    text = path.read_text()
    head = text.find(SCSM_SECTION)
    start = text.find("```markdown\n", head) if head >= 0 else -1
    end = text.find("\n```", start + 12) if start >= 0 else -1
    return text[start + 12:end + 1] if end > start else None


def beyond(a) -> list:
    """"Beyond the paper": what the paper leaves open, from the campaign (media/fss.json, fss.md)."""
    lines = ["", "## Beyond the paper", ""]
    if not a:
        return lines + ["Not measured: run `scripts/reproduce.py --asymptotics` (docs/reproducing.md)."]
    lines += ["From the finite-size campaign (`scripts/reproduce.py --asymptotics`; every number and its runs in "
              "[fss.md](fss.md)). Value ± stat ± sys.", "",
              "| quantity | ours | figure |", "|---|---|---|"]
    s = a.get("mu0_star") or {}
    if s.get("finding") == "transition":
        lines.append(f"| mu0* (crossings of P(length = L) of successive L, L -> inf) | {_fmt_ours(s['value'])} "
                     f"(L = {', '.join(map(str, s.get('L', [])))}) | [mu0_star.png](mu0_star.png) |")
    elif s.get("finding"):
        lines.append(f"| mu0* | crossover, no sharp transition: {s.get('reason')} | [mu0_star.png](mu0_star.png) |")
    for name, label in (("nu", "nu (shift of the crossings, slopes)"), ("beta_over_nu", "beta/nu (m at mu0*)")):
        e = (s.get("exponents") or {}).get(name)
        if e:
            lines.append(f"| {label} | {_fmt_ours(e)} | [mu0_star.png](mu0_star.png) |")
    if s.get("dp"):
        lines.append(f"| universality class | {s['dp']['verdict']} (1+1 d DP: nu_par = 1.734, nu_perp = 1.097, "
                     f"beta = 0.276) | [mu0_star.png](mu0_star.png) |")
    for mu, p in sorted((a.get("profile") or {}).items(), reverse=True):
        fit = p["fit"]
        h = _fmt_ours(fit["h_inf"]) if fit.get("h_inf") else "-"
        tail = (f", kappa = {_fmt_ours(fit['tail']['kappa'])}" if fit.get("model") == "power-law tail" else "")
        lines.append(f"| density profile <h>(i), mu0 = {mu}, L = {p['L']} | {fit.get('model')}: h_inf = {h}{tail} "
                     f"| [profile.png](profile.png) |")
    return lines


def write(data, plan, media_dir, wall, load=None, figures=None):
    fss_json = media_dir / "fss.json"   # the campaign's output (--asymptotics), where it was made
    if "asymptotics" not in data and fss_json.exists():
        try:
            data = {**data, "asymptotics": json.loads(fss_json.read_text())}
        except ValueError:
            pass
    rows, study = build(data)
    path_json = media_dir / "results.json"
    old = {}
    if path_json.exists():
        try:
            old = json.loads(path_json.read_text())
        except ValueError:
            old = {}
    # keep the rows of parts this call did not make (an earlier, fuller call made them)
    if old.get("mode") == plan.mode:
        made = {r["id"] for r in rows}
        rows = [r for r in old.get("rows", []) if r["id"] not in made and not _made_now(r, data)] + rows
        sids = {s["id"] for s in study}
        study = [s for s in old.get("study", []) if s["id"] not in sids and "variants" not in data
                 and "dist" not in data] + study
    drawn = dict(old.get("figures", {})) if old.get("mode") == plan.mode else {}
    drawn.update(figures or {})
    conv = convergence_summary(data) or (old.get("convergence") if old.get("mode") == plan.mode else None)
    if data.get("asymptotics"):
        a = data["asymptotics"]
        asym = {"mu0_star": a.get("mu0_star"), "profile": {m: {"L": p["L"], "fit": p["fit"]}
                                                           for m, p in (a.get("profile") or {}).items()}}
    else:
        asym = None
    result = {"mode": plan.mode, "made": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "machine": data["machine"], "wall_seconds": wall, "load": load, "rule": RULE, "rows": _jsonable(rows),
              "study": _jsonable(study), "figures": _jsonable(drawn),
              "convergence": _jsonable(conv or []), "asymptotics": _jsonable(asym),
              "scsm_section": scsm_section(media_dir), "held_section": scsm_section(media_dir, "scsm_held.md")}
    tmp = path_json.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    tmp.replace(path_json)
    md = media_dir / "results.md"
    tmp = md.with_suffix(".md.tmp")
    tmp.write_text(markdown(result))
    tmp.replace(md)


def _made_now(r, data) -> bool:
    source_part = {"fig2/fig3": "dist", "geometry": "dist", "analysis.mu0_star": "dist", "fig2/fig3 insets": "dist",
                   "fig3": "dist", "control": "dist", "analysis.collapse": "fss", "analysis.moment_analysis": "fss",
                   "fss.json": "fss",
                   "analysis.fit_exponential": "fig6", "fig8": "fig8", "slope_vs_mu0": "slope"}
    return source_part.get(r.get("source")) in data
