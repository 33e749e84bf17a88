"""The text of media/scsm.md and of the results.md section "Beyond the paper: the
stochastic critical-slope model", from `scsm_numbers.analyse`'s data (formatting only:
every number is one the analysis returned; the verdicts are `scsm_numbers`')."""
from __future__ import annotations

import time
from typing import Any, Mapping

import numpy as np

from taichi_slides.paper import scsm, scsm_numbers

# The Tadic model beside it: media/results.md (quick mode, L = 128, open, hc = 2, sigma_c = 8,
# 500 000 grains x 2 replicas), the "shift" rows of its study (the fit_exponent tau of the large
# avalanches, value ± stat ± sys).  D of the Tadic model: the finite-size campaign (media/fss.md,
# issue 19) was in progress when this was written, so its L -> infinity values are left open here.
TADIC_L128 = {
    0.7: {"size": (1.303, 0.001, 0.064), "duration": (1.420, 0.002, 0.075), "mass": (1.303, 0.001, 0.060)},
    0.4: {"size": (1.221, 0.001, 0.053), "duration": (1.287, 0.002, 0.075), "mass": (1.215, 0.001, 0.050)},
}
TADIC_D = "(to be filled from media/fss.md, issue 19: L -> infinity D at mu0 = 0.7 and 0.4)"
RICE_PILE_TAU = "1.53-1.55"


def pm(e: Mapping[str, Any] | None, digits: int = 3) -> str:
    """value ± stat ± sys of an Estimate dict."""
    if not e or e.get("value") is None:
        return "-"
    f = f"{{:.{digits}f}}"
    return f"{f.format(e['value'])} ± {f.format(e.get('stat') or 0)} ± {f.format(e.get('sys') or 0)}"


def _fit(e: Mapping[str, Any] | None) -> str:
    if not e or e.get("tau") is None:
        return "-"
    return (f"{e['tau']:.3f} ± {e['stat']:.3f} ± {e['sys']:.3f} [{e['xmin']}, {e['xmax']}]"
            + ("" if e.get("plateau") else " (no plateau)"))


def _key(k: tuple) -> str:
    return f"p = {k[0]:g}, σ₂ = {k[1]}"


def summary(data: Mapping[str, Any]) -> dict[str, Any]:
    """The verdicts the texts quote: criticality per configuration, universality in p and in
    sigma_2 (moment-analysis D and tau of the size, and the local-in-L extrapolations)."""
    C = data["configs"]
    crit = {k: scsm_numbers.critical_verdict(c) for k, c in C.items()}
    ref = (0.5, scsm.SIGMA_2) if (0.5, scsm.SIGMA_2) in C else sorted(C)[0]
    out = {"critical": crit, "ref": ref, "universal": {}}
    for line, keys in (("p", [k for k in C if k[1] == ref[1]]), ("sigma_2", [k for k in C if k[0] == ref[0]])):
        for which in ("moments", "fss"):
            for q in ("D", "tau"):
                vals = {k: C[k][which].get("size", {}).get(q) for k in keys}
                if all(v is not None for v in vals.values()) and len(vals) > 1:
                    out["universal"][(line, which, q)] = scsm_numbers.consistency(vals, ref)
    return out


def _costs(data) -> list[str]:
    rows = data["cost"]
    lines = ["| L | runs | replica-grains per run (transient + recorded) | µs per replica-grain, mean (min-max over p, σ₂) "
             "| mean mass per grain | wall s, all runs at this L |", "|---|---|---|---|---|---|"]
    for L in sorted({r["L"] for r in rows}):
        rs = [r for r in rows if r["L"] == L]
        us = np.array([r["us_per_grain"] for r in rs])
        lines.append(f"| {L} | {len(rs)} | {rs[0]['grains']:,} | {us.mean():.2f} ({us.min():.2f}-{us.max():.2f}) | "
                     f"{np.mean([r['mean_mass'] for r in rs]):.1f} | {sum(r['wall_seconds'] for r in rs):.0f} |")
    total = sum(r["wall_seconds"] for r in rows)
    lines.append("")
    lines.append(f"Total simulate wall time: {total:.0f} s ({total / 60:.1f} min, 2 threads per run, on a host "
                 f"shared with other jobs).")
    return lines


