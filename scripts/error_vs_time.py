"""Statistical error of a fitted exponent against run time (media/error_vs_time.png).

    python scripts/error_vs_time.py [--L 128] [--mu0 1.0 0.7] [--max-grains 1600000]

For each mu0, one run keeps driving grains (2 replicas on the available
threads); after each doubling of the sample the cumulative duration exponent
tau_t is fitted on [4, L/2] with its block-bootstrap error, and the wall time
is noted.  The error falls as 1/sqrt(time) while the run is long compared
with the correlation of successive avalanches; the printed table is what the
README quotes.
"""
import argparse
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from taichi_slides import ModelConfig, runtime  # noqa: E402
from taichi_slides.analysis import fit_cumulative  # noqa: E402
from taichi_slides.engine import FastEngine  # noqa: E402
from taichi_slides.render import save_figure  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--L", type=int, default=128)
    p.add_argument("--mu0", type=float, nargs="+", default=[1.0, 0.7])
    p.add_argument("--start-grains", type=int, default=25_000)
    p.add_argument("--max-grains", type=int, default=1_600_000)
    p.add_argument("--transient", type=int, default=50_000)
    p.add_argument("--out", default="media/error_vs_time.png")
    a = p.parse_args()
    runtime.init("cpu")
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120, constrained_layout=True)
    print(f"{'mu0':>5s} {'grains':>10s} {'seconds':>8s} {'tau_t':>7s} {'error':>7s}")
    for mu0 in a.mu0:
        cfg = ModelConfig(L=a.L, mu0=mu0, boundary="periodic")
        with FastEngine(cfg, replicas=2, seed=7, batch=8192) as eng:
            eng.initialize("random")
            eng.run(a.transient)
            durations, seconds, rows = [], 0.0, []
            target = a.start_grains
            while target <= a.max_grains:
                t0 = time.perf_counter()
                recs = eng.run(target - sum(d.shape[1] for d in durations) if durations else target)
                seconds += time.perf_counter() - t0
                durations.append(recs["duration"])
                t = np.concatenate(durations, axis=1)
                fit = fit_cumulative(t[t > 0], 4, a.L // 2)
                rows.append((seconds, fit.error))
                print(f"{mu0:5.2f} {2 * target:10d} {seconds:8.2f} {fit.tau:7.4f} {fit.error:7.4f}")
                target *= 2
        s, e = np.array(rows).T
        ax.loglog(s, e, "o-", label=f"mu0 = {mu0}")
    ax.loglog(s, e[0] * np.sqrt(s[0] / s), "k--", lw=0.8, label="∝ 1/√time")
    ax.set_xlabel("run time (s, 2 threads)")
    ax.set_ylabel("error of tau_t (bootstrap)")
    ax.set_title(f"L = {a.L}, periodic, cumulative fit on [4, {a.L // 2}]")
    ax.legend()
    save_figure(fig, a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
