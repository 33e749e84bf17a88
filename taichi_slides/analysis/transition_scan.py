"""A transition in a control parameter p across L, from estimators that can cross (issue 32).

The same code serves the directed-percolation control (`dp_control`) and the sandpile
(p = mu0): every function takes plain arrays of per-avalanche (or per-sample) observables,
per L and per p, never a model's objects.  `data[L]` is either
* a 2-D array (samples, n_p): one set of coupled samples read at every p (the control:
  each sample is one cluster seen at all p); the bootstrap draws the same blocks at every
  p, so that differences and slopes in p keep their correlation; or
* a sequence of n_p 1-D arrays: independent runs, one per p (the sandpile); each is
  resampled on its own.
Blocks are contiguous equal parts of each array (consecutive avalanches of a run stay
together: their correlation stays inside a block), `bootstrap.BLOCKS` of them.

Estimators (justified in docs/analysis.md, "A transition that can be found"):
* `survival_ratio`: S_L(p) = P(length >= L) / P(length >= L/2), with the length capped at L
  (the sandpile's 1 + deepest toppled row; the control's rows reached).  It is 2^-(tau_l - 1)
  with tau_l - 1 the local decay rate of the spanning probability, fitted on the same data.
  At a critical point it is L-independent (P ~ L^-(tau_l - 1)), below it falls to 0 and above
  it rises to 1, so successive L cross; in a critical phase it is L-independent at every p.
* `moment_ratio`: <X^(k+1)> <X^(k-1)> / <X^k>^2, L-independent under simple finite-size
  scaling when k - 1 > tau - 1; a cross-check (its corrections to scaling are larger).
* `susceptibility`: chi = V (<b^2> - <b>^2) of a bulk density b measured over a volume V;
  its peak grows and drifts with L at a transition.
* `crossings`, `slopes_at`, `fit_drift`, `transition_verdict`: the crossings of successive L
  (bootstrap errors), their drift p*(L) = p_c + a L^-y (y fitted), 1/nu from the slopes
  d S / dp ~ L^(1/nu) at p_c, and the decision rule TRANSITION_RULE.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .bootstrap import BLOCKS, BOOTSTRAP, SEED, AnalysisError, Estimate, _std, bootstrap_weights, systematic

Y_SCAN = np.linspace(0.25, 4.0, 76)   # drift exponents tried by `fit_drift` (below 0.25, a L^-y over
                                      # L = 16 .. 512 is a near-constant offset, degenerate with p_c)
CROSS_SHARE = 0.84                   # a crossing must exist in this share of the replicates
SLOPE_HALF = 4                       # slopes in p from the 2 x SLOPE_HALF nearest grid points
SIGMA = 3.0                          # the decision rule's significance, in standard errors
TRANSITION_RULE = (
    "a transition needs (1) crossings of the curves of three or more successive pairs of L, each "
    f"present in >= {CROSS_SHARE:.0%} of the bootstrap replicates and with the curves' difference "
    f"changing sign at more than {SIGMA:g} errors of its slope (curves that coincide within errors "
    f"do not cross); (2) slopes d ratio / dp at p_c that grow with L: 1/nu more than {SIGMA:g} total "
    "errors above 0 (in a critical phase the curves tend to one L-independent curve); (3) the "
    "crossings converge: p*(L) = p_c + a L^-y fits them (chi2 / dof < 3 where dof > 0) with y > 0 "
    "and p_c inside the scanned grid.  Otherwise: no transition, with the first rule that fails.")
PEAK_RULE = (f"a susceptibility shows a transition when its peak height grows with L (chi_max ~ L^g, g more than "
             f"{SIGMA:g} errors above 0) and the peaks' drift p_c + a L^-y extrapolates inside the grid")


@dataclass(frozen=True)
class Curves:
    """A ratio per L on a common p grid: value (nL, n_p) and bootstrap replicates (R, nL, n_p)."""

    name: str
    Ls: np.ndarray
    p: np.ndarray
    value: np.ndarray
    boot: np.ndarray

    @property
    def stat(self) -> np.ndarray:
        return _std(self.boot)


def _block_sums(x: np.ndarray, columns: Callable[[np.ndarray], np.ndarray], blocks: int) -> np.ndarray:
    """(blocks, m) sums of columns(x) over contiguous equal parts of x (along axis 0)."""
    n = x.shape[0]
    if n < blocks:
        raise AnalysisError(f"{n} samples cannot fill {blocks} bootstrap blocks")
    starts = -((-np.arange(blocks) * n) // blocks)             # block b: samples with (i * blocks) // n == b
    return np.add.reduceat(columns(x), starts, axis=0)          # (blocks, m) or (blocks, n_p, m)


def _curves(name: str, data: Mapping[int, Any], p: Sequence[float], columns, combine, blocks: int,
            replicates: int, seed: int) -> Curves:
    """combine(sums, L) -> ratio, from per-block sums of columns(x, L), per L and p."""
    Ls = np.array(sorted(int(L) for L in data))
    p = np.asarray(p, float)
    value = np.empty((Ls.size, p.size))
    boot = np.empty((replicates, Ls.size, p.size))
    for a, L in enumerate(Ls):
        d = data[L]
        if isinstance(d, np.ndarray) and d.ndim == 2:          # coupled: one weight matrix for every p
            if d.shape[1] != p.size:
                raise AnalysisError(f"L = {L}: {d.shape[1]} columns for {p.size} values of p")
            s = _block_sums(d, lambda x: columns(x, L), blocks)                 # (B, n_p, m)
            w = bootstrap_weights(blocks, replicates, seed + a)
            value[a] = combine(s.sum(axis=0), L)
            boot[:, a] = combine(np.einsum("rb,bpm->rpm", w, s), L)
        else:
            if len(d) != p.size:
                raise AnalysisError(f"L = {L}: {len(d)} runs for {p.size} values of p")
            for k, x in enumerate(d):
                s = _block_sums(np.asarray(x)[:, None], lambda y: columns(y, L), blocks)[:, 0]
                w = bootstrap_weights(blocks, replicates, seed + 1000 * a + k)
                value[a, k] = combine(s.sum(axis=0)[None], L)[0]
                boot[:, a, k] = combine(w @ s, L)
    return Curves(name, Ls, p, value, boot)


def survival_ratio(lengths: Mapping[int, Any], p: Sequence[float], blocks: int = BLOCKS,
                   replicates: int = BOOTSTRAP, seed: int = SEED) -> Curves:
    """S_L(p) = P(length >= L) / P(length >= L/2) per L (lengths capped at L)."""
    def columns(x, L):
        x = np.asarray(x)
        return np.stack([x >= L, x >= L // 2], axis=-1).astype(float)

    def combine(s, L):
        with np.errstate(invalid="ignore", divide="ignore"):
            return s[..., 0] / s[..., 1]
    return _curves("survival ratio P(l >= L) / P(l >= L/2)", lengths, p, columns, combine, blocks, replicates,
                   seed)


def moment_ratio(values: Mapping[int, Any], p: Sequence[float], k: int = 2, blocks: int = BLOCKS,
                 replicates: int = BOOTSTRAP, seed: int = SEED) -> Curves:
    """<X^(k+1)> <X^(k-1)> / <X^k>^2 per L (X / L inside, which the ratio does not see: no overflow)."""
    def columns(x, L):
        y = np.asarray(x, float) / L
        return np.stack([y ** (k - 1), y ** k, y ** (k + 1)], axis=-1)

    def combine(s, L):
        with np.errstate(invalid="ignore", divide="ignore"):
            return s[..., 2] * s[..., 0] / s[..., 1] ** 2
    return _curves(f"moment ratio <X^{k + 1}><X^{k - 1}>/<X^{k}>^2", values, p, columns, combine, blocks,
                   replicates, seed)


def susceptibility(bulk: Mapping[int, Any], p: Sequence[float], volume: Mapping[int, float] | Callable[[int], float],
                   blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED) -> Curves:
    """chi_L(p) = V_L (<b^2> - <b>^2) of per-sample bulk densities b over V_L sites."""
    vol = volume if callable(volume) else (lambda L: float(volume[L]))

    def columns(x, L):
        b = np.asarray(x, float)
        return np.stack([np.ones_like(b), b, b * b], axis=-1)

    def combine(s, L):
        with np.errstate(invalid="ignore", divide="ignore"):
            m = s[..., 1] / s[..., 0]
            return vol(L) * (s[..., 2] / s[..., 0] - m * m)
    return _curves("susceptibility V var(b)", bulk, p, columns, combine, blocks, replicates, seed)


def _zero(p: np.ndarray, d: np.ndarray) -> float:
    """Zero of d(p) at its strongest sign change (largest |d| on its two sides: where the
    curves coincide noise alone flips the sign), linearly interpolated; nan without one."""
    s = np.flatnonzero(np.sign(d[:-1]) * np.sign(d[1:]) < 0)
    if s.size == 0:
        return np.nan
    k = int(s[np.argmax(np.abs(d[s]) + np.abs(d[s + 1]))])
    return float(p[k] - d[k] * (p[k + 1] - p[k]) / (d[k + 1] - d[k]))


def _slope(p: np.ndarray, y: np.ndarray, at: float, half: int = SLOPE_HALF) -> float:
    """d y / dp at `at`: the slope at `at` of a least-squares quadratic through the 2 half grid
    points nearest to it (a wide window: the derivative of noisy points, not of two of them)."""
    if not np.isfinite(at):
        return np.nan
    n = min(p.size, 2 * half)
    k = int(np.clip(np.searchsorted(p, at) - half, 0, p.size - n))
    c = np.polyfit(p[k:k + n] - at, y[k:k + n], 2 if n >= 4 else 1)
    return float(c[-2])


def crossings(c: Curves) -> list[dict[str, Any]]:
    """The crossing of each pair of successive L: {"L": [L1, L2], "p": E or None, "present"
    (share of replicates with a crossing), "separation": E of d(r_L2 - r_L1)/dp there, "value":
    E of the ratio there, "rows": (R + 1,) crossing per replicate (nan where none)}.
    stat: the bootstrap spread; sys: the zero of a quadratic through the four nearest points
    against the linear interpolation."""
    out = []
    rows = np.concatenate([c.value[None], c.boot])
    for a in range(c.Ls.size - 1):
        d = rows[:, a + 1] - rows[:, a]
        x = np.array([_zero(c.p, dd) for dd in d])
        rec: dict[str, Any] = {"L": [int(c.Ls[a]), int(c.Ls[a + 1])], "present": float(np.mean(np.isfinite(x[1:]))),
                               "rows": x}
        if not np.isfinite(x[0]):
            out.append({**rec, "p": None, "separation": None, "value": None})
            continue
        k = int(np.clip(np.searchsorted(c.p, x[0]) - 2, 0, max(0, c.p.size - 4)))
        q = np.roots(np.polyfit(c.p[k:k + 4], d[0, k:k + 4], min(2, c.p[k:k + 4].size - 1)))
        q = [r.real for r in q if abs(r.imag) < 1e-12 and c.p[k] <= r.real <= c.p[min(k + 3, c.p.size - 1)]]
        sys = min((abs(r - x[0]) for r in q), default=0.0)
        sep = np.array([_slope(c.p, dd, xx) for dd, xx in zip(d, x)])
        val = np.array([np.interp(xx, c.p, r[a]) if np.isfinite(xx) else np.nan for xx, r in zip(x, rows)])
        out.append({**rec, "p": Estimate(float(x[0]), float(_std(x[1:])), float(sys)),
                    "separation": Estimate(float(sep[0]), float(_std(sep[1:])), 0.0),
                    "value": Estimate(float(val[0]), float(_std(val[1:])), 0.0)})
    return out


def _drift_fit(L: np.ndarray, x: np.ndarray, w: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Weighted least squares of x = p_c + a L^-y over the y grid, for every row of x (R, n) at
    once (one design matrix per y): (R, 4) columns p_c, a, y, chi2 at each row's best y."""
    sw = np.sqrt(w)
    best = np.full((x.shape[0], 4), np.nan)
    best[:, 3] = np.inf
    for y in ys:
        A = np.stack([np.ones_like(L), L ** -y], axis=1)
        coef = np.linalg.pinv(A * sw[:, None]) @ (x * sw).T           # (2, R)
        chi = np.sum(w * (x - (A @ coef).T) ** 2, axis=1)
        better = chi < best[:, 3]
        best[better] = np.stack([coef[0], coef[1], np.full(x.shape[0], y), chi], axis=1)[better]
    return best