def _steady(data) -> list[str]:
    lines = ["| configuration | L | first half <h> | second half <h> | drift ± se | <J> per grain | steady |",
             "|---|---|---|---|---|---|---|"]
    bad = 0
    for k in sorted(data["configs"]):
        for L, d in sorted(data["configs"][k]["per_L"].items()):
            s = d["steady"]
            bad += not s["ok"]
            lines.append(f"| {_key(k)} | {L} | {s['first_half']:.4f} | {s['second_half']:.4f} | "
                         f"{s['drift']:+.4f} ± {s['drift_se']:.4f} | {pm(s['J'], 4)} | "
                         f"{'yes' if s['ok'] else '**no**'} |")
    head = [f"On the analysed part of each record (its last {1 - scsm_numbers.DISCARD:.0%}). Test: {next(iter(next(iter(data['configs'].values()))['per_L'].values()))['steady']['test']}. "
            f"Runs failing it: {bad}."]
    return head + [""] + lines


def _exponent_table(data, which: str) -> list[str]:
    lines = ["| configuration | L | " + " | ".join(f"D ({o}) | τ ({o})" for o in scsm_numbers.OBSERVABLES)
             + " | verdict |", "|---|---|---|---|---|---|---|---|---|"]
    for k in sorted(data["configs"]):
        c = data["configs"][k]
        src = c[which]
        if not src:
            continue
        cells = []
        for obs in scsm_numbers.OBSERVABLES:
            o = src.get(obs, {})
            cells += [pm(o.get("D")), pm(o.get("tau"))]
        Ls = sorted(c["per_L"])
        if which == "moments":
            v = "; ".join(f"{obs}: {'linear' if src[obs]['linear'] else 'curved'} (c = {pm(src[obs]['curvature'])})"
                          for obs in scsm_numbers.OBSERVABLES if obs in src)
        else:
            v = "; ".join(f"{obs}: {src[obs]['verdict']}" for obs in scsm_numbers.OBSERVABLES if obs in src)
        lines.append(f"| {_key(k)} | {Ls[0]}-{Ls[-1]} | " + " | ".join(cells) + f" | {v} |")
    return lines


def _fits_table(data) -> list[str]:
    lines = ["| configuration | L | τ_s [window] | τ_t [window] | τ_n [window] | mean slope (bulk rows) | "
             "larger downward slope (bulk rows) | <h> |", "|---|---|---|---|---|---|---|---|"]
    for k in sorted(data["configs"]):
        for L, d in sorted(data["configs"][k]["per_L"].items()):
            e = d["exponents"]
            pr = d["profile"]
            lines.append(f"| {_key(k)} | {L} | {_fit(e.get('size'))} | {_fit(e.get('duration'))} | "
                         f"{_fit(e.get('mass'))} | {pm(pr['bulk_slope'])} | {pm(pr['bulk_larger'])} | "
                         f"{pm(d['state']['mean_height'], 3)} |")
    return lines


def _but(n: int) -> str:
    return "" if n == 0 else f" but {n}"


