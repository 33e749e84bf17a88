"""Chains, blocks and the bootstrap: the statistical errors of the analysis, and the
rule that turns a family of estimates into a systematic one.

Conventions (every module of `taichi_slides.analysis` follows them)
-------------------------------------------------------------------
* A *chain* is one replica of one run: its records in driving order.  Successive
  avalanches of a chain are correlated, different chains are independent.
* Statistical errors (`stat`) are block bootstraps: each chain is cut into
  contiguous blocks of consecutive grains (or, with >= `BLOCKS` chains, each
  chain is one block: a bootstrap over replicas and seeds), and blocks are drawn
  with replacement, `BOOTSTRAP` times, from a fixed seed.  Every estimator is a
  function of per-block sums (histograms), so a bootstrap replicate is a matrix
  product and no Python loop runs over events.
* Systematic errors (`sys`) come from a family of nearby estimates (windows and
  estimators: see `distributions` and `geometry`); `systematic` takes the largest
  deviation of any of them from the quoted value, less the statistical noise of
  that deviation.
* `error = sqrt(stat^2 + sys^2)` (`Estimate.error`).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

BLOCKS = 40            # bootstrap blocks over all chains together
BOOTSTRAP = 300        # bootstrap replicates
SEED = 20240611        # fixed: an analysis is a pure function of its input


class AnalysisError(ValueError):
    """Input the analysis cannot use (a one-line message naming the problem)."""


def _num(x: float) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


@dataclass(frozen=True)
class Estimate:
    """A value with its statistical and systematic errors."""

    value: float
    stat: float
    sys: float = 0.0

    @property
    def error(self) -> float:
        return float(math.hypot(self.stat, self.sys))

    def to_dict(self) -> dict[str, Any]:
        return {"value": _num(self.value), "stat": _num(self.stat), "sys": _num(self.sys),
                "error": _num(self.error)}

    def __str__(self) -> str:
        return f"{self.value:.4f} +- {self.stat:.4f} (stat) +- {self.sys:.4f} (sys)"


def _as_chains(chains: np.ndarray | Sequence[np.ndarray]) -> list[np.ndarray]:
    if isinstance(chains, np.ndarray):
        chains = [chains] if chains.ndim <= 1 else list(chains)
    return [np.asarray(c).ravel() for c in chains]


def block_layout(lengths: Sequence[int], blocks: int = BLOCKS) -> tuple[list[int], list[int], int]:
    """The first block and the number of blocks of each chain, and the number of blocks
    (`block_index`; streamed tallies cut the same blocks from the counts alone)."""
    per = max(1, int(np.ceil(blocks / max(1, len(lengths)))))
    first, ks, offset = [], [], 0
    for n in lengths:
        k = min(per, max(1, int(n)))
        first.append(offset)
        ks.append(k)
        offset += k
    return first, ks, offset


def block_index(lengths: Sequence[int], blocks: int = BLOCKS) -> tuple[np.ndarray, int]:
    """Block label of every element of the concatenated chains, and the number of blocks.

    With fewer chains than `blocks`, each chain is cut into equal contiguous parts
    (consecutive grains stay together, so their correlation stays inside a block);
    with more, each chain is one block (a bootstrap over replicas and seeds).
    """
    first, ks, B = block_layout(lengths, blocks)
    labels = [f + (np.arange(n) * k) // max(n, 1) for n, f, k in zip(lengths, first, ks)]
    return (np.concatenate(labels) if labels else np.zeros(0, np.int64)), B


def bootstrap_weights(blocks: int, replicates: int = BOOTSTRAP, seed: int = SEED) -> np.ndarray:
    """(replicates, blocks) multiplicities of blocks drawn with replacement."""
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, blocks, (replicates, blocks)) + blocks * np.arange(replicates)[:, None]
    return np.bincount(draws.ravel(), minlength=replicates * blocks).reshape(replicates, blocks).astype(float)


def _std(boot: np.ndarray, axis: int = 0) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanstd(boot, axis=axis, ddof=1)


def _ratio_bootstrap(num: np.ndarray, den: np.ndarray, label: np.ndarray, B: int,
                     replicates: int, seed: int) -> Estimate:
    """sum(num) / sum(den) with a block-bootstrap error (sys = 0: no window is chosen)."""
    n = np.bincount(label, weights=num, minlength=B)
    d = np.bincount(label, weights=den, minlength=B)
    W = bootstrap_weights(B, replicates, seed)
    with np.errstate(invalid="ignore", divide="ignore"):
        value = n.sum() / d.sum() if d.sum() > 0 else np.nan
        boot = (W @ n) / (W @ d)
    return Estimate(float(value), float(_std(boot)), 0.0)


def mean_per_grain(chains: Sequence[np.ndarray], blocks: int = BLOCKS, replicates: int = BOOTSTRAP,
                   seed: int = SEED) -> Estimate:
    """Mean of a per-grain series (e.g. grains_moved of every record) over all chains,
    with a block-bootstrap error."""
    chains = _as_chains(chains)
    label, B = block_index([c.size for c in chains], blocks)
    v = np.concatenate(chains).astype(float)
    if v.size == 0:
        raise AnalysisError("no grains to average")
    return _ratio_bootstrap(v, np.ones_like(v), label, B, replicates, seed)


def systematic(values: np.ndarray, boot: np.ndarray) -> float:
    """sys from a family of estimates: the largest deviation from the quoted one (index 0),
    less the statistical noise of that deviation (Barlow, "Systematic errors: facts and
    fictions", 2002): max_f sqrt(max(0, d_f^2 - s_f^2)), with d_f = values[f] - values[0]
    and s_f the bootstrap spread of d_f (boot: (replicates, family), same replicates).
    A narrow window that differs only by its own noise adds nothing."""
    values = np.asarray(values, float)
    d = values - values[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        s_f = np.nanstd(boot - boot[:, :1], axis=0, ddof=1)
    ok = np.isfinite(d) & np.isfinite(s_f)
    if not ok.any():
        return float("nan")
    return float(np.sqrt(np.max(np.maximum(0.0, d[ok] ** 2 - s_f[ok] ** 2))))
