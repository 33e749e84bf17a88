"""Fig. 6: distribution of the outflow current P(J) at L=48, periodic sides, for
mu0 = 1, 0.8, 0.6, 0.4, 0.2; inset: the mean interval (in driven grains)
between outflow events against mu0, for sigma_c = 8 and 4.

    python scripts/fig6.py [--grains 400000] [--mu0 ...]

An outflow event is a grain whose avalanche puts at least one grain into the
bottom sink (J > 0).  The paper finds the intervals growing exponentially as
mu0 falls; the inset has a logarithmic y axis to show it.
"""
from _figures import np, parser, plt, run_grid, save

from taichi_slides.analysis import log_binned_density


def mean_interval(J):
    """Mean number of grains between successive outflow events, over replicas."""
    gaps = [np.diff(np.flatnonzero(row > 0)) for row in J]
    gaps = np.concatenate([g for g in gaps if g.size])
    return gaps.mean() if gaps.size else np.nan


def main():
    p = parser(__doc__, grains=400_000)
    p.add_argument("--mu0", type=float, nargs="+", default=[1.0, 0.8, 0.6, 0.4, 0.2])
    p.add_argument("--L", type=int, default=48)
    a = p.parse_args()
    mu = ",".join(map(str, a.mu0))
    runs = run_grid(a, "fig6", [f"mu0={mu}", "sigma_c=8,4", f"L={a.L}"], "fig6")
    fig, ax = plt.subplots(figsize=(6, 5), dpi=120, constrained_layout=True)
    inset = ax.inset_axes([0.12, 0.1, 0.36, 0.33])
    intervals = {8: [], 4: []}
    for d in runs:
        J = d.records["outflow_bottom"] + d.records["outflow_side"]
        intervals[d.model.sigma_c].append((d.model.mu0, mean_interval(J)))
        if d.model.sigma_c == 8:
            x, P = log_binned_density(J.ravel())
            ax.loglog(x, P, "o-", ms=2, label=f"mu0={d.model.mu0}")
    for sigma_c, marker in [(8, "^"), (4, "v")]:
        pts = sorted(intervals[sigma_c])
        inset.semilogy([m for m, _ in pts], [v for _, v in pts], marker + "-", ms=4,
                       mfc="none" if sigma_c == 8 else None, label=f"sigma_c={sigma_c}")
        print(f"sigma_c={sigma_c}: mean interval between outflow events " +
              ", ".join(f"mu0={m}: {v:.2f}" for m, v in pts))
    inset.set_xlabel("mu0", fontsize=7)
    inset.set_ylabel("mean interval", fontsize=7)
    inset.tick_params(labelsize=6)
    inset.legend(fontsize=6)
    ax.set_xlabel("outflow current J")
    ax.set_ylabel("P(J)")
    ax.set_title(f"Fig. 6: L={a.L}, periodic, sigma_c=8")
    ax.legend(fontsize=7, loc="upper right")
    save(fig, a, "fig6.png")


if __name__ == "__main__":
    main()
