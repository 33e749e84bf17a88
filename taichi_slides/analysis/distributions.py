"""Exponents tau of distributions P(x) ~ x^-tau, with statistical and systematic errors.

`fit_exponent` is the analysis' fit: the window from the rule of `windows` (or
given), stat from the block bootstrap (`bootstrap`), and sys as follows.
Systematic errors (`sys`) come from a family of nearby windows (each end
moved in and out by sqrt(2), see `window_family`, and, for windows the rule
chose, the upper half of the window) and two estimators: the least-squares
slope of log P(X >= x) at the log-grid points of the window (`cumulative`,
MODEL.md's form P(X >= x) ~ x^(1 - tau): the quoted value) and the maximum
likelihood fit of a discrete power law truncated to the window (`mle`).
sys is the largest deviation of any of them from the quoted value, less the
statistical noise of that deviation (`systematic`).

`cumulative`, `fit_power_law` and `fit_cumulative` are kept from the first
analysis layer (scripts use them).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from .bootstrap import (BLOCKS, BOOTSTRAP, SEED, AnalysisError, _as_chains, _num, _std, bootstrap_weights,
                        systematic)
from .estimators import _cumulative_tau, _support, binned_mle_tau, mle_tau
from .histograms import BlockHistogram, _tails, block_histogram
from .tally import Tally
from .windows import (MIN_TAIL, Effective, _check_finite, _check_window_data, _edge_index, _family,
                      choose_windows, effective_exponents, window_family)

FAMILY_TAIL = 10       # events above a window's upper end for it to be used


@dataclass(frozen=True)
class ExponentFit:
    """tau of P(x) ~ x^-tau on [xmin, xmax], i.e. P(X >= x) ~ x^(1 - tau)."""

    tau: float
    stat: float
    sys: float
    xmin: int
    xmax: int
    n: int
    crossover: float | None = None
    small: "ExponentFit | None" = None
    estimators: Mapping[str, float] = field(default_factory=dict)
    family: tuple = ()          # (xmin, xmax, estimator, tau) of every window of the family
    effective: Effective | None = None
    auto: bool = True           # window chosen by the rule (False: given)
    plateau: bool = True        # False: tau_eff has no flat run (no power law); the window is a guess
    boot: np.ndarray | None = field(default=None, repr=False)   # bootstrap replicates of tau

    @property
    def error(self) -> float:
        return float(math.hypot(self.stat, self.sys))

    def to_dict(self, with_small: bool = True) -> dict[str, Any]:
        d = {"tau": _num(self.tau), "stat": _num(self.stat), "sys": _num(self.sys),
             "error": _num(self.error), "xmin": int(self.xmin), "xmax": int(self.xmax), "n": int(self.n),
             "mle": _num(self.estimators.get("mle", np.nan)), "auto": bool(self.auto)}
        if with_small:
            d["plateau"] = bool(self.plateau)
            if self.effective is not None:   # tau_eff(x), for plots of the plateau
                e = self.effective
                d["effective"] = {"x": [float(v) for v in e.x], "tau": [_num(v) for v in e.value],
                                  "stat": [_num(v) for v in e.stat]}
            d["crossover"] = _num(self.crossover) if self.crossover is not None else None
            d["small"] = self.small.to_dict(with_small=False) if self.small is not None else None
        return d

    def __str__(self) -> str:
        return (f"tau = {self.tau:.3f} +- {self.stat:.3f} (stat) +- {self.sys:.3f} (sys) "
                f"on [{self.xmin}, {self.xmax}] (n = {self.n})")


def fit_exponent(chains: np.ndarray | Sequence[np.ndarray] | Tally, window: tuple[int, int] | None = None,
                 small_window: tuple[int, int] | None = None, x_limit: float | None = None,
                 blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED,
                 name: str = "x") -> ExponentFit:
    """tau of one observable, with stat and sys errors, the crossover and the small window.

    `chains`: positive integer events of each chain in driving order, or their `Tally`.  `window`
    and `small_window` override the rule (inclusive ends); `x_limit` keeps the
    automatic windows below it (e.g. L/2 for lengths, which end at L).
    """
    if isinstance(chains, Tally):
        t, n = chains, chains.n
        values, counts = t.value, t.count
    else:
        t = chains = _as_chains(chains)
        values = np.concatenate(chains) if chains else np.zeros(0)
        n, counts = values.size, None
    if n == 0:
        raise AnalysisError(f"no {name} events to fit")
    vmax = int(values.max())
    for label, w in (("window", window), ("small-window", small_window)):
        if w is not None:
            a, b = int(w[0]), int(w[1])
            if not (1 <= a < b <= vmax):
                raise AnalysisError(f"--{label} {name}={a}:{b} lies outside the data: {name} spans 1 .. {vmax} "
                                    f"(need 1 <= LO < HI <= {vmax})")
            _check_window_data(values, (a, b), f"--{label}", name, counts)
    # every window end of the families must be a histogram edge
    extra: list[int] = []
    for w in (window, small_window):
        if w is not None:
            for a, b in window_family(int(w[0]), int(w[1]), 1, vmax):
                extra += [a, b + 1]
    hist = block_histogram(t, blocks, extra)
    W = bootstrap_weights(hist.counts.shape[0], replicates, seed)
    eff = effective_exponents(hist, W)
    auto = choose_windows(eff, x_limit)
    large = window if window is not None else auto.large
    if large is None:
        raise AnalysisError(f"too few {name} events for an exponent ({n}; need >= {3 * MIN_TAIL} "
                            f"spread over a decade)")
    sw = small_window if small_window is not None else auto.small
    # ends of windows the rule chose snap to the fine grid (given ones are edges already)
    fam_large = _family(large, auto.upper if window is None else None, vmax)
    fam_small = _family(sw, None, vmax) if sw is not None else []
    main = _fit_on(hist, W, fam_large, window is None, eff)
    small = _fit_on(hist, W, fam_small, small_window is None, None) if sw is not None else None
    if window is not None:
        _check_finite(main.tau, "--window", name, window)
    if small_window is not None:
        _check_finite(small.tau, "--small-window", name, small_window)
    cross = auto.crossover if window is None or small_window is None else None
    return ExponentFit(main.tau, main.stat, main.sys, main.xmin, main.xmax, main.n,
                       crossover=cross, small=small, estimators=main.estimators, family=main.family,
                       effective=eff, auto=main.auto, plateau=auto.flat if window is None else True,
                       boot=main.boot)


def window_estimate(chains: np.ndarray | Sequence[np.ndarray], window: tuple[int, int],
                    blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED,
                    mle: bool = True) -> ExponentFit:
    """Both estimators (the MLE only if `mle`) on one given window with their bootstrap
    errors, and no family (sys = 0): the statistical core of `fit_exponent`."""
    a, b = int(window[0]), int(window[1])
    if not 1 <= a < b:
        raise AnalysisError(f"need a window 1 <= xmin < xmax, got [{a}, {b}]")
    # values above the window matter only through their number: one bin [b + 1, ...) keeps it;
    # the bins reach b, so that the MLE is truncated to the window even where the data end below it
    capped = chains.capped(b + 1) if isinstance(chains, Tally) else [np.minimum(c, b + 1) for c in _as_chains(chains)]
    hist = block_histogram(capped, blocks, (a, b + 1), top=b)
    W = bootstrap_weights(hist.counts.shape[0], replicates, seed)
    return _fit_on(hist, W, [(a, b)], False, None, mle=mle)


def _fit_on(hist: BlockHistogram, W: np.ndarray, windows: list[tuple[int, int]], auto: bool,
            eff: Effective | None, mle: bool = True) -> ExponentFit:
    """Both estimators on every window of a family (the first is the quoted one)."""
    edges = hist.edges
    total = hist.counts.sum(axis=0)
    tails = _tails(total)
    fam = []
    for k, (a, b) in enumerate(windows):
        i, j = _edge_index(edges, a), _edge_index(edges, b + 1)
        if k and (j - i < 2 or tails[min(j, edges.size - 1)] < FAMILY_TAIL):
            continue  # a neighbour window without data above it says nothing
        fam.append((a, b, i, j))
    F = len(fam)
    fi, fj = np.array([f[2] for f in fam]), np.array([f[3] for f in fam])
    n_f = np.array([total[i:j].sum() for i, j in zip(fi, fj)])
    # the full data (row 0) and every bootstrap replicate, for every window of the family
    counts = np.concatenate([total[None], W @ hist.counts])          # (1 + R, M)
    sumlog = np.concatenate([hist.sumlog.sum(axis=0)[None], W @ hist.sumlog])
    R1 = counts.shape[0]
    csum = np.concatenate([np.zeros((R1, 1)), np.cumsum(counts, axis=1)], axis=1)
    lsum = np.concatenate([np.zeros((R1, 1)), np.cumsum(sumlog, axis=1)], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_log = (lsum[:, fj] - lsum[:, fi]) / (csum[:, fj] - csum[:, fi])   # (1 + R, F)
    if mle:
        # Newton for every replicate starts from the unbinned MLE of the full data on that window
        start = np.broadcast_to(mle_tau(mean_log[0], edges[fi], edges[fj] - 1), (R1, F))
        rows = np.repeat(np.arange(R1), F)
        mle = binned_mle_tau(counts[rows], edges, np.tile(fi, R1), np.tile(fj, R1),
                             start.ravel()).reshape(R1, F)
    else:
        mle = np.full((R1, F), np.nan)
    tails_all = _tails(counts)
    cum = np.stack([_cumulative_tau(tails_all, edges, i, j) for i, j in zip(fi, fj)], axis=1)  # (1 + R, F)
    # The quoted tau is the cumulative slope: the form of MODEL.md and of the paper, and the
    # quantity whose plateau chose the window.  The density (MLE) has stronger corrections at
    # small x (at mu0 = 1 it gives 1.36 for the duration on [2, 81], the cumulative 1.49).
    tau = float(cum[0, 0])
    values = np.concatenate([cum[0], mle[0]])
    boot = np.concatenate([cum[1:], mle[1:]], axis=1)
    family = tuple((a, b, "cumulative", float(t)) for (a, b, *_), t in zip(fam, cum[0])) + \
        tuple((a, b, "mle", float(t)) for (a, b, *_), t in zip(fam, mle[0]))
    return ExponentFit(tau, float(_std(cum[1:, 0])), systematic(values, boot), int(edges[fi[0]]),
                       int(edges[fj[0]] - 1), int(n_f[0]),
                       estimators={"cumulative": tau, "mle": float(mle[0, 0]),
                                   "cumulative_stat": float(_std(cum[1:, 0])),
                                   "mle_stat": float(_std(mle[1:, 0]))},
                       family=family, effective=eff, auto=auto, boot=cum[1:, 0])


# =============================================================================
# Kept from the first analysis layer (scripts use these)
# =============================================================================

@dataclass(frozen=True)
class PowerLawFit:
    """tau of P(x) ~ x^-tau on xmin <= x <= xmax (so P(X >= x) ~ x^(1 - tau) there)."""

    tau: float
    error: float      # one standard error
    xmin: int
    xmax: int
    n: int            # events inside the window

    def __str__(self) -> str:
        return f"tau = {self.tau:.4f} +- {self.error:.4f} on [{self.xmin}, {self.xmax}] (n = {self.n})"


def cumulative(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct values x and P(X >= x) (the paper's 'integrated' distributions)."""
    v = np.sort(np.asarray(values).ravel())
    x, first = np.unique(v, return_index=True)
    return x, 1.0 - first / v.size


