"""Lattice geometry (docs/MODEL.md, "Lattice"): neighbour tables of the brick array.

Sites are numbered `s = i * W + j`.  The tables are plain NumPy arrays, built
once per config and copied into Taichi fields by the engines, so no kernel
divides by W or branches on the boundary type.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import ModelConfig

BOTTOM_SINK = -1   # a downward neighbour below row L-1
SIDE_SINK = -2     # a downward neighbour outside 0..W-1 with open sides
NO_SITE = -1       # an upward neighbour that does not exist


@dataclass(frozen=True)
class Neighbours:
    """Index tables, each shaped (L*W,), dtype int32.

    down_left/down_right: site index, BOTTOM_SINK or SIDE_SINK.
    up_a/up_b: the sites that feed this one (NO_SITE where absent).  With
    periodic W = 1 both entries name the same site, which is harmless.
    row: the row index i of each site.
    """

    down_left: np.ndarray
    down_right: np.ndarray
    up_a: np.ndarray
    up_b: np.ndarray
    row: np.ndarray


def build_neighbours(config: ModelConfig) -> Neighbours:
    L, W, periodic = config.L, config.W, config.boundary == "periodic"
    i, j = np.divmod(np.arange(L * W, dtype=np.int64), W)
    odd = i % 2
    tables = []
    # Downward (left, right): even rows (j-1, j), odd rows (j, j+1).
    for jj in (j - 1 + odd, j + odd):
        if periodic:
            t = (i + 1) * W + jj % W
        else:
            t = np.where((jj >= 0) & (jj < W), (i + 1) * W + jj, SIDE_SINK)
        tables.append(np.where(i == L - 1, BOTTOM_SINK, t))
    # Upward: the sites of row i-1 that feed (i, j): even rows (j-1, j), odd rows (j, j+1).
    for jj in (j - 1 + odd, j + odd):
        if periodic:
            t = (i - 1) * W + jj % W
        else:
            t = np.where((jj >= 0) & (jj < W), (i - 1) * W + jj, NO_SITE)
        tables.append(np.where(i == 0, NO_SITE, t))
    down_left, down_right, up_a, up_b = (t.astype(np.int32) for t in tables)
    nb = Neighbours(down_left, down_right, up_a, up_b, i.astype(np.int32))
    _check_consistent(nb)
    return nb


def _check_consistent(nb: Neighbours) -> None:
    """Every upward link is the reverse of a downward link, and vice versa."""
    n = nb.row.size
    down = {(int(u), int(s)) for u in range(n) for s in (nb.down_left[u], nb.down_right[u]) if s >= 0} \
        if n <= 4096 else None
    for up in (nb.up_a, nb.up_b):
        s = np.flatnonzero(up != NO_SITE)
        u = up[s]
        if not np.all((nb.down_left[u] == s) | (nb.down_right[u] == s)):
            raise AssertionError("neighbour tables disagree: an upward link has no downward twin")
    if down is not None:
        ups = {(int(u), s) for s in range(n) for u in (nb.up_a[s], nb.up_b[s]) if u != NO_SITE}
        if ups != down:
            raise AssertionError("neighbour tables disagree: a downward link has no upward twin")


def down_heights(heights: np.ndarray, config: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
    """Heights of each site's left and right downward neighbours (a sink reads 0), shaped
    like `heights` ((L, W) or (replicas, L, W)): the geometry of rule (ii), for any boundary."""
    nb = build_neighbours(config)
    shape = np.shape(heights)
    h = np.asarray(heights).reshape(-1, config.sites).astype(np.int64)
    padded = np.concatenate([h, np.zeros((h.shape[0], 1), np.int64)], axis=1)  # index `sites` -> 0
    return tuple(padded[:, np.where(down < 0, config.sites, down)].reshape(shape)
                 for down in (nb.down_left, nb.down_right))


# Whole-lattice checks work in slabs of about this many sites (int64 temporaries), so that
# they add a few MiB to a run, not tens of bytes per site.
SLAB_SITES = 1 << 18


def _down_columns(i0: int, i1: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Columns (i1 - i0, W) of the left and right downward neighbours of rows i0 .. i1-1,
    before wrapping or the side sinks: j - 1 + (i odd) and j + (i odd)."""
    odd = (np.arange(i0, i1) % 2)[:, None]
    j = np.arange(W)[None, :]
    return j - 1 + odd, j + odd


def slopes_stable(heights: np.ndarray, config: ModelConfig) -> bool:
    """True if every slope h - h_nb is below sigma_c (scsm: sigma_2; sinks read 0).

    In slabs of rows (SLAB_SITES), with the neighbours by arithmetic: no table, no whole-lattice
    int64 copy."""
    L, W = config.L, config.W
    h = np.asarray(heights).reshape(-1, L, W)
    rows = max(1, SLAB_SITES // max(1, W * h.shape[0]))
    limit = config.stable_slope
    for i0 in range(0, L, rows):
        i1 = min(L, i0 + rows)
        own = h[:, i0:i1].astype(np.int64)
        # the rows below, and a row of zeros below row L-1: the bottom sink comes first
        below = np.zeros((h.shape[0], i1 - i0, W + 2), np.int64)  # columns -1 .. W: side sinks read 0
        below[:, :min(i1, L - 1) - i0, 1:W + 1] = h[:, i0 + 1:min(i1 + 1, L)]
        for cols in _down_columns(i0, i1, W):
            cols = cols % W if config.boundary == "periodic" else cols
            nb = np.take_along_axis(below, np.broadcast_to(cols + 1, own.shape), axis=2)
            if own.size and (own - nb).max() >= limit:
                return False
    return True


def sink_distance(config: ModelConfig) -> np.ndarray:
    """d(x), (L, W) int64: the fewest downward steps from x to a sink (d = 0 for a sink,
    d(x) = 1 + min(d(left), d(right))).  Row L-1 has d = 1; with open sides the side
    sinks make it a roof, not a plane.  Row by row from the bottom, by arithmetic."""
    L, W = config.L, config.W
    d = np.zeros((L, W), np.int64)
    below = np.zeros(W + 2, np.int64)  # the row below, columns -1 .. W (side sinks: 0); the bottom sink: 0
    for i in range(L - 1, -1, -1):
        left, right = (c[0] for c in _down_columns(i, i + 1, W))
        if config.boundary == "periodic":
            left, right = left % W, right % W
        d[i] = 1 + np.minimum(below[left + 1], below[right + 1])
        below[1:W + 1] = d[i]
    return d
