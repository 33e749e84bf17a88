"""The figures of the finite-size campaign (`media/fss_*.png`), drawn from
`asym_numbers.analyse`'s data with Agg; no Taichi, no fitting (the extrapolation band
is the analysis' X_inf with its total error, the line through the local values only
shows its slope).  Legends sit outside the axes, so they never cover data.
"""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from taichi_slides.paper.draw import FIG_DPI, LEGEND, _save

OUTPUTS = ("fss_local.png", "fss_curvature.png", "fss_collapse.png", "mu0_star.png", "profile.png")
COLORS = {"1.0": "tab:blue", "0.7": "tab:orange", "0.4": "tab:green", "0.3": "tab:red"}
LOCAL_OBS = ("duration", "size", "outflow")
OMEGA_SHOWN = 1.0     # x axis L^-omega where omega was bracketed (the bracket's geometric middle)


def _color(mu: str, k: int = 0) -> str:
    return COLORS.get(mu, f"C{k % 10}")


def _pairs(r: dict) -> list:
    return [x for x in r["local"] if len(x["L"]) == 2]


def _omega(r: dict, name: str) -> float:
    om = r["extrapolation"][name].get("omega")
    return float(om["value"]) if om else OMEGA_SHOWN


def _legend(fig, axes, y=1.0):
    handles, labels = [], []
    for ax in np.ravel(axes):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    if handles:
        fig.legend(handles, labels, loc="upper center", ncol=min(len(labels), 6), fontsize=LEGEND,
                   bbox_to_anchor=(0.5, y), frameon=False)


def local_exponents(data, path, partial=""):
    exps = data["exponents"]
    obs = [o for o in LOCAL_OBS if any(o in v for v in exps.values())]
    fig, axes = plt.subplots(2, len(obs), figsize=(4.2 * len(obs), 6.6), dpi=FIG_DPI, squeeze=False)
    for col, o in enumerate(obs):
        for row, name in enumerate(("D", "tau")):
            ax = axes[row, col]
            xmax = 0.0
            for k, (mu, per) in enumerate(exps.items()):
                if o not in per:
                    continue
                r = per[o]
                om = _omega(r, name)
                loc = _pairs(r)
                x = np.array([np.sqrt(p["L"][0] * p["L"][1]) ** -om for p in loc])
                key = "tau_at_D" if name == "tau" and "tau_at_D" in loc[0] else name   # what tau_inf extrapolates
                y = np.array([p[key]["value"] for p in loc])
                e = np.array([p[key]["error"] for p in loc])
                c = _color(mu, k)
                ax.errorbar(x, y, e, fmt="o", color=c, ms=4, capsize=2, label=f"mu0 = {mu}: local (L, 2L)")
                X = r[name]
                w = 1 / np.maximum(e, 1e-9) ** 2
                a = np.sum(w * (y - X["value"]) * x) / max(np.sum(w * x * x), 1e-300)
                xs = np.linspace(0, x.max() * 1.05, 50)
                ax.fill_between(xs, X["value"] - X["error"] + a * xs, X["value"] + X["error"] + a * xs, color=c,
                                alpha=0.18, lw=0, label=f"mu0 = {mu}: L -> inf, +- total error")
                ax.errorbar([0], [X["value"]], [X["error"]], fmt="s", color=c, ms=5, capsize=3)
                xmax = max(xmax, x.max())
            if o in ("duration", "size") and "1.0" in exps:
                exact = {("duration", "D"): 1.0, ("duration", "tau"): 1.5, ("size", "D"): 1.5,
                         ("size", "tau"): 4 / 3}[(o, name)]
                ax.axhline(exact, color="k", lw=0.8, ls=":", label="exact at mu0 = 1")
            ax.set_xlim(-0.03 * xmax, 1.08 * xmax)
            ax.set_title(f"{name} of {o}", fontsize=10)
            ax.set_xlabel("L_eff^-omega (omega fitted, else 1; L_eff = sqrt(L 2L))", fontsize=8)
            ax.set_ylabel(name)
    fig.suptitle(f"Local exponents from pairs (L, 2L) and their extrapolation{partial}", y=0.995, fontsize=11)
    _legend(fig, axes, 0.965)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    return _save(fig, path)


