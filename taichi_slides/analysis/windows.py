"""Effective exponents on log bins, the rule that chooses the fit windows from them, and
the family of nearby windows whose spread enters the systematic error.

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

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .bootstrap import AnalysisError, _std, bootstrap_weights
from .histograms import BlockHistogram, _tails

EFF_PER_DECADE = 5     # coarser grid of the effective exponents
PLATEAU_TOL = 0.05     # flatness of a plateau of tau_eff (absolute)
TWO_SCALE = 0.12       # small-x excess of tau_eff that counts as a second scale
MIN_TAIL = 100         # events above a tau_eff point for it to count
LARGE_XMIN = 8         # the large window starts here (the density's lattice corrections ~ 1/x)
FAMILY_FACTORS = (2 ** -0.5, 1.0, 2 ** 0.5)
FAMILY_MIN_SPAN = 3    # xmax / xmin of a family member, at least
MIN_WINDOW_VALUES = 3  # distinct event values inside a given window: two points fix a line, not a test of it
MIN_WINDOW_EVENTS = 30  # events inside a given window (a bootstrap over 40 blocks needs some in most blocks)


@dataclass(frozen=True)
class Effective:
    """Local exponents on log bins: tau_eff (or D_eff) at x, with bootstrap errors."""

    x: np.ndarray
    value: np.ndarray
    stat: np.ndarray
    lo: np.ndarray     # bin edges of each point
    hi: np.ndarray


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


def _family(window: tuple[int, int], upper: tuple[int, int] | None, vmax: int) -> list[tuple[int, int]]:
    """`window_family` of the window, and its upper half where the rule chose the window."""
    fam = window_family(int(window[0]), int(window[1]), 1, vmax)
    if upper is not None and tuple(upper) not in fam:
        fam.append(tuple(int(x) for x in upper))
    return fam


def _edge_index(edges: np.ndarray, x: int) -> int:
    return int(np.searchsorted(edges, x))


def _check_window_data(values: np.ndarray, window: tuple[int, int], flag: str, name: str,
                       counts: np.ndarray | None = None) -> None:
    """Refuse a given window that holds too few events or distinct values for a slope
    (`counts`: the events of each value, where `values` are a tally's)."""
    a, b = int(window[0]), int(window[1])
    sel = (values >= a) & (values <= b)
    n = int(sel.sum()) if counts is None else int(counts[sel].sum())
    distinct = np.unique(values[sel]).size
    if n < MIN_WINDOW_EVENTS or distinct < MIN_WINDOW_VALUES:
        raise AnalysisError(f"{flag} {name}={a}:{b} holds {n} events with {distinct} distinct values "
                            f"(need >= {MIN_WINDOW_EVENTS} events and >= {MIN_WINDOW_VALUES} distinct values)")


def _check_finite(value: float, flag: str, name: str, window: tuple[int, int]) -> None:
    if not np.isfinite(value):
        raise AnalysisError(f"{flag} {name}={int(window[0])}:{int(window[1])} gives no finite estimate "
                            f"(choose a window with data spread over it)")
