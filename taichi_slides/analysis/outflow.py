"""The outflow J = outflow_bottom + outflow_side: the mean interval between outflow events
and the time series J(t) (Fig. 8), with block-bootstrap errors."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from .bootstrap import BLOCKS, BOOTSTRAP, SEED, AnalysisError, Estimate, _as_chains, _ratio_bootstrap, block_index
from .tally import Tally, tally_from

CURRENT_WINDOW = 1000  # grains per point of J(t) (Fig. 8)


def outflow_current(records: Mapping[str, np.ndarray]) -> np.ndarray:
    """J = outflow_bottom + outflow_side of every record (MODEL.md)."""
    missing = [n for n in ("outflow_bottom", "outflow_side") if n not in records]
    if missing:
        raise AnalysisError(f"the outflow needs {' and '.join(missing)}, which was not recorded")
    return np.asarray(records["outflow_bottom"], np.int64) + np.asarray(records["outflow_side"], np.int64)


def mean_interval(current_chains: Sequence[np.ndarray] | Tally, blocks: int = BLOCKS,
                  replicates: int = BOOTSTRAP, seed: int = SEED) -> Estimate:
    """Mean number of grains between successive outflow events (J > 0), over all chains.

    Each interval belongs to the block of the grain that ends it; the time before
    a chain's first event is not an interval (it is censored).  `current_chains`: J of
    every grain of each chain, or the `Tally` of the intervals (`interval_tally`).
    """
    t = current_chains if isinstance(current_chains, Tally) else interval_tally(current_chains, blocks)
    if t.n == 0:
        return Estimate(np.nan, np.nan, 0.0)
    # sums of integers: exact, the same bits as summing interval by interval
    return _ratio_bootstrap((t.value * t.count).astype(float), t.count.astype(float), t.block, t.B,
                            replicates, seed)


def interval_tally(current_chains: Sequence[np.ndarray], blocks: int = BLOCKS) -> Tally:
    """The intervals between outflow events, each in the block of the grain that ends it."""
    chains = _as_chains(current_chains)
    label, B = block_index([c.size for c in chains], blocks)
    offsets = np.cumsum([0] + [c.size for c in chains])
    gaps, lab = [], []
    for c, off in zip(chains, offsets):   # one step per chain, vectorised inside
        t = np.flatnonzero(c > 0)
        gaps.append(np.diff(t))
        lab.append(label[off + t[1:]] if t.size > 1 else np.zeros(0, np.int64))
    return tally_from(np.concatenate(lab).astype(np.int64), np.concatenate(gaps).astype(np.int64), B)


@dataclass(frozen=True)
class CurrentSeries:
    """J(t) averaged over windows of `window` grains (Fig. 8) and its linear fit."""

    t: np.ndarray          # centre grain of each window, per chain (concatenated)
    J: np.ndarray          # mean J in each window
    chain: np.ndarray      # chain of each window
    mean: Estimate         # mean of J
    slope: Estimate        # dJ/dt per grain, a common slope with one intercept per chain


def window_sums(current: np.ndarray, window: int = CURRENT_WINDOW) -> np.ndarray:
    """J summed over each whole window of `window` grains of one chain (int64: exact)."""
    n = current.size // window
    return np.asarray(current[:n * window], np.int64).reshape(n, window).sum(axis=1)


@dataclass(frozen=True)
class WindowSums:
    """Per chain, J summed over consecutive windows of `window` grains (what J(t) needs)."""

    sums: tuple[np.ndarray, ...]
    window: int


def current_series(current_chains: Sequence[np.ndarray] | WindowSums, window: int = CURRENT_WINDOW,
                   blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED) -> CurrentSeries:
    """J(t) over windows of `window` grains; `current_chains`: J of every grain of each chain,
    or their `WindowSums` (of the same window)."""
    if isinstance(current_chains, WindowSums):
        if current_chains.window != window:
            raise AnalysisError(f"window sums of {current_chains.window} grains cannot give J(t) over {window}")
        # a window's mean from its exact integer sum: the bits of the mean of integer J over it
        means = [s / window for s in current_chains.sums]
    else:
        means = [c[:c.size // window * window].reshape(-1, window).mean(axis=1) for c in _as_chains(current_chains)]
    ts, js, cs = [], [], []
    for k, m in enumerate(means):
        n = m.size
        if n:
            js.append(m)
            ts.append((np.arange(n) + 0.5) * window)
            cs.append(np.full(n, k))
    if not js:
        raise AnalysisError(f"J(t) needs at least {window} recorded grains per chain")
    t, J, chain = np.concatenate(ts), np.concatenate(js), np.concatenate(cs)
    # per-chain centred sums make the slope a ratio of block sums, so it bootstraps like the rest
    tc = t - np.bincount(chain, weights=t)[chain] / np.bincount(chain)[chain]
    jc = J - np.bincount(chain, weights=J)[chain] / np.bincount(chain)[chain]
    label, B = block_index([x.size for x in js], blocks)
    mean = _ratio_bootstrap(J, np.ones_like(J), label, B, replicates, seed)
    slope = _ratio_bootstrap(tc * jc, tc * tc, label, B, replicates, seed)
    return CurrentSeries(t, J, chain, mean, slope)
