"""Estimators of tau on a window, vectorised over bootstrap replicates: the maximum
likelihood fit of a discrete power law truncated to the window (`mle_tau`, and
`binned_mle_tau` on histogram bins) and the least-squares slope of log P(X >= x)
at the bin edges of the window (`_cumulative_tau`)."""
from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from scipy import optimize

from .histograms import _tails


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
