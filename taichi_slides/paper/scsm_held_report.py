"""MEDIA/scsm_held.md and scsm_held.json: the 2D critical-slope model with held thresholds
(`taichi_slides.paper.scsm_held`), its criticality verdicts, its exponents against p and the
gap sigma_2 - sigma_1, and beside them the 1D Oslo control, the Dhar-Ramaswamy class, the Tadic
model and `redraw = step` (read from MEDIA's oslo.json, fss.json and scsm.json where present)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

from taichi_slides.paper.scsm_numbers import CRITICAL_RULE, consistency, critical_verdict, to_json

OBSERVABLES = ("duration", "size", "mass")


def _e(x: Mapping[str, Any] | None, digits: int = 3) -> str:
    if not x or x.get("value") is None:
        return "-"
    return f"{x['value']:.{digits}f} ± {x.get('stat') or 0:.{digits}f} ± {x.get('sys') or 0:.{digits}f}"


def _key(k: tuple) -> str:
    return f"p = {k[0]:g}, sigma_2 = {k[1]}, {k[2]}"


def _json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def neighbours(media_dir: Path) -> list[tuple[str, dict, dict]]:
    """(label, D, tau) of the mass (the toppling count) in the classes to compare with."""
    rows = [("Dhar-Ramaswamy (exact; mass = size there)", {"value": 1.5, "stat": 0, "sys": 0},
             {"value": 4 / 3, "stat": 0, "sys": 0})]
    oslo = _json(media_dir / "oslo.json")
    if oslo and oslo.get("mass", {}).get("D"):
        rows.append(("1D Oslo, this project (oslo.md)", oslo["mass"]["D"], oslo["mass"]["tau"]))
    rows.append(("1D Oslo, published (D = 2.25, tau = 1.55)", {"value": 2.25, "stat": 0, "sys": 0},
                 {"value": 1.55, "stat": 0, "sys": 0}))
    fss = _json(media_dir / "fss.json")
    for mu in ("0.7", "0.4"):
        m = ((fss or {}).get("exponents", {}).get(mu) or {}).get("mass")
        if m:
            rows.append((f"Tadic model, mu0 = {mu} (fss.md)", m["D"], m["tau"]))
    step = _json(media_dir / "scsm.json")
    m = ((step or {}).get("configs", {}).get("p=0.5,sigma_2=4") or {}).get("fss", {}).get("mass")
    if m:
        rows.append(("scsm redraw = step, p = 0.5, sigma_2 = 4 (scsm.md)", m["D"], m["tau"]))
    return rows


def summary(data: Mapping[str, Any]) -> dict[str, Any]:
    """Verdicts and the p / gap comparisons (the mass's D and tau at L -> inf)."""
    cfgs = data["configs"]
    verdicts = {k: critical_verdict(c) for k, c in cfgs.items()}
    out: dict[str, Any] = {"verdicts": verdicts, "rule": CRITICAL_RULE}
    for name, keys in (("p", [k for k in cfgs if k[1] == 4 and k[2] == "open"]),
                       ("gap", [k for k in cfgs if k[0] == 0.5 and k[2] == "open"])):
        ref = (0.5, 4, "open")
        if ref not in keys or len(keys) < 2:
            continue
        out[name] = {obs: {q: consistency({k: (cfgs[k]["fss"].get(obs) or {}).get(q) for k in keys}, ref)
                           for q in ("D", "tau")} for obs in OBSERVABLES if all(cfgs[k]["fss"].get(obs) for k in keys)}
    return out


def report(data: Mapping[str, Any], media_dir: Path, wall: float, load: str) -> str:
    cfgs = data["configs"]
    s = summary(data)
    lines = ["# The 2D critical-slope model with held thresholds (`redraw = toppling`)", "",
             "scsm, `sigma_1 = 2`, thresholds held until a site topples (docs/MODEL.md, \"When the critical slope "
             "is redrawn\"). Its control, the 1D Oslo model, is [oslo.md](oslo.md); the first rule, "
             "`redraw = step`, is [scsm.md](scsm.md). Made by `python scripts/reproduce.py --scsm-held` "
             f"({data['mode']} plan; {wall:.0f} s wall, load {load}). Errors: value ± stat ± sys (L -> inf "
             "from the local-in-L exponents, docs/analysis.md).", "",
             "**Statistics:** the relative stat error of <mass^4> at each configuration's largest L is "
             f"{statistics(data) or '-'}, against a target of 2 %: the rare system-wide avalanches dominate the "
             "high moments (see the steady-state table below), so the exponents carry large errors.", "",
             "## Is it critical?", "", f"Rule: {CRITICAL_RULE}.", "",
             "| configuration | L | verdict | why |", "|---|---|---|---|"]
    for k in sorted(cfgs):
        v = s["verdicts"][k]
        lines.append(f"| {_key(k)} | {min(cfgs[k]['per_L'])} .. {v.get('L', '-')} | {v['verdict']} | {v['reason']} |")
    lines += ["", "## Exponents (L -> inf)", "",
              "| configuration | D duration | tau duration | D size | tau size | D mass | tau mass | FSS verdict (mass) |",
              "|---|---|---|---|---|---|---|---|"]
    for k in sorted(cfgs):
        f = cfgs[k]["fss"] or {}
        cells = []
        for obs in OBSERVABLES:
            cells += [_e((f.get(obs) or {}).get("D")), _e((f.get(obs) or {}).get("tau"))]
        lines.append(f"| {_key(k)} | " + " | ".join(cells) + f" | {(f.get('mass') or {}).get('verdict', '-')} |")
    for name, title in (("p", "Do the exponents depend on p (sigma_2 = 4, open; against p = 0.5)?"),
                        ("gap", "Do they depend on the gap sigma_2 - sigma_1 (p = 0.5, open; against sigma_2 = 4)?")):
        if name not in s:
            continue
        lines += ["", f"## {title}", "", "| observable | exponent | all within 2 total errors | |z| per configuration |",
                  "|---|---|---|---|"]
        for obs, qs in s[name].items():
            for q, c in qs.items():
                zs = ", ".join(f"{_key(k)}: {x['z']:.1f}" for k, x in sorted(c["each"].items()))
                lines.append(f"| {obs} | {q} | {'yes' if c['all_same'] else 'no'} | {zs} |")
    lines += ["", "## Beside the other classes (the mass: topplings counted with multiplicity)", "",
              "| model | D mass | tau mass |", "|---|---|---|"]
    base = cfgs.get((0.5, 4, "open"))
    if base and base["fss"].get("mass"):
        lines.append(f"| this model, p = 0.5, sigma_2 = 4, open | {_e(base['fss']['mass']['D'])} | "
                     f"{_e(base['fss']['mass']['tau'])} |")
    for label, D, tau in neighbours(media_dir):
        lines.append(f"| {label} | {_e(D)} | {_e(tau)} |")
    lines += ["", "## The stationary slope profile and the steady state", "",
              "| configuration | L | bulk mean slope | bulk larger slope | steady (halves, <J>) | rel. stat error of <mass^4> |",
              "|---|---|---|---|---|---|"]
    for k in sorted(cfgs):
        for L, d in sorted(cfgs[k]["per_L"].items(), key=lambda kv: int(kv[0])):
            st = d["steady"]
            lines.append(f"| {_key(k)} | {L} | {_e(d['profile']['bulk_slope'])} | {_e(d['profile']['bulk_larger'])} | "
                         f"{'yes' if st['ok'] else 'NO'} (drift {st['drift']:+.4f} ± {st['drift_se']:.4f}; "
                         f"<J> {st['J']['value']:.4f} ± {st['J']['error']:.4f}) | "
                         f"{100 * (d.get('q4_error') or {}).get('mass', float('nan')):.2f} % |")
    lines += ["", "![distributions](scsm_held_distributions.png)", "", "![tau_eff](scsm_held_tau_eff.png)", "",
              "![exponents](scsm_held_exponents.png)", "", "![profile](scsm_held_profile.png)", "",
              "![outflow](scsm_held_outflow.png)", "", "## Cost", "",
              "| configuration | L | replicas | grains | wall s | us per grain | mean mass |", "|---|---|---|---|---|---|---|"]
    for r in data["cost"]:
        lines.append(f"| p = {r['p']:g}, sigma_2 = {r['sigma_2']}, {r['boundary']} | {r['L']} | {r['replicas']} | "
                     f"{r['grains']:,} | {r['wall_seconds']:.0f} | {r['us_per_grain']:.1f} | {r['mean_mass']:.1f} |")
    return "\n".join(lines) + "\n"


RESULTS_HEADING = "## Section for media/results.md"


def statistics(data: Mapping[str, Any]) -> str:
    """The relative stat error of <mass^4> at each configuration's largest L, as text."""
    parts = []
    for k in sorted(data["configs"]):
        per_L = data["configs"][k]["per_L"]
        L = max(per_L, key=int)
        e = (per_L[L].get("q4_error") or {}).get("mass")
        if e is not None:
            parts.append(f"{100 * e:.0f} % ({_key(k)}, L = {L})")
    return ", ".join(parts)


def results_section(data: Mapping[str, Any], media_dir: Path) -> str:
    """The short section "Beyond the paper: held thresholds" of media/results.md: the 1D control
    (oslo.json, where it ran) and the 2D verdicts."""
    s = summary(data)
    cfgs = data["configs"]
    lines = ["## Beyond the paper: the critical-slope model with held thresholds (Oslo type)", "",
             "scsm with `redraw = toppling` (thresholds held until a site topples; docs/MODEL.md), issue 30. "
             "Value ± stat ± sys."]
    oslo = _json(media_dir / "oslo.json")
    if oslo:
        t = oslo.get("slope_trend") or {}
        lines += ["", f"- The control, the 1D Oslo model ([oslo.md](oslo.md), L = "
                      f"{min(r['L'] for r in oslo['checks'])} … {max(r['L'] for r in oslo['checks'])}): mean slope "
                      f"z_inf = {_e(t.get('z_inf'), 4)} (published 1.733); D of mass {_e(oslo['mass']['D'])} (2.25), "
                      f"tau of mass {_e(oslo['mass']['tau'])} (1.55)."]
    verdicts = "; ".join(f"{_key(k)}: {v['verdict']}" for k, v in sorted(s["verdicts"].items()))
    lines += ["", f"- The 2D model ([scsm_held.md](scsm_held.md)), criticality by the rule of scsm.md: {verdicts}."]
    base = cfgs.get((0.5, 4, "open"))
    if base:
        f = base["fss"] or {}
        lines += ["", "- Exponents at p = 0.5, sigma_2 = 4, open (L -> inf): " + "; ".join(
            f"{obs}: D = {_e((f.get(obs) or {}).get('D'))}, tau = {_e((f.get(obs) or {}).get('tau'))}"
            for obs in OBSERVABLES) + "."]
    worst = statistics(data)
    if worst:
        lines.append(f"- Statistics are short of the target: the relative stat error of <mass^4> at each "
                     f"configuration's largest L is {worst} (target <= 2 %): the rare system-wide avalanches "
                     f"dominate the high moments, so every exponent above carries large errors and the scaling "
                     f"verdicts stay undecided.")
    for name, what in (("p", "p"), ("gap", "the gap sigma_2 - sigma_1")):
        if name in s and "mass" in s[name]:
            same = all(c["all_same"] for c in s[name]["mass"].values())
            lines.append(f"- Along {what}: the mass's D and tau {'agree within 2 total errors' if same else 'differ'}.")
    return "\n".join(lines) + "\n"


def write(data: Mapping[str, Any], media_dir: Path, wall: float, load: str) -> None:
    text = report(data, media_dir, wall, load)
    text += f"\n{RESULTS_HEADING}\n\n```markdown\n{results_section(data, media_dir)}```\n"
    (media_dir / "scsm_held.md").write_text(text)
    out = {"configs": {_key(k): v for k, v in data["configs"].items()}, "summary": {
        **{k: v for k, v in summary(data).items() if k != "verdicts"},
        "verdicts": {_key(k): v for k, v in summary(data)["verdicts"].items()}},
        "cost": data["cost"], "mode": data["mode"]}
    (media_dir / "scsm_held.json").write_text(json.dumps(to_json(out), indent=1))