def fit_power_law(values: np.ndarray, xmin: int, xmax: int) -> PowerLawFit:
    """Maximum-likelihood tau of a discrete power law truncated to [xmin, xmax].

    The error is 1 / sqrt(n * Var_tau[log x]), the inverse Fisher information
    (right for independent events only; `fit_exponent` bootstraps instead).
    """
    v = np.asarray(values).ravel()
    if xmin < 1 or xmax <= xmin:
        raise ValueError(f"need 1 <= xmin < xmax, got xmin={xmin}, xmax={xmax}")
    v = v[(v >= xmin) & (v <= xmax)].astype(np.float64)
    if v.size < 10:
        raise ValueError(f"only {v.size} events in [{xmin}, {xmax}]; need at least 10")
    tau = float(mle_tau(np.array([np.log(v).mean()]), np.array([xmin]), np.array([xmax]))[0])
    x, w = _support(np.array([xmin]), np.array([xmax]))
    lx = np.log(x)
    p = w * np.exp(-tau * (lx - lx[0]))
    p /= p.sum()
    var_log = float((p * lx ** 2).sum() - (p * lx).sum() ** 2)
    return PowerLawFit(tau, 1.0 / np.sqrt(v.size * var_log), int(xmin), int(xmax), int(v.size))


def _cumulative_slope(values: np.ndarray, points: np.ndarray) -> float:
    v = np.sort(values)
    tail = 1.0 - np.searchsorted(v, points, side="left") / v.size  # P(X >= x)
    keep = tail > 0
    return float(np.polyfit(np.log(points[keep]), np.log(tail[keep]), 1)[0])


def fit_cumulative(values: np.ndarray, xmin: float, xmax: float, blocks: int = 20,
                   points: int = 16, seed: int = 0) -> PowerLawFit:
    """tau from the slope of log P(X >= x) on [xmin, xmax], with a block-bootstrap error.

    Statistical error only; `fit_exponent` adds the systematic one of the window.
    """
    v = np.asarray(values).ravel()
    if xmin <= 0 or xmax <= xmin:
        raise ValueError(f"need 0 < xmin < xmax, got xmin={xmin}, xmax={xmax}")
    if v.size < 10 * blocks:
        raise ValueError(f"only {v.size} events; need at least {10 * blocks}")
    grid = np.unique(np.round(np.geomspace(xmin, xmax, points)))
    slope = _cumulative_slope(v, grid)
    chunks = np.array_split(v, blocks)
    rng = np.random.default_rng(seed)
    boot = [_cumulative_slope(np.concatenate([chunks[k] for k in rng.integers(0, blocks, blocks)]), grid)
            for _ in range(100)]
    n = int(((v >= xmin) & (v <= xmax)).sum())
    return PowerLawFit(1.0 - slope, float(np.std(boot, ddof=1)), int(xmin), int(xmax), n)
