"""Statistics of records: distributions, exponents with statistical and systematic errors.

Pure functions of NumPy arrays (and of `Pool`, a plain container of arrays);
nothing here reads files, plots or imports Taichi.  `taichi_slides.analyze` is
the command line on top of it.

Conventions
-----------
* A *chain* is one replica of one run: its records in driving order.  Successive
  avalanches of a chain are correlated, different chains are independent.
* Statistical errors (`stat`) are block bootstraps: each chain is cut into
  contiguous blocks of consecutive grains (or, with >= `BLOCKS` chains, each
  chain is one block: a bootstrap over replicas and seeds), and blocks are drawn
  with replacement, `BOOTSTRAP` times, from a fixed seed.  Every estimator is a
  function of per-block sums (histograms), so a bootstrap replicate is a matrix
  product and no Python loop runs over events.
* Systematic errors (`sys`) come from a family of nearby windows (each end
  moved in and out by sqrt(2), see `window_family`, and, for windows the rule
  chose, the upper half of the window) and two estimators: the least-squares
  slope of log P(X >= x) at the log-grid points of the window (`cumulative`,
  MODEL.md's form P(X >= x) ~ x^(1 - tau): the quoted value) and the maximum
  likelihood fit of a discrete power law truncated to the window (`mle`).
  sys is the largest deviation of any of them from the quoted value, less the
  statistical noise of that deviation (`systematic`).
* `error = sqrt(stat^2 + sys^2)`.

Window rule (`choose_windows`): tau_eff(x) = 1 - dlog P(X >= x)/dlog x on log
bins (5 per decade), kept where at least `MIN_TAIL` events lie above the bin.
A run of >= 3 consecutive points is *flat* when every point lies within
max(PLATEAU_TOL, 2 stat) of the run's median.  The large-avalanche window is
the flat run, among points with x >= `LARGE_XMIN` (all points where fewer
than three lie there), spanning the widest range of log x (ties: the higher
one); where nothing is flat, the three consecutive points of least spread.
The window is that run shrunk by sqrt(2) at each end (where it still spans a
factor 2), so that its family of windows stays on the plateau; its upper half
in log x (at least a factor 3), where corrections to scaling are smallest,
joins the family, so the drift of the local exponent enters `sys`.  The
distribution has *two scales* when the median of the first three tau_eff
points (x = 1 .. ~4) exceeds the plateau by more than `TWO_SCALE`; the
crossover is then where tau_eff, followed down from the plateau, first reaches
half-way between the two, and the small-avalanche window is [1, crossover / 2]
(when that spans at least a factor 3).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
from scipy import optimize

BLOCKS = 40            # bootstrap blocks over all chains together
BOOTSTRAP = 300        # bootstrap replicates
SEED = 20240611        # fixed: an analysis is a pure function of its input
PER_DECADE = 20        # fine log grid of the histograms (window ends snap to it)
EFF_PER_DECADE = 5     # coarser grid of the effective exponents
PLATEAU_TOL = 0.05     # flatness of a plateau of tau_eff (absolute)
TWO_SCALE = 0.12       # small-x excess of tau_eff that counts as a second scale
MIN_TAIL = 100         # events above a tau_eff point for it to count
LARGE_XMIN = 8         # the large window starts here (the density's lattice corrections ~ 1/x)
FAMILY_TAIL = 10       # events above a window's upper end for it to be used
FAMILY_FACTORS = (2 ** -0.5, 1.0, 2 ** 0.5)
FAMILY_MIN_SPAN = 3    # xmax / xmin of a family member, at least
MIN_WINDOW_VALUES = 3  # distinct event values inside a given window: two points fix a line, not a test of it
MIN_WINDOW_EVENTS = 30  # events inside a given window (a bootstrap over 40 blocks needs some in most blocks)
MOMENT_Q = tuple(np.round(np.arange(0.5, 4.01, 0.25), 2))
LINEAR_Q_MIN = 1.5     # simple FSS: sigma(q) = D (q - tau + 1) for q > tau - 1 (tau < 2); the
                       # lower limit of <X^q> adds L^-D(q + 1 - tau) corrections, small from 1.5 on
L0 = X0 = 0.25         # the paper's multifractal reference scales
CURRENT_WINDOW = 1000  # grains per point of J(t) (Fig. 8)
CORRECTION_OMEGA = 0.5  # leading correction to <y | x> ~ x^e: x^-1/2, the lattice offset of a
                        # width ~ x^(1/2) (at mu0 = 1, <s | l> = a l^1.5 + b l + ...)


class AnalysisError(ValueError):
    """Input the analysis cannot use (a one-line message naming the problem)."""


# =============================================================================
# Results
# =============================================================================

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


@dataclass(frozen=True)
class Effective:
    """Local exponents on log bins: tau_eff (or D_eff) at x, with bootstrap errors."""

    x: np.ndarray
    value: np.ndarray
    stat: np.ndarray
    lo: np.ndarray     # bin edges of each point
    hi: np.ndarray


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


@dataclass(frozen=True)
class ScalingFit:
    """Exponent of <y | x> ~ x^value on [xmin, xmax] (D_par, zeta)."""

    estimate: Estimate
    xmin: int
    xmax: int
    n: int
    estimators: Mapping[str, float] = field(default_factory=dict)
    effective: Effective | None = None
    boot: np.ndarray | None = field(default=None, repr=False)   # bootstrap replicates of the value

    def to_dict(self) -> dict[str, Any]:
        return {**self.estimate.to_dict(), "xmin": int(self.xmin), "xmax": int(self.xmax), "n": int(self.n)}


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


def conditional_mean(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distinct x, <y | x> and the count of each x (e.g. <size | length>)."""
    x = np.asarray(x).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    keys, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    return keys, np.bincount(inverse, weights=y) / counts, counts


def fit_scaling(x: np.ndarray, y: np.ndarray, xmin: float, xmax: float,
                weights: np.ndarray | None = None) -> tuple[float, float]:
    """Slope (and its standard error) of log y against log x on [xmin, xmax]."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    keep = (x >= xmin) & (x <= xmax) & (y > 0)
    if keep.sum() < 3:
        raise ValueError("need at least 3 points to fit a scaling law")
    lx, ly = np.log(x[keep]), np.log(y[keep])
    w = None if weights is None else np.sqrt(np.asarray(weights, np.float64)[keep])
    coef, cov = np.polyfit(lx, ly, 1, w=w, cov="unscaled" if w is not None else True)
    return float(coef[0]), float(np.sqrt(cov[0, 0]))


def avalanches(records: Mapping[str, np.ndarray]) -> np.ndarray:
    """Mask of the records that are avalanches (size > 0; mass, duration or length where
    size was not recorded: each is > 0 exactly when something toppled)."""
    for name in ("size", "mass", "duration", "length"):
        if name in records:
            return np.asarray(records[name]) > 0
    raise AnalysisError("cannot tell avalanches apart: none of size, mass, duration, length was recorded")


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


def _binned_counts(values: np.ndarray, bins_per_decade: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = np.asarray(values).ravel()
    v = v[v > 0]
    if v.size == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
    edges = _even_edges(v.max(), bins_per_decade)
    counts = np.bincount(np.searchsorted(edges, v, side="right") - 1, minlength=edges.size - 1)
    centres = np.sqrt(edges[:-1] * (edges[1:] - 1).clip(min=1))
    return centres, counts / np.diff(edges) / v.size, counts


def log_binned_density(values: np.ndarray, bins_per_decade: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Probability per integer of positive integer values in logarithmic bins (centres, P)."""
    c, p, counts = _binned_counts(values, bins_per_decade)
    keep = counts > 0
    return c[keep], p[keep]


def multifractal_spectrum(x: np.ndarray, p: np.ndarray, L: float, L0: float = L0,
                          X0: float = X0) -> tuple[np.ndarray, np.ndarray]:
    """The paper's Eqs. (1)-(2): alpha = log(X/X0) / log(L/L0), phi = log P / log(L/L0).

    Curves from several L collapse onto one phi(alpha) when the multifractal form
    P(X, L) ~ (L/L0)^phi(alpha) holds (L0 = X0 = 1/4 in the paper).
    """
    x = np.asarray(x, np.float64)
    p = np.asarray(p, np.float64)
    keep = (x > 0) & (p > 0)
    scale = np.log(L / L0)
    return np.log(x[keep] / X0) / scale, np.log(p[keep]) / scale


# =============================================================================
# Blocks and the bootstrap
# =============================================================================