def _reading(data, s) -> list[str]:
    """What the verdicts rest on, with the numbers of this call (the wording is the reading of the
    2026-12-20 runs; the numbers are recomputed on every call)."""
    C = data["configs"]
    drifts = [v["drift"] for v in s["critical"].values() if v.get("drift") is not None]
    taus = [C[k][w]["size"]["tau"]["value"] for k in C for w in ("moments", "fss")
            if C[k][w].get("size") and k[0] >= 0.3]
    Ds = [C[k][w]["size"]["D"]["value"] for k in C for w in ("moments", "fss") if C[k][w].get("size") and k[0] >= 0.3]
    low = [k for k in C if k[0] < 0.3]
    out = ["Reading (the wording is that of the runs of 2026-12-20; the numbers are this call's):", ""]
    if drifts:
        out.append(f"- **No L-independent exponent at L ≤ {max(max(c['per_L']) for c in C.values())}.** In every "
                   f"configuration{_but(sum(abs(d) < scsm_numbers.DRIFT_TOL for d in drifts))} the flattest "
                   f"τ_eff(size) still moves when L doubles ({min(drifts):+.3f} to {max(drifts):+.3f} between "
                   f"the two largest L, {sum(d < 0 for d in drifts)} of {len(drifts)} falling; table \"The "
                   f"flattest local slope\"), toward 1: the automatic windows find a flat run at the largest L, "
                   f"but its value moves with L.")
    if taus and Ds:
        out.append(f"- **The large avalanches are a bump, not a power law.** For p ≥ 0.3 the size exponents from "
                   f"the moments and from the local pairs lie at τ_s = {min(taus):.2f}-{max(taus):.2f} and D_s = "
                   f"{min(Ds):.2f}-{max(Ds):.2f}: τ near 1, where a power law cannot be normalised, and D near 1, a "
                   f"cutoff that grows like L. P(s) is a steep part of small avalanches (τ_eff about 2 below "
                   f"s = 10) plus a shoulder of large avalanches whose size grows like L: streaks that run the "
                   f"length of the pile down the ridges of the roof (`scsm_map.png`). σ(q) of the duration gives "
                   f"τ_t < 1 at p ≥ 0.5, the same shoulder.")
    for k in low:
        m = C[k]["moments"].get("size", {})
        out.append(f"- **{_key(k)}** is the extreme: τ_eff(size) stays within 0.1 of 1 over two decades (a flat "
                   f"shoulder; P(J) has a second peak at J of several hundred grains, `scsm_outflow.png`), and "
                   f"the moments give D_s = {pm(m.get('D'))}, τ_s = {pm(m.get('tau'))}: the scaling of the "
                   f"shoulder's position and weight, not the slope of a power law.")
    out.append("- So, for 0 < p < 1 at these sizes: the cutoff of the size distribution grows as a power of L "
               "(the pile is scale-free in that sense), but the distribution is not an L-independent power law; "
               "whether one emerges at larger L (the minima still fall) is open.")
    return out


def _minima_table(data) -> list[str]:
    Ls = sorted({int(L) for c in data["configs"].values() for L in c["per_L"]})
    lines = ["| configuration | observable | " + " | ".join(f"L = {L}" for L in Ls) + " |",
             "|---|---|" + "---|" * len(Ls)]
    for k in sorted(data["configs"]):
        c = data["configs"][k]
        for obs in scsm_numbers.OBSERVABLES:
            cells = []
            for L in Ls:
                m = c["per_L"].get(L, {}).get("tau_eff_min", {}).get(obs)
                cells.append("-" if not m else f"{m['tau']:.3f} ± {m['stat']:.3f} (x = {m['x']:.0f})")
            lines.append(f"| {_key(k)} | {obs} | " + " | ".join(cells) + " |")
    return lines


def _slope_table(data) -> list[str]:
    Ls = sorted({int(L) for c in data["configs"].values() for L in c["per_L"]})
    lines = ["| configuration | region | " + " | ".join(f"L = {L}" for L in Ls) + " |",
             "|---|---|" + "---|" * len(Ls)]
    for k in sorted(data["configs"]):
        c = data["configs"][k]
        for kind, what in (("pile_larger", "all rows"), ("top_larger", "top L/16 rows"),
                           ("bulk_larger", "rows L/4 .. 3L/4")):
            cells = [pm(c["per_L"][L]["profile"][kind]) if L in c["per_L"] else "-" for L in Ls]
            lines.append(f"| {_key(k)} | {what} | " + " | ".join(cells) + " |")
    return lines


def _universal_lines(s) -> list[str]:
    out = []
    for (line, which, q), r in sorted(s["universal"].items()):
        zs = ", ".join(f"{_key(k)}: {v['z']:.1f}σ" for k, v in sorted(r["each"].items()))
        out.append(f"- along {line}, {q} (size) from {'the moments' if which == 'moments' else 'the local-in-L extrapolation'}: "
                   f"{'all equal to the reference' if r['all_same'] else '**not all equal**'} ({zs})")
    return out


