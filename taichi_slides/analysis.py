"""Statistics of records: distributions, exponent fits with error bars.

Pure functions of NumPy arrays; nothing here plots or writes files.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize


@dataclass(frozen=True)
class PowerLawFit:
    """tau of P(x) ~ x^-tau on xmin <= x <= xmax (so P(X >= x) ~ x^(1 - tau) there)."""

    tau: float
    error: float      # one standard error, from the Fisher information of the likelihood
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

    Fits the density, so corrections to scaling at small x weigh in; prefer
    `fit_cumulative` for the paper's integrated distributions.

    Truncation at xmax keeps the finite-size cutoff out of the fit; the error is
    1 / sqrt(n * Var_tau[log x]), the inverse Fisher information.
    """
    v = np.asarray(values).ravel()
    v = v[(v >= xmin) & (v <= xmax)].astype(np.float64)
    if xmin < 1 or xmax <= xmin:
        raise ValueError(f"need 1 <= xmin < xmax, got xmin={xmin}, xmax={xmax}")
    if v.size < 10:
        raise ValueError(f"only {v.size} events in [{xmin}, {xmax}]; need at least 10")
    support = np.arange(xmin, xmax + 1, dtype=np.float64)
    log_support = np.log(support)
    mean_log = np.log(v).mean()

    def negative_log_likelihood(tau: float) -> float:
        log_z = np.logaddexp.reduce(-tau * log_support)
        return tau * mean_log + log_z

    best = optimize.minimize_scalar(negative_log_likelihood, bounds=(0.0, 6.0), method="bounded",
                                    options={"xatol": 1e-7})
    tau = float(best.x)
    w = np.exp(-tau * log_support - np.logaddexp.reduce(-tau * log_support))
    var_log = float((w * log_support**2).sum() - (w * log_support).sum() ** 2)
    return PowerLawFit(tau, 1.0 / np.sqrt(v.size * var_log), int(xmin), int(xmax), int(v.size))


def _cumulative_slope(values: np.ndarray, points: np.ndarray) -> float:
    v = np.sort(values)
    tail = 1.0 - np.searchsorted(v, points, side="left") / v.size  # P(X >= x)
    keep = tail > 0
    return float(np.polyfit(np.log(points[keep]), np.log(tail[keep]), 1)[0])


def fit_cumulative(values: np.ndarray, xmin: float, xmax: float, blocks: int = 20,
                   points: int = 16, seed: int = 0) -> PowerLawFit:
    """tau from the slope of log P(X >= x) on [xmin, xmax] (MODEL.md's form, x^(1 - tau)).

    The cumulative is exact up to the cutoff (capping large events does not change
    {X >= x} below it), so it has fewer small-x corrections than the density.
    Its points are correlated, so the error is a bootstrap over `blocks`
    consecutive blocks of the event sequence (which also covers the correlation of
    successive avalanches).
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


def avalanches(records: dict[str, np.ndarray]) -> np.ndarray:
    """Mask of the records that are avalanches (size > 0)."""
    return np.asarray(records["size"]) > 0


def log_binned_density(values: np.ndarray, bins_per_decade: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Probability per integer of positive integer values in logarithmic bins (centres, P).

    Bin edges after the first are even, so each wide bin holds as many even as
    odd integers: outflows come in pairs at mu0 = 1, and unequal parity counts
    would make the density zigzag.
    """
    v = np.asarray(values).ravel()
    v = v[v > 0]
    if v.size == 0:
        return np.zeros(0), np.zeros(0)
    top = np.log10(v.max() + 2)
    raw = np.logspace(np.log10(2), top, max(2, int(np.ceil(top * bins_per_decade)) + 1))
    edges = np.unique(np.concatenate([[1, 2], 2 * np.ceil(raw / 2)]))
    edges = np.append(edges[edges <= v.max()], v.max() + 1)  # the last bin ends at the maximum
    counts, _ = np.histogram(v, bins=edges)
    widths = np.diff(edges)  # integers inside each bin
    keep = counts > 0
    centres = np.sqrt(edges[:-1] * (edges[1:] - 1).clip(min=1))
    return centres[keep], counts[keep] / widths[keep] / v.size


def multifractal_spectrum(x: np.ndarray, p: np.ndarray, L: float, L0: float = 0.25,
                          X0: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """The paper's Eqs. (1)-(2): alpha = log(X/X0) / log(L/L0), phi = log P / log(L/L0).

    Curves from several L collapse onto one phi(alpha) when the multifractal form
    P(X, L) ~ (L/L0)^phi(alpha) holds (L0 = X0 = 1/4 in the paper).
    """
    x = np.asarray(x, np.float64)
    p = np.asarray(p, np.float64)
    keep = (x > 0) & (p > 0)
    scale = np.log(L / L0)
    return np.log(x[keep] / X0) / scale, np.log(p[keep]) / scale
