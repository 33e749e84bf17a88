"""The figures of the reproduction, drawn from `experiments.analyse`'s data.

Layout rules (a reader of the paper should read them like the paper's):
insets sit in a corner the curves leave empty and the legend in another, so
neither covers data; inset labels are at least 8 pt; axis labels name the
quantity; every title names L, the boundary and the statistics.
"""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from taichi_slides.analysis import multifractal_spectrum
from taichi_slides.paper import numbers as paper
from taichi_slides.render.maps import toppling_map_figure

INSET = 8       # pt, inset labels and ticks
LEGEND = 8
FIG_DPI = 120

OUTPUTS = {"fig1": "fig1.png", "fig2": "fig2.png", "fig3": "fig3.png", "fig4": "fig4.png",
           "fig5": "fig5.png", "fig6": "fig6.png", "fig7": "fig7.png", "fig8": "fig8.png",
           "slope": "slope_vs_mu0.png", "convergence": "convergence.png"}


def outputs(parts) -> list:
    return [OUTPUTS[p] for p in parts if p in OUTPUTS]


def _grains(stats) -> str:
    n = stats["grains_per_replica"]
    r = stats["replicas"]
    return f"{r} x {n:,} grains".replace(",", " ") if r > 1 else f"{n:,} grains".replace(",", " ")


def _inset(ax, bounds):
    ins = ax.inset_axes(bounds)
    ins.tick_params(labelsize=INSET)
    return ins


