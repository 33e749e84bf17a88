"""Histograms of positive integer events on integer log bins: per bootstrap block
(`block_histogram`, what every estimator sums over) and as a density (`log_binned_density`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from .bootstrap import BLOCKS, AnalysisError, _as_chains, block_index
from .tally import Tally

PER_DECADE = 20        # fine log grid of the histograms (window ends snap to it)


def _even_edges(vmax: int, per_decade: int) -> np.ndarray:
    """Integer log-bin edges 1, 2, then even numbers, ending at vmax + 1.

    Even edges keep as many even as odd integers in each wide bin: outflows
    come in pairs at mu0 = 1, and unequal parity counts would make a density zigzag.
    """
    vmax = max(int(vmax), 1)
    top = np.log10(vmax + 2)
    raw = np.logspace(np.log10(2), top, max(2, int(np.ceil(top * per_decade)) + 1))
    edges = np.unique(np.concatenate([[1, 2], 2 * np.ceil(raw / 2)])).astype(np.int64)
    return np.append(edges[edges <= vmax], vmax + 1)


def _binned_counts(values: np.ndarray | Tally, bins_per_decade: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if isinstance(values, Tally):   # counts of integers: the same numbers as from the events
        pos = values.value > 0
        v, w = values.value[pos], values.count[pos]
    else:
        v = np.asarray(values).ravel()
        v = v[v > 0]
        w = None
    if v.size == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
    n = v.size if w is None else int(w.sum())
    edges = _even_edges(v.max(), bins_per_decade)
    counts = np.bincount(np.searchsorted(edges, v, side="right") - 1, weights=w, minlength=edges.size - 1)
    counts = counts.astype(np.int64)
    centres = np.sqrt(edges[:-1] * (edges[1:] - 1).clip(min=1))
    return centres, counts / np.diff(edges) / n, counts


def log_binned_density(values: np.ndarray | Tally, bins_per_decade: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Probability per integer of positive integer values in logarithmic bins (centres, P)."""
    c, p, counts = _binned_counts(values, bins_per_decade)
    keep = counts > 0
    return c[keep], p[keep]


@dataclass(frozen=True)
class BlockHistogram:
    """Per-block counts and sums of log x in integer log bins [edges[k], edges[k+1])."""

    edges: np.ndarray     # (M + 1,) int64
    counts: np.ndarray    # (B, M)
    sumlog: np.ndarray    # (B, M)

    @property
    def total(self) -> np.ndarray:
        return self.counts.sum(axis=1)


def block_histogram(chains: np.ndarray | Sequence[np.ndarray] | Tally, blocks: int = BLOCKS,
                    extra_edges: Iterable[int] = (), per_decade: int = PER_DECADE,
                    top: int | None = None) -> BlockHistogram:
    """Histogram of positive integer events, one row per bootstrap block; the bins reach
    `top` (default: the largest value).  `chains`: the events of each chain, or their `Tally`;
    the sums run over its (block, value) entries, so any order of arrival gives the same bits."""
    if isinstance(chains, Tally):
        t = chains
        if t.n == 0:
            raise AnalysisError("no events to analyse")
        label, values, B, weights = t.block, t.value, t.B, t.count
    else:
        chains = _as_chains(chains)
        values = np.concatenate(chains) if chains else np.zeros(0, np.int64)
        if values.size == 0:
            raise AnalysisError("no events to analyse")
        label, B = block_index([c.size for c in chains], blocks)
        weights = None
    if values.min() < 1:
        raise AnalysisError("event values must be positive integers")
    vmax = max(int(values.max()), int(top or 0))
    edges = _even_edges(vmax, per_decade)
    extra = [int(e) for e in extra_edges if 1 <= int(e) <= vmax]
    edges = np.unique(np.concatenate([edges, np.asarray(extra, np.int64)])) if extra else edges
    M = edges.size - 1
    idx = label * M + (np.searchsorted(edges, values, side="right") - 1)
    counts = np.bincount(idx, weights=weights, minlength=B * M).reshape(B, M).astype(float)
    logs = np.log(values) if weights is None else weights * np.log(values)
    sumlog = np.bincount(idx, weights=logs, minlength=B * M).reshape(B, M)
    return BlockHistogram(edges, counts, sumlog)


def _tails(counts: np.ndarray) -> np.ndarray:
    """Events >= edges[k] for k = 0 .. M (the last is 0)."""
    c = np.cumsum(counts[..., ::-1], axis=-1)[..., ::-1]
    return np.concatenate([c, np.zeros(c.shape[:-1] + (1,))], axis=-1)
