"""MEDIA/oslo.md, oslo.json and the figures of the 1D Oslo control (`taichi_slides.paper.oslo`):
what `oslo_numbers.analyse` measured, put beside the published values."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

FIGURES = ("oslo_local.png", "oslo_slope.png", "oslo_distributions.png")


def _e(x: Mapping[str, Any] | None, digits: int = 3) -> str:
    if not x or x.get("value") is None:
        return "-"
    stat, sys = x.get("stat") or 0.0, x.get("sys") or 0.0
    return f"{x['value']:.{digits}f} ± {stat:.{digits}f} ± {sys:.{digits}f}"


def draw(name: str, data: Mapping[str, Any], path: Path) -> None:
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.4), constrained_layout=True)
    if name == "oslo_local.png":
        fss = data["config"]["fss"].get("mass") or {}
        pairs = [x for x in fss.get("local", []) if len(x["L"]) == 2]
        Lg = [np.sqrt(x["L"][0] * x["L"][1]) for x in pairs]
        for key, marker, published in (("D", "o", data["published"]["D_mass"]),
                                       ("tau", "s", data["published"]["tau_mass"])):
            v = [x[key]["value"] for x in pairs]
            e = [x[key]["error"] for x in pairs]
            ax.errorbar(Lg, v, yerr=e, marker=marker, capsize=3, label=f"local {key} of mass (pairs L, 2L)")
            ax.axhline(published, ls=":", color="gray")
            inf = fss.get(key)
            if inf and inf.get("value") is not None:
                ax.errorbar([max(Lg) * 1.6], [inf["value"]], yerr=[inf["error"]], marker="*", ms=12, color="k",
                            capsize=3)
        ax.set_xscale("log")
        ax.set_xlabel("L (geometric mean of the pair); star: L -> inf; dotted: published")
        ax.set_ylabel("exponent")
        ax.set_title("1D Oslo control: local exponents of the avalanche mass")
        ax.legend(loc="center right", fontsize=8)
    elif name == "oslo_slope.png":
        rows = data["slope"]
        L = np.array([r["L"] for r in rows], float)
        z = np.array([r["slope"]["value"] for r in rows])
        e = np.array([r["slope"]["stat"] for r in rows])
        ax.errorbar(L, z, yerr=e, marker="o", capsize=3, label="<h(0)> / L, measured")
        t = data.get("slope_trend")
        if t:
            x = np.geomspace(L.min(), L.max() * 4, 100)
            ax.plot(x, t["z_inf"]["value"] - t["a"] * x ** -t["omega"]["value"], "--",
                    label=f"fit: z_inf = {t['z_inf']['value']:.4f}, omega = {t['omega']['value']:.2f}")
        ax.axhline(data["published"]["slope"], ls=":", color="gray", label="published 1.733")
        ax.set_xscale("log")
        ax.set_xlabel("L")
        ax.set_ylabel("mean slope")
        ax.set_title("1D Oslo control: the mean slope and its finite-size trend")
        ax.legend(loc="lower right", fontsize=8)
    elif name == "oslo_distributions.png":
        per_L = data["config"]["per_L"]
        D = (data["mass"]["D"] or {}).get("value") or data["published"]["D_mass"]
        tau = (data["mass"]["tau"] or {}).get("value") or data["published"]["tau_mass"]
        for L in sorted(per_L, key=int):
            dens = per_L[L]["density"]["mass"]
            x, P = np.asarray(dens["x"], float), np.asarray(dens["P"], float)
            ok = P > 0
            ax.loglog(x[ok] / float(L) ** D, P[ok] * x[ok] ** tau, label=f"L = {L}")
        ax.set_xlabel(f"mass / L^D  (D = {D:.3f})")
        ax.set_ylabel(f"P(mass) mass^tau  (tau = {tau:.3f})")
        ax.set_title("1D Oslo control: the mass distributions, collapsed")
        ax.legend(loc="lower left", fontsize=8)
    else:
        raise ValueError(f"no figure {name}")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(data: Mapping[str, Any], wall: float, load: str) -> str:
    c = data["compare"]
    lines = ["# The control of redraw = toppling: the one-dimensional Oslo model", "",
             "scsm with `redraw = toppling` on a chain (`W = 1`, periodic sides, `sigma_1 = 2`, `sigma_2 = 3`, "
             "`p = 1/2`, scene `oslo-1d`): the Oslo model with thresholds z_c in {1, 2} (docs/MODEL.md, "
             "\"When the critical slope is redrawn\"). Made by `python scripts/reproduce.py --oslo` "
             f"({data['mode']} plan; {wall:.0f} s wall, load {load}). Errors: value ± stat ± sys.", "",
             "## Against the published values", "",
             "| quantity | measured (L -> inf) | published | distance (total errors) | agrees within 2 |",
             "|---|---|---|---|---|"]
    trend = data.get("slope_trend")
    for name, label, meas in (("slope", "mean slope", trend["z_inf"] if trend else None),
                              ("D_mass", "D of mass", data["mass"]["D"]),
                              ("tau_mass", "tau of mass", data["mass"]["tau"])):
        a = c.get(name)
        dist = "-" if not a else f"{a['distance']:+.1f}"
        agrees = "-" if not a else ("yes" if a["agrees"] else "no")
        lines.append(f"| {label} | {_e(meas, 4 if name == 'slope' else 3)} | {data['published'][name]} | "
                     f"{dist} | {agrees} |")
    lines += ["", f"Finite-size verdict of the mass (`analysis.fss`): {data['mass']['verdict'] or '-'}.", "",
              "## Exact checks, per L", "",
              "| L | mean mass per grain | (mean - L) / stat | batch (grains) | batches >= 10 L^2 | side outflow | "
              "steady (halves, <J>) |", "|---|---|---|---|---|---|---|"]
    for r in data["checks"]:
        st = r["steady"]
        lines.append(f"| {r['L']} | {_e(r['mean_mass'], 3)} | {r['mass_over_L_z']:+.2f} | {r['batch_grains']:,} | "
                     f"{'yes' if r['batches_long'] else 'no'} | {r['side_outflow']} | "
                     f"{'yes' if st['ok'] else 'no'} (drift {st['drift']:+.4f} ± {st['drift_se']:.4f}) |")
    mass_ok = all(abs(r["mass_over_L_z"]) <= 3 for r in data["checks"])
    side_ok = all(r["side_outflow"] == 0 for r in data["checks"])
    short = [r["L"] for r in data["checks"] if not r["batches_long"]]
    lines += ["", "The mean mass per grain is exactly L in the steady state (each grain crosses L rows, one per "
              "toppling), and no grain can leave by a side. Measured: the mean mass "
              + ("is L within 3 errors at every L" if mass_ok else "misses L by more than 3 errors at some L") + "; "
              + ("no grain left by a side." if side_ok else "SOME GRAINS LEFT BY A SIDE.")
              + (f" At L = {short} the record holds fewer than 5 batches of 10 L^2 grains, so its error is "
                 f"from shorter batches and may be too small." if short else ""), "",
              "## The mean slope", "",
              "| L | <h(0)> / L | samples x replicas | grains between samples | tau_int (samples) | batches >= 10 tau | "
              "potential identity: records checked, broken |", "|---|---|---|---|---|---|---|"]
    for r in data["slope"]:
        lines.append(f"| {r['L']} | {_e(r['slope'], 4)} | {r['samples']} x {r['replicas']} | {r['every']:,} | "
                     f"{r['tau_int_samples']:.2f} | {'yes' if r['batches_long'] else 'no'} | "
                     f"{r['identity_records']:,}, {r['identity_broken']} |")
    if trend:
        lines += ["", f"Trend: {trend['how']}; z_inf = {_e(trend['z_inf'], 4)}, omega = "
                      f"{_e(trend['omega'], 2)}, chi^2 = {trend['chi2']:.1f} for {trend['dof']} dof."]
    broken = sum(r["identity_broken"] for r in data["slope"])
    checked = sum(r["identity_records"] for r in data["slope"])
    lines += ["", f"The potential identity mass = P_before + L - P_after, P = sum_i (L - i) h(i), was checked on "
              f"{checked:,} consecutive records (per L, each chain of the slope sampler's run right after its "
              f"transient; the recorded runs keep no per-grain state): "
              + ("it held on every one." if broken == 0 else f"it FAILED on {broken}."), "",
              "## Local exponents of the mass", "", "| L | D | tau |", "|---|---|---|"]
    fss = data["config"]["fss"].get("mass") or {}
    for loc in fss.get("local", []):
        lines.append(f"| {loc['L']} | {_e(loc['D'])} | {_e(loc['tau'])} |")
    lines.append(f"| L -> inf | {_e(fss.get('D'))} | {_e(fss.get('tau'))} |")
    lines += ["", "![local exponents](oslo_local.png)", "", "![slope](oslo_slope.png)", "",
              "![distributions](oslo_distributions.png)", "", "## Cost", "",
              "| L | replicas | grains (transient and recorded) | wall s | mean mass |", "|---|---|---|---|---|"]
    for r in data["cost"]:
        lines.append(f"| {r['L']} | {r['replicas']} | {r['grains']:,} | {r['wall_seconds']:.0f} | "
                     f"{r['mean_mass']:.2f} |")
    return "\n".join(lines) + "\n"


def to_json(data: Mapping[str, Any]) -> dict[str, Any]:
    from taichi_slides.paper.scsm_numbers import to_json as convert
    keep = {k: v for k, v in data.items() if k != "config"}
    keep["local_mass"] = (data["config"]["fss"].get("mass") or {}).get("local")
    return convert(keep)


def write(data: Mapping[str, Any], media_dir: Path, wall: float, load: str) -> None:
    (media_dir / "oslo.md").write_text(report(data, wall, load))
    (media_dir / "oslo.json").write_text(json.dumps(to_json(data), indent=1))
