"""Tallies: the events of one observable as exact integer counts per bootstrap block.

Every estimator of the analysis is a function of per-block sums over events
(`bootstrap`), and the events are integers, so the counts of each (block, value)
hold all the information and are exact however the events arrive: all at once
from arrays (`tally`, `joint_tally`) or chunk by chunk as a file streams
(`Counter`, fed by `pooling.TallyBuilder`).  Both give the same sorted entries,
hence the same numbers to the last bit.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .bootstrap import BLOCKS, AnalysisError, _as_chains, block_index

DENSE_ENTRIES = 1 << 22   # a key space up to this is counted in a dense array (32 MiB), larger ones sparsely


@dataclass(frozen=True)
class Tally:
    """Events per (block, value), sorted by block then value, counts > 0."""

    block: np.ndarray     # (K,) int64 bootstrap block
    value: np.ndarray     # (K,) int64 event value
    count: np.ndarray     # (K,) int64 events with that block and value
    B: int                # blocks (block_index over the chains the events came from)

    @property
    def n(self) -> int:
        return int(self.count.sum())

    @property
    def size(self) -> int:  # the number of events, as for an array of them
        return self.n

    def max(self) -> int:
        return int(self.value.max())

    def min(self) -> int:
        return int(self.value.min())

    def capped(self, top: int) -> "Tally":
        """The same events with values above `top` set to `top` (entries may repeat)."""
        return Tally(self.block, np.minimum(self.value, top), self.count, self.B)


@dataclass(frozen=True)
class JointTally:
    """Events per (block, x, y), sorted, counts > 0; events with x > x_limit left out before the
    blocks were cut (`geometry.fit_conditional`)."""

    block: np.ndarray
    x: np.ndarray
    y: np.ndarray
    count: np.ndarray
    B: int
    x_limit: float | None

    @property
    def n(self) -> int:
        return int(self.count.sum())


def _unique_counts(keys: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sorted distinct keys and their (integer) counts."""
    if keys.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(keys, kind="stable")
    k = keys[order]
    start = np.flatnonzero(np.concatenate([[True], k[1:] != k[:-1]]))
    if weights is None:
        c = np.diff(np.append(start, k.size))
    else:
        c = np.add.reduceat(np.asarray(weights, np.int64)[order], start)
    return k[start], c.astype(np.int64)


class Counter:
    """Counts of integer keys in [0, space), added chunk by chunk; exact (int64)."""

    def __init__(self, space: int):
        self.space = int(space)
        self.dense = np.zeros(self.space, np.int64) if self.space <= DENSE_ENTRIES else None
        self.parts: list[tuple[np.ndarray, np.ndarray]] = []

    def add(self, keys: np.ndarray) -> None:
        if keys.size == 0:
            return
        if self.dense is not None:
            self.dense += np.bincount(keys, minlength=self.space)
            return
        self.parts.append(_unique_counts(keys))
        if len(self.parts) > 16:   # merge now and then: the sparse parts stay about the tally's size
            self.parts = [self._merged()]

    def _merged(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.parts:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return _unique_counts(np.concatenate([p[0] for p in self.parts]), np.concatenate([p[1] for p in self.parts]))

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(keys, counts), sorted, counts > 0."""
        if self.dense is not None:
            keys = np.flatnonzero(self.dense)
            return keys.astype(np.int64), self.dense[keys]
        return self._merged()


def key_space(*sizes: int) -> int:
    """The size of a mixed-radix key space; refused where it would overflow int64."""
    space = 1
    for s in sizes:
        space *= max(1, int(s))
    if space >= 1 << 62:
        raise AnalysisError(f"a tally key space of {space} entries overflows 64-bit keys")
    return space


def tally_from(label: np.ndarray, value: np.ndarray, B: int, vmax: int | None = None) -> Tally:
    """Tally of events with block labels and values >= 0 (vmax: an upper bound of the values)."""
    value = np.asarray(value, np.int64)
    vmax = int(value.max()) if vmax is None and value.size else int(vmax or 0)
    c = Counter(key_space(B, vmax + 1))
    c.add(np.asarray(label, np.int64) * (vmax + 1) + value)
    return tally_of(c, B, vmax)


def tally_of(counter: Counter, B: int, vmax: int) -> Tally:
    keys, counts = counter.result()
    block, value = np.divmod(keys, vmax + 1)
    return Tally(block, value, counts, int(B))


def tally(chains: np.ndarray | Sequence[np.ndarray] | Tally, blocks: int = BLOCKS) -> Tally:
    """Tally of the events of each chain in driving order (a Tally is returned as it is)."""
    if isinstance(chains, Tally):
        return chains
    chains = _as_chains(chains)
    values = np.concatenate(chains) if chains else np.zeros(0, np.int64)
    if values.size and values.min() < 0:
        raise AnalysisError("event values must be positive integers")
    if values.size and not np.issubdtype(values.dtype, np.integer):
        if not np.all(values == np.round(values)):
            raise AnalysisError("event values must be positive integers")
    label, B = block_index([c.size for c in chains], blocks)
    return tally_from(label, values.astype(np.int64), B)


def joint_of(counter: Counter, B: int, xmax: int, ymax: int, x_limit: float | None) -> JointTally:
    keys, counts = counter.result()
    bx, y = np.divmod(keys, ymax + 1)
    block, x = np.divmod(bx, xmax + 1)
    return JointTally(block, x, y, counts, int(B), x_limit)


def joint_tally(x_chains: Sequence[np.ndarray] | JointTally, y_chains: Sequence[np.ndarray] | None = None,
                x_limit: float | None = None, blocks: int = BLOCKS) -> JointTally:
    """Joint tally of (x, y) event pairs per chain; events with x > x_limit are left out before
    the blocks are cut (a JointTally is returned as it is)."""
    if isinstance(x_chains, JointTally):
        if x_chains.x_limit != x_limit:
            raise AnalysisError(f"a joint tally cut at x <= {x_chains.x_limit} cannot be used at x <= {x_limit}")
        return x_chains
    xc, yc = _as_chains(x_chains), _as_chains(y_chains)
    if x_limit is not None:
        keep = [c <= x_limit for c in xc]
        xc, yc = [c[k] for c, k in zip(xc, keep)], [c[k] for c, k in zip(yc, keep)]
    x = np.concatenate(xc).astype(np.int64) if xc else np.zeros(0, np.int64)
    y = np.concatenate(yc).astype(np.int64) if yc else np.zeros(0, np.int64)
    if x.size and (x.min() < 0 or y.min() < 0):
        raise AnalysisError("conditional means need positive x and y")
    label, B = block_index([c.size for c in xc], blocks)
    xmax, ymax = (int(x.max()), int(y.max())) if x.size else (0, 0)
    c = Counter(key_space(B, xmax + 1, ymax + 1))
    c.add((label * (xmax + 1) + x) * (ymax + 1) + y)
    return joint_of(c, B, xmax, ymax, x_limit)