def fit_drift(cross: Sequence[dict[str, Any]], ys: np.ndarray = Y_SCAN) -> dict[str, Any]:
    """p*(L) = p_c + a L^-y on the crossings (at L_eff = sqrt(L1 L2)), y fitted, not assumed.

    stat: the fit repeated on every bootstrap replicate of the crossings (y refitted);
    sys (Barlow's rule, `bootstrap.systematic`): the same fit without the smallest pair,
    and with L_eff = L1 and L2 instead of sqrt(L1 L2).  Needs three or more crossings.
    """
    ok = [c for c in cross if c["p"] is not None]
    if len(ok) < 3:
        raise AnalysisError(f"a drift fit p_c + a L^-y needs three or more crossings, got {len(ok)}")
    L1 = np.array([c["L"][0] for c in ok], float)
    L2 = np.array([c["L"][1] for c in ok], float)
    rows = np.stack([c["rows"] for c in ok], axis=1)              # (R + 1, n)
    err = np.array([c["p"].error for c in ok])
    w = 1 / np.maximum(err, 1e-12) ** 2

    def run(L, sel):
        out = np.full((rows.shape[0], 4), np.nan)
        fin = np.all(np.isfinite(rows[:, sel]), axis=1)               # replicates with every crossing
        out[fin] = _drift_fit(L[sel], rows[fin][:, sel], w[sel], ys)
        return out
    Le = np.sqrt(L1 * L2)
    every = np.ones(len(ok), bool)
    main = run(Le, every)
    fams = [main[:, 0]]
    for L, sel in ((Le, np.arange(len(ok)) > 0), (L1, every), (L2, every)):
        if sel.sum() >= 3:
            fams.append(run(L, sel)[:, 0])
    fam = np.stack(fams, axis=1)
    sys = systematic(fam[0], fam[1:]) if fam.shape[1] > 1 else 0.0
    dof = len(ok) - 3
    return {"p_c": Estimate(float(main[0, 0]), float(_std(main[1:, 0])), float(sys if np.isfinite(sys) else 0.0)),
            "y": Estimate(float(main[0, 2]), float(_std(main[1:, 2])), 0.0),
            "a": float(main[0, 1]), "chi2": float(main[0, 3]), "dof": int(dof),
            "at_edge": bool(main[0, 2] in (ys[0], ys[-1])), "L_eff": Le.tolist()}