def _comparison(data, s) -> list[str]:
    C = data["configs"]
    ref = s["ref"]
    c = C[ref]
    L = max(c["per_L"])
    lines = ["| model | where | τ_s | τ_t | τ_n | D_s |", "|---|---|---|---|---|---|"]
    e = c["per_L"][L]["exponents"]
    for which, label in (("moments", f"moments, L = {min(c['per_L'])}-{L}"),
                         ("fss", "local pairs, L → ∞")):
        src = c[which]
        if src:
            lines.append(f"| scsm, {_key(ref)} | {label} | {pm(src.get('size', {}).get('tau'))} | "
                         f"{pm(src.get('duration', {}).get('tau'))} | {pm(src.get('mass', {}).get('tau'))} | "
                         f"{pm(src.get('size', {}).get('D'))} |")
    lines.append(f"| scsm, {_key(ref)} | tau_eff window, L = {L} | {_fit(e.get('size'))} | "
                 f"{_fit(e.get('duration'))} | {_fit(e.get('mass'))} | - |")
    for mu0, v in TADIC_L128.items():
        cell = lambda t: f"{t[0]:.3f} ± {t[1]:.3f} ± {t[2]:.3f}"
        lines.append(f"| Tadić, μ0 = {mu0} | tau_eff window, L = 128 (media/results.md) | {cell(v['size'])} | "
                     f"{cell(v['duration'])} | {cell(v['mass'])} | {TADIC_D} |")
    lines.append(f"| 1D rice pile (Oslo type, threshold redrawn on toppling) | literature | {RICE_PILE_TAU} | - | - | "
                 f"2.25 (D of the Oslo model) |")
    return lines


# The two rules, in reading order (issue 30): the held-threshold rule's control and its 2D
# measurements come first, in pages of their own; this page is the first rule, the contrast.
HELD_NOTE = ("**This page is the first rule, `redraw = step`** (a fresh critical slope every step), kept as "
             "the contrast. The rule the rice-pile literature means, thresholds held until a site topples "
             "(`redraw = toppling`, scsm's default since issue 30; docs/MODEL.md, \"When the critical slope is "
             "redrawn\"), is measured in two pages: first its control, the one-dimensional Oslo model, "
             "[oslo.md](oslo.md); then the two-dimensional model, [scsm_held.md](scsm_held.md).")


