"""Figs. 4, 5 and 7: distributions of duration P(t), size D(s) and outflow P(J) at
mu0=0.7, open sides, for L = 12, 24, 48, 96, 192, with the multifractal spectra
phi_X(alpha_X) of Eqs. (1)-(2), L0 = X0 = 1/4 (the insets).

    python scripts/fig4_5_7.py [--L 12 24 48 96 192] [--grains 400000]

P(t) and D(s) are the integrated distributions, as in the paper; P(J) is the
density of J > 0 in logarithmic bins.  Curves of all L collapsing onto one
phi(alpha) is the multifractal scaling the paper reports.
"""
from _figures import parser, plt, plot_cumulative, pooled, run_grid, save

from taichi_slides.analysis import log_binned_density, multifractal_spectrum


def main():
    p = parser(__doc__, grains=400_000)
    p.add_argument("--L", type=int, nargs="+", default=[12, 24, 48, 96, 192])
    p.add_argument("--mu0", type=float, default=0.7)
    a = p.parse_args()
    runs = run_grid(a, "fig4", [f"L={','.join(map(str, a.L))}", f"mu0={a.mu0}"], "fig4")
    panels = [("fig4.png", "duration", "t", "P(t)"), ("fig5.png", "size", "s", "D(s)"),
              ("fig7.png", "outflow", "J", "P(J)")]
    for name, key, x_name, y_name in panels:
        fig, ax = plt.subplots(figsize=(6, 5), dpi=120, constrained_layout=True)
        inset = ax.inset_axes([0.1, 0.1, 0.38, 0.35])
        for d in runs:
            L = d.model.L
            if key == "outflow":
                J = d.records["outflow_bottom"] + d.records["outflow_side"]
                x, P = log_binned_density(J.ravel())
                ax.loglog(x, P, "o-", ms=2, label=f"L={L}")
            else:
                x, P = plot_cumulative(ax, pooled(d, key), label=f"L={L}")
            alpha, phi = multifractal_spectrum(x, P, L)
            inset.plot(alpha, phi, ".", ms=2)
        ax.set_xlabel(x_name)
        ax.set_ylabel(y_name)
        ax.set_title(f"mu0={a.mu0}, open sides")
        ax.legend(fontsize=7, loc="upper right")
        inset.set_xlabel(f"alpha_{x_name}", fontsize=7)
        inset.set_ylabel(f"phi_{x_name}", fontsize=7)
        inset.tick_params(labelsize=6)
        save(fig, a, name)


if __name__ == "__main__":
    main()