def slopes_at(c: Curves, p_c: Estimate, skip_smallest: bool = False) -> dict[str, Any]:
    """1/nu from d ratio / dp at p_c ~ L^(1/nu): the least-squares slope of ln|d r_L / dp| on ln L.

    Where L is the extent in the time direction (the avalanche's length, the control's rows),
    the scaling variable is (p - p_c) L^(1/nu_par), so this 1/nu is 1/nu_par.  stat: every
    replicate's slopes; sys (Barlow): p_c moved by +- its total error, and the fit without
    the smallest L.
    """
    rows = np.concatenate([c.value[None], c.boot])
    lnL = np.log(c.Ls.astype(float))

    def inv(at, sel=slice(None)):
        s = np.array([[_slope(c.p, r[a], at) for a in range(c.Ls.size)] for r in rows])
        with np.errstate(invalid="ignore", divide="ignore"):
            ls = np.log(np.abs(s))
        return np.array([np.polyfit(lnL[sel], v[sel], 1)[0] if np.all(np.isfinite(v[sel])) else np.nan
                         for v in ls]), s[0]
    main, s0 = inv(p_c.value)
    fam = [main]
    for at in (p_c.value - p_c.error, p_c.value + p_c.error):
        fam.append(inv(at)[0])
    if c.Ls.size >= 4:
        fam.append(inv(p_c.value, slice(1, None))[0])
    F = np.stack(fam, axis=1)
    sys = systematic(F[0], F[1:])
    one = Estimate(float(main[0]), float(_std(main[1:])), float(sys if np.isfinite(sys) else 0.0))
    nu = Estimate(1 / one.value, one.stat / one.value ** 2, one.sys / one.value ** 2) if one.value > 0 else \
        Estimate(np.nan, np.nan, np.nan)
    return {"inv_nu": one, "nu": nu, "slopes": s0.tolist(), "L": c.Ls.tolist()}


