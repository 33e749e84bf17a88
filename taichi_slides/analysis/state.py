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
BLOCK_TAU = 4.0          # bootstrap blocks at least this many integrated correlation times long
MAX_BLOCKS = 10          # blocks per chain and half at most
MIN_BLOCKS = 2           # fewer per chain and half: the error is not trusted ("short")
TAU_WINDOW = 6.0         # Sokal's automatic window: sum the autocorrelation up to M >= 6 tau
TAU_POINTS = 1 << 16     # the series is thinned to at most this many points for tau


def integrated_time(x: np.ndarray, window: float = TAU_WINDOW, points: int = TAU_POINTS) -> float:
    """Integrated autocorrelation time (in elements of x) of a series with its linear trend
    removed (a drift is what the check tests, not part of the fluctuations' memory):
    tau = 1/2 + sum_{t=1..M} rho(t), M the first lag >= window tau (Sokal).  The series is
    thinned by a step s to at most `points` values, so tau is known only down to s."""
    x = np.asarray(x, float)
    step = max(1, int(np.ceil(x.size / points)))
    y = x[::step]
    n = y.size
    if n < 8:
        raise AnalysisError(f"an autocorrelation time needs 8 or more values, got {n}")
    t = np.arange(n)
    y = y - np.polyval(np.polyfit(t, y, 1), t)
    if not np.any(y):
        return float(step) / 2
    f = np.fft.rfft(y, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    acf = acf / acf[0]
    tau = 0.5
    for M in range(1, n):
        tau += acf[M]
        if M >= window * tau:
            break
    return float(max(tau, 0.5) * step)


def steady_state_check(series: Sequence[np.ndarray], sigma: float = STEADY_SIGMA,
                       replicates: int = BOOTSTRAP, seed: int = SEED) -> dict:
    """Is a record in its steady state?  The mean of the first half of every chain's series
    against that of the second half.

    Each half's error is a block bootstrap over all chains with blocks of >= BLOCK_TAU
    integrated times (the largest of the chains', `integrated_time`), at most MAX_BLOCKS
    per chain.  "pass": |second - first| <= sigma x the error of the difference; "fail":
    beyond it (a drift); "short": fewer than MIN_BLOCKS such blocks fit in a half, so
    the error cannot be trusted and the steady state is not proved.
    """
    chains = _as_chains(series)
    n = min(c.size for c in chains)
    if n < 16:
        raise AnalysisError(f"a steady-state check needs 16 or more grains per chain, got {n}")
    half = n // 2
    tau = max(integrated_time(c[:2 * half]) for c in chains)
    k = min(MAX_BLOCKS, int(half // (BLOCK_TAU * tau)))
    out = {"tau_int": tau, "half": int(half), "blocks_per_chain": k, "sigma": sigma}
    if k < MIN_BLOCKS:
        out.update(status="short", first=None, second=None, z=None,
                   reason=f"a half holds {half / tau:.1f} integrated times (tau = {tau:.3g} grains), "
                          f"fewer than {MIN_BLOCKS} blocks of {BLOCK_TAU:g} tau per chain")
        return out
    first = mean_per_grain([c[:half] for c in chains], k * len(chains), replicates, seed)
    second = mean_per_grain([c[half:2 * half] for c in chains], k * len(chains), replicates, seed + 1)
    z = (second.value - first.value) / max(np.hypot(first.stat, second.stat), 1e-300)
    ok = abs(z) <= sigma
    out.update(status="pass" if ok else "fail", first=first.to_dict(), second=second.to_dict(), z=float(z),
               reason=f"second half - first half = {second.value - first.value:.3g}, {abs(z):.1f} errors "
                      f"({'<=' if ok else '>'} {sigma:g})")
    return out
