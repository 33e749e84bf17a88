"""The transition at mu0* across L (issue 19, section 4) and the row profile <h>(i) (section 5).

mu0*: two quantities per (mu0, L) (`order_and_ratio`), each an `Estimate`:
* the order parameter m = <h> - 1/2, the excess of the time-mean height of the
  pile over its exact mu0 = 1 value (the DR limit fills every site with
  probability 1/2); below mu0* the pile grows steeper and m rises;
* the dimensionless ratio f = P(length = L), the fraction of avalanches that span
  the lattice.  Being a probability it has no L-dependent scale, so at a
  critical point the curves f_L(mu0) of different L cross (like a Binder ratio).
`crossings` interpolates f_2L - f_L in mu0 for successive L; `transition_finding`
extrapolates mu0*(L) = mu0* + a L^-y (y fitted with >= 4 crossings, else bracketed
over Y_BRACKET), takes 1/nu from the slopes, d f / d mu0 ~ L^(1/nu) at the crossing
(crossings themselves drift as L^-(1/nu + omega), so the slope is the cleaner
probe), and beta/nu from m(mu0*, L) ~ L^(-beta/nu); or it reports a crossover.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
from scipy import stats

from .bootstrap import BLOCKS, BOOTSTRAP, SEED, AnalysisError, Estimate, _ratio_bootstrap, _std, block_index
from .fss import extrapolate
from .state import time_mean_height

Y_BRACKET = (0.4, 1.5)   # shift exponent of mu0*(L); DP 1+1: 1/nu_par = 0.58, 1/nu_perp = 0.91
DRAWS = 400              # Monte Carlo draws that carry stat through interpolations
TAIL_SIGMA = 3.0         # the profile's tail must be this many sigma and pass the chi2 test below
TAIL_CHI2 = float(stats.chi2.ppf(stats.norm.cdf(3.0) * 2 - 1, 2))   # Delta chi2 for 2 extra parameters at 3 sigma


def order_and_ratio(pool: Any, blocks: int = BLOCKS, replicates: int = BOOTSTRAP,
                    seed: int = SEED) -> dict[str, Estimate]:
    """m = <h> - 1/2 (time mean over the run, `state.time_mean_height`; needs the outflow) and
    f = P(length = L) (block bootstrap) of one pool.  sys 0: no window or fit is chosen."""
    out = {}
    if pool.has("outflow"):
        h = time_mean_height(pool.current(), pool.heights, blocks=blocks, replicates=replicates, seed=seed)
        out["order"] = Estimate(h.value - 0.5, h.stat, 0.0)
    if pool.has("length"):
        v = pool.values("length")
        label, B = block_index([c.size for c in v], blocks)
        x = np.concatenate(v).astype(float)
        out["ratio"] = _ratio_bootstrap((x >= pool.L).astype(float), np.ones_like(x), label, B, replicates, seed)
    return out


def _draws(values: np.ndarray, errors: np.ndarray, seed: int) -> np.ndarray:
    """Row 0: the values, rows 1..DRAWS: normal draws with the errors (independent points)."""
    rng = np.random.default_rng(seed)
    return np.concatenate([values[None], values + errors * rng.standard_normal((DRAWS,) + values.shape)])


def _crossing(mu: np.ndarray, d: np.ndarray, deg: int) -> float:
    """Zero of d(mu) at its strongest sign change, the one with the largest |d| on its two sides
    (where the curves coincide, e.g. both saturated, noise alone flips the sign), interpolated
    by a polynomial of degree deg through the deg + 1 nearest points; nan without a sign change."""
    s = np.flatnonzero(np.sign(d[:-1]) * np.sign(d[1:]) < 0)
    if s.size == 0:
        return np.nan
    k = int(s[np.argmax(np.abs(d[s]) + np.abs(d[s + 1]))])
    if deg == 1 or mu.size < deg + 1:
        return float(mu[k] - d[k] * (mu[k + 1] - mu[k]) / (d[k + 1] - d[k]))
    lo = int(np.clip(k - (deg - 1) // 2, 0, mu.size - deg - 1))
    c = np.polyfit(mu[lo:lo + deg + 1], d[lo:lo + deg + 1], deg)
    r = [x.real for x in np.roots(c) if abs(x.imag) < 1e-12 and mu[k] <= x.real <= mu[k + 1]]
    return float(r[0]) if r else float(mu[k] - d[k] * (mu[k + 1] - mu[k]) / (d[k + 1] - d[k]))


def crossings(mu0: Sequence[float], Ls: Sequence[int], value: np.ndarray, error: np.ndarray,
              seed: int = SEED) -> list[dict[str, Any]]:
    """Crossings of the curves f_L(mu0) of successive L (value, error: (nL, nmu), same mu0 grid).

    Each: {"L": [L1, L2], "mu0": E, "slope": (E at L1, E at L2) of d f / d mu0 there}, or mu0 None
    where the curves do not cross on the grid.  stat: the spread over DRAWS normal draws of
    the points; sys: linear against quadratic interpolation of the difference.
    """
    mu = np.asarray(mu0, float)
    order = np.argsort(mu)
    mu, value, error = mu[order], np.asarray(value, float)[:, order], np.asarray(error, float)[:, order]
    Ls = [int(x) for x in Ls]
    if mu.size < 3 or value.shape != (len(Ls), mu.size):
        raise AnalysisError("crossings need values (L, mu0) on a common grid of three or more mu0")
    sims = _draws(value, error, seed)                       # (DRAWS+1, nL, nmu)
    out = []
    for i in range(len(Ls) - 1):
        d = sims[:, i + 1] - sims[:, i]
        x = np.array([_crossing(mu, dd, 1) for dd in d])
        if not np.isfinite(x[0]):
            out.append({"L": [Ls[i], Ls[i + 1]], "mu0": None, "slope": None})
            continue
        x2 = _crossing(mu, d[0], 2)
        slopes = []
        for j in (i, i + 1):
            sl = np.array([np.interp(xx, mu[:-1] + np.diff(mu) / 2, np.diff(s[j]) / np.diff(mu))
                           if np.isfinite(xx) else np.nan for xx, s in zip(x, sims)])
            slopes.append(Estimate(float(sl[0]), float(_std(sl[1:])), 0.0))
        out.append({"L": [Ls[i], Ls[i + 1]], "mu0": Estimate(float(x[0]), float(_std(x[1:])), abs(x2 - x[0])),
                    "slope": tuple(slopes)})
    return out


def transition_finding(cross: Sequence[dict[str, Any]], mu0: Sequence[float] | None = None,
                       Ls: Sequence[int] | None = None, order: np.ndarray | None = None,
                       order_err: np.ndarray | None = None, seed: int = SEED) -> dict[str, Any]:
    """"transition" with mu0* = lim mu0*(L) ± stat ± sys, nu and beta/nu where measurable, or
    "crossover" with the reason.

    A transition needs crossings at two or more successive pairs whose shifts shrink
    (|Delta_k+1| < |Delta_k| + 2 errors where three or more crossings exist), and an
    extrapolation inside the grid.  mu0*: `fss.extrapolate`-style fit of
    mu0*(L) = mu0* + a L^-y at L_eff = sqrt(L1 L2), y bracketed over Y_BRACKET (sys: half
    the spread) unless >= 4 crossings fix it.  1/nu: the least-squares slope of
    ln(d f / d mu0) at the crossing against ln L (stat: draws; sys: the slope on the
    smaller L of each pair against the larger).  beta/nu: minus the slope of ln m(mu0*, L)
    against ln L, m interpolated in mu0 (stat: draws of m and mu0*; sys: the change
    when mu0* moves by its total error).
    """
    ok = [c for c in cross if c["mu0"] is not None]
    by_L = [{"L": c["L"], "mu0": c["mu0"].to_dict() if c["mu0"] is not None else None} for c in cross]
    base = {"by_L": by_L, "exponents": {}}
    if len(ok) < 2:
        return {**base, "finding": "crossover", "value": None,
                "reason": f"the curves of successive L cross at {len(ok)} pair(s) of L on the grid (need 2)"}
    x = np.array([c["mu0"].value for c in ok])
    e = np.array([c["mu0"].error for c in ok])
    if len(ok) >= 3:
        dx = np.abs(np.diff(x))
        de = np.hypot(e[1:], e[:-1])
        if np.any(dx[1:] > dx[:-1] + 2 * de[1:]):
            return {**base, "finding": "crossover", "value": None,
                    "reason": "the crossings drift without converging (their shifts grow with L)"}
    L_eff = np.array([np.sqrt(c["L"][0] * c["L"][1]) for c in ok])
    rng = np.random.default_rng(seed)
    rows = np.concatenate([x[None], x + np.array([c["mu0"].stat for c in ok]) * rng.standard_normal((DRAWS, x.size))])
    ext = extrapolate(L_eff, rows, e, bracket=Y_BRACKET)   # the same fit, with a shift exponent's bracket
    star = ext.value
    if mu0 is not None and not (min(mu0) - star.error <= star.value <= max(mu0) + star.error):
        return {**base, "finding": "crossover", "value": None,
                "reason": f"mu0*(L) extrapolates to {star.value:.3g}, outside the grid"}
    exps: dict[str, Any] = {}
    lo = np.log([c["L"][0] for c in ok])
    hi = np.log([c["L"][1] for c in ok])
    s_lo = np.array([c["slope"][0].value for c in ok])
    s_hi = np.array([c["slope"][1].value for c in ok])
    if np.all(s_lo > 0) and np.all(s_hi > 0) or np.all(s_lo < 0) and np.all(s_hi < 0):
        ll = np.concatenate([lo, hi])
        ls = np.log(np.abs(np.concatenate([s_lo, s_hi])))
        err = np.concatenate([[c["slope"][0].stat for c in ok], [c["slope"][1].stat for c in ok]]) / \
            np.abs(np.concatenate([s_lo, s_hi]))
        draws = ls + err * rng.standard_normal((DRAWS, ls.size))
        inv = np.polyfit(ll, np.vstack([ls, draws]).T, 1)[0]
        per = (ls[len(ok):] - ls[:len(ok)]) / (hi - lo)          # per pair, at its own crossing
        sys = float(np.max(np.abs(per - inv[0]))) if per.size > 1 else 0.0
        nu = Estimate(float(1 / inv[0]), float(_std(1 / inv[1:])), float(sys / inv[0] ** 2))
        exps["nu"] = nu.to_dict()
    if order is not None and Ls is not None and mu0 is not None:
        m, me = np.asarray(order, float), np.asarray(order_err, float)
        srt = np.argsort(mu0)
        mus = np.asarray(mu0, float)[srt]
        md = _draws(m[:, srt], me[:, srt], seed + 1)
        stars = star.value + star.stat * np.concatenate([[0], rng.standard_normal(DRAWS)])

        def bon(at, arr):
            vals = np.array([np.interp(at, mus, row) for row in arr])
            if np.any(vals <= 0):
                return np.nan
            return -np.polyfit(np.log(Ls), np.log(vals), 1)[0]
        b = np.array([bon(s, md[r]) for r, s in enumerate(stars)])
        shift = [bon(star.value + k * star.error, md[0]) for k in (-1, 1)]
        if np.isfinite(b[0]):
            exps["beta_over_nu"] = Estimate(float(b[0]), float(_std(b[1:])),
                                            float(np.nanmax(np.abs(np.array(shift) - b[0])))).to_dict()
    return {**base, "finding": "transition", "value": star.to_dict(), "how": ext.how, "exponents": exps,
            "reason": f"{len(ok)} crossings converging"}


def row_profile(heights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """<h>(i) per row i = 1 .. L of final states (chains, L, W): the mean over columns and chains,
    and its error from the spread between chains (nan with one chain)."""
    h = np.asarray(heights, float)
    if h.ndim == 2:
        h = h[None]
    rows = h.mean(axis=2)                                    # (chains, L)
    R = rows.shape[0]
    err = rows.std(axis=0, ddof=1) / np.sqrt(R) if R > 1 else np.full(rows.shape[1], np.nan)
    return rows.mean(axis=0), err


def fit_profile(h: Sequence[float], h_err: Sequence[float], i: Sequence[float] | None = None) -> dict[str, Any]:
    """Constant h_inf against h_inf + A i^-kappa for a row profile (rows i from 1).

    The tail is chosen when the chi2 drop over the constant exceeds TAIL_CHI2 (two extra
    parameters at 3 sigma) and A is more than TAIL_SIGMA errors from 0; otherwise the
    constant, called "constant 1/2" when within 2 total errors of 1/2 (the mu0 = 1 control).
    stat: the fit's covariance; sys of h_inf: the change when the first quarter of the
    rows is left out (it holds the largest tail corrections).
    """
    from scipy import optimize
    h, e = np.asarray(h, float), np.asarray(h_err, float)
    i = np.arange(1, h.size + 1, dtype=float) if i is None else np.asarray(i, float)
    if h.size < 5 or not np.all(np.isfinite(e) & (e > 0)):
        raise AnalysisError("a profile fit needs five or more rows with finite positive errors")
    w = 1 / e ** 2

    def const(sel):
        c = np.sum(w[sel] * h[sel]) / np.sum(w[sel])
        return c, 1 / np.sqrt(np.sum(w[sel])), float(np.sum(w[sel] * (h[sel] - c) ** 2))
    allr = np.ones(h.size, bool)
    late = i > i.min() + (i.max() - i.min()) / 4
    c0, s0, chi0 = const(allr)
    out = {"model": "constant", "constant": {"chi2": chi0, "dof": int(h.size - 1)}}
    out["criterion"] = (f"tail when the chi2 drops by more than {TAIL_CHI2:.1f} and |A| > {TAIL_SIGMA:g} errors; "
                        f"'constant 1/2' when h_inf is within 2 total errors of 1/2")

    try:
        p, cov = optimize.curve_fit(lambda x, a, A, k: a + A * x ** -k, i, h, p0=[h[-1], h[0] - h[-1], 1.0],
                                    sigma=e, absolute_sigma=True, bounds=([-np.inf, -np.inf, 0.05], np.inf),
                                    maxfev=5000)
        chi1 = float(np.sum(w * (h - (p[0] + p[1] * i ** -p[2])) ** 2))
        perr = np.sqrt(np.diag(cov))
        out["tail"] = {"chi2": chi1, "dof": int(h.size - 3), "A": float(p[1]), "A_stat": float(perr[1]),
                       "kappa": Estimate(float(p[2]), float(perr[2]), 0.0).to_dict()}
        tail = chi0 - chi1 > TAIL_CHI2 and abs(p[1]) > TAIL_SIGMA * perr[1]
    except (RuntimeError, ValueError):
        tail = False
    if tail:
        out["model"] = "power-law tail"
        out["h_inf"] = Estimate(float(p[0]), float(perr[0]), 0.0).to_dict()
        return out
    c1 = const(late)[0]
    est = Estimate(float(c0), float(s0), float(abs(c1 - c0)))
    if abs(est.value - 0.5) <= 2 * est.error:
        out["model"] = "constant 1/2"
    out["h_inf"] = est.to_dict()
    return out
