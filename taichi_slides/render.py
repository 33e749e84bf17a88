"""Pictures from run data: gray-scale toppling maps (Fig. 1) and GIF movies.

Headless: matplotlib's Agg backend, imageio for GIFs.  Inputs are NumPy arrays
(from `recorder.read_run` or an engine); nothing here simulates.

The lattice is a brick array (odd rows shifted half a cell), so each site is
drawn as two pixels wide and odd rows are offset by one pixel.  As in the
paper, transport runs from left to right.
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import imageio.v2 as imageio  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import BoundaryNorm, ListedColormap  # noqa: E402

# Fig. 1: untoppled white, then 1, 2, 3 and >= 4 topplings in darkening grays.
TOPPLING_COLORS = ["#ffffff", "#c8c8c8", "#909090", "#505050", "#000000"]
TOPPLING_LABELS = ["0", "1", "2", "3", "≥4"]


def brick_image(values: np.ndarray) -> np.ndarray:
    """(L, W) site values -> (W*2+1, L) pixels: rows of the lattice become columns."""
    L, W = values.shape
    img = np.zeros((L, 2 * W + 1), dtype=values.dtype)
    for parity in (0, 1):
        rows = values[parity::2]
        img[parity::2, parity:parity + 2 * W:2] = rows
        img[parity::2, parity + 1:parity + 2 * W:2] = rows
    return img.T  # transport (row index) along x


def toppling_levels(count: np.ndarray) -> np.ndarray:
    """Map toppling counts to the five gray levels 0, 1, 2, 3, >=4."""
    return np.minimum(np.asarray(count), 4)


def toppling_map_figure(count: np.ndarray, title: str = "", ax=None):
    """A Fig. 1 style map of one avalanche's toppling counts, shape (L, W)."""
    if ax is None:
        L, W = count.shape
        fig, ax = plt.subplots(figsize=(min(12, 2 + L / 12), min(8, 1 + W / 12)), dpi=120)
    else:
        fig = ax.figure
    cmap = ListedColormap(TOPPLING_COLORS)
    norm = BoundaryNorm(np.arange(-0.5, 5.5), cmap.N)
    im = ax.imshow(brick_image(toppling_levels(count)), cmap=cmap, norm=norm, interpolation="nearest",
                   aspect="auto", origin="lower", extent=(0, count.shape[0], 0, count.shape[1]))
    ax.set_xlabel("row i (transport →)")
    ax.set_ylabel("column j")
    if title:
        ax.set_title(title)
    cbar = fig.colorbar(im, ax=ax, ticks=range(5), fraction=0.03, pad=0.02)
    cbar.ax.set_yticklabels(TOPPLING_LABELS)
    cbar.set_label("topplings per site")
    return fig


def save_figure(fig, path: str) -> None:
    fig.savefig(path)
    plt.close(fig)


def frame_rgb(count: np.ndarray, active: np.ndarray | None = None, scale: int = 3) -> np.ndarray:
    """One movie frame (uint8 RGB): toppling levels so far, sites toppling now in red."""
    gray = np.array([int(c[1:3], 16) for c in TOPPLING_COLORS], dtype=np.uint8)
    img = gray[brick_image(toppling_levels(count))]
    rgb = np.repeat(img[:, :, None], 3, axis=2)
    if active is not None:
        hot = brick_image(np.asarray(active) > 0)
        rgb[hot] = (220, 30, 30)
    rgb = rgb[::-1]  # origin lower, as in the PNG maps
    # a site is two pixels tall (brick offset) and one wide: widen to keep it square
    return np.kron(rgb, np.ones((scale, 2 * scale, 1), dtype=np.uint8))


def write_gif(frames: list[np.ndarray], path: str, fps: float = 12.0) -> None:
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    # imageio's pillow plugin takes the frame duration in milliseconds
    imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)


def main(argv=None) -> int:
    """python -m taichi_slides.render FILE.h5 [--out PATH]: a GIF of a movie run's
    frames, or a PNG of the largest avalanche map of a run stored with maps."""
    import argparse
    import sys

    from .recorder import RunFileError, read_run
    p = argparse.ArgumentParser(prog="python -m taichi_slides.render", description=main.__doc__)
    p.add_argument("file")
    p.add_argument("--out", help="output image (default: FILE with .gif or .png)")
    p.add_argument("--fps", type=float, default=15.0)
    a = p.parse_args(argv)
    if not a.fps > 0:
        print(f"render: error: --fps must be > 0, got {a.fps}", file=sys.stderr)
        return 2
    try:
        d = read_run(a.file, records=False)
    except RunFileError as exc:
        print(f"render: error: {exc}", file=sys.stderr)
        return 2
    stem = a.file[:-3] if a.file.endswith(".h5") else a.file
    if d.frames:
        out = a.out or stem + ".gif"
        images = [frame_rgb(c, t) for c, t in zip(d.frames["count"], d.frames["toppling"])]
        write_gif(images + [images[-1]] * int(a.fps), out, fps=a.fps)
        rec = d.frames["record"]
        print(f"{out}: grain {d.frames['grain']} of replica {d.frames['replica']}, "
              f"{len(images)} steps, size {rec['size']}, mass {rec['mass']}")
    elif d.maps:
        out = a.out or stem + ".png"
        r = int(np.argmax(d.maps["size"]))
        count = d.maps["count"][r]
        title = (f"L={d.model.L}, mu0={d.model.mu0}: size {int(d.maps['size'][r])}, "
                 f"mass {int(count.sum())}, grain {int(d.maps['grain'][r])}")
        save_figure(toppling_map_figure(count, title=title), out)
        print(f"{out}: the largest avalanche of replica {r}")
    else:
        print(f"render: error: {a.file} holds neither frames (--scene movie) nor maps (--maps)",
              file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