def curvature(data, path, partial=""):
    exps = data["exponents"]
    obs = [o for o in ("duration", "size", "mass", "outflow", "length") if any(o in v for v in exps.values())]
    fig, axes = plt.subplots(1, len(obs), figsize=(3.4 * len(obs), 4.4), dpi=FIG_DPI, squeeze=False)
    for col, o in enumerate(obs):
        ax = axes[0, col]
        for k, (mu, per) in enumerate(exps.items()):
            if o not in per:
                continue
            r = per[o]
            loc = _pairs(r)
            x = np.array([np.sqrt(p["L"][0] * p["L"][1]) for p in loc])
            c = _color(mu, k)
            ax.errorbar(x, [p["curvature"]["value"] for p in loc], [p["curvature"]["error"] for p in loc], fmt="o-",
                        color=c, ms=4, capsize=2, label=f"mu0 = {mu}: c(L) of pairs")
            ci = r["curvature"]
            ax.axhspan(ci["value"] - ci["error"], ci["value"] + ci["error"], color=c, alpha=0.15, lw=0,
                       label=f"mu0 = {mu}: c at L -> inf")
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xscale("log", base=2)
        ax.set_title(o, fontsize=10)
        ax.set_xlabel("L_eff = sqrt(L 2L)")
        ax.set_ylabel("curvature c of sigma(q)" if col == 0 else "")
    fig.suptitle(f"Curvature of sigma(q) on pairs of L{partial}", y=0.995, fontsize=11)
    _legend(fig, axes, 0.94)
    fig.tight_layout(rect=(0, 0, 1, 0.86))
    return _save(fig, path)