def _legend_outside(ax):
    """The legend right of the axes: it can never cover a curve or the inset."""
    ax.legend(fontsize=LEGEND, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def _floor(ax, curves):
    """y axis down to just below the smallest plotted probability (no empty decades)."""
    low = min((np.min(P[P > 0]) for P in curves if np.any(P > 0)), default=1e-6)
    ax.set_ylim(bottom=low / 3)


def _axes_summary(ax) -> dict:
    """What an axes shows: its title, labels and every labelled line with its number of points."""
    lines = [{"label": ln.get_label(), "points": int(np.size(ln.get_xdata()))} for ln in ax.get_lines()
             if not ln.get_label().startswith("_") and np.size(ln.get_xdata())]
    for c in ax.containers:  # errorbar plots: the data line is the container's first artist
        if hasattr(c, "lines") and c.lines[0] is not None and not c.get_label().startswith("_"):
            lines.append({"label": c.get_label(), "points": int(np.size(c.lines[0].get_xdata()))})
    out = {"title": ax.get_title(), "xlabel": ax.get_xlabel(), "ylabel": ax.get_ylabel(), "lines": lines,
           "images": len(ax.get_images())}
    insets = [_axes_summary(a) for a in ax.child_axes]
    if insets:
        out["insets"] = insets
    return out


def _save(fig, path) -> list:
    """Write the PNG; return the summary of its axes (results.json keeps it, the tests read it)."""
    summary = [_axes_summary(ax) for ax in fig.axes if ax.get_visible() and ax.axison and
               (ax.get_lines() or ax.get_images() or ax.containers)]
    fig.savefig(path)
    plt.close(fig)
    return summary


# --- Fig. 1 -----------------------------------------------------------------------

def fig1(data, plan, path):
    maps = data["fig1"]
    fig, axes = plt.subplots(len(maps), 1, figsize=(9, 4 * len(maps)), dpi=FIG_DPI, constrained_layout=True)
    for ax, m in zip(np.atleast_1d(axes), maps):
        kind = "scaling region" if m["mu0"] > paper.MU0_STAR else "erosional slide"
        n = f"{m['grains']:,}".replace(",", " ")
        toppling_map_figure(m["count"], ax=ax, title=(
            f"Fig. 1 ({kind}): L = {m['L']}, open sides, mu0 = {m['mu0']}: the largest avalanche of {n} "
            f"grains\nsize {m['size']}, mass {int(m['count'].sum())}, at most {int(m['count'].max())} "
            f"toppling(s) per site"))
    return _save(fig, path)


# --- Figs. 2 and 3 ------------------------------------------------------------------

def _fit_lines(ax, x, P, fit, color):
    """Dashed: the small-avalanche slope; dotted: the large-avalanche slope (as in the paper)."""
    for f, ls in ((fit.small, "--"), (fit, ":")):
        if f is None:
            continue
        xs = np.geomspace(max(f.xmin, 1), f.xmax, 20)
        mid = np.sqrt(max(f.xmin, 1) * f.xmax)
        p_mid = np.interp(np.log(mid), np.log(x), np.log(P))
        ax.loglog(xs, np.exp(p_mid) * (xs / mid) ** (1 - f.tau), ls, color="k", lw=1.1)


def _trend_inset(ax, dist, obs, bounds, label, exact=None, paper_04=None):
    ins = _inset(ax, bounds)
    mus = sorted(m for m in dist if m >= paper.MU0_STAR - 1e-9)
    fits = [dist[m]["analysis"].exponents[obs] for m in mus]
    ins.errorbar(mus, [f.tau - 1 for f in fits], [f.error for f in fits], fmt="o-", ms=3, lw=1,
                 capsize=2, label="ours")
    if exact is not None:
        ins.plot([1.0], [float(exact) - 1], "s", mfc="none", mec="C3", ms=6, label="exact, mu0 = 1")
    if paper_04 is not None:
        ins.plot([paper.MU0_STAR], [paper_04 - 1], "*", color="C3", ms=9, label="paper, mu0 = 0.4")
    ins.set_xlabel("mu0", fontsize=INSET)
    ins.set_ylabel(label, fontsize=INSET)
    ins.legend(fontsize=INSET - 1, loc="lower right", frameon=False)
    return ins


def fig2(data, plan, path):
    dist = data["dist"]
    mus = [m for m in (*paper.FIG2_MU0, paper.MU0_STAR) if m in dist]
    fig, ax = plt.subplots(figsize=(8, 6), dpi=FIG_DPI, constrained_layout=True)
    for k, m in enumerate(mus):
        x, P = dist[m]["cum"]["duration"]
        ax.loglog(x, P, drawstyle="steps-post", color=f"C{k}", lw=1.3, label=f"mu0 = {m}")
        _fit_lines(ax, x, P, dist[m]["analysis"].exponents["duration"], f"C{k}")
    ax.plot([], [], "k--", lw=1.1, label="small-avalanche slope")
    ax.plot([], [], "k:", lw=1.1, label="large-avalanche slope")
    ax.set_xlabel("duration t (steps)")
    ax.set_ylabel("P(t): fraction of avalanches lasting t steps or longer")
    st = dist[mus[0]]["stats"]
    ax.set_title(f"Fig. 2: L = {st['L']}, open sides, hc = 2, sigma_c = 8; {_grains(st)} per mu0")
    _legend_outside(ax)
    _trend_inset(ax, dist, "duration", [0.09, 0.08, 0.4, 0.34], "tau_t - 1 (large)",
                 exact=paper.EXACT_MU0_1["duration"], paper_04=paper.LARGE_04["duration"])
    _floor(ax, [dist[m]["cum"]["duration"][1] for m in mus])
    return _save(fig, path)


def fig3(data, plan, path):
    dist = data["dist"]
    mus = [m for m in (*paper.FIG3_MU0, paper.MU0_STAR) if m in dist]
    fig, axes = plt.subplots(2, 1, figsize=(8, 10), dpi=FIG_DPI, constrained_layout=True)
    st = dist[mus[0]]["stats"]
    for ax, obs, name, sym in ((axes[0], "mass", "mass n (topplings)", "tau_n"),
                               (axes[1], "size", "size s (distinct sites)", "tau_s")):
        for k, m in enumerate(mus):
            x, P = dist[m]["cum"][obs]
            ax.loglog(x, P, drawstyle="steps-post", color=f"C{k}", lw=1.3, label=f"mu0 = {m}")
            _fit_lines(ax, x, P, dist[m]["analysis"].exponents[obs], f"C{k}")
        ax.plot([], [], "k--", lw=1.1, label="small-avalanche slope")
        ax.plot([], [], "k:", lw=1.1, label="large-avalanche slope")
        ax.set_xlabel(name)
        letter = "n" if obs == "mass" else "s"
        ax.set_ylabel(f"D({letter}): fraction of avalanches of {obs} >= {letter}")
        _legend_outside(ax)
        exact = paper.EXACT_MU0_1["size"]  # at mu0 = 1 mass = size
        _trend_inset(ax, dist, obs, [0.09, 0.08, 0.4, 0.34], f"{sym} - 1 (large)", exact=exact,
                     paper_04=paper.LARGE_04[obs])
        _floor(ax, [dist[m]["cum"][obs][1] for m in mus])
    axes[0].set_title(f"Fig. 3: L = {st['L']}, open sides, hc = 2, sigma_c = 8; {_grains(st)} per mu0")
    return _save(fig, path)


# --- Figs. 4, 5, 7 --------------------------------------------------------------------

def _fss_figure(data, path, key, xlabel, ylabel, fig_name, sym):
    f = data["fss"]
    fig, ax = plt.subplots(figsize=(8, 6), dpi=FIG_DPI, constrained_layout=True)
    ins = _inset(ax, [0.09, 0.08, 0.38, 0.34])
    plotted = []
    for k, (L, d) in enumerate(sorted(f["L"].items())):
        if key == "outflow":
            x, P = d["J"]
            ax.loglog(x, P, "o-", ms=2.5, lw=1, color=f"C{k}", label=f"L = {L}")
        else:
            x, P = d["cum"][key]
            ax.loglog(x, P, drawstyle="steps-post", lw=1.3, color=f"C{k}", label=f"L = {L}")
        plotted.append(P)
        alpha, phi = multifractal_spectrum(x, P, L)
        ins.plot(alpha, phi, ".", ms=2, color=f"C{k}", label=f"L = {L}")  # colours as in the legend
    ins.set_xlabel(f"alpha_{sym} = ln({sym}/X0) / ln(L/L0)", fontsize=INSET)
    ins.set_ylabel(f"phi_{sym}", fontsize=INSET)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    c = f["collapse"].get(key)
    m = f["moments"].get(key)
    verdict = ""
    if c is not None:
        verdict = (f"\ncollapse measure: multifractal {c.multifractal:.3g}, simple FSS {c.fss:.3g}"
                   f" (D = {c.D:.2f}); moments: sigma(q) {'linear' if m.linear else 'curved'}")
    st = f["stats"]
    grains = f"{st['grains_per_replica']:,}".replace(",", " ")
    ax.set_title(f"{fig_name}: mu0 = 0.7, open sides, L = {', '.join(map(str, sorted(f['L'])))}; "
                 f"{st['replicas'] // len(f['L'])} x {grains} grains per L" + verdict, fontsize=9)
    _legend_outside(ax)
    _floor(ax, plotted)
    return _save(fig, path)


def fig4(data, plan, path):
    return _fss_figure(data, path, "duration", "duration t (steps)", "P(t): fraction lasting t or longer",
                "Fig. 4", "t")


def fig5(data, plan, path):
    return _fss_figure(data, path, "size", "size s (distinct sites)", "D(s): fraction of size s or larger",
                "Fig. 5", "s")


def fig7(data, plan, path):
    return _fss_figure(data, path, "outflow", "outflow current J (grains leaving per avalanche)",
                "P(J): probability per unit J of an outflow event", "Fig. 7", "J")


# --- Fig. 6 -----------------------------------------------------------------------------

def fig6(data, plan, path):
    f = data["fig6"]
    fig, ax = plt.subplots(figsize=(8, 6), dpi=FIG_DPI, constrained_layout=True)
    plotted = []
    for k, m in enumerate(m for m in sorted(f["P"], reverse=True) if m in paper.FIG6_MU0):
        x, P = f["P"][m]
        plotted.append(P)
        ax.loglog(x, P, "o-", ms=2.5, lw=1, color=f"C{k}", label=f"mu0 = {m}")
    ins = _inset(ax, [0.09, 0.08, 0.4, 0.36])
    for sc, marker, fill in ((8, "^", "none"), (4, "^", None)):
        pts = f["interval"][sc]
        mus = np.array(sorted(pts))
        vals = np.array([pts[m].value for m in mus])
        errs = np.array([pts[m].error for m in mus])
        kw = {"mfc": fill} if fill else {}
        color = "C0" if sc == 8 else "C3"
        ins.errorbar(mus, vals, errs, fmt=marker, ms=5, color=color, label=f"sigma_c = {sc}", **kw)
        fit = f["fit_critical"].get(sc) or f["fit"][sc]
        lo = paper.MU0_STAR if f["fit_critical"].get(sc) else mus.min()
        xs = np.linspace(lo, mus.max(), 50)
        ins.plot(xs, fit.amplitude * np.exp(-fit.rate.value * xs), "-", color=color, lw=0.9,
                 label=f"exp fit (mu0 >= {lo:g}), rate {fit.rate.value:.2f}")
        xe = np.linspace(mus.min(), lo, 20)
        ins.plot(xe, fit.amplitude * np.exp(-fit.rate.value * xe), ":", color=color, lw=0.9)
    ins.set_yscale("log")
    ins.set_xlabel("mu0", fontsize=INSET)
    ins.set_ylabel("mean interval (grains)", fontsize=INSET)
    ins.legend(fontsize=INSET - 1, loc="upper right", frameon=False)
    st = next(iter(f["stats"].values()))
    ax.set_xlabel("outflow current J (grains leaving per avalanche)")
    ax.set_ylabel("P(J): probability per unit J of an outflow event")
    ax.set_title(f"Fig. 6: L = {st['L']}, periodic sides, sigma_c = 8 (inset: 8 and 4); "
                 f"{_grains(st)} per point", fontsize=10)
    _legend_outside(ax)
    _floor(ax, plotted)
    return _save(fig, path)


# --- Fig. 8 ------------------------------------------------------------------------------

def fig8(data, plan, path):
    f = data["fig8"]
    mus = sorted(f)  # top to bottom: 0.3, 0.4, 0.7, 1 (the paper: bottom to top 1, 0.7, 0.4, 0.3)
    fig, axes = plt.subplots(len(mus), 1, figsize=(8, 2.3 * len(mus)), dpi=FIG_DPI, sharex=True,
                             constrained_layout=True)
    t0 = 40
    for ax, m in zip(np.atleast_1d(axes), mus):
        s, late = f[m]["series"], f[m]["late"]
        t = s.t / 1000.0
        ax.plot(t, s.J, lw=0.7, color="C0", label="J(t), mean over 1000 grains")
        tl = np.array([t0, t.max()])
        mean, slope = late.mean.value, late.slope.value
        ax.plot(tl, mean + slope * (tl * 1000 - late.t.mean()), "--", color="C3", lw=1.4,
                label=f"fit for t > {t0}: mean {mean:.4f} +- {late.mean.stat:.4f}")
        ref = paper.FIG8_MEANS.get(m)
        if ref is not None:
            ax.plot(tl, [ref, ref], ":", color="k", lw=1.2, label=f"paper's mean {ref}")
        ax.axhline(1.0, color="0.6", lw=0.6)
        ax.set_ylabel("J(t)")
        ax.set_title(f"mu0 = {m}: slope {slope * 1000:.1e} +- {late.slope.stat * 1000:.0e} per 1000 grains"
                     + (f"; paper: mean {ref}" if ref else ""), fontsize=9)
        ax.legend(fontsize=LEGEND - 1, loc="upper right", ncol=3, frameon=False)
        lo, hi = np.percentile(s.J, [0.5, 99.5])
        pad = 0.35 * (hi - lo)
        ax.set_ylim(lo - 0.1 * pad, hi + pad)  # headroom for the legend above the data
    st = f[mus[0]]["stats"]
    np.atleast_1d(axes)[-1].set_xlabel("t (thousands of driven grains)")
    fig.suptitle(f"Fig. 8: outflow current, L = {st['L']}, periodic sides; {_grains(st)} per mu0", fontsize=11)
    return _save(fig, path)


# --- the mean slope -------------------------------------------------------------------------

def slope(data, plan, path):
    f = data["slope"]
    mus = sorted(f)
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=FIG_DPI, constrained_layout=True)
    ax.errorbar(mus, [f[m]["slope"].value for m in mus], [f[m]["slope"].stat for m in mus], fmt="o-",
                label="mean slope of the final states")
    ax.axhline(paper.SIGMA_C, ls="--", color="k", lw=0.8, label="sigma_c (the paper's limit)")
    ax.axhline(paper.SIGMA_C - 1, ls=":", color="k", lw=0.8, label="sigma_c - 1 (steepest stable slope)")
    ax.set_yscale("log")
    ax.set_xlabel("mu0")
    ax.set_ylabel("mean slope h(i, j) - h(i+1, j±)")
    st = f[mus[0]]["stats"]
    ax.set_title(f"Mean slope: L = {st['L']}, periodic sides, sigma_c = 8; {_grains(st)} after the transient",
                 fontsize=10)
    ax.legend(fontsize=LEGEND, loc="center right")
    return _save(fig, path)