def peaks(c: Curves) -> list[dict[str, Any]]:
    """The maximum of each L's curve (a susceptibility): {"L", "p": E, "height": E}, the vertex
    of a parabola through the largest grid point and its neighbours (stat: the replicates);
    p None where the largest point is at the grid's edge (no peak inside the grid)."""
    rows = np.concatenate([c.value[None], c.boot])
    out = []
    for a, L in enumerate(c.Ls):
        xs, hs = [], []
        for r in rows:
            k = int(np.nanargmax(r[a]))
            if k in (0, c.p.size - 1):
                xs.append(np.nan), hs.append(np.nan)
                continue
            q = np.polyfit(c.p[k - 1:k + 2], r[a, k - 1:k + 2], 2)
            x = -q[1] / (2 * q[0]) if q[0] < 0 else c.p[k]
            xs.append(x), hs.append(np.polyval(q, x))
        xs, hs = np.array(xs), np.array(hs)
        out.append({"L": int(L), "p": Estimate(float(xs[0]), float(_std(xs[1:])), 0.0) if np.isfinite(xs[0]) else None,
                    "height": Estimate(float(hs[0]), float(_std(hs[1:])), 0.0) if np.isfinite(hs[0]) else None,
                    "rows": xs})
    return out


def peak_drift(c: Curves) -> dict[str, Any]:
    """The susceptibility's peaks and their drift: p_peak(L) = p_c + a L^-y (`fit_drift` on the
    peaks as points at L_eff = L), and the growth exponent of the height, chi_max ~ L^g."""
    pk = peaks(c)
    ok = [q for q in pk if q["p"] is not None]
    res: dict[str, Any] = {"peaks": [{"L": q["L"], "p": q["p"].to_dict() if q["p"] else None,
                                      "height": q["height"].to_dict() if q["height"] else None} for q in pk]}
    if len(ok) >= 2:
        h = np.array([q["height"].value for q in ok])
        he = np.array([q["height"].stat for q in ok])
        lnL = np.log([q["L"] for q in ok])
        g, cov = np.polyfit(lnL, np.log(h), 1, w=h / np.maximum(he, 1e-12), cov="unscaled") if len(ok) > 2 else \
            (np.polyfit(lnL, np.log(h), 1), np.full((2, 2), np.nan))
        res["growth"] = Estimate(float(g[0]), float(np.sqrt(cov[0, 0])), 0.0).to_dict()
    if len(ok) >= 3:
        pseudo = [{"L": [q["L"], q["L"]], "p": q["p"], "rows": q["rows"]} for q in ok]
        d = fit_drift(pseudo)
        res["drift"] = {k: (v.to_dict() if isinstance(v, Estimate) else v) for k, v in d.items()}
    # PEAK_RULE: a peak that does not grow is a smooth maximum of a finite quantity, not a transition
    g = res.get("growth")
    if g is None or not g["value"] > SIGMA * g["error"]:
        res.update(finding="no transition", reason="the peak does not grow with L" if g else "fewer than two peaks")
    elif "drift" not in res or not c.p.min() <= res["drift"]["p_c"]["value"] <= c.p.max():
        res.update(finding="no transition", reason="the peaks do not converge inside the grid")
    else:
        res.update(finding="transition", reason=f"peaks growing as L^{g['value']:.2f}, drifting to "
                                                f"{res['drift']['p_c']['value']:.4f}")
    return res