def _as_chains(chains: np.ndarray | Sequence[np.ndarray]) -> list[np.ndarray]:
    if isinstance(chains, np.ndarray):
        chains = [chains] if chains.ndim <= 1 else list(chains)
    return [np.asarray(c).ravel() for c in chains]


def block_index(lengths: Sequence[int], blocks: int = BLOCKS) -> tuple[np.ndarray, int]:
    """Block label of every element of the concatenated chains, and the number of blocks.

    With fewer chains than `blocks`, each chain is cut into equal contiguous parts
    (consecutive grains stay together, so their correlation stays inside a block);
    with more, each chain is one block (a bootstrap over replicas and seeds).
    """
    per = max(1, int(np.ceil(blocks / max(1, len(lengths)))))
    labels, offset = [], 0
    for n in lengths:
        k = min(per, max(1, n))
        labels.append(offset + (np.arange(n) * k) // max(n, 1))
        offset += k
    return (np.concatenate(labels) if labels else np.zeros(0, np.int64)), offset


def bootstrap_weights(blocks: int, replicates: int = BOOTSTRAP, seed: int = SEED) -> np.ndarray:
    """(replicates, blocks) multiplicities of blocks drawn with replacement."""
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, blocks, (replicates, blocks)) + blocks * np.arange(replicates)[:, None]
    return np.bincount(draws.ravel(), minlength=replicates * blocks).reshape(replicates, blocks).astype(float)


def _std(boot: np.ndarray, axis: int = 0) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanstd(boot, axis=axis, ddof=1)


@dataclass(frozen=True)
class BlockHistogram:
    """Per-block counts and sums of log x in integer log bins [edges[k], edges[k+1])."""

    edges: np.ndarray     # (M + 1,) int64
    counts: np.ndarray    # (B, M)
    sumlog: np.ndarray    # (B, M)

    @property
    def total(self) -> np.ndarray:
        return self.counts.sum(axis=1)


def block_histogram(chains: np.ndarray | Sequence[np.ndarray], blocks: int = BLOCKS,
                    extra_edges: Iterable[int] = (), per_decade: int = PER_DECADE,
                    top: int | None = None) -> BlockHistogram:
    """Histogram of positive integer events, one row per bootstrap block; the bins reach
    `top` (default: the largest value)."""
    chains = _as_chains(chains)
    values = np.concatenate(chains) if chains else np.zeros(0, np.int64)
    if values.size == 0:
        raise AnalysisError("no events to analyse")
    if values.min() < 1:
        raise AnalysisError("event values must be positive integers")
    label, B = block_index([c.size for c in chains], blocks)
    vmax = max(int(values.max()), int(top or 0))
    edges = _even_edges(vmax, per_decade)
    extra = [int(e) for e in extra_edges if 1 <= int(e) <= vmax]
    edges = np.unique(np.concatenate([edges, np.asarray(extra, np.int64)])) if extra else edges
    M = edges.size - 1
    idx = label * M + (np.searchsorted(edges, values, side="right") - 1)
    counts = np.bincount(idx, minlength=B * M).reshape(B, M).astype(float)
    sumlog = np.bincount(idx, weights=np.log(values), minlength=B * M).reshape(B, M)
    return BlockHistogram(edges, counts, sumlog)


def _tails(counts: np.ndarray) -> np.ndarray:
    """Events >= edges[k] for k = 0 .. M (the last is 0)."""
    c = np.cumsum(counts[..., ::-1], axis=-1)[..., ::-1]
    return np.concatenate([c, np.zeros(c.shape[:-1] + (1,))], axis=-1)


# =============================================================================
# Estimators of tau on a window (vectorised over bootstrap replicates)
# =============================================================================

def _support(lo: np.ndarray, hi: np.ndarray, exact_up_to: int = 64, rel_width: float = 0.02):
    """Nodes and weights representing the integers of [min lo, max hi] for sums of smooth functions.

    Integers up to `exact_up_to` are nodes themselves; above, runs of consecutive
    integers of relative width `rel_width` are represented by their midpoint
    (a relative error ~ rel_width^2 tau^2 / 24 per term, below 1e-4 in tau).
    Window ends are group boundaries, so every window is a union of groups.
    """
    a, b = int(np.min(lo)), int(np.max(hi)) + 1
    small = np.arange(a, min(b, exact_up_to) + 1)
    big = np.unique(np.round(np.geomspace(max(exact_up_to, a), b, max(2, int(np.log(b / max(exact_up_to, a))
                                                                          / rel_width) + 2)))) \
        if b > exact_up_to else np.zeros(0)
    breaks = np.unique(np.concatenate([small, big, np.ravel(lo), np.ravel(hi) + 1]).astype(np.int64))
    breaks = breaks[(breaks >= a) & (breaks <= b)]
    return (breaks[:-1] + breaks[1:] - 1) / 2.0, np.diff(breaks).astype(float)