def collapse(data, path, partial=""):
    curves = data["collapse"]
    mus = list(curves)
    obs = [o for o in ("duration", "size") if any(o in curves[m] for m in mus)]
    fig, axes = plt.subplots(max(1, len(mus)), len(obs), figsize=(4.4 * len(obs), 3.2 * max(1, len(mus))),
                             dpi=FIG_DPI, squeeze=False)
    for i, mu in enumerate(mus):
        for j, o in enumerate(obs):
            ax = axes[i, j]
            r = data["exponents"][mu][o]
            D, tau = r["D"]["value"], r["tau"]["value"]
            Ls = sorted(curves[mu][o])
            for k, L in enumerate(Ls):
                x, P = curves[mu][o][L]
                ax.loglog(x / L ** D, P * x ** tau, color=plt.cm.viridis(k / max(1, len(Ls) - 1)), lw=1.2,
                          label=f"L = {L}")
            ax.set_title(f"mu0 = {mu}, {o}: D = {D:.3f}, tau = {tau:.3f}", fontsize=9)
            ax.set_xlabel(f"{o} / L^D")
            ax.set_ylabel(f"{o}^tau P({o}, L)")
        # one legend per row, beside its last panel: inside, it covered the small-x curves
        axes[i, -1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.suptitle(f"Simple finite-size collapse at the extrapolated exponents{partial}", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def mu0_star(data, path, partial=""):
    s = data["mu0_star"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.0), dpi=FIG_DPI)
    if s is None:
        for ax in axes:
            ax.text(0.5, 0.5, "no star points", ha="center", transform=ax.transAxes)
        return _save(fig, path)
    for k, L in enumerate(s["L"]):
        c = plt.cm.viridis(k / max(1, len(s["L"]) - 1))
        d = s["per_L"][L]
        axes[0].errorbar(d["mu0"], d["order"], d["order_err"], fmt="o-", ms=3, capsize=2, color=c, label=f"L = {L}")
        axes[1].errorbar(d["mu0"], d["ratio"], d["ratio_err"], fmt="o-", ms=3, capsize=2, color=c, label=f"L = {L}")
    f = s["finding"]
    for cr in s.get("crossings", []):
        if cr["mu0"] is not None:
            axes[1].axvline(cr["mu0"].value, color="grey", lw=0.6, ls=":")
    if f.get("value"):
        v = f["value"]
        for ax in axes:
            ax.axvspan(v["value"] - v["error"], v["value"] + v["error"], color="tab:red", alpha=0.15,
                       label="mu0* (L -> inf) +- total error")
    axes[0].set_ylabel("order parameter m = <h> - 1/2")
    axes[1].set_ylabel("spanning fraction P(length = L)")
    axes[1].set_yscale("log")
    for ax in axes:
        ax.set_xlabel("mu0")
    axes[0].set_title("order parameter",
                      fontsize=10)
    crossed = any(c["mu0"] is not None for c in s.get("crossings", []))
    axes[1].set_title(f"ratio; finding: {f['finding']}" + (" (dotted: crossings of successive L)" if crossed else
                                                           " (no crossing of successive L)"), fontsize=9)
    axes[0].set_yscale("log")
    axes[1].legend(fontsize=LEGEND, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.suptitle(f"The transition at mu0*: open sides, hc = 2, sigma_c = 8{partial}", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def _log_rows(i, h, e, per_decade=12):
    """Rows averaged in logarithmic bins of i, for display only (512 rows are unreadable): the
    mean of each bin and its error sqrt(sum e^2) / n (rows taken as independent)."""
    edges = np.unique(np.floor(np.logspace(0, np.log10(i.max() + 1), int(per_decade * np.log10(i.max() + 1)) + 1)))
    k = np.clip(np.searchsorted(edges, i, side="right") - 1, 0, edges.size - 1)
    out = [(i[k == b].mean(), h[k == b].mean(), np.sqrt(np.sum(e[k == b] ** 2)) / np.sum(k == b))
           for b in np.unique(k)]
    return tuple(np.array(x) for x in zip(*out))


def profile(data, path, partial=""):
    prof = data["profile"]
    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=FIG_DPI)
    if not prof:
        ax.text(0.5, 0.5, "profile not sampled", ha="center", transform=ax.transAxes)
        return _save(fig, path)
    for k, (mu, p) in enumerate(prof.items()):
        i = np.asarray(p["rows"]) + 1
        c = _color(mu, k)
        fit = p["fit"]
        model = fit.get("model", "")
        h_inf = fit.get("h_inf")
        lab = f"mu0 = {mu}: {model}" + (f", h_inf = {h_inf['value']:.4f}" if h_inf else "")
        ib, hb, eb = _log_rows(i, np.asarray(p["h"]), np.asarray(p["h_err"]))
        ax.errorbar(ib, hb, eb, fmt="o", ms=3, elinewidth=0.8, capsize=1.5, color=c, label=lab)
        if model == "power-law tail":
            t = fit["tail"]
            ax.plot(i, h_inf["value"] + t["A"] * i ** -t["kappa"]["value"], color=c, lw=1)
        elif h_inf:
            ax.axhline(h_inf["value"], color=c, lw=0.8, ls="--")
    ax.axhline(0.5, color="k", lw=0.8, ls=":", label="1/2 (exact at mu0 = 1)")
    ax.set_xscale("log")
    ax.set_xlabel("row i (1 = top, where grains are added; rows averaged in log bins)")
    ax.set_ylabel("<h>(i), mean height of row i")
    L = next(iter(prof.values()))["L"]
    ax.set_title(f"Density profile in the steady state, L = {L}, open sides{partial}", fontsize=10)
    ax.legend(fontsize=LEGEND, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return _save(fig, path)


DRAW = {"fss_local.png": local_exponents, "fss_curvature.png": curvature, "fss_collapse.png": collapse,
        "mu0_star.png": mu0_star, "profile.png": profile}


def draw_all(data, media_dir, partial="") -> dict:
    """Every figure into media_dir; {name: axes summary}."""
    out = {}
    for name in OUTPUTS:
        if name in ("fss_local.png", "fss_curvature.png", "fss_collapse.png") and not data["exponents"]:
            continue
        out[name] = DRAW[name](data, media_dir / name, partial)
    return out