def transition_verdict(c: Curves, p_grid: Sequence[float] | None = None) -> dict[str, Any]:
    """TRANSITION_RULE applied to one ratio's curves: {"finding": "transition" | "no transition",
    "reason", "crossings", "drift", "exponents"}; p_c and 1/nu where the rule is met."""
    cr = crossings(c)
    grid = np.asarray(c.p if p_grid is None else p_grid, float)
    by = [{"L": x["L"], "p": x["p"].to_dict() if x["p"] else None, "present": x["present"],
           "separation": x["separation"].to_dict() if x["separation"] else None} for x in cr]
    base = {"ratio": c.name, "rule": TRANSITION_RULE, "crossings": by}

    def real(x):
        s = x["separation"]
        return x["p"] is not None and x["present"] >= CROSS_SHARE and abs(s.value) > SIGMA * s.stat
    good = [x for x in cr if real(x)]
    if len(good) < 3:
        return {**base, "finding": "no transition",
                "reason": f"(1) {len(good)} pair(s) of successive L cross (need 3): the curves do not cross, "
                          "or coincide within errors"}
    drift = fit_drift(good)
    dd = {k: (v.to_dict() if isinstance(v, Estimate) else v) for k, v in drift.items()}
    sl = slopes_at(c, drift["p_c"])
    exps = {"inv_nu": sl["inv_nu"].to_dict(), "nu": sl["nu"].to_dict(), "slopes": sl["slopes"]}
    if not sl["inv_nu"].value > SIGMA * sl["inv_nu"].error:
        return {**base, "drift": dd, "exponents": exps, "finding": "no transition",
                "reason": f"(2) the slopes at the crossings do not grow with L: 1/nu = {sl['inv_nu'].value:.3f} "
                          f"+- {sl['inv_nu'].error:.3f}"}
    pc = drift["p_c"]
    bad_fit = drift["dof"] > 0 and drift["chi2"] / drift["dof"] > 3
    if bad_fit or not drift["y"].value > 0 or not (grid.min() <= pc.value <= grid.max()):
        return {**base, "drift": dd, "exponents": exps, "finding": "no transition",
                "reason": f"(3) the crossings do not converge inside the grid (p_c = {pc.value:.4f}, "
                          f"chi2 = {drift['chi2']:.1f} on {drift['dof']} dof)"}
    return {**base, "drift": dd, "exponents": exps, "finding": "transition", "p_c": pc.to_dict(),
            "reason": f"{len(good)} crossings converging, slopes growing as L^{sl['inv_nu'].value:.2f}"}
