"""Fig. 8: the outflow current J(t), averaged over windows of 1000 grains, at L=54,
periodic sides, for mu0 = 1, 0.7, 0.4, 0.3, with the mean from a linear fit of
the data for t > 40 (t in thousands of grains), as in the paper.

    python scripts/fig8.py [--grains 200000] [--mu0 1 0.7 0.4 0.3]

The paper's means: 0.9972, 1.0004, 0.9935, 0.9892 (slopes below 1e-5).
"""
from _figures import np, parser, plt, run_grid, save

PAPER = {1.0: 0.9972, 0.7: 1.0004, 0.4: 0.9935, 0.3: 0.9892}


def main():
    p = parser(__doc__, grains=200_000, replicas=1)
    p.add_argument("--mu0", type=float, nargs="+", default=[1.0, 0.7, 0.4, 0.3])
    p.add_argument("--L", type=int, default=54)
    p.add_argument("--window", type=int, default=1000)
    a = p.parse_args()
    runs = run_grid(a, "fig8", [f"mu0={','.join(map(str, a.mu0))}", f"L={a.L}"], "fig8")
    runs.sort(key=lambda d: -d.model.mu0)
    fig, axes = plt.subplots(len(runs), 1, figsize=(7, 2 * len(runs)), dpi=120, sharex=True,
                             constrained_layout=True)
    for ax, d in zip(np.atleast_1d(axes)[::-1], runs):  # mu0 = 1 at the bottom, as in the paper
        J = (d.records["outflow_bottom"] + d.records["outflow_side"])[0]
        n = J.size // a.window
        Jt = J[: n * a.window].reshape(n, a.window).mean(axis=1)
        t = np.arange(1, n + 1)
        late = t > 40
        slope, mean = np.polyfit(t[late] - t[late].mean(), Jt[late], 1) if late.sum() > 2 else (np.nan, Jt.mean())
        ax.plot(t, Jt, lw=0.6)
        ax.axhline(mean, ls="--", color="k", lw=0.8)
        ref = PAPER.get(d.model.mu0)
        ax.set_ylabel("J(t)")
        ax.set_title(f"mu0={d.model.mu0}: mean {mean:.4f}, slope {slope:.1e}"
                     + (f" (paper {ref})" if ref else ""), fontsize=8)
        print(f"mu0={d.model.mu0}: mean J for t > 40: {mean:.4f} (slope {slope:.2e} per 1000 grains)"
              + (f"; paper {ref}" if ref else ""))
    np.atleast_1d(axes)[-1].set_xlabel(f"t ({a.window} grains)")
    save(fig, a, "fig8.png")


if __name__ == "__main__":
    main()
