"""The pile itself: mean height and slope of final states, and the mean height over a
run, which conservation fixes from the outflow and the final state."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .bootstrap import BLOCKS, BOOTSTRAP, SEED, AnalysisError, Estimate, _as_chains, mean_per_grain


def _downward_tables(L: int, W: int, periodic: bool) -> tuple[np.ndarray, np.ndarray]:
    """Downward (left, right) neighbour of each site s = i*W + j as a site index, or -1 for a
    sink (MODEL.md; the same tables as `lattice.build_neighbours`)."""
    i, j = np.divmod(np.arange(L * W), W)
    odd = i % 2
    out = []
    for jj in (j - 1 + odd, j + odd):
        t = (i + 1) * W + (jj % W if periodic else jj)
        if not periodic:
            t = np.where((jj >= 0) & (jj < W), t, -1)
        out.append(np.where(i == L - 1, -1, t))
    return out[0], out[1]


def state_means(heights: np.ndarray, periodic: bool) -> tuple[Estimate, Estimate]:
    """Mean height and mean slope of final states (chains, L, W).

    The slope is h - h_nb averaged over every site and both of its downward
    neighbours (MODEL.md's lattice, sinks read 0, so open sides count their side
    sinks); each average is per chain, the error the spread between chains.
    """
    h = np.asarray(heights, np.float64)
    if h.ndim == 2:
        h = h[None]
    R, L, W = h.shape
    left, right = _downward_tables(L, W, periodic)
    flat = np.concatenate([h.reshape(R, -1), np.zeros((R, 1))], axis=1)   # index -1 reads the sink's 0
    slope = ((flat[:, :-1] - flat[:, left]) + (flat[:, :-1] - flat[:, right])).mean(axis=1) / 2
    height = h.reshape(R, -1).mean(axis=1)

    def est(per_chain):
        err = per_chain.std(ddof=1) / np.sqrt(R) if R > 1 else np.nan
        return Estimate(float(per_chain.mean()), float(err), 0.0)
    return est(height), est(slope)


def time_mean_height(current_chains: Sequence[np.ndarray], final_heights: np.ndarray,
                     first: int | None = None, blocks: int = BLOCKS, replicates: int = BOOTSTRAP,
                     seed: int = SEED) -> Estimate:
    """Mean height per site averaged over the grains of a run, from its outflow alone.

    Conservation (MODEL.md) fixes the content after grain g of a chain of N:
    C_g = C_N - (N - g) + sum_{g' > g} J_g', with C_N from the final state; so
    the whole time series of the mean height follows exactly from J and the
    final heights.  `first`: average over the first `first` grains only (a
    prefix of the run, for error-against-run-time studies).
    """
    chains = _as_chains(current_chains)
    h = np.asarray(final_heights)
    if h.ndim == 2:
        h = h[None]
    if h.shape[0] != len(chains):
        raise AnalysisError(f"{len(chains)} outflow chains but {h.shape[0]} final states")
    sites = h.shape[1] * h.shape[2]
    series = []
    for c, hh in zip(chains, h):
        after = np.concatenate([np.cumsum(c[::-1])[::-1][1:], [0]])   # sum of J after grain g
        N = c.size
        content = hh.sum() - (N - 1 - np.arange(N)) + after          # C_g, g = 0 .. N-1
        series.append((content / sites)[:first] if first is not None else content / sites)
    return mean_per_grain(series, blocks, replicates, seed)
