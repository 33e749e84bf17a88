"""Animated GIF of one large avalanche, step by step (media/avalanche.gif).

    python scripts/movie.py [--L 64] [--mu0 0.6] [--out media/avalanche.gif]

The fast engine finds the largest of --search grains after a transient; the
dense stepper replays it one synchronous step per frame.  Gray levels: sites
toppled 1, 2, 3, >= 4 times so far; red: sites toppling in that step.
"""
import argparse

from taichi_slides import ModelConfig, runtime
from taichi_slides.render import frame_rgb, write_gif
from taichi_slides.replay import largest_avalanche_frames


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--L", type=int, default=64)
    p.add_argument("--mu0", type=float, default=0.6)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--transient", type=int, default=20_000)
    p.add_argument("--search", type=int, default=20_000)
    p.add_argument("--fps", type=float, default=15)
    p.add_argument("--out", default="media/avalanche.gif")
    a = p.parse_args()
    runtime.init("cpu")
    cfg = ModelConfig(L=a.L, mu0=a.mu0)
    frames, record, grain = largest_avalanche_frames(cfg, a.seed, a.transient, a.search)
    images = [frame_rgb(count, now) for count, now in frames]
    images += [images[-1]] * int(a.fps)  # hold the last frame for a second
    write_gif(images, a.out, fps=a.fps)
    print(f"grain {grain}: {record}; {len(frames)} steps -> {a.out}")


if __name__ == "__main__":
    main()