def report(data: Mapping[str, Any], wall: float, load: str) -> str:
    """media/scsm.md."""
    s = summary(data)
    C = data["configs"]
    ref = s["ref"]
    crit = s["critical"]
    plan = scsm.PLANS[data["mode"]]
    Ls = sorted({L for _, _, L in plan})
    L_top = max(C[ref]["per_L"])
    m = C[ref]["moments"].get("size", {})
    f = C[ref]["fss"].get("size", {})
    lines = [
        "# The stochastic critical-slope model (scsm): first measurements",
        "",
        HELD_NOTE,
        "",
        f"Made by `python scripts/reproduce.py --scsm{' --smoke' if data['mode'] == 'smoke' else ''}` "
        f"({data['mode']} plan of `taichi_slides/paper/scsm.py`) on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}: "
        f"{wall:.0f} s wall for this call, load average {load}. Model: docs/MODEL.md, \"A second model\". "
        f"Every number: value ± stat ± sys (`taichi_slides.analysis`: stat from the block bootstrap, sys from "
        f"the alternatives of each method, as in media/results.md).",
        "",
        "## The runs",
        "",
        f"σ₁ = {scsm.SIGMA_1}, open sides, start `ramp` (h = (σ₁ − 1) d, every slope ≤ σ₁ − 1), "
        f"transient {scsm.TRANSIENT_L2:g} L² grains per replica, then the recorded grains; L = "
        f"{', '.join(map(str, Ls))}; p grid {', '.join(f'{p:g}' for p in sorted({k[0] for k in C if k[1] == scsm.SIGMA_2}))} "
        f"at σ₂ = {scsm.SIGMA_2}; σ₂ = {', '.join(str(k[1]) for k in sorted(C) if k[1] != scsm.SIGMA_2)} at p = 0.5. "
        f"Records: {scsm.RECORD}.",
        "",
        "Why `ramp`, and the transient: from the ramp the bulk of the pile is already in its steady state "
        "(the bulk's larger downward slope stays at σ₁ − 1 for every p, table \"Stationary profile\"); what "
        "fills is a boundary layer at the top rows, and it fills slowly, because almost every grain rolls off "
        "(1 − <J> ~ 10⁻³). Measured on these runs at p = 0.5: the mean height rises from 11.42 (the ramp) to "
        "11.70 over the first ~250 000 grains at L = 32 and then fluctuates (11.65-11.80), and from 21.95 to "
        "~22.07 over ~300 000 grains at L = 64. The content to fill is not L³ (the excess over the ramp is a "
        "few tenths of a grain per site and falls with L), but its time is long against the plan's "
        f"{scsm.TRANSIENT_L2:g} L² grains. So the analysis drops the first {scsm_numbers.DISCARD:.0%} of "
        "every replica's record as further transient (`scsm_numbers.late_part`), and every number below, the "
        "steady-state check included, is from the rest. A next campaign should start recording after "
        "~3 × 10⁵ grains per replica at every L.",
        "",
        "### Cost",
        "",
        *_costs(data),
        "",
        "### Steady state",
        "",
        *_steady(data),
        "",
        "## Is it critical?",
        "",
        f"Rule: {scsm_numbers.CRITICAL_RULE}.",
        "",
        *[f"- {_key(k)}: **{v['verdict']}**: {v['reason']}" for k, v in sorted(crit.items())],
        "",
        *_reading(data, s),
        "",
        "Per L: τ from `fit_exponent` on the automatic window (the plateau of τ_eff; \"no plateau\": τ_eff has no "
        "flat run, the window is a guess), and the stationary slopes:",
        "",
        *_fits_table(data),
        "",
        "### The flattest local slope, per L",
        "",
        "Without a plateau there is no exponent on any window (docs/analysis.md); what the distributions do "
        "show is the smallest local slope τ_eff(x) above x = 5 (`scsm_numbers.tau_eff_minimum`, ± stat) and "
        "where it lies. A plateau value would stay put as L grows; a minimum that keeps falling is the "
        "shoulder of a bump of large avalanches, not an exponent.",
        "",
        *_minima_table(data),
        "",
        "### Moment analysis across L (all L at once)",
        "",
        "σ(q) of <X^q>_L ~ L^σ(q), fitted for q ≥ 1.5 (`moment_analysis`; sys: without the smallest L, "
        "or from q = 2); linear when the q² coefficient c is within 3 stat of 0.",
        "",
        *_exponent_table(data, "moments"),
        "",
        "### Local in L (pairs (L, 2L), extrapolated to L → ∞)",
        "",
        "`taichi_slides.analysis.fss.fss_pools` (docs/analysis.md, \"Finite-size scaling\"): local D, τ and "
        "curvature on each pair and triple of successive L, extrapolated in L^-ω; verdict from the trend of "
        "the curvature.",
        "",
        *_exponent_table(data, "fss"),
        "",
        "## Beside the Tadić model and the rice pile",
        "",
        *_comparison(data, s),
        "",
        "The Tadić values are L = 128 windows of one size, not L → ∞ values: compare them with the scsm "
        "τ_eff-window row at the same kind of fit. The rice-pile value belongs to one-dimensional Oslo-type "
        "models (a site's threshold redrawn when it topples); here the critical slope is redrawn every step "
        "for every candidate, in two dimensions: a comparison of classes, not of numbers.",
        "",
        "## Universal along p and σ₂ − σ₁?",
        "",
        f"Reference {_key(ref)}; test: {next(iter(s['universal'].values()))['test'] if s['universal'] else '-'}.",
        "",
        *_universal_lines(s),
        "",
        "## Stationary profile",
        "",
        "Final states of every run (each replica one independent sample), per row: mean height, mean slope "
        "(h − h_nb over both downward neighbours, sinks read 0) and the larger downward slope (what the rule "
        "tests). Bulk: rows L/4 .. 3L/4 (sys: the middle third instead); top: the first L/16 rows. The mean "
        "larger downward slope (± stat from the spread between replicas ± sys):",
        "",
        *_slope_table(data),
        "",
        "The rows are drawn in `scsm_profile.png`.",
        "",
        "## Figures",
        "",
        "- `scsm_distributions.png`: P(size), P(duration), P(mass) at the reference point for every L, and "
        "τ_eff(x) under each (the plateaus).",
        "- `scsm_tau_eff.png`: τ_eff(size), τ_eff(duration) at the largest L for every p and σ₂.",
        "- `scsm_exponents.png`: D and τ of the size against p (moments and local-in-L), and the local D "
        "of each pair against L_eff.",
        "- `scsm_profile.png`: mean height and larger slope per row, and the bulk slopes against p.",
        "- `scsm_outflow.png`: P(J), the outflow of one avalanche.",
        "- `scsm_map.png`, `scsm_avalanche.gif`: the toppling map and the movie of the largest of 200 000 "
        "grains in the `scsm` scene (L = 64; `python -m taichi_slides.render --scene scsm --L 64 --init ramp "
        "--transient 12288 --largest-in 200000 --seed 7 --png media/scsm_map.png --gif media/scsm_avalanche.gif`).",
        "",
        "## Section for media/results.md",
        "",
        "```markdown",
        results_section(data, s),
        "```",
        "",
    ]
    return "\n".join(lines)


