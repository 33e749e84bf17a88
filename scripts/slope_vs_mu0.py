"""The mean slope of the pile against mu0 (media/slope_vs_mu0.png).

    python scripts/slope_vs_mu0.py [--L 48] [--grains 400000] [--mu0 0 0.02 0.05 0.1 0.2 0.3 0.4 0.6 1]

The paper: "a substantial growth of the average slope occurs only for mu0 < 0.2,
reaching the value sigma_c at mu0 -> 0".  Each run (periodic sides, so only the
bottom drains the pile) drives its transient and --grains more grains, storing
no tables, only the final state.  The slope is the mean height difference
between successive rows, sum over the two downward links / 2, averaged over
the lattice and the replicas; its error is the spread between replicas.
"""
from _figures import np, parser, plt, run_grid, save

from taichi_slides.lattice import down_heights


def mean_slope(heights, config):
    """Per replica: mean over sites of h(i, j) - (h_left + h_right) / 2 over the two
    downward neighbours of the lattice (taichi_slides.lattice), sinks at height 0."""
    left, right = down_heights(heights, config)
    return (heights - (left + right) / 2).mean(axis=(1, 2))


def main():
    p = parser(__doc__, grains=400_000, replicas=4)
    p.add_argument("--L", type=int, default=48)
    p.add_argument("--sigma-c", type=int, default=8)
    p.add_argument("--mu0", type=float, nargs="+", default=[0, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.6, 1])
    a = p.parse_args()
    runs = run_grid(a, "default", [f"mu0={','.join(map(str, a.mu0))}", f"L={a.L}",
                                   f"sigma_c={a.sigma_c}"], "slope",
                    extra=["--boundary", "periodic", "--record", "none"])
    rows = []
    for d in sorted(runs, key=lambda d: d.model.mu0):
        s = mean_slope(d.state["heights"], d.model)
        rows.append((d.model.mu0, s.mean(), s.std(ddof=1) / np.sqrt(s.size) if s.size > 1 else 0.0,
                     d.transient.get("settled", False)))
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120, constrained_layout=True)
    mu, sl, err, _ = map(np.array, zip(*rows))
    ax.errorbar(mu, sl, err, fmt="o-")
    ax.axhline(a.sigma_c, ls="--", color="k", lw=0.8, label="sigma_c")
    ax.set_xlabel("mu0")
    ax.set_ylabel("mean slope")
    ax.set_yscale("log")
    ax.set_title(f"L={a.L}, periodic, sigma_c={a.sigma_c}")
    ax.legend()
    save(fig, a, "slope_vs_mu0.png")
    for m, s, e, settled in rows:
        print(f"mu0={m:5.2f}: mean slope {s:7.3f} +- {e:.3f}" + ("" if settled else "  (transient not settled)"))


if __name__ == "__main__":
    main()
