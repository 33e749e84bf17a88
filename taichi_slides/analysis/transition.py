"""The transition in mu0: mu0* from runs over a grid of mu0 (three independent
signatures, `mu0_star`), and the exponential fit of the interval between outflow
events against mu0 (Fig. 6 inset, `fit_exponential`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .bootstrap import AnalysisError, Estimate, _num
from .windows import PLATEAU_TOL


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