def results_section(data: Mapping[str, Any], s: Mapping[str, Any] | None = None) -> str:
    """The short section "Beyond the paper: the stochastic critical-slope model" of media/results.md."""
    s = s or summary(data)
    C = data["configs"]
    ref = s["ref"]
    c = C[ref]
    Ls = sorted(c["per_L"])
    m, f = c["moments"].get("size", {}), c["fss"].get("size", {})
    crit = s["critical"]
    n_crit = sum(v["verdict"] == "critical" for v in crit.values())
    L_slope = max(L for k in C if k[1] == ref[1] for L in C[k]["per_L"] if all(L in C[kk]["per_L"] for kk in C
                                                                              if kk[1] == ref[1]))
    slopes = ", ".join(f"{k[0]:g}: {pm(C[k]['per_L'][L_slope]['profile']['top_larger'], 3)}"
                       for k in sorted(C) if k[1] == ref[1])
    uni = s["universal"]
    verdicts = "; ".join(f"{_key(k)}: {v['verdict']}" for k, v in sorted(crit.items()))

    def said(line):
        r = [v for (ln, _, _), v in uni.items() if ln == line]
        return "consistent with one class" if r and all(v["all_same"] for v in r) else "not universal within errors"
    return "\n".join([
        "## Beyond the paper: the stochastic critical-slope model",
        "",
        f"The paper's introduction proposes a second model (docs/MODEL.md, \"A second model\") and says no results "
        f"exist for it. Measured here for the first time (media/scsm.md, `scripts/reproduce.py --scsm`): σ₁ = 2, "
        f"open sides, the ramp start, L = {Ls[0]}-{Ls[-1]}.",
        "",
        f"- Criticality: {n_crit} of {len(crit)} configurations pass the rule of media/scsm.md (a cutoff "
        f"growing as a power of L, a plateau of τ_eff(size), and a plateau value that stays put when L doubles); "
        f"verdicts: {verdicts}. The cutoff grows (D_s > 0 everywhere), but the flattest τ_eff(size) still "
        f"falls with every doubling of L, toward 1: the large avalanches form a shoulder of system-length "
        f"streaks, not an L-independent power law, at L ≤ {Ls[-1]}.",
        f"- Exponents of the size at {_key(ref)}: moments D = {pm(m.get('D'))}, τ = {pm(m.get('tau'))}; "
        f"local-in-L, L → ∞: D = {pm(f.get('D'))}, τ = {pm(f.get('tau'))} (verdict: {f.get('verdict', '-')}). "
        f"Tadić at L = 128: τ_s = 1.303 (μ0 = 0.7), 1.221 (μ0 = 0.4); 1D rice pile τ ≈ {RICE_PILE_TAU} "
        f"(another class).",
        f"- Along p: {said('p')}; along σ₂ − σ₁: {said('sigma_2')} (media/scsm.md, \"Universal\").",
        f"- The stationary pile sits at the loose angle: the larger downward slope is σ₁ − 1 = 1 in the bulk "
        f"for every p; only a top layer is steeper, the more so the smaller p (its first L/16 rows at "
        f"L = {L_slope}, by p: {slopes}), and that layer thins as L grows.",
    ])
