"""Maps of one avalanche: the brick geometry, Fig. 1 toppling maps (matplotlib), and the
exact 16-bit PNG of a count map with its read-back.

Geometry: the lattice is a brick array (odd rows sit half a cell to larger j).
In every picture the row index i (transport) runs left to right and the column
j bottom to top, and a site is twice as wide in pixels as a brick half-cell, so
odd rows sit half a site higher than even rows.
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # headless: pictures are files
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import BoundaryNorm, ListedColormap  # noqa: E402
from PIL import Image  # noqa: E402

# Fig. 1: untoppled white, then 1, 2, 3 and >= 4 topplings in darkening grays.
TOPPLING_COLORS = ["#ffffff", "#c8c8c8", "#909090", "#505050", "#000000"]
TOPPLING_LABELS = ["0", "1", "2", "3", "≥4"]

# --exact PNG (16-bit gray, one site per block x block pixels): the value of a site
# with 0, 1, 2, 3 topplings is Fig. 1's gray (x 257), and count - 4 for count >= 4
# (black to the eye); read back exactly by `read_exact_png`.
EXACT_GRAYS = (65535, 51400, 37008, 20560)
EXACT_MAX_COUNT = EXACT_GRAYS[-1] - 1 + 4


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
        ax.set_title(title, fontsize=9)
    cbar = fig.colorbar(im, ax=ax, ticks=range(5), fraction=0.03, pad=0.02)
    cbar.ax.set_yticklabels(TOPPLING_LABELS)
    cbar.set_label("topplings per site")
    return fig


def save_figure(fig, path: str) -> None:
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def exact_image(count: np.ndarray, block: int = 4) -> np.ndarray:
    """The --exact picture of a count map (L, W): uint16, (W*block + block//2, L*block).

    Site (i, j) fills the block of pixels x = i*block + a, y = (W-1-j)*block + b + o(i),
    0 <= a, b < block, with the brick offset o(i) = block//2 for even i and 0 for odd
    i (odd rows sit half a site higher).  Pixels no site covers are white (65535).
    """
    count = np.asarray(count)
    if count.size and (count.min() < 0 or count.max() > EXACT_MAX_COUNT):
        raise ValueError(f"counts must be in 0 .. {EXACT_MAX_COUNT} for an exact picture")
    L, W = count.shape
    values = np.where(count < 4, np.take(EXACT_GRAYS, np.minimum(count, 3)), count - 4).astype(np.uint16)
    img = np.full((W * block + block // 2, L * block), 65535, np.uint16)
    for parity in (0, 1):
        off = block // 2 if parity == 0 else 0
        rows = values[parity::2][:, ::-1].T  # (W, rows of this parity), j = W-1 on top
        cells = np.kron(rows, np.ones((block, block), np.uint16))
        for n, i in enumerate(range(parity, L, 2)):
            img[off:off + W * block, i * block:(i + 1) * block] = cells[:, n * block:(n + 1) * block]
    return img


def decode_exact(img: np.ndarray, block: int) -> np.ndarray:
    """The count map of an `exact_image`; refuses a picture whose blocks are not uniform."""
    img = np.asarray(img)
    L, W = img.shape[1] // block, (img.shape[0] - block // 2) // block
    if img.ndim != 2 or img.shape != (W * block + block // 2, L * block):
        raise ValueError(f"not an exact picture with {block} x {block} blocks: shape {img.shape}")
    count = np.zeros((L, W), np.int64)
    for i in range(L):
        off = block // 2 if i % 2 == 0 else 0
        col = img[off:off + W * block, i * block:(i + 1) * block].reshape(W, block, block)
        if not np.all(col == col[:, :1, :1]):
            raise ValueError(f"row {i}: a block is not uniform (smoothed or not an exact picture)")
        v = col[::-1, 0, 0].astype(np.int64)  # j = 0 at the bottom
        count[i] = np.select([v == g for g in EXACT_GRAYS], range(4), default=v + 4)
    return count


def write_exact_png(count: np.ndarray, path: str, block: int = 4) -> None:
    Image.fromarray(exact_image(count, block)).save(path, format="PNG")  # 16-bit gray, lossless


def read_exact_png(path: str, block: int = 4) -> np.ndarray:
    with Image.open(path) as im:
        return decode_exact(np.asarray(im).astype(np.int64), block)
