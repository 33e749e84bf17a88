"""Scaling across lattice sizes L: moments <X^q>_L ~ L^sigma(q) (`moment_analysis`) and
how well P(X, L) collapses under the paper's multifractal form and under simple
finite-size scaling (`collapse`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
from scipy import optimize

from .bootstrap import (BLOCKS, BOOTSTRAP, SEED, AnalysisError, Estimate, _as_chains, _num, _std, block_index,
                        bootstrap_weights)
from .histograms import _binned_counts
from .tally import Tally

MOMENT_Q = tuple(np.round(np.arange(0.5, 4.01, 0.25), 2))
LINEAR_Q_MIN = 1.5     # simple FSS: sigma(q) = D (q - tau + 1) for q > tau - 1 (tau < 2); the
                       # lower limit of <X^q> adds L^-D(q + 1 - tau) corrections, small from 1.5 on
L0 = X0 = 0.25         # the paper's multifractal reference scales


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


def log_moments(chains_by_L: Mapping[int, Sequence[np.ndarray]], q: Sequence[float] = MOMENT_Q,
                blocks: int = BLOCKS, replicates: int = BOOTSTRAP,
                seed: int = SEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ln <X^q>_L per L (sorted) and q, and its block-bootstrap replicates.

    Returns (L, logm (nL, nq), boot (nL, R, nq)); replicate r at the k-th L uses
    the weights of seed + k, so any subset of L gives a joint bootstrap (the
    sizes are independent samples) and `moment_analysis` and `fss` agree.
    """
    Ls = np.array(sorted(chains_by_L), dtype=float)
    q = np.asarray(q, float)
    logm, boot = [], []
    for k, L in enumerate(Ls):
        t = chains_by_L[int(L)]
        if isinstance(t, Tally):   # sums over the (block, value) entries: any order of arrival, the same bits
            v, label, B, w = t.value.astype(float), t.block, t.B, t.count
        else:
            chains = _as_chains(t)
            v = np.concatenate(chains).astype(float)
            label, B = block_index([c.size for c in chains], blocks)
            w = None
        if v.size == 0:
            raise AnalysisError(f"no events at L = {int(L)} for the moment analysis")
        # per-block sums of x^q, scaled by the largest value to stay in floating range
        scale = v.max()
        S = np.stack([np.bincount(label, weights=(v / scale) ** qq if w is None else w * (v / scale) ** qq,
                                  minlength=B) for qq in q], axis=1)
        n = np.bincount(label, weights=w, minlength=B).astype(float)
        W = bootstrap_weights(B, replicates, seed + k)
        logm.append(np.log(S.sum(0) / n.sum()) + q * np.log(scale))
        with np.errstate(divide="ignore", invalid="ignore"):
            boot.append(np.log((W @ S) / (W @ n)[:, None]) + q * np.log(scale))
    return Ls, np.array(logm), np.array(boot)


def sigma_of(lL: np.ndarray, logm: np.ndarray) -> np.ndarray:
    """sigma(q): least-squares slope of ln <X^q> against ln L (logm (..., nL, nq) -> (..., nq))."""
    return _line(lL, np.moveaxis(logm, -2, -1))[0]


def linear_part(q: np.ndarray, sig: np.ndarray, qmin: float = LINEAR_Q_MIN,
                qmax: float = np.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """D, tau and the curvature c of sigma(q) on qmin <= q <= qmax (sig (..., nq)).

    D and tau from the line sigma = D (q + 1 - tau); c is the q^2 coefficient of a
    quadratic fit on the same q."""
    sel = (q >= qmin - 1e-9) & (q <= qmax + 1e-9)
    slope, icpt = _line(q[sel], sig[..., sel])
    return slope, 1.0 - icpt / slope, _line(q[sel], sig[..., sel], 2)[0]


def moment_analysis(chains_by_L: Mapping[int, Sequence[np.ndarray]], q: Sequence[float] = MOMENT_Q,
                    blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED) -> MomentAnalysis:
    """Moments of one observable (events of each chain, per L) against L; see `MomentAnalysis`."""
    if len(chains_by_L) < 2:
        raise AnalysisError("the moment analysis needs runs at two or more L")
    q = np.asarray(q, float)
    Ls, logm, boot = log_moments(chains_by_L, q, blocks, replicates, seed)   # (nL, nq), (nL, R, nq)
    lL = np.log(Ls)
    sigma = sigma_of(lL, logm)                               # slope over L, per q
    sigma_b = sigma_of(lL, np.moveaxis(boot, 0, 1))          # (R, nq)
    D, tau, curv = linear_part(q, sigma)
    Db, taub, curvb = linear_part(q, sigma_b)
    alts = [linear_part(q, sigma, LINEAR_Q_MIN + 0.5)]
    if Ls.size >= 3:
        alts.append(linear_part(q, sigma_of(lL[1:], logm[1:])))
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
        if not isinstance(v, Tally):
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