# --- error against run time -----------------------------------------------------------------

def convergence(data, plan, path):
    c = data["conv"]
    panels = [("duration", "|tau_t - 3/2| (automatic window)"), ("size", "|tau_s - 4/3| (automatic window)"),
              ("height", "|mean height - 1/2|"), ("moved", "|<grains moved per grain> - L|")]
    fig, axes = plt.subplots(3, 2, figsize=(11, 12), dpi=FIG_DPI, constrained_layout=True)
    axes = axes.ravel()
    for ax, (key, label) in zip(axes, panels):
        for k, (L, rows) in enumerate(sorted(c["L"].items())):
            rows = [r for r in rows if key in r]
            if not rows:
                continue
            s = np.array([r["seconds"] for r in rows])
            e = np.array([r[key]["error"] for r in rows])
            st = np.array([r[key]["stat"] for r in rows])
            ax.loglog(s, e, "o-", color=f"C{k}", ms=4, label=f"L = {L}: |estimate - exact|")
            ax.fill_between(s, np.maximum(e - st, e * 0.05), e + st, color=f"C{k}", alpha=0.2, lw=0,
                            label=f"L = {L}: ± stat error")
            ax.loglog(s, st, ":", color=f"C{k}", lw=1.2, label=f"L = {L}: stat error alone")
        first = min((r for rows in c["L"].values() for r in rows if key in r), key=lambda r: r["seconds"],
                    default=None)
        if first is not None:
            s = np.geomspace(first["seconds"], max(r["seconds"] for rows in c["L"].values() for r in rows), 10)
            ax.loglog(s, first[key]["stat"] * np.sqrt(first["seconds"] / s), "k--", lw=0.9, label="∝ 1/√time")
        ax.set_xlabel("wall seconds of recording (1 thread)")
        ax.set_ylabel(label)
        ax.set_title(f"mu0 = 1 (exact), periodic sides: {label}", fontsize=9)
    ax = axes[4]
    rows = c.get("mu0_04", [])
    if rows:
        s = np.array([r["seconds"] for r in rows])
        ax.loglog(s, [r["stat"] for r in rows], "o-", color="C4", label="stat error of tau_t")
        ax.loglog(s, rows[0]["stat"] * np.sqrt(s[0] / s), "k--", lw=0.9, label="∝ 1/√time")
        ax.set_xlabel("wall seconds of recording (1 thread)")
        ax.set_ylabel("stat error of tau_t")
        ax.set_title(f"mu0 = 0.4, L = {c['L04']}, open sides: statistical error of tau_t (automatic window)",
                     fontsize=9)
        ax.legend(fontsize=8, loc="lower left")
    axes[5].axis("off")
    handles, labels = axes[0].get_legend_handles_labels()
    axes[5].legend(handles, labels, loc="lower left", fontsize=8, ncol=2, frameon=False)  # one legend for all
    axes[5].text(0.0, 1.0, "Points: |estimate - exact| after that much recording.\n"
                            "Band: ± its statistical error; dotted: the statistical\n"
                            "error alone, which falls as 1/√time (dashed).\n\n"
                            "While the points lie inside their band, statistics\n"
                            "dominate. Where they flatten above the dotted line,\n"
                            "the finite-size bias of that L dominates: a longer\n"
                            "run no longer helps, a larger L does.\n\n"
                            "Mean height and grains moved need no window; the\n"
                            "height's stat error stays flat while the run is short\n"
                            "against the pile's memory (about L x L grains).", fontsize=10, va="top")
    fig.suptitle(f"Error against run time on this machine: {c['machine']}", fontsize=11)
    return _save(fig, path)


DRAW = {"fig1.png": fig1, "fig2.png": fig2, "fig3.png": fig3, "fig4.png": fig4, "fig5.png": fig5,
        "fig6.png": fig6, "fig7.png": fig7, "fig8.png": fig8, "slope_vs_mu0.png": slope,
        "convergence.png": convergence}


def draw(name, data, plan, path) -> list:
    """Draw one output; returns what each of its axes shows (`_axes_summary`)."""
    return DRAW[name](data, plan, path)
