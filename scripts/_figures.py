"""Shared plumbing of the figure scripts: run a grid of scenes, read the files, draw."""
import argparse
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402,F401  (re-exported for the scripts)
import numpy as np  # noqa: E402

from taichi_slides.analysis import avalanches, cumulative  # noqa: E402
from taichi_slides.recorder import read_run  # noqa: E402
from taichi_slides.sweep import SweepFailed, sweep  # noqa: E402


def parser(doc, grains, replicas=2):
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grains", type=int, default=grains, help="recorded grains per replica and run")
    p.add_argument("--replicas", type=int, default=replicas)
    p.add_argument("--dir", default="runs", help="folder of the run files (reused when complete)")
    p.add_argument("--workers", type=int, default=2, help="parallel runs (Dask); 0: one after the other")
    p.add_argument("--scheduler", help="a Dask scheduler address, to run on a cluster")
    p.add_argument("--media", default="media", help="folder of the figures")
    return p


def run_grid(args, scene, axes, subdir, extra=()):
    """One run per point of the grid `axes` (['mu0=1,0.5', ...]); returns the RunData, in order."""
    flags = ["--grains", str(args.grains), "--replicas", str(args.replicas), *extra]
    try:  # the sweep gives each run its share of the cores and reuses only matching files
        paths = sweep(scene, axes, os.path.join(args.dir, subdir), extra=flags,
                      scheduler=args.scheduler, workers=args.workers)
    except SweepFailed as exc:
        raise SystemExit(str(exc)) from None
    return [read_run(p) for p in paths]


def pooled(data, name, avalanches_only=True):
    """All replicas' values of one observable (of avalanches only, by default)."""
    v = data.records[name].ravel()
    return v[avalanches(data.records).ravel()] if avalanches_only and "size" in data.records else v


def plot_cumulative(ax, values, **kw):
    x, P = cumulative(values)
    ax.loglog(x, P, drawstyle="steps-post", **kw)
    return x, P


def save(fig, args, name):
    os.makedirs(args.media, exist_ok=True)
    path = os.path.join(args.media, name)
    fig.savefig(path)
    plt.close(fig)
    print(f"wrote {path}")


def window(L, kind):
    """Fit windows of the 'large avalanches' (above the crossover, below the cutoff)."""
    return {"t": (max(4, L // 8), L // 2), "s": (L, int(L ** 1.5 / 2)), "n": (L, int(L ** 1.5 / 2)),
            "t_small": (2, max(3, L // 16)), "s_small": (2, max(3, L // 8))}[kind]


__all__ = ["np", "plt", "parser", "run_grid", "pooled", "plot_cumulative", "save", "window"]
