"""Fig. 1: toppling maps of a large avalanche in the scaling region and of an
erosional slide (media/fig1.png), from the `fig1` and `fig1-erosion` scenes.

    python scripts/fig1.py [--L 128] [--grains 100000]

Runs both scenes through `taichi_slides.sweep` (one command-line run each, in
--dir/fig1 and --dir/fig1-erosion; complete files are reused), then draws the
largest avalanche of each.  Like every figure script, it reads files and
never imports Taichi.
"""
import argparse
import os

import matplotlib.pyplot as plt
import numpy as np

from taichi_slides.recorder import read_run
from taichi_slides.render import save_figure, toppling_map_figure
from taichi_slides.sweep import SweepFailed, sweep


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--L", type=int, default=128)
    p.add_argument("--grains", type=int, default=100_000)
    p.add_argument("--dir", default="runs")
    p.add_argument("--out", default="media/fig1.png")
    a = p.parse_args()
    os.makedirs(a.dir, exist_ok=True)
    fig, axes = plt.subplots(2, 1, figsize=(9, 8), dpi=120, constrained_layout=True)
    for ax, scene in zip(axes, ["fig1", "fig1-erosion"]):
        try:
            [path] = sweep(scene, [f"L={a.L}"], os.path.join(a.dir, scene),
                           extra=["--grains", str(a.grains)], workers=0)
        except SweepFailed as exc:
            raise SystemExit(str(exc)) from None
        d = read_run(path)
        r = int(np.argmax(d.maps["size"]))
        count = d.maps["count"][r]
        toppling_map_figure(count, ax=ax, title=(
            f"{scene}: L={d.model.L}, mu0={d.model.mu0}, size {int(d.maps['size'][r])}, "
            f"mass {int(count.sum())}, max {int(count.max())} topplings per site"))
    save_figure(fig, a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
