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


def downward_slopes(heights: np.ndarray, periodic: bool) -> tuple[np.ndarray, np.ndarray]:
    """heights (chains, L, W) -> the slopes h - h_nb to the left and right downward neighbour
    of every site, (chains, L * W) each (MODEL.md's lattice; a sink reads 0)."""
    R, L, W = heights.shape
    left, right = _downward_tables(L, W, periodic)
    flat = np.concatenate([heights.reshape(R, -1), np.zeros((R, 1))], axis=1)   # index -1 reads the sink's 0
    return flat[:, :-1] - flat[:, left], flat[:, :-1] - flat[:, right]


def state_means(heights: np.ndarray, periodic: bool) -> tuple[Estimate, Estimate]:
    """Mean height and mean slope of final states (chains, L, W).

    The slope is h - h_nb averaged over every site and both of its downward
    neighbours (MODEL.md's lattice, sinks read 0, so open sides count their side
    sinks); each average is per chain, the error the spread between chains.
    """
    h = np.asarray(heights, np.float64)
    if h.ndim == 2:
        h = h[None]
    R = h.shape[0]
    s_left, s_right = downward_slopes(h, periodic)
    slope = (s_left + s_right).mean(axis=1) / 2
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
    series = height_series(current_chains, final_heights)
    if first is not None:
        series = [s[:first] for s in series]
    return mean_per_grain(series, blocks, replicates, seed)


def height_series(current_chains: Sequence[np.ndarray], final_heights: np.ndarray) -> list[np.ndarray]:
    """Per chain: the mean height per site after every grain (conservation, as in
    `time_mean_height`)."""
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
        series.append(content / sites)
    return series


# The steady-state check (docs/reproducing.md, "Finite-size campaign"): the mean height of
# the first half of a record against its second half.
STEADY_SIGMA = 3.0       # halves must agree within this many errors of their difference
BLOCK_TAU = 4.0          # bootstrap blocks this many integrated correlation times long where they fit
MAX_BLOCKS = 10          # blocks per chain and half at most
MIN_BLOCKS = 2           # and at least (shorter blocks than BLOCK_TAU tau: the check gets stricter)
TAU_POINTS = 1 << 16     # the series is averaged down to at most this many points for tau
TAU_MIN_BLOCKS = 32      # blocking: block lengths up to n / 32 (the variance of 32 means: +- 25 %)


def integrated_time(x: np.ndarray, points: int = TAU_POINTS) -> float:
    """Integrated autocorrelation time (in elements of x) by blocking (Flyvbjerg and Petersen):
    tau_b = b Var(means of blocks of b) / (2 Var(x)) for b = 1, 2, 4, ... up to n / TAU_MIN_BLOCKS,
    and tau = the largest tau_b.  Blocking, not a windowed sum of the autocorrelation: the mean
    height's autocorrelation drops fast and then carries a long tail (block means of 10 L^2
    still correlate at 0.5 at L = 32, mu0 = 0.7), which a window cuts off.  The linear trend is
    removed first (a drift is what the check tests, not part of the fluctuations' memory).  The
    largest tau_b errs high, which makes the blocks longer and the check more lenient, never
    stricter.  The series is averaged over steps of s to at most `points` values first."""
    x = np.asarray(x, float)
    step = max(1, int(np.ceil(x.size / points)))
    n = x.size // step
    if n < 2 * TAU_MIN_BLOCKS:
        raise AnalysisError(f"an autocorrelation time needs {2 * TAU_MIN_BLOCKS * step} or more values, got {x.size}")
    y = x[:n * step].reshape(n, step).mean(axis=1)
    t = np.arange(n)
    y = y - np.polyval(np.polyfit(t, y, 1), t)
    v1 = float(np.mean((x[:n * step].reshape(n, step) - x[:n * step].reshape(n, step).mean(axis=1)[:, None]) ** 2)
               + np.var(y))                      # Var(x) about the (trend-free) step means
    if v1 <= 0:
        return 0.5
    tau = 0.5
    b = 1
    while n // b >= TAU_MIN_BLOCKS:
        m = y[:(n // b) * b].reshape(-1, b).mean(axis=1)
        tau = max(tau, b * step * float(np.var(m, ddof=1)) / (2 * v1))
        b *= 2
    return float(tau)


def steady_state_check(series: Sequence[np.ndarray], sigma: float = STEADY_SIGMA,
                       replicates: int = BOOTSTRAP, seed: int = SEED) -> dict:
    """Is a record in its steady state?  The mean of the first half of every chain's series
    against that of the second half.

    Each half's error is a block bootstrap over all chains with k blocks per chain,
    k = half / (BLOCK_TAU tau) within [MIN_BLOCKS, MAX_BLOCKS], tau the largest of the
    chains' `integrated_time`.  Blocking measures tau only up to about n / 64 (blocks of
    n / 32), so on a record shorter than its correlation time tau reads low, the blocks
    are too short and the error too small: the check gets stricter, never more lenient
    (a fail is then rerun with a longer transient by the campaign, and refused if it
    fails again).  "pass": |second - first| <= sigma x the error of the difference;
    "fail": beyond it (a drift).
    """
    chains = _as_chains(series)
    n = min(c.size for c in chains)
    half = n // 2
    tau = max(integrated_time(c[:2 * half]) for c in chains)
    k = int(np.clip(half // (BLOCK_TAU * tau), MIN_BLOCKS, MAX_BLOCKS))
    out = {"tau_int": tau, "half": int(half), "blocks_per_chain": k, "block_tau": half / k / tau, "sigma": sigma}
    first = mean_per_grain([c[:half] for c in chains], k * len(chains), replicates, seed)
    second = mean_per_grain([c[half:2 * half] for c in chains], k * len(chains), replicates, seed + 1)
    z = (second.value - first.value) / max(np.hypot(first.stat, second.stat), 1e-300)
    ok = abs(z) <= sigma
    out.update(status="pass" if ok else "fail", first=first.to_dict(), second=second.to_dict(), z=float(z),
               reason=f"second half - first half = {second.value - first.value:.3g}, {abs(z):.1f} errors "
                      f"({'<=' if ok else '>'} {sigma:g}); {k} blocks of {half / k / tau:.1f} tau per chain")
    return out
