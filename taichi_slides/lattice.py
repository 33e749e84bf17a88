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


def slopes_stable(heights: np.ndarray, config: ModelConfig) -> bool:
    """True if every slope h - h_nb is below sigma_c (scsm: sigma_2; sinks read 0)."""
    h = np.asarray(heights).astype(np.int64)
    worst = max(int((h - nb).max(initial=0)) for nb in down_heights(h, config))
    return worst < config.stable_slope


def sink_distance(config: ModelConfig) -> np.ndarray:
    """d(x), (L, W) int64: the fewest downward steps from x to a sink (d = 0 for a sink,
    d(x) = 1 + min(d(left), d(right))).  Row L-1 has d = 1; with open sides the side
    sinks make it a roof, not a plane."""
    nb = build_neighbours(config)
    d = np.zeros(config.sites + 1, np.int64)  # index `sites` stands for every sink (d = 0)
    for i in range(config.L - 1, -1, -1):
        s = np.arange(i * config.W, (i + 1) * config.W)
        left, right = (np.where(t[s] < 0, config.sites, t[s]) for t in (nb.down_left, nb.down_right))
        d[s] = 1 + np.minimum(d[left], d[right])
    return d[:-1].reshape(config.L, config.W)
