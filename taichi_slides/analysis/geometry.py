"""Geometry of avalanches: exponents of conditional means <y | x> ~ x^e (D_par: y = size,
zeta: y = width, x = length), with the window rule of `windows` applied to the local
slope and stat and sys as for the exponents of `distributions`.

`conditional_mean` and `fit_scaling` are kept from the first analysis layer.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from .bootstrap import (BLOCKS, BOOTSTRAP, SEED, AnalysisError, Estimate, _as_chains, _num, _std, block_index,
                        bootstrap_weights, systematic)
from .histograms import PER_DECADE, _even_edges
from .tally import JointTally, joint_tally
from .windows import (MIN_TAIL, Effective, _check_finite, _check_window_data, _coarse, _edge_index, _family,
                      choose_windows, window_family)

CORRECTION_OMEGA = 0.5  # leading correction to <y | x> ~ x^e: x^-1/2, the lattice offset of a
                        # width ~ x^(1/2) (at mu0 = 1, <s | l> = a l^1.5 + b l + ...)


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


def fit_conditional(x_chains: Sequence[np.ndarray] | JointTally, y_chains: Sequence[np.ndarray] | None,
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
    `x_chains` may be the events' `JointTally` (cut at the same `x_limit`), `y_chains` then None.
    """
    if isinstance(x_chains, JointTally):
        t = joint_tally(x_chains, None, x_limit)   # refuses a tally cut at another x_limit
        if t.n == 0:
            raise AnalysisError(f"no events for <y | {name}>")
        x, y, label, B, w = t.x, t.y.astype(float), t.block, t.B, t.count
    else:
        xc, yc = _as_chains(x_chains), _as_chains(y_chains)
        if x_limit is not None:  # events cut by the lattice (length = L) do not follow the scaling form
            keep = [c <= x_limit for c in xc]
            xc, yc = [c[k] for c, k in zip(xc, keep)], [c[k] for c, k in zip(yc, keep)]
        x = np.concatenate(xc)
        y = np.concatenate(yc).astype(float)
        if x.size == 0:
            raise AnalysisError(f"no events for <y | {name}>")
        label, B = block_index([c.size for c in xc], blocks)
        w = None
    if x.min() < 1 or y.min() <= 0:
        raise AnalysisError("conditional means need positive x and y")
    vmax = int(x.max())
    extra = []
    if window is not None:
        a, b = int(window[0]), int(window[1])
        if not (1 <= a < b <= vmax):
            raise AnalysisError(f"--window {window_name or name}={a}:{b} lies outside the data: {name} spans 1 .. {vmax}")
        _check_window_data(x, (a, b), "--window", window_name or name, w)
        for a2, b2 in window_family(a, b, 1, vmax):
            extra += [a2, b2 + 1]
    edges = np.unique(np.concatenate([_even_edges(vmax, PER_DECADE), np.asarray(extra, np.int64)]))
    M = edges.size - 1
    idx = label * M + np.searchsorted(edges, x, side="right") - 1
    # a tally's sums run over its (block, x, y) entries: exact counts, so any order of arrival gives the same bits
    weights = (None, y, np.log(y), np.log(x)) if w is None else (w, w * y, w * np.log(y), w * np.log(x))
    sums = [np.bincount(idx, weights=v, minlength=B * M).reshape(B, M) for v in weights]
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
# Kept from the first analysis layer (scripts use these)
# =============================================================================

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