def mle_tau(mean_log: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """tau maximising the likelihood of a discrete power law truncated to [lo, hi].

    The likelihood equation is E_tau[log x] = mean_log (the sufficient statistic),
    solved with scipy's vectorised Newton iteration from a tabulated start.
    Arrays broadcast together; NaN where mean_log is not inside (log lo, log hi).
    """
    mean_log, lo, hi = np.broadcast_arrays(np.asarray(mean_log, float), np.asarray(lo), np.asarray(hi))
    shape = mean_log.shape
    m, lo, hi = mean_log.ravel(), lo.ravel(), hi.ravel()
    x, w = _support(lo, hi)
    lx = np.log(x)
    inside = w * ((x >= lo[:, None]) & (x <= hi[:, None]))          # (n, N)
    ref = np.log(lo)[:, None]

    def moments(tau):
        p = inside * np.exp(-np.clip(tau[:, None], -5, 15) * (lx - ref))
        z = p.sum(axis=1)
        mean = (p * lx).sum(axis=1) / z
        return mean, (p * lx * lx).sum(axis=1) / z - mean ** 2

    valid = np.isfinite(m) & (m > np.log(lo)) & (m < np.log(hi))
    # start: the continuous, untruncated MLE 1 + 1 / (<log x> - log(lo - 1/2)), kept in range
    with np.errstate(divide="ignore", invalid="ignore"):
        start = np.clip(1 + 1 / (m - np.log(np.maximum(lo - 0.5, 0.5))), 0.0, 6.0)
    start = np.where(np.isfinite(start), start, 1.5)
    out = np.full(m.size, np.nan)
    if valid.any():
        sel = np.flatnonzero(valid)
        sub = dict(inside=inside[sel], ref=ref[sel])

        def f(tau):
            p = sub["inside"] * np.exp(-np.clip(tau[:, None], -5, 15) * (lx - sub["ref"]))
            return (p * lx).sum(axis=1) / p.sum(axis=1) - m[sel]

        def fprime(tau):
            p = sub["inside"] * np.exp(-np.clip(tau[:, None], -5, 15) * (lx - sub["ref"]))
            z = p.sum(axis=1)
            mean = (p * lx).sum(axis=1) / z
            return -((p * lx * lx).sum(axis=1) / z - mean ** 2)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                if sel.size == 1:
                    root = np.array([optimize.newton(lambda t: f(np.array([t]))[0], start[sel][0],
                                                     fprime=lambda t: fprime(np.array([t]))[0],
                                                     tol=1e-10, maxiter=100)])
                else:
                    root = np.asarray(optimize.newton(f, start[sel], fprime=fprime, tol=1e-10,
                                                      maxiter=100, disp=False))
            except RuntimeError:
                root = np.full(sel.size, np.nan)
        bad = ~np.isfinite(root) | (np.abs(f(np.nan_to_num(root))) > 1e-7)
        if bad.any():  # rare: restart those from a table of E_tau[log x]
            grid = np.linspace(-3.0, 8.0, 45)
            rows = sel[bad]
            table = np.array([moments(np.full(m.size, t))[0][rows] for t in grid]).T
            root[bad] = [np.interp(-mi, -row, grid) for mi, row in zip(m[rows], table)]
        out[sel] = root
    return out.reshape(shape)


def _cumulative_tau(tails: np.ndarray, edges: np.ndarray, i: int, j: int) -> np.ndarray:
    """1 - least-squares slope of log P(X >= x) at the edges i..j (leading axes: replicates);
    edges with no event at or above them are left out."""
    lx = np.broadcast_to(np.log(edges[i:j + 1].astype(float)), tails[..., i:j + 1].shape)
    t = tails[..., i:j + 1]
    w = (t > 0).astype(float)
    ly = np.log(np.where(t > 0, t, 1.0))
    nw = w.sum(axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        mx = (w * lx).sum(-1, keepdims=True) / nw
        my = (w * ly).sum(-1, keepdims=True) / nw
        slope = (w * (lx - mx) * (ly - my)).sum(-1) / (w * (lx - mx) ** 2).sum(-1)
    return np.where(nw[..., 0] >= 2, 1.0 - slope, np.nan)


def binned_mle_tau(counts: np.ndarray, edges: np.ndarray, i: np.ndarray, j: np.ndarray,
                   start: np.ndarray) -> np.ndarray:
    """Maximum-likelihood tau of a discrete power law truncated to [edges[i], edges[j] - 1],
    from the counts of the bins [edges[k], edges[k+1]) (one row of counts per (i, j)).

    Binning the likelihood (exact where the bins are single integers) keeps the fit
    from reading parity as a power law: at mu0 = 1 outflows are even numbers, and
    the even bin edges hold one odd and one even integer per pair.  Solved with
    scipy's vectorised Newton iteration from `start` (e.g. the unbinned MLE).
    """
    counts = np.atleast_2d(np.asarray(counts, float))
    i, j, start = (np.broadcast_to(np.asarray(a), counts.shape[:1]) for a in (i, j, start))
    a, b = int(i.min()), int(j.max())
    x, w = _support(edges[a:b], edges[a + 1:b + 1] - 1)
    lx = np.log(x)
    node_bin = np.searchsorted(edges, x, side="right") - 1            # the bin of each node
    first = np.searchsorted(node_bin, np.arange(a, b))                # first node of each bin a..b-1
    K = np.arange(a, b)
    inside = (K >= i[:, None]) & (K < j[:, None])                     # (S, bins)
    n = np.where(inside, counts[:, a:b], 0.0)
    N = n.sum(axis=1)
    ref = np.log(edges[i])[:, None]
    ok = np.isfinite(start) & (N > 0) & ((inside & (n > 0)).sum(axis=1) >= 2)

    def sums(tau, rows):
        p = w * np.exp(-np.clip(tau[:, None], -5, 15) * (lx - ref[rows]))
        Z, L1, L2 = (np.add.reduceat(q, first, axis=1) for q in (p, p * lx, p * lx * lx))
        msk = inside[rows]
        Z, L1, L2 = Z * msk, L1 * msk, L2 * msk
        with np.errstate(invalid="ignore", divide="ignore"):
            mk, vk = L1 / Z, L2 / Z - (L1 / Z) ** 2
        mw = L1.sum(1) / Z.sum(1)
        vw = L2.sum(1) / Z.sum(1) - mw ** 2
        return np.nan_to_num(mk), np.nan_to_num(vk), mw, vw

    out = np.full(counts.shape[0], np.nan)
    rows = np.flatnonzero(ok)
    if rows.size:
        cache: dict[str, Any] = {}

        def cached(tau):  # newton asks for the score and its derivative at the same tau
            key = np.asarray(tau).tobytes()
            if cache.get("key") != key:
                cache["key"], cache["val"] = key, sums(np.atleast_1d(tau), rows)
            return cache["val"]

        def score(tau):
            mk, _, mw, _ = cached(tau)
            return N[rows] * mw - (n[rows] * mk).sum(1)

        def dscore(tau):
            _, vk, _, vw = cached(tau)
            return (n[rows] * vk).sum(1) - N[rows] * vw

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                if rows.size == 1:
                    root = np.array([optimize.newton(lambda t: score(np.array([t]))[0], float(start[rows][0]),
                                                     fprime=lambda t: dscore(np.array([t]))[0],
                                                     tol=1e-10, maxiter=100)])
                else:
                    root = np.asarray(optimize.newton(score, start[rows].astype(float), fprime=dscore,
                                                      tol=1e-10, maxiter=100, disp=False))
            except RuntimeError:
                root = np.full(rows.size, np.nan)
        out[rows] = root
    return out


def _window_taus(counts: np.ndarray, sumlog: np.ndarray, edges: np.ndarray, i: int, j: int):
    """(mle, cumulative) tau on bins i..j-1, i.e. x in [edges[i], edges[j] - 1]."""
    counts = np.atleast_2d(counts)
    n = counts[..., i:j].sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_log = np.atleast_2d(sumlog)[..., i:j].sum(axis=-1) / n
    start = mle_tau(mean_log, np.full(n.shape, edges[i]), np.full(n.shape, edges[j] - 1))
    mle = binned_mle_tau(counts, edges, np.full(n.shape, i), np.full(n.shape, j), start)
    return mle, _cumulative_tau(_tails(counts), edges, i, j), n


# =============================================================================
# Effective exponents and windows
# =============================================================================

def _coarse(edges: np.ndarray, per_decade: int = EFF_PER_DECADE) -> np.ndarray:
    """Indices into `edges` of a coarser log grid."""
    target = np.geomspace(1, edges[-1], max(2, int(np.log10(edges[-1]) * per_decade) + 1))
    idx = np.unique(np.searchsorted(edges, target, side="left").clip(0, edges.size - 1))
    return idx


def effective_exponents(hist: BlockHistogram, weights: np.ndarray | None = None,
                        per_decade: int = EFF_PER_DECADE, min_tail: int = MIN_TAIL) -> Effective:
    """tau_eff = 1 - dlog P(X >= x)/dlog x between successive points of a log grid,
    where at least `min_tail` events lie above the upper point; bootstrap errors."""
    weights = bootstrap_weights(hist.counts.shape[0]) if weights is None else weights
    k = _coarse(hist.edges, per_decade)
    tails = _tails(hist.counts.sum(axis=0))[k]
    boot = _tails(weights @ hist.counts)[:, k]
    lx = np.log(hist.edges[k].astype(float))
    with np.errstate(divide="ignore", invalid="ignore"):
        val = 1.0 - np.diff(np.log(tails)) / np.diff(lx)
        bt = 1.0 - np.diff(np.log(np.where(boot > 0, boot, np.nan)), axis=1) / np.diff(lx)
    keep = tails[1:] >= min_tail
    lo, hi = hist.edges[k][:-1], hist.edges[k][1:]
    return Effective(np.sqrt(lo * hi)[keep], val[keep], _std(bt)[keep], lo[keep], hi[keep])


def _flat_runs(value: np.ndarray, stat: np.ndarray, tol: float) -> list[tuple[int, int]]:
    """All runs [p, q] (q - p >= 2) of consecutive points within max(tol, 2 stat) of the run median."""
    runs = []
    n = value.size
    for p in range(n):          # a loop over a few dozen log bins, not over events
        for q in range(p + 2, n):
            med = np.median(value[p:q + 1])
            if np.all(np.abs(value[p:q + 1] - med) <= np.maximum(tol, 2 * stat[p:q + 1])):
                runs.append((p, q))
            else:
                break
    return runs


@dataclass(frozen=True)
class Windows:
    """What `choose_windows` decided, in x (inclusive ends)."""

    large: tuple[int, int] | None
    small: tuple[int, int] | None
    crossover: float | None
    plateau: float | None        # median tau_eff over the flat run
    upper: tuple[int, int] | None   # the upper half of the large window (a member of its family)
    flat: bool = True            # False: nothing was flat, the least-spread points were taken


def choose_windows(eff: Effective, x_limit: float | None = None, tol: float = PLATEAU_TOL,
                   two_scale: float = TWO_SCALE, large_xmin: int = LARGE_XMIN) -> Windows:
    """The documented window rule (module docstring) applied to effective exponents."""
    keep = np.isfinite(eff.value)
    if x_limit is not None:
        keep &= eff.hi <= x_limit + 1
    x, v, s, lo, hi = eff.x[keep], eff.value[keep], np.nan_to_num(eff.stat[keep]), eff.lo[keep], eff.hi[keep]
    if v.size < 3:
        return Windows(None, None, None, None, None, False)
    # the large window starts at x >= large_xmin where the data reach that far
    first = int(np.searchsorted(lo, large_xmin))
    if v.size - first < 3:
        first = 0
    runs = [(p + first, q + first) for p, q in _flat_runs(v[first:], s[first:], tol)]
    if runs:
        p, q = max(runs, key=lambda r: (round(float(np.log(hi[r[1]] / lo[r[0]])), 6), r[1]))
    else:  # nothing flat: the three consecutive points with the least spread
        p = first + int(np.argmin([np.ptp(v[k:k + 3]) for k in range(first, v.size - 2)]))
        q = p + 2
    plateau = float(np.median(v[p:q + 1]))
    # shrink by FAMILY_FACTORS[-1] at each end, so that the family of windows stays on the
    # plateau instead of reaching into the cutoff (or the crossover) it ends at
    f = FAMILY_FACTORS[-1]
    a, b = int(np.ceil(lo[p] * f)), int(np.floor((hi[q] - 1) / f))
    if b < 2 * a:
        a, b = int(lo[p]), int(hi[q]) - 1
    large = (a, b)
    # its upper half (in log x, at least a factor 3) joins the family: corrections to scaling
    # shrink with x, so the drift between the two enters sys
    top = int(np.ceil(max(a, min(np.sqrt(a * b), b / 3))))
    upper = (top, b) if top > a else None
    small = crossover = None
    head = float(np.median(v[:3]))
    if p >= 3 and head - plateau > two_scale:
        mid = 0.5 * (head + plateau)
        k = p - 1
        while k > 0 and v[k] < mid:
            k -= 1
        if v[k] >= mid and v[k] != v[k + 1]:  # log-interpolate the crossing between k and k + 1
            f = (v[k] - mid) / (v[k] - v[k + 1])
            crossover = float(np.exp(np.log(x[k]) + f * (np.log(x[k + 1]) - np.log(x[k]))))
        else:
            crossover = float(x[k])
        top = int(np.floor(crossover / 2))
        if top >= 3:
            small = (1, top)
    return Windows(large, small, crossover, plateau, upper, bool(runs))


def window_family(xmin: int, xmax: int, lowest: int, highest: int,
                  factors: Sequence[float] = FAMILY_FACTORS) -> list[tuple[int, int]]:
    """Windows with each end moved by the factors (in and out), inside [lowest, highest],
    spanning at least FAMILY_MIN_SPAN (narrower ones mostly add statistical noise); the
    given window first."""
    out = [(xmin, xmax)]
    for fa in factors:
        for fb in factors:
            a = int(max(lowest, round(xmin * fa)))
            b = int(min(highest, round(xmax * fb)))
            if b >= FAMILY_MIN_SPAN * a and (a, b) not in out:
                out.append((a, b))
    return out


def _edge_index(edges: np.ndarray, x: int) -> int:
    return int(np.searchsorted(edges, x))


def _check_window_data(values: np.ndarray, window: tuple[int, int], flag: str, name: str) -> None:
    """Refuse a given window that holds too few events or distinct values for a slope."""
    a, b = int(window[0]), int(window[1])
    inside = values[(values >= a) & (values <= b)]
    distinct = np.unique(inside).size
    if inside.size < MIN_WINDOW_EVENTS or distinct < MIN_WINDOW_VALUES:
        raise AnalysisError(f"{flag} {name}={a}:{b} holds {inside.size} events with {distinct} distinct values "
                            f"(need >= {MIN_WINDOW_EVENTS} events and >= {MIN_WINDOW_VALUES} distinct values)")


def _check_finite(value: float, flag: str, name: str, window: tuple[int, int]) -> None:
    if not np.isfinite(value):
        raise AnalysisError(f"{flag} {name}={int(window[0])}:{int(window[1])} gives no finite estimate "
                            f"(choose a window with data spread over it)")


def fit_exponent(chains: np.ndarray | Sequence[np.ndarray], window: tuple[int, int] | None = None,
                 small_window: tuple[int, int] | None = None, x_limit: float | None = None,
                 blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED,
                 name: str = "x") -> ExponentFit:
    """tau of one observable, with stat and sys errors, the crossover and the small window.

    `chains`: positive integer events of each chain in driving order.  `window`
    and `small_window` override the rule (inclusive ends); `x_limit` keeps the
    automatic windows below it (e.g. L/2 for lengths, which end at L).
    """
    chains = _as_chains(chains)
    allv = np.concatenate(chains) if chains else np.zeros(0)
    if allv.size == 0:
        raise AnalysisError(f"no {name} events to fit")
    vmax = int(allv.max())
    for label, w in (("window", window), ("small-window", small_window)):
        if w is not None:
            a, b = int(w[0]), int(w[1])
            if not (1 <= a < b <= vmax):
                raise AnalysisError(f"--{label} {name}={a}:{b} lies outside the data: {name} spans 1 .. {vmax} "
                                    f"(need 1 <= LO < HI <= {vmax})")
            _check_window_data(allv, (a, b), f"--{label}", name)
    # every window end of the families must be a histogram edge
    extra: list[int] = []
    for w in (window, small_window):
        if w is not None:
            for a, b in window_family(int(w[0]), int(w[1]), 1, vmax):
                extra += [a, b + 1]
    hist = block_histogram(chains, blocks, extra)
    W = bootstrap_weights(hist.counts.shape[0], replicates, seed)
    eff = effective_exponents(hist, W)
    auto = choose_windows(eff, x_limit)
    large = window if window is not None else auto.large
    if large is None:
        raise AnalysisError(f"too few {name} events for an exponent ({allv.size}; need >= {3 * MIN_TAIL} "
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
    chains = _as_chains(chains)
    a, b = int(window[0]), int(window[1])
    if not 1 <= a < b:
        raise AnalysisError(f"need a window 1 <= xmin < xmax, got [{a}, {b}]")
    # values above the window matter only through their number: one bin [b + 1, ...) keeps it;
    # the bins reach b, so that the MLE is truncated to the window even where the data end below it
    hist = block_histogram([np.minimum(c, b + 1) for c in chains], blocks, (a, b + 1), top=b)
    W = bootstrap_weights(hist.counts.shape[0], replicates, seed)
    return _fit_on(hist, W, [(a, b)], False, None, mle=mle)


def _family(window: tuple[int, int], upper: tuple[int, int] | None, vmax: int) -> list[tuple[int, int]]:
    """`window_family` of the window, and its upper half where the rule chose the window."""
    fam = window_family(int(window[0]), int(window[1]), 1, vmax)
    if upper is not None and tuple(upper) not in fam:
        fam.append(tuple(int(x) for x in upper))
    return fam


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
# Geometry: <y | x> ~ x^exponent
# =============================================================================

def fit_conditional(x_chains: Sequence[np.ndarray], y_chains: Sequence[np.ndarray],
                    window: tuple[int, int] | None = None, x_limit: float | None = None,
                    blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED,
                    name: str = "x", relation: tuple[float, np.ndarray] | None = None,
                    window_name: str | None = None) -> ScalingFit:
    """Exponent of <y | x> ~ x^e (D_par: y = size, zeta: y = width, x = length).

    Estimators: the least-squares slope of log <y | x> against log x (`mean`,
    quoted) and of <log y | x> (`log_mean`), over the fine log bins of x in the
    window.  The window is the plateau of the local slope e_eff(x), by the same
    rule as for tau; stat and sys as for `fit_exponent`.  `relation`, the same
    exponent from a scaling relation (see `analyze_pool`; its value and its
    bootstrap replicates over the same blocks), joins the estimates
    whose spread makes sys: the local slopes converge slowly (at mu0 = 1,
    <s | l> ~ l^1.5 (1 + c l^-1/2)), and the relation between the cumulative
    exponents is free of that correction.  Events with
    x > `x_limit` are left out (pass L - 1 for lengths: those that reach the
    bottom are cut by it).  `window_name` names a given window in messages (e.g. zeta).
    """
    xc, yc = _as_chains(x_chains), _as_chains(y_chains)
    if x_limit is not None:  # events cut by the lattice (length = L) do not follow the scaling form
        keep = [c <= x_limit for c in xc]
        xc, yc = [c[k] for c, k in zip(xc, keep)], [c[k] for c, k in zip(yc, keep)]
    x = np.concatenate(xc)
    y = np.concatenate(yc).astype(float)
    if x.size == 0:
        raise AnalysisError(f"no events for <y | {name}>")
    if x.min() < 1 or y.min() <= 0:
        raise AnalysisError("conditional means need positive x and y")
    label, B = block_index([c.size for c in xc], blocks)
    vmax = int(x.max())
    extra = []
    if window is not None:
        a, b = int(window[0]), int(window[1])
        if not (1 <= a < b <= vmax):
            raise AnalysisError(f"--window {window_name or name}={a}:{b} lies outside the data: {name} spans 1 .. {vmax}")
        _check_window_data(x, (a, b), "--window", window_name or name)
        for a2, b2 in window_family(a, b, 1, vmax):
            extra += [a2, b2 + 1]
    edges = np.unique(np.concatenate([_even_edges(vmax, PER_DECADE), np.asarray(extra, np.int64)]))
    M = edges.size - 1
    idx = label * M + np.searchsorted(edges, x, side="right") - 1
    sums = [np.bincount(idx, weights=w, minlength=B * M).reshape(B, M)
            for w in (None, y, np.log(y), np.log(x))]
    W = bootstrap_weights(B, replicates, seed)
    full = [s.sum(axis=0) for s in sums]
    boot = [W @ s for s in sums]

    def slopes(c, sy, sly, slx, i, j):
        """Both estimators on bins i..j-1 (leading axes: replicates)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            ok = c[..., i:j] > 0
            lxb = np.where(ok, slx[..., i:j] / c[..., i:j], 0.0)
            out = []
            for ly in (np.log(np.where(ok, sy[..., i:j] / c[..., i:j], 1.0)),
                       np.where(ok, sly[..., i:j] / c[..., i:j], 0.0)):
                wgt = ok.astype(float)
                nw = wgt.sum(axis=-1, keepdims=True)
                mx = (wgt * lxb).sum(-1, keepdims=True) / nw
                my = (wgt * ly).sum(-1, keepdims=True) / nw
                out.append(((wgt * (lxb - mx) * (ly - my)).sum(-1) / (wgt * (lxb - mx) ** 2).sum(-1)))
            # with the leading correction: ln<y|x> = a + e ln x + b x^-CORRECTION_OMEGA
            ly = np.log(np.where(ok, sy[..., i:j] / c[..., i:j], 1.0))
            basis = np.stack([np.ones_like(lxb), lxb, np.exp(-CORRECTION_OMEGA * lxb)], axis=-1) * ok[..., None]
            A_ = np.einsum("...ka,...kb->...ab", basis, basis)
            b_ = np.einsum("...ka,...k->...a", basis, ly)
            good = np.abs(np.linalg.det(A_)) > 1e-12 * np.abs(A_).max(axis=(-1, -2)) ** 3
            A_ = np.where(good[..., None, None], A_, np.eye(3))
            coef = np.linalg.solve(A_, b_[..., None])[..., 0]
            out.append(np.where(good & (ok.sum(-1) >= 4), coef[..., 1], np.nan))
        return out

    # local slopes on the coarse grid, for the plateau rule
    k = _coarse(edges)
    def coarse(s):
        cs = np.concatenate([np.zeros(s.shape[:-1] + (1,)), np.cumsum(s, axis=-1)], axis=-1)
        return np.diff(cs[..., k], axis=-1)
    cf = [coarse(s) for s in full]
    cb = [coarse(s) for s in boot]
    with np.errstate(invalid="ignore", divide="ignore"):
        def local(c, sy, slx):
            ly, lx = np.log(sy / c), slx / c
            return np.diff(ly, axis=-1) / np.diff(lx, axis=-1)
        val = local(cf[0], cf[1], cf[3])
        bt = local(cb[0], cb[1], cb[3])
        ncount = np.minimum(cf[0][:-1], cf[0][1:])
    lo, hi = edges[k][:-2], edges[k][2:]
    keep = ncount >= MIN_TAIL
    eff = Effective(np.sqrt(edges[k][:-2] * edges[k][2:])[keep], val[keep], _std(bt)[keep], lo[keep], hi[keep])
    if window is None:
        rule = choose_windows(eff, x_limit, two_scale=np.inf)
        if rule.large is None:
            raise AnalysisError(f"too few events for <y | {name}> (need >= {MIN_TAIL} per log bin)")
        windows_ = _family(rule.large, rule.upper, vmax)
    else:
        windows_ = _family((int(window[0]), int(window[1])), None, vmax)
    fam = []
    for k, (a, b) in enumerate(windows_):  # window ends snap to the fine grid (first edge >= the end)
        i, j = _edge_index(edges, a), _edge_index(edges, b + 1)
        if j - i >= 2 or k == 0:
            fam.append((a, b, i, max(j, i + 2)))
    point = np.array([slopes(*full, i, j) for *_, i, j in fam])       # (F, 3)
    bt = np.array([slopes(*boot, i, j) for *_, i, j in fam])           # (F, 3, R)
    i0, j0 = fam[0][2], fam[0][3]
    values = np.concatenate([point[:, 0], point[:, 1], point[:1, 2]])
    reps = np.concatenate([bt[:, 0].T, bt[:, 1].T, bt[:1, 2].T], axis=1)   # (R, 2F + 1)
    rel_value = None
    if relation is not None:
        rel_value, rel_boot = float(relation[0]), np.asarray(relation[1], float)
        if np.isfinite(rel_value) and rel_boot.shape == (reps.shape[0],):
            values = np.append(values, rel_value)
            reps = np.concatenate([reps, rel_boot[:, None]], axis=1)
    n = int(full[0][i0:j0].sum())
    value = float(point[0, 0])
    if window is not None:
        _check_finite(value, "--window", window_name or name, window)
    return ScalingFit(Estimate(value, float(_std(bt[0, 0])), systematic(values, reps)),
                      int(edges[i0]), int(edges[j0] - 1), n,
                      estimators={"mean": value, "log_mean": float(point[0, 1]),
                                  "corrected": float(point[0, 2]),
                                  "relation": _num(rel_value) if rel_value is not None else None},
                      effective=eff, boot=bt[0, 0])


# =============================================================================
# Outflow
# =============================================================================

def outflow_current(records: Mapping[str, np.ndarray]) -> np.ndarray:
    """J = outflow_bottom + outflow_side of every record (MODEL.md)."""
    missing = [n for n in ("outflow_bottom", "outflow_side") if n not in records]
    if missing:
        raise AnalysisError(f"the outflow needs {' and '.join(missing)}, which was not recorded")
    return np.asarray(records["outflow_bottom"], np.int64) + np.asarray(records["outflow_side"], np.int64)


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


def mean_interval(current_chains: Sequence[np.ndarray], blocks: int = BLOCKS,
                  replicates: int = BOOTSTRAP, seed: int = SEED) -> Estimate:
    """Mean number of grains between successive outflow events (J > 0), over all chains.

    Each interval belongs to the block of the grain that ends it; the time before
    a chain's first event is not an interval (it is censored).
    """
    chains = _as_chains(current_chains)
    label, B = block_index([c.size for c in chains], blocks)
    offsets = np.cumsum([0] + [c.size for c in chains])
    gaps, lab = [], []
    for c, off in zip(chains, offsets):   # one step per chain, vectorised inside
        t = np.flatnonzero(c > 0)
        gaps.append(np.diff(t).astype(float))
        lab.append(label[off + t[1:]] if t.size > 1 else np.zeros(0, np.int64))
    gaps, lab = np.concatenate(gaps), np.concatenate(lab).astype(np.int64)
    if gaps.size == 0:
        return Estimate(np.nan, np.nan, 0.0)
    return _ratio_bootstrap(gaps, np.ones_like(gaps), lab, B, replicates, seed)


@dataclass(frozen=True)
class CurrentSeries:
    """J(t) averaged over windows of `window` grains (Fig. 8) and its linear fit."""

    t: np.ndarray          # centre grain of each window, per chain (concatenated)
    J: np.ndarray          # mean J in each window
    chain: np.ndarray      # chain of each window
    mean: Estimate         # mean of J
    slope: Estimate        # dJ/dt per grain, a common slope with one intercept per chain


def current_series(current_chains: Sequence[np.ndarray], window: int = CURRENT_WINDOW,
                   blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED) -> CurrentSeries:
    chains = _as_chains(current_chains)
    ts, js, cs = [], [], []
    for k, c in enumerate(chains):
        n = c.size // window
        if n:
            js.append(c[:n * window].reshape(n, window).mean(axis=1))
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


# =============================================================================
# The final state
# =============================================================================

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


# =============================================================================
# Pools of runs
# =============================================================================

OBSERVABLES = ("duration", "size", "mass", "length", "outflow")   # the exponents the analysis quotes


@dataclass(frozen=True)
class Pool:
    """Runs of one model configuration (seeds, replicas) pooled for analysis.

    Each chain (one replica of one run) keeps its records in driving order, so
    the bootstrap cuts blocks inside chains and never joins two chains.
    `fields` are the observables every run recorded.
    """

    model: Any                               # the shared ModelConfig
    chains: tuple[Mapping[str, np.ndarray], ...]
    heights: np.ndarray                      # (chains, L, W) final states
    sources: tuple[str, ...]                 # the run (path) of each chain
    fields: tuple[str, ...]

    @property
    def L(self) -> int:
        return int(self.model.L)

    @property
    def grains(self) -> int:
        return int(sum(next(iter(c.values())).size for c in self.chains)) if self.fields else 0

    def has(self, name: str) -> bool:
        if name == "outflow":
            return {"outflow_bottom", "outflow_side"} <= set(self.fields)
        return name in self.fields

    def values(self, name: str, avalanches_only: bool = True) -> list[np.ndarray]:
        """Per chain: one observable of every avalanche ("outflow": J of every outflow event)."""
        if not self.has(name):
            raise AnalysisError(f"{name} was not recorded in {', '.join(sorted(set(self.sources)))}")
        if name == "outflow":
            return [j[j > 0] for j in self.current()]
        return [np.asarray(c[name])[avalanches(c)] if avalanches_only else np.asarray(c[name])
                for c in self.chains]

    def current(self) -> list[np.ndarray]:
        """Per chain: J of every record (time series)."""
        return [outflow_current(c) for c in self.chains]


def _model_dict(model: Any) -> dict[str, Any]:
    return model.to_dict() if hasattr(model, "to_dict") else dict(model)


def pool_runs(runs: Sequence[Any]) -> Pool:
    """Pool runs (objects with .model, .records, .state["heights"], .run["seed"], .path, as
    `recorder.read_run` returns them) of the same model configuration.

    Refuses runs with different model parameters, and two runs with the same seed
    (their random numbers are the same, so they are not independent).
    """
    runs = list(runs)
    if not runs:
        raise AnalysisError("no runs to pool")
    ref = _model_dict(runs[0].model)
    seeds: dict[Any, str] = {}
    for r in runs:
        m = _model_dict(r.model)
        diff = [k for k in sorted(set(ref) | set(m)) if ref.get(k) != m.get(k)]
        if diff:
            k = diff[0]
            raise AnalysisError(f"{r.path} and {runs[0].path} have different model parameters "
                                f"({k} = {m.get(k)!r} and {ref.get(k)!r}); a pool needs one configuration")
        seed = r.run.get("seed") if isinstance(getattr(r, "run", None), Mapping) else None
        if seed is not None and seed in seeds:
            raise AnalysisError(f"{r.path} and {seeds[seed]} have the same seed {seed}: "
                                f"they are not independent runs")
        seeds[seed] = r.path
    fields = tuple(n for n in runs[0].records if all(n in r.records for r in runs))
    chains, sources, heights = [], [], []
    for r in runs:
        R = int(np.asarray(r.state["heights"]).shape[0])
        for k in range(R):
            chains.append({n: np.asarray(r.records[n])[k] for n in fields})
            sources.append(r.path)
        heights.append(np.asarray(r.state["heights"]))
    return Pool(runs[0].model, tuple(chains), np.concatenate(heights), tuple(sources), fields)


def group_runs(runs: Sequence[Any]) -> dict[int, Pool]:
    """Pools by lattice size L: runs may differ in L (and W with W/L fixed), nothing else."""
    runs = list(runs)
    if not runs:
        raise AnalysisError("no runs given")
    ref = _model_dict(runs[0].model)
    aspect = ref["W"] / ref["L"]
    by_L: dict[int, list] = {}
    for r in runs:
        m = _model_dict(r.model)
        diff = [k for k in sorted(set(ref) | set(m)) if k not in ("L", "W") and ref.get(k) != m.get(k)]
        if not diff and m["W"] / m["L"] != aspect:
            diff = ["W"]
        if diff:
            k = diff[0]
            raise AnalysisError(f"{r.path} and {runs[0].path} have different model parameters "
                                f"({k} = {m.get(k)!r} and {ref.get(k)!r}); only L may differ between runs "
                                f"given together")
        by_L.setdefault(int(m["L"]), []).append(r)
    return {L: pool_runs(rs) for L, rs in sorted(by_L.items())}


# =============================================================================
# Moment analysis and data collapse across L
# =============================================================================

@dataclass(frozen=True)
class MomentAnalysis:
    """<X^q>_L ~ L^sigma(q), and what its linear part says.

    Simple finite-size scaling P(X, L) = X^-tau G(X / L^D) gives
    sigma(q) = D (q + 1 - tau) for q > tau - 1, a straight line: D is its slope
    and tau = 1 - intercept / D.  Fit on q >= LINEAR_Q_MIN.  Linearity test: the
    quadratic coefficient c of sigma(q) = a + b q + c q^2 on the same q; sigma
    is called linear when |c| < 3 stat(c).  sys of D and tau: the largest change
    when the smallest L is left out or the fit starts at q = LINEAR_Q_MIN + 0.5.
    """

    L: np.ndarray
    q: np.ndarray
    sigma: np.ndarray
    sigma_stat: np.ndarray
    D: Estimate
    tau: Estimate
    curvature: Estimate
    linear: bool
    moments: np.ndarray        # (L, q) log <X^q>

    def to_dict(self) -> dict[str, Any]:
        return {"L": [int(x) for x in self.L], "q": [float(x) for x in self.q],
                "sigma": [_num(x) for x in self.sigma], "sigma_stat": [_num(x) for x in self.sigma_stat],
                "D": self.D.to_dict(), "tau": self.tau.to_dict(), "curvature": self.curvature.to_dict(),
                "linear": bool(self.linear),
                "test": f"sigma(q) linear in q for q >= {LINEAR_Q_MIN} when |c| < 3 stat(c), "
                        f"c the q^2 coefficient"}


def _line(x: np.ndarray, y: np.ndarray, deg: int = 1) -> np.ndarray:
    """Least-squares polynomial coefficients (highest first) of y over the last axis of x."""
    V = np.vander(x, deg + 1)
    coef, *_ = np.linalg.lstsq(V, np.moveaxis(y, -1, 0).reshape(x.size, -1), rcond=None)
    return coef.reshape((deg + 1,) + y.shape[:-1])


def moment_analysis(chains_by_L: Mapping[int, Sequence[np.ndarray]], q: Sequence[float] = MOMENT_Q,
                    blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED) -> MomentAnalysis:
    """Moments of one observable (events of each chain, per L) against L; see `MomentAnalysis`."""
    Ls = np.array(sorted(chains_by_L), dtype=float)
    if Ls.size < 2:
        raise AnalysisError("the moment analysis needs runs at two or more L")
    q = np.asarray(q, float)
    logm, boot = [], []
    for k, L in enumerate(Ls):
        chains = _as_chains(chains_by_L[int(L)])
        v = np.concatenate(chains).astype(float)
        if v.size == 0:
            raise AnalysisError(f"no events at L = {int(L)} for the moment analysis")
        label, B = block_index([c.size for c in chains], blocks)
        # per-block sums of x^q, scaled by the largest value to stay in floating range
        scale = v.max()
        S = np.stack([np.bincount(label, weights=(v / scale) ** qq, minlength=B) for qq in q], axis=1)
        n = np.bincount(label, minlength=B).astype(float)
        W = bootstrap_weights(B, replicates, seed + k)
        logm.append(np.log(S.sum(0) / n.sum()) + q * np.log(scale))
        with np.errstate(divide="ignore", invalid="ignore"):
            boot.append(np.log((W @ S) / (W @ n)[:, None]) + q * np.log(scale))
    logm, boot = np.array(logm), np.array(boot)            # (nL, nq), (nL, R, nq)
    lL = np.log(Ls)
    sigma = _line(lL, logm.T)[0]                             # slope over L, per q
    sigma_b = _line(lL, np.moveaxis(boot, 0, -1))[0]         # (R, nq)

    def linear_part(sig, qmin=LINEAR_Q_MIN):
        sel = q >= qmin - 1e-9
        slope, icpt = _line(q[sel], sig[..., sel])
        return slope, 1.0 - icpt / slope

    D, tau = linear_part(sigma)
    Db, taub = linear_part(sigma_b)
    sel = q >= LINEAR_Q_MIN - 1e-9
    curv = _line(q[sel], sigma[sel], 2)[0]
    curvb = _line(q[sel], sigma_b[:, sel], 2)[0]
    alts = [linear_part(sigma, LINEAR_Q_MIN + 0.5)]
    if Ls.size >= 3:
        alts.append(linear_part(_line(lL[1:], logm[1:].T)[0]))
    D_sys = max(abs(a[0] - D) for a in alts)
    tau_sys = max(abs(a[1] - tau) for a in alts)
    c_stat = float(_std(curvb))
    return MomentAnalysis(Ls.astype(int), q, sigma, _std(sigma_b), Estimate(float(D), float(_std(Db)), float(D_sys)),
                          Estimate(float(tau), float(_std(taub)), float(tau_sys)),
                          Estimate(float(curv), c_stat, 0.0), bool(abs(curv) < 3 * c_stat), logm)


@dataclass(frozen=True)
class Collapse:
    """How well P(X, L) collapses under the multifractal form and under simple FSS.

    Both measures are in the same units, the mean squared difference of ln P
    between the curves of each pair of L, interpolated onto their common range
    and averaged over pairs, so the smaller one marks the better form.
    Multifractal: phi(alpha) = ln P / ln(L/L0) at alpha = ln(X/X0) / ln(L/L0);
    a difference dphi at one alpha is a difference ln(L/L0) dphi of ln P (for the
    pair: the geometric mean of their ln(L/L0)).  FSS: ln P + beta ln L against ln X - D ln L,
    with the beta and D that minimise the measure (scipy Nelder-Mead).
    """

    multifractal: float
    fss: float
    beta: float
    D: float
    curves: Mapping[int, tuple[np.ndarray, np.ndarray]]   # L -> (x, P), the log-binned densities

    def to_dict(self) -> dict[str, Any]:
        return {"multifractal": {"measure": _num(self.multifractal), "L0": L0, "X0": X0},
                "fss": {"measure": _num(self.fss), "beta": _num(self.beta), "D": _num(self.D)},
                "better": None if not (np.isfinite(self.multifractal) and np.isfinite(self.fss))
                else ("multifractal" if self.multifractal < self.fss else "fss")}


def _pair_measure(curves: Sequence[tuple[np.ndarray, np.ndarray, float]]) -> float:
    """Mean over pairs of the mean squared difference of y on the common u range; each curve is
    (u, y, w), and a pair's difference is multiplied by sqrt(w1 w2)."""
    out = []
    for a in range(len(curves)):
        for b in range(a + 1, len(curves)):
            (u1, y1, w1), (u2, y2, w2) = curves[a], curves[b]
            lo, hi = max(u1[0], u2[0]), min(u1[-1], u2[-1])
            if hi <= lo:
                continue
            u = np.concatenate([u1[(u1 >= lo) & (u1 <= hi)], u2[(u2 >= lo) & (u2 <= hi)]])
            d = (np.interp(u, u1, y1) - np.interp(u, u2, y2)) * np.sqrt(w1 * w2)
            out.append(np.mean(d * d))
    return float(np.mean(out)) if out else np.nan


def collapse(values_by_L: Mapping[int, np.ndarray], min_count: int = 10, beta0: float | None = None,
             D0: float | None = None, bins_per_decade: int = 10) -> Collapse:
    """Both collapse measures of one observable (events per L); bins with fewer than
    `min_count` events are left out (their noise would dominate the measures)."""
    curves = {}
    for L, v in sorted(values_by_L.items()):
        v = np.concatenate(_as_chains(v)) if not isinstance(v, np.ndarray) else v.ravel()
        c, p, n = _binned_counts(v, bins_per_decade)
        keep = n >= min_count
        if keep.sum() >= 2:
            curves[int(L)] = (c[keep], p[keep])
    if len(curves) < 2:
        raise AnalysisError("a collapse needs two or more L with data")
    mf = []
    for L, (x, p) in curves.items():
        a, f = multifractal_spectrum(x, p, L)
        mf.append((a, f, np.log(L / L0)))  # sqrt(w1 w2): the pair's geometric mean
    m_mf = _pair_measure(mf)
    logs = {L: (np.log(x), np.log(p)) for L, (x, p) in curves.items()}

    def fss(params):
        beta, D = params
        return _pair_measure([(lx - D * np.log(L), lp + beta * np.log(L), 1.0) for L, (lx, lp) in logs.items()])

    def safe(params):
        m = fss(params)
        return m if np.isfinite(m) else 1e6

    if D0 is None:
        # start from the shift of the largest value and of the density at a common x
        Ls = sorted(logs)
        D0 = float(np.polyfit(np.log(Ls), [logs[L][0][-1] for L in Ls], 1)[0]) if len(Ls) > 1 else 1.0
    if beta0 is None:
        beta0 = 1.3 * D0
    best = optimize.minimize(safe, [beta0, D0], method="Nelder-Mead",
                             options={"xatol": 1e-4, "fatol": 1e-8, "maxiter": 2000})
    return Collapse(m_mf, float(best.fun), float(best.x[0]), float(best.x[1]), curves)


# =============================================================================
# mu0* from runs over mu0
# =============================================================================

MU0_CRITERIA = {
    "plateau": "the large-avalanche plateau of tau_eff(size) falls to 1 + PLATEAU_TOL (P(s) stops "
               "decaying: a bump of huge slides replaces the power law); between the grid points "
               "where the plateau value crosses it",
    "spanning": "the fraction f of avalanches that reach the bottom row (length = L) jumps: the "
                "largest |d ln f / d mu0| between neighbouring grid points, where it is more than "
                "twice the median over the grid (a jump, not a steady decline)",
    "interval": "the mean interval between outflow events grows faster than exponentially: the "
                "first pair of neighbouring grid points (from the top) where -d ln(interval) / d mu0 "
                "exceeds twice its value between the two highest mu0",
}


def mu0_star(mu0: Sequence[float], plateau: Sequence[float] | None = None,
             spanning: Sequence[float] | None = None,
             interval: Sequence[float] | None = None) -> dict[str, dict[str, Any]]:
    """mu0* from up to three independent signatures (MU0_CRITERIA), each on the grid of mu0.

    Arguments are per grid point: the plateau value of tau_eff of sizes, the
    spanning fraction, the mean interval between outflow events (None where not
    measured).  Each answer is the midpoint of the two grid points that bracket
    it, with half their distance (the grid resolution) as its error; value None
    where the criterion is not met on the grid.
    """
    mu = np.asarray(mu0, float)
    order = np.argsort(-mu)
    mu = mu[order]
    if mu.size < 3 or np.unique(mu).size != mu.size:
        raise AnalysisError("mu0* needs runs at three or more distinct mu0")
    out: dict[str, dict[str, Any]] = {}

    def answer(k):
        return {"value": float(0.5 * (mu[k] + mu[k + 1])), "error": float(0.5 * (mu[k] - mu[k + 1]))}

    def col(x):
        return None if x is None else np.asarray(x, float)[order]

    p, s, t = col(plateau), col(spanning), col(interval)
    if p is not None:
        below = np.flatnonzero((p[:-1] > 1 + PLATEAU_TOL) & (p[1:] <= 1 + PLATEAU_TOL))
        out["plateau"] = {**(answer(int(below[0])) if below.size else {"value": None, "error": None}),
                          "criterion": MU0_CRITERIA["plateau"]}
    if s is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            rate = np.abs(np.diff(np.log(s)) / np.diff(mu))
        ok = np.isfinite(rate)
        k = int(np.nanargmax(np.where(ok, rate, np.nan))) if ok.any() else -1
        jump = k >= 0 and rate[k] > 2 * np.median(rate[ok])
        out["spanning"] = {**(answer(k) if jump else {"value": None, "error": None}),
                           "criterion": MU0_CRITERIA["spanning"]}
    if t is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            rate = -np.diff(np.log(t)) / np.diff(mu)      # > 0 when the interval grows as mu0 falls
        hit = np.flatnonzero(rate[1:] > 2 * rate[0]) + 1 if np.isfinite(rate[0]) and rate[0] > 0 else []
        out["interval"] = {**(answer(int(hit[0])) if len(hit) else {"value": None, "error": None}),
                           "criterion": MU0_CRITERIA["interval"]}
    return out


# =============================================================================
# The whole analysis of one pool, and of pools across L
# =============================================================================

GEOMETRY = {"D_par": "size", "zeta": "width"}   # <y | length> ~ length^exponent


@dataclass
class PoolAnalysis:
    """Everything `analyze_pool` measured; `to_dict` gives the JSON shape of the command."""

    L: int
    exponents: dict[str, ExponentFit | None]
    geometry: dict[str, ScalingFit | None]
    mean_interval: Estimate | None
    current: CurrentSeries | None
    height: Estimate
    slope: Estimate
    spanning: float | None
    notes: list[str]
    outflow_density: tuple[np.ndarray, np.ndarray] | None = None   # P(J) over outflow events (log bins)

    def to_dict(self) -> dict[str, Any]:
        null = Estimate(np.nan, np.nan, np.nan).to_dict()
        return {"L": self.L,
                "exponents": {k: (f.to_dict() if f is not None else None) for k, f in self.exponents.items()},
                **{k: (g.to_dict() if g is not None else None) for k, g in self.geometry.items()},
                "outflow": {"mean_interval": self.mean_interval.to_dict() if self.mean_interval else null,
                            "mean_current": self.current.mean.to_dict() if self.current else null,
                            "current_slope": self.current.slope.to_dict() if self.current else null,
                            "distribution": None if self.outflow_density is None else
                            {"J": [float(v) for v in self.outflow_density[0]],
                             "P": [float(v) for v in self.outflow_density[1]]}},
                "state": {"mean_height": self.height.to_dict(), "mean_slope": self.slope.to_dict()},
                "spanning_fraction": _num(self.spanning) if self.spanning is not None else None,
                "notes": list(self.notes)}


def analyze_pool(pool: Pool, windows: Mapping[str, tuple[int, int]] | None = None,
                 small_windows: Mapping[str, tuple[int, int]] | None = None,
                 observables: Sequence[str] | None = None) -> PoolAnalysis:
    """Exponents (OBSERVABLES), D_par, zeta, outflow and state of one pool.

    `windows` / `small_windows` override the rule per observable (D_par and zeta
    take windows of length).  Observables that were not recorded are skipped
    with a note, unless named in `observables` or in a window, which is an error.
    """
    windows, small_windows = dict(windows or {}), dict(small_windows or {})
    asked = set(observables or ()) | set(windows) | set(small_windows)
    known = set(OBSERVABLES) | set(GEOMETRY)
    unknown = sorted(asked - known)
    if unknown:
        raise AnalysisError(f"unknown observable {unknown[0]!r}; known: {', '.join(OBSERVABLES + tuple(GEOMETRY))}")
    for k in small_windows:
        if k in GEOMETRY:
            raise AnalysisError(f"--small-window {k}: only distributions have a small-avalanche window")
    needs = {k: ([k] if k in OBSERVABLES else ["length", GEOMETRY[k]]) for k in known}
    for k in sorted(asked):
        missing = [n for n in needs[k] if not pool.has(n)]
        if missing:
            files = ", ".join(sorted(set(pool.sources)))
            raise AnalysisError(f"{k} was not recorded in {files}" if missing == [k] else
                                f"{k} needs {' and '.join(missing)}, not recorded in {files}")
    todo = list(observables) if observables else list(known)
    if pool.grains == 0 and any(pool.has(n) for n in needs["size"] + ["outflow"]):
        raise AnalysisError(f"{', '.join(sorted(set(pool.sources)))}: no recorded grains")
    if any(pool.has(n) for n in needs["size"] + ["mass", "duration", "length"]):
        n_aval = sum(int(avalanches(c).sum()) for c in pool.chains)
        if n_aval == 0:  # every table entry would be empty: say so instead
            raise AnalysisError(f"{', '.join(sorted(set(pool.sources)))}: no avalanches in {pool.grains} "
                                f"recorded grains (nothing toppled); nothing to analyse")
    notes: list[str] = []
    L = pool.L
    exps: dict[str, ExponentFit | None] = {}
    for k in OBSERVABLES:
        if k not in todo:
            continue
        if not pool.has(needs[k][0]):
            exps[k] = None
            notes.append(f"{k}: not recorded")
            continue
        try:
            exps[k] = fit_exponent(pool.values(k), windows.get(k), small_windows.get(k),
                                   x_limit=L if k == "length" else None, name=k)
        except AnalysisError as exc:
            if k in windows or k in small_windows:
                raise
            exps[k] = None
            notes.append(f"{k}: {exc}")
    geo: dict[str, ScalingFit | None] = {}
    # scaling relations: P(l >= x) = P(s >= x^D) gives tau_l - 1 = D_par (tau_s - 1); compact
    # avalanches (size ~ length x width, as the paper's D_par = 1 + zeta) give zeta = D_par - 1
    relation: dict[str, tuple | None] = {"D_par": None, "zeta": None}
    tl, ts = exps.get("length"), exps.get("size")
    if tl is not None and ts is not None and ts.tau > 1 and tl.boot is not None and ts.boot is not None:
        # the same avalanches, hence the same blocks and bootstrap replicates
        relation["D_par"] = ((tl.tau - 1) / (ts.tau - 1), (tl.boot - 1) / (ts.boot - 1))
    for k, y in GEOMETRY.items():
        if k not in todo:
            continue
        if not (pool.has("length") and pool.has(y)):
            geo[k] = None
            notes.append(f"{k}: length or {y} not recorded")
            continue
        try:
            if k == "zeta" and geo.get("D_par") is not None and geo["D_par"].boot is not None:
                relation["zeta"] = (geo["D_par"].estimate.value - 1, geo["D_par"].boot - 1)
            geo[k] = fit_conditional(pool.values("length"), pool.values(y), windows.get(k), x_limit=L - 1,
                                     name="length", relation=relation[k], window_name=k)
        except AnalysisError as exc:
            if k in windows:
                raise
            geo[k] = None
            notes.append(f"{k}: {exc}")
    interval = current = density = None
    if pool.has("outflow"):
        J = pool.current()
        interval = mean_interval(J)
        events = np.concatenate([j[j > 0] for j in J])
        density = log_binned_density(events) if events.size else None
        try:
            current = current_series(J)
        except AnalysisError as exc:
            notes.append(f"J(t): {exc}")
    height, slope = state_means(pool.heights, pool.model.boundary == "periodic")
    spanning = None
    if pool.has("length"):
        lengths = np.concatenate(pool.values("length"))
        spanning = float((lengths >= L).mean()) if lengths.size else None
    return PoolAnalysis(L, exps, geo, interval, current, height, slope, spanning, notes, density)


def analyze_sizes(pools: Mapping[int, Pool], observables: Sequence[str] = ("duration", "size", "mass",
                                                                            "outflow")) -> dict[str, Any]:
    """Moment analysis and both collapses, per observable, across the pools' L."""
    moments, collapses = {}, {}
    for k in observables:
        if not all(p.has(k) for p in pools.values()):
            continue
        per_L = {L: p.values(k) for L, p in pools.items()}
        m = moment_analysis(per_L)
        moments[k] = m
        if k in ("duration", "size", "outflow"):
            collapses[k] = collapse({L: np.concatenate(v) for L, v in per_L.items()},
                                    beta0=m.tau.value * m.D.value, D0=m.D.value)
    return {"moments": moments, "collapse": collapses}


# =============================================================================
# Additions for scripts/reproduce.py: per-grain means, the time-averaged
# height, an exponential fit (Fig. 6 inset)
# =============================================================================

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


@dataclass(frozen=True)
class ExponentialFit:
    """y = amplitude * exp(-rate * x) by weighted least squares on ln y."""

    rate: Estimate
    amplitude: float
    chi2: float            # of the straight line in ln y
    dof: int
    curvature: Estimate    # q^2-like coefficient of a quadratic in x: 0 for a pure exponential

    def to_dict(self) -> dict[str, Any]:
        return {"rate": self.rate.to_dict(), "amplitude": _num(self.amplitude), "chi2": _num(self.chi2),
                "dof": int(self.dof), "curvature": self.curvature.to_dict()}


def fit_exponential(x: np.ndarray, y: np.ndarray, y_err: np.ndarray) -> ExponentialFit:
    """Rate of y ~ exp(-rate x) (Fig. 6 inset: intervals against mu0).

    stat: from the weights (errors of ln y = y_err / y); sys: the largest change
    of the rate when either end point is left out.  `curvature`: the quadratic
    coefficient of ln y in x with its error; a pure exponential has 0.
    """
    x, y, e = (np.asarray(a, float) for a in (x, y, y_err))
    ok = np.isfinite(x) & np.isfinite(y) & (y > 0) & np.isfinite(e) & (e > 0)
    x, ly, w = x[ok], np.log(y[ok]), (y[ok] / e[ok])
    if x.size < 3:
        raise AnalysisError("an exponential fit needs three or more points")
    coef, cov = np.polyfit(x, ly, 1, w=w, cov="unscaled")
    chi2 = float(np.sum((w * (ly - np.polyval(coef, x))) ** 2))
    alts = [np.polyfit(x[s], ly[s], 1, w=w[s])[0] for s in (slice(1, None), slice(None, -1)) if x[s].size >= 3]
    sys = max((abs(a - coef[0]) for a in alts), default=0.0)
    if x.size >= 4:
        c2, cov2 = np.polyfit(x, ly, 2, w=w, cov="unscaled")
        curv = Estimate(float(c2[0]), float(np.sqrt(cov2[0, 0])), 0.0)
    else:
        curv = Estimate(np.nan, np.nan, 0.0)
    return ExponentialFit(Estimate(float(-coef[0]), float(np.sqrt(cov[0, 0])), float(sys)),
                          float(np.exp(coef[1])), chi2, int(x.size - 2), curv)
