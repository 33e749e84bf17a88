"""The figures of the scsm measurements, drawn from `scsm_numbers.analyse`'s data (no
computing here: every value plotted is one the analysis returned)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

FIGURES = ("scsm_distributions.png", "scsm_tau_eff.png", "scsm_exponents.png", "scsm_profile.png",
           "scsm_outflow.png")
NAMES = {"duration": "duration t", "size": "size s", "mass": "mass n"}


def _main_key(configs: Mapping) -> tuple:
    """The reference point p = 0.5, sigma_2 = 4 where the plan has it, else the first."""
    return (0.5, 4) if (0.5, 4) in configs else sorted(configs)[0]


def _largest_L(cfg: Mapping) -> int:
    return max(int(L) for L in cfg["per_L"])


def _colors(n: int):
    import matplotlib.pyplot as plt
    return [plt.cm.viridis(x) for x in np.linspace(0, 0.9, max(n, 1))]


def _label(key: tuple) -> str:
    return f"p = {key[0]:g}, $\\sigma_2$ = {key[1]}"


def _distributions(data, path):
    """P(x, L) at the reference point, and tau_eff(x, L) under each."""
    import matplotlib.pyplot as plt
    cfg = data["configs"][_main_key(data["configs"])]
    Ls = sorted(int(L) for L in cfg["per_L"])
    fig, ax = plt.subplots(2, 3, figsize=(13, 7.5), sharex="col")
    for j, k in enumerate(NAMES):
        for L, c in zip(Ls, _colors(len(Ls))):
            d = cfg["per_L"][L]
            den = d["density"][k]
            ax[0, j].loglog(den["x"], den["P"], ".-", color=c, ms=3, lw=0.8, label=f"L = {L}")
            e = (d["exponents"].get(k) or {}).get("effective")
            if e:
                x, t, s = (np.asarray(e[n], float) for n in ("x", "tau", "stat"))
                ax[1, j].semilogx(x, t, color=c, lw=1)
                ax[1, j].fill_between(x, t - s, t + s, color=c, alpha=0.25, lw=0)
        ax[0, j].set_title(f"P({NAMES[k]})")
        ax[0, j].set_ylabel(f"P({k[0]})")
        ax[1, j].set_xlabel(NAMES[k])
        ax[1, j].set_ylabel(f"$\\tau_{{\\mathrm{{eff}}}}$ ({k})")
        ax[1, j].set_ylim(0.8, 2.5)
        ax[1, j].axhline(1.0, color="0.6", lw=0.5)
        ax[0, j].grid(alpha=0.3)
        ax[1, j].grid(alpha=0.3)
    ax[0, 0].legend(fontsize=8)
    key = _main_key(data["configs"])
    fig.suptitle(f"scsm, {_label(key)}, $\\sigma_1$ = 2, open, ramp start: distributions (log bins) and the "
                 f"local slope of the cumulative ($\\pm$ stat)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _tau_eff(data, path):
    """tau_eff(size) and tau_eff(duration) at the largest L, every (p, sigma_2)."""
    import matplotlib.pyplot as plt
    keys = sorted(data["configs"], key=lambda k: (k[1] != 4, k))
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.8))
    for key, c in zip(keys, _colors(len(keys))):
        cfg = data["configs"][key]
        L = _largest_L(cfg)
        for a, k in zip(ax, ("size", "duration")):
            e = (cfg["per_L"][L]["exponents"].get(k) or {}).get("effective")
            if e:
                ls = "-" if key[1] == 4 else "--"
                a.semilogx(e["x"], e["tau"], ls, color=c, lw=1.2, label=f"{_label(key)}, L = {L}")
    for a, k in zip(ax, ("size", "duration")):
        a.set_xlabel(NAMES[k])
        a.set_ylabel(f"$\\tau_{{\\mathrm{{eff}}}}$ ({k})")
        a.set_ylim(0.8, 2.5)
        a.axhspan(1.53, 1.55, color="tab:red", alpha=0.2, lw=0)
        a.text(1.5, 1.56, "1D rice pile $\\tau$ 1.53-1.55 (Oslo class)", fontsize=8, color="tab:red")
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7)
    fig.suptitle("scsm: local slopes of P(X >= x) at the largest L, for every p ($\\sigma_2$ = 4, solid) "
                 "and $\\sigma_2$ = 3, 6 at p = 0.5 (dashed)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _exponents(data, path):
    """D and tau of size from the moments (all L) and the local-in-L extrapolation, against p;
    the local D of each pair against L_eff."""
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))
    keys = sorted(data["configs"])
    for which, mk, off in (("moments", "o", -0.01), ("fss", "s", 0.01)):
        for qty, a in (("D", ax[0]), ("tau", ax[1])):
            for s2, col in ((4, "k"), (3, "tab:blue"), (6, "tab:orange")):
                ks = [k for k in keys if k[1] == s2]
                xs, ys, es = [], [], []
                for k in ks:
                    v = data["configs"][k][which].get("size", {}).get(qty)
                    if v and v.get("value") is not None:
                        xs.append(k[0] + off)
                        ys.append(v["value"])
                        es.append(v["error"] or 0)
                if xs:
                    a.errorbar(xs, ys, es, fmt=mk, color=col, ms=5, capsize=2, mfc="none" if which == "fss" else col,
                               label=f"$\\sigma_2$ = {s2}, " + ("moments, all L" if which == "moments"
                                                               else "local pairs, L $\\to\\infty$"))
    ax[0].set_ylabel("D (size)")
    ax[1].set_ylabel("$\\tau$ (size)")
    ax[1].axhspan(1.53, 1.55, color="tab:red", alpha=0.2, lw=0, label="1D rice pile (Oslo class)")
    for a in ax[:2]:
        a.set_xlabel("p (probability of the loose slope)")
        a.grid(alpha=0.3)
    ax[1].legend(fontsize=7)
    for k, c in zip([k for k in keys if k[1] == 4], _colors(len(keys))):
        loc = [x for x in data["configs"][k]["fss"].get("size", {}).get("local", []) if len(x["L"]) == 2]
        if loc:
            Le = [np.sqrt(x["L"][0] * x["L"][1]) for x in loc]
            ax[2].errorbar(Le, [x["D"]["value"] for x in loc], [x["D"]["error"] for x in loc], fmt="o-",
                           color=c, ms=4, capsize=2, label=_label(k))
    ax[2].set_xscale("log")
    ax[2].set_xlabel("$L_{\\mathrm{eff}} = \\sqrt{L \\cdot 2L}$")
    ax[2].set_ylabel("local D (size), pairs (L, 2L)")
    ax[2].grid(alpha=0.3)
    ax[2].legend(fontsize=7, loc="lower left")
    fig.suptitle("scsm exponents of the avalanche size: moment analysis and the local-in-L analysis "
                 "(errors: stat and sys combined)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _profile(data, path):
    """Mean height and slope per row at the largest L every configuration has; the slopes against p."""
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))
    keys = sorted(data["configs"], key=lambda k: (k[1] != 4, k))
    common = sorted(set.intersection(*({int(L) for L in c["per_L"]} for c in data["configs"].values())))
    L = common[-1]   # one L for every curve, so the rows line up
    for key, c in zip(keys, _colors(len(keys))):
        cfg = data["configs"][key]
        pr = cfg["per_L"][L]["profile"]
        rows = np.asarray(pr["rows"]) + 1
        ls = "-" if key[1] == 4 else "--"
        ax[0].plot(rows, pr["height"], ls, color=c, lw=1, label=f"{_label(key)}, L = {L}")
        ax[1].plot(rows, pr["larger"], ls, color=c, lw=1)
    ax[0].set_xlabel("row i (1 = top, L = next to the bottom sinks)")
    ax[0].set_ylabel("mean height of row i")
    ax[1].set_xscale("log")
    ax[1].set_xlabel("row i (log scale: the top layer)")
    ax[1].set_ylabel("mean larger downward slope of row i")
    ax[0].legend(fontsize=7)
    from matplotlib.lines import Line2D
    Ls = common
    regions = (("pile_larger", "o", "all rows"), ("top_larger", "^", "top L/16 rows"),
               ("bulk_larger", "s", "rows L/4 .. 3L/4"))
    for kind, mk, what in regions:
        for L_, c in zip(Ls, _colors(len(Ls))):
            ks = [k for k in sorted(data["configs"]) if k[1] == 4]
            v = [data["configs"][k]["per_L"][L_]["profile"][kind] for k in ks]
            ax[2].errorbar([k[0] for k in ks], [x["value"] for x in v], [x["error"] or 0 for x in v],
                           fmt=mk + "-", color=c, ms=4, lw=0.8, capsize=2)
    handles = [Line2D([], [], color=c, lw=1.5, label=f"L = {L_}") for L_, c in zip(Ls, _colors(len(Ls)))]
    handles += [Line2D([], [], color="k", marker=mk, ls="none", label=what) for _, mk, what in regions]
    ax[2].legend(handles=handles, fontsize=7, ncol=2)
    ax[2].set_xlabel("p ($\\sigma_2$ = 4)")
    ax[2].set_ylabel("mean larger downward slope")
    ax[2].set_title("colour: L; marker: which rows are averaged", fontsize=9)
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle("scsm stationary profile (final states of the runs, several replicas): height and slope per row")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _outflow(data, path):
    """P(J) over outflow events at the largest L for every (p, sigma_2)."""
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 5))
    keys = sorted(data["configs"], key=lambda k: (k[1] != 4, k))
    for key, c in zip(keys, _colors(len(keys))):
        cfg = data["configs"][key]
        L = _largest_L(cfg)
        dist = cfg["per_L"][L]["outflow"]["distribution"]
        if dist:
            ax.loglog(dist["J"], dist["P"], ".-" if key[1] == 4 else "x--", color=c, ms=4, lw=0.8,
                      label=f"{_label(key)}, L = {L}")
    ax.set_xlabel("J (grains leaving the pile in one avalanche, J > 0)")
    ax.set_ylabel("P(J)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("scsm: the outflow of one avalanche")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


DRAWERS = {"scsm_distributions.png": _distributions, "scsm_tau_eff.png": _tau_eff,
           "scsm_exponents.png": _exponents, "scsm_profile.png": _profile, "scsm_outflow.png": _outflow}


def draw(name: str, data: Mapping[str, Any], path: Path) -> Path:
    DRAWERS[name](data, path)
    return path
