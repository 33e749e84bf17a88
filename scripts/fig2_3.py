"""Figs. 2 and 3: integrated distributions of duration P(t), size D(s) and mass D(n)
at L=128, open sides, for several mu0, with the exponents of large avalanches
(tau_X - 1 against mu0, the insets) and of small ones.

    python scripts/fig2_3.py [--L 128] [--grains 400000] [--mu0 1 0.9 0.8 0.7 0.6 0.5 0.4]

Writes media/fig2.png, media/fig3.png and media/exponents.txt.  Fits: cumulative
slopes (analysis.fit_cumulative) on [L/8, L/2] for t and [L, L^1.5/2] for s and
n (large avalanches), [2, L/16] and [2, L/8] (small ones); errors are block
bootstraps (statistical only: the window choice adds a systematic shift).
"""
from _figures import parser, plt, plot_cumulative, pooled, run_grid, save, window

from taichi_slides.analysis import fit_cumulative

PAPER_04 = {"t": 1.253, "s": 1.202, "n": 1.190, "t_small": 1.92, "s_small": 1.67}


def main():
    p = parser(__doc__, grains=400_000)
    p.add_argument("--L", type=int, default=128)
    p.add_argument("--mu0", type=float, nargs="+", default=[1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4])
    a = p.parse_args()
    runs = run_grid(a, "fig2", [f"mu0={','.join(map(str, a.mu0))}", f"L={a.L}"], "fig2")
    fits = {}
    fig2, ax2 = plt.subplots(figsize=(6, 5), dpi=120, constrained_layout=True)
    fig3, (ax_n, ax_s) = plt.subplots(2, 1, figsize=(6, 8), dpi=120, constrained_layout=True)
    for d in runs:
        mu0 = d.model.mu0
        t, s, n = pooled(d, "duration"), pooled(d, "size"), pooled(d, "mass")
        plot_cumulative(ax2, t, label=f"mu0={mu0}")
        plot_cumulative(ax_s, s, label=f"mu0={mu0}")
        plot_cumulative(ax_n, n, label=f"mu0={mu0}")
        fits[mu0] = {k: fit_cumulative(v, *window(a.L, w))
                     for k, v, w in [("t", t, "t"), ("s", s, "s"), ("n", n, "n"),
                                     ("t_small", t, "t_small"), ("s_small", s, "s_small")]}
    for ax, name in [(ax2, "P(t)"), (ax_s, "D(s)"), (ax_n, "D(n)")]:
        ax.set_ylabel(name)
        ax.legend(fontsize=7)
    ax2.set_xlabel("duration t")
    ax_s.set_xlabel("size s")
    ax_n.set_xlabel("mass n")
    mus = sorted(fits)
    for ax, keys in [(ax2, ["t"]), (ax_s, ["s"]), (ax_n, ["n"])]:
        inset = ax.inset_axes([0.08, 0.08, 0.35, 0.3])
        for k in keys:
            inset.errorbar(mus, [fits[m][k].tau - 1 for m in mus], [fits[m][k].error for m in mus],
                           fmt="o-", ms=3)
        inset.set_xlabel("mu0", fontsize=7)
        inset.set_ylabel(f"tau_{keys[0]} - 1", fontsize=7)
        inset.tick_params(labelsize=6)
    ax2.set_title(f"Fig. 2: L={a.L}, open sides")
    ax_n.set_title(f"Fig. 3: L={a.L}, open sides")
    save(fig2, a, "fig2.png")
    save(fig3, a, "fig3.png")
    lines = [f"L={a.L}, {a.replicas} x {a.grains} grains per mu0; tau from cumulative fits (+- bootstrap)",
             f"{'mu0':>5s} " + " ".join(f"{k:>16s}" for k in ["t", "s", "n", "t_small", "s_small"])]
    for m in mus:
        lines.append(f"{m:5.2f} " + " ".join(f"{fits[m][k].tau:8.3f} +-{fits[m][k].error:5.3f}"
                                             for k in ["t", "s", "n", "t_small", "s_small"]))
    lines.append("paper, mu0=0.4: " + ", ".join(f"tau_{k}={v}" for k, v in PAPER_04.items()))
    text = "\n".join(lines)
    print(text)
    with open(f"{a.media}/exponents.txt", "w") as fh:
        fh.write(text + "\n")


if __name__ == "__main__":
    main()
