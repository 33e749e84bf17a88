"""Finite-size scaling local in L: exponents from successive pairs (L, 2L) and triples of
sizes, their extrapolation to L -> infinity, a cross-check of D from the cutoff, and
the scaling verdict (simple FSS, multifractal or undecided).

Method (docs/analysis.md, "Finite-size scaling"):

* Local values.  sigma(q) of <X^q>_L ~ L^sigma(q) (`scaling.log_moments`, the
  moments of `moment_analysis`) is fitted on each pair (L, 2L) and each triple
  (L, 2L, 4L) of successive sizes; each gives D, tau (`scaling.linear_part`,
  q >= LINEAR_Q_MIN) and the curvature c (q^2 coefficient).  stat: the block
  bootstrap (replicate r at every L at once, so neighbouring local values keep
  their correlation).  sys (`systematic`, Barlow): the q range (Q_RANGES) and a
  pair against the triples that contain it (a triple against its two pairs).
  sys = 0 means every alternative agrees with the quoted value within its own noise.
* Extrapolation.  X(L) = X_inf + a L^-omega on the pairs at L_eff = sqrt(L 2L),
  weighted by their total errors.  omega is fitted (scan over OMEGA_SCAN) where
  the data fix it (>= 4 pairs, bootstrap spread of omega < omega / 3, not at the
  scan's edge); otherwise it is bracketed over OMEGA_BRACKET: X_inf is the midpoint
  of the values over the bracket and half their spread goes into sys.  The other
  sys sources: the same extrapolation of the local values of the other q ranges,
  of the triples (>= 2 triples) and without the smallest pair (>= 3 pairs).  tau is
  extrapolated from the local values read at the extrapolated D (`_tau_at_fixed_D`:
  a pair's own tau hides a correction to the amplitude), with each pair's own tau(L)
  as one more sys source.
* Cross-check of D from the cutoff: the quantile x_p with P(X >= x_p) = 10^-3
  grows as L^D (local pairs, the same extrapolation; sys: p = 10^-2.5, 10^-3.5).
  At fixed p the quantile's share of the cutoff shifts with L (x_p / L^D solves
  y^(1 - tau) F(y) = p L^(D (tau - 1))), so it carries its own slow correction
  and reads low: it is kept as `cutoff`, never quoted as a confirmation.  The
  consistent one (`scaled_quantile_growth`, `cutoff_scaled`) lets p fall as
  L^-D (tau - 1), so the quantile stays at one point of the scaling function.
* Verdict (VERDICT_RULE), from the trend of c(L) rather than one global fit.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from .bootstrap import BLOCKS, BOOTSTRAP, SEED, AnalysisError, Estimate, _as_chains, _std, block_index, \
    bootstrap_weights, systematic
from .tally import Tally
from .scaling import LINEAR_Q_MIN, MOMENT_Q, collapse, linear_part, log_moments, sigma_of
from .convergence import CONVERGE_RULE, VERDICT_RULE, Convergence, convergence, scaling_verdict  # noqa: F401

Q_RANGES = ((LINEAR_Q_MIN, 4.0), (LINEAR_Q_MIN + 0.5, 4.0), (LINEAR_Q_MIN, 3.0))   # first: the quoted one
OMEGA_BRACKET = (0.5, 2.0)     # corrections L^-omega: 0.5 = D (tau - 1) of the normalisation of P
                               # at the DR point (both t and s); 2 = the fastest we allow for
OMEGA_SCAN = np.round(np.arange(0.2, 4.001, 0.1), 2)
QUANTILE_P = (1e-3, 10 ** -2.5, 10 ** -3.5)   # first: the quoted one
QUANTILE_MIN_TAIL = 10                          # events above x_p needed to quote it


@dataclass(frozen=True)
class Local:
    """D, tau, c from one pair or triple of successive sizes."""

    L: tuple[int, ...]
    D: Estimate
    tau: Estimate
    curvature: Estimate
    tau_at_D: Estimate | None = None    # tau read at the extrapolated D (`_tau_at_fixed_D`): what tau_inf extrapolates

    def to_dict(self) -> dict[str, Any]:
        out = {"L": list(self.L), "D": self.D.to_dict(), "tau": self.tau.to_dict(),
               "curvature": self.curvature.to_dict()}
        if self.tau_at_D is not None:
            out["tau_at_D"] = self.tau_at_D.to_dict()
        return out


@dataclass(frozen=True)
class Extrapolation:
    """X_inf of X(L) = X_inf + a L^-omega; omega fitted (`omega` an Estimate) or bracketed."""

    value: Estimate
    omega: Estimate | None            # None: bracketed over OMEGA_BRACKET
    how: str
    rows: np.ndarray | None = field(default=None, repr=False, compare=False)   # X_inf: central, replicates
    # the sys's parts, for `bounds.combine`: family {name: (value, replicates)}, omega_curve (X_inf over
    # the bracket; None where fitted, then omega_width), extra_sys (carried in, e.g. D's into tau)
    family: dict | None = field(default=None, repr=False, compare=False)
    omega_curve: np.ndarray | None = field(default=None, repr=False, compare=False)
    omega_width: float = field(default=0.0, repr=False, compare=False)
    extra_sys: float = field(default=0.0, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        return {**self.value.to_dict(), "omega": None if self.omega is None else self.omega.to_dict(),
                "how": self.how}


@dataclass(frozen=True)
class ObservableFSS:
    """Everything `fss_observable` measured for one observable; `to_dict` is its `exponents` entry."""

    L: tuple[int, ...]
    local: tuple[Local, ...]              # pairs, then triples
    D: Extrapolation
    tau: Extrapolation
    curvature: Extrapolation
    verdict: str
    reason: str
    cutoff: dict[str, Any] | None         # the D cross-check from the quantile
    collapse: dict[str, Any] | None = field(default=None)
    cutoff_scaled: dict[str, Any] | None = field(default=None)   # the consistent D cross-check
    convergence: Mapping[str, "Convergence"] | None = field(default=None)   # "D", "tau" (`convergence`)
    gamma: Extrapolation | None = field(default=None)     # growth of the mean per grain (`mean_growth`)
    gamma_local: tuple[tuple[tuple[int, int], Estimate], ...] = ()
    pair_rows: Mapping[str, np.ndarray] | None = field(default=None, repr=False, compare=False)
    c_paper: Estimate | None = field(default=None)        # the margin the verdict used

    def to_dict(self) -> dict[str, Any]:
        def value(name):
            d = getattr(self, name).value.to_dict()
            if self.convergence is not None and name in self.convergence:
                d.update(self.convergence[name].to_dict())
            return d
        out = {"D": value("D"), "tau": value("tau"),
               "curvature": self.curvature.value.to_dict(), "verdict": self.verdict, "reason": self.reason,
               "L": list(self.L), "local": [x.to_dict() for x in self.local],
               "extrapolation": {"D": self.D.to_dict(), "tau": self.tau.to_dict(),
                                 "curvature": self.curvature.to_dict()},
               "cutoff": self.cutoff, "cutoff_scaled": self.cutoff_scaled}
        if self.gamma is not None:
            out["gamma"] = {**self.gamma.to_dict(),
                            "local": [{"L": list(L), "gamma": e.to_dict()} for L, e in self.gamma_local]}
        if self.c_paper is not None:
            out["c_paper"] = self.c_paper.to_dict()
        if self.collapse is not None:
            out["collapse"] = self.collapse
        return out


def check_sizes(Ls: Sequence[int]) -> list[int]:
    """The sizes, sorted; refused unless there are >= 3 and each doubles the one before
    (local values come from pairs (L, 2L), and the extrapolation needs two of them)."""
    Ls = sorted(int(x) for x in Ls)
    if len(Ls) < 3:
        raise AnalysisError(f"finite-size scaling needs three or more L (pairs (L, 2L) at two L at least), "
                            f"got L = {Ls}")
    bad = [(a, b) for a, b in zip(Ls, Ls[1:]) if b != 2 * a]
    if bad:
        raise AnalysisError(f"finite-size scaling needs successive L in ratio 2 (pairs (L, 2L)), got L = "
                            f"{bad[0][0]} then {bad[0][1]}")
    return Ls


def _with_central(value: np.ndarray, boot: np.ndarray) -> np.ndarray:
    """Row 0: the value, rows 1..R: the replicates (the layout every fit below works on)."""
    return np.concatenate([np.asarray(value)[None], boot], axis=0)


def _local_family(q: np.ndarray, lL: np.ndarray, lm: np.ndarray, idx: Sequence[int]) -> np.ndarray:
    """(n_q_ranges, R + 1, 3): D, tau, c of the sizes idx, per q range (rows of lm: central, replicates)."""
    sig = sigma_of(lL[list(idx)], lm[:, list(idx)])                     # (R+1, nq)
    return np.stack([np.stack(linear_part(q, sig, lo, hi), axis=-1) for lo, hi in Q_RANGES])


def _fit_at(x_eff: np.ndarray, y: np.ndarray, w: np.ndarray, omegas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares of y = X_inf + a L^-omega, per omega: (X_inf, chi2), each (rows, n_omega)."""
    X, C = [], []
    for om in omegas:
        A = np.stack([np.ones_like(x_eff), x_eff ** -om], axis=1) * np.sqrt(w)[:, None]
        coef, *_ = np.linalg.lstsq(A, (y * np.sqrt(w)).T, rcond=None)
        X.append(coef[0])
        C.append(np.sum(((A @ coef).T - y * np.sqrt(w)) ** 2, axis=1))
    return np.array(X).T, np.array(C).T


def extrapolate(L_eff: Sequence[float], rows: np.ndarray, err: Sequence[float],
                alternatives: Sequence[tuple[Sequence[float], np.ndarray, Sequence[float]]] = (),
                bracket: tuple[float, float] = OMEGA_BRACKET) -> Extrapolation:
    """X_inf ± stat ± sys from local values (rows: (R + 1, n): central, then bootstrap replicates).

    stat: the spread of X_inf over the replicates (omega refitted on each where it is
    fitted).  sys: half the spread over OMEGA_BRACKET where omega is bracketed (or the
    change over the bootstrap interval of omega where fitted), combined in quadrature
    with `systematic` over the same extrapolation of each alternative set of local
    values (L_eff, rows, err) given by the caller.
    """
    L_eff, err = np.asarray(L_eff, float), np.asarray(err, float)
    if L_eff.size < 2:
        raise AnalysisError("an extrapolation in L needs local values at two or more L")
    w = 1.0 / np.maximum(err, 1e-12) ** 2

    grid = np.linspace(*bracket, 16)

    def bracketed(x, r, ww):
        Xo, _ = _fit_at(x, r, ww, grid)
        lo, hi = np.nanmin(Xo, axis=1), np.nanmax(Xo, axis=1)
        return 0.5 * (lo + hi), 0.5 * (hi - lo), Xo[0]

    omega = None
    if L_eff.size >= 4:
        Xs, chi = _fit_at(L_eff, rows, w, OMEGA_SCAN)
        best = np.argmin(np.where(np.isfinite(chi), chi, np.inf), axis=1)
        om = OMEGA_SCAN[best]
        spread = _std(om[1:])
        if 0 < best[0] < OMEGA_SCAN.size - 1 and spread < om[0] / 3:
            omega = Estimate(float(om[0]), float(spread), 0.0)
            central = Xs[np.arange(rows.shape[0]), best]
            band = (OMEGA_SCAN >= om[0] - spread) & (OMEGA_SCAN <= om[0] + spread)
            width = 0.5 * float(np.ptp(Xs[0, band]))
    curve = None
    if omega is None:
        central, halves, curve = bracketed(L_eff, rows, w)
        width = float(halves[0])
    values, boots = [central[0]], [central[1:]]
    family = {"quoted": (float(central[0]), np.asarray(central[1:], float))}
    for k, alt_set in enumerate(alternatives):
        x, r, e = alt_set[:3]
        name = alt_set[3] if len(alt_set) > 3 else f"alternative {k + 1}"
        x = np.asarray(x, float)
        if x.size < 2:
            continue
        ww = 1.0 / np.maximum(np.asarray(e, float), 1e-12) ** 2
        if omega is not None:
            alt = _fit_at(x, r, ww, np.array([omega.value]))[0][:, 0]
        else:
            alt = bracketed(x, r, ww)[0]
        values.append(alt[0])
        boots.append(alt[1:])
        family[name] = (float(alt[0]), np.asarray(alt[1:], float))
    other = systematic(np.array(values), np.stack(boots, axis=1)) if len(values) > 1 else 0.0
    sys = float(np.hypot(width, other if np.isfinite(other) else 0.0))
    how = (f"omega fitted: {omega.value:.2f} +- {omega.stat:.2f}" if omega is not None else
           f"omega bracketed over [{bracket[0]:g}, {bracket[1]:g}]: half the spread of X_inf in sys")
    return Extrapolation(Estimate(float(central[0]), float(_std(central[1:])), sys), omega, how,
                         np.asarray(central, float), family, None if curve is None else np.asarray(curve, float),
                         width)


def _log_quantiles(chains_by_L: Mapping[int, Sequence[np.ndarray]], ps: np.ndarray, blocks: int,
                   replicates: int, seed: int, per_decade: int) -> np.ndarray | None:
    """ln x_p per L, replicate and p, (nL, R + 1, n_p), with P(X >= x_p) = ps[L index, p index]
    (log-interpolated on a fine log grid of per-block counts, so the bootstrap is a matrix
    product); None where some L has fewer than QUANTILE_MIN_TAIL events above its smallest p."""
    Ls = sorted(chains_by_L)
    lx = []
    for k, L in enumerate(Ls):
        t = chains_by_L[L]
        if isinstance(t, Tally):   # integer counts: the same bits as event by event
            v, label, B, w, n = t.value.astype(float), t.block, t.B, t.count.astype(float), t.n
        else:
            chains = _as_chains(t)
            v = np.concatenate(chains).astype(float)
            label, B = block_index([c.size for c in chains], blocks)
            w, n = 1.0, v.size
        if n * np.min(ps[k]) < QUANTILE_MIN_TAIL or not (v > 0).any():
            return None
        edges = np.log10(v[v > 0].min()) + np.arange(0, np.log10(v.max() / v[v > 0].min()) + 2 / per_decade,
                                                     1 / per_decade)
        b = np.clip(np.searchsorted(edges, np.log10(np.maximum(v, 1e-300)), side="right") - 1, 0, edges.size - 1)
        counts = np.zeros((B, edges.size))
        np.add.at(counts, (label, b), w)
        W = _with_central(np.ones(B), bootstrap_weights(B, replicates, seed + k))
        c = W @ counts                                       # (R+1, nbins)
        tail = np.cumsum(c[:, ::-1], axis=1)[:, ::-1] / c.sum(1, keepdims=True)   # P(X >= edge_j)
        out = []
        for p in ps[k]:
            # the first edge where the tail falls to p, interpolated in log P between the two edges
            j = np.clip(np.argmax(tail < p, axis=1), 1, edges.size - 1)
            r = np.arange(tail.shape[0])
            t0, t1 = np.log(tail[r, j - 1]), np.log(np.maximum(tail[r, j], 1e-300))
            f = np.clip((t0 - np.log(p)) / np.maximum(t0 - t1, 1e-12), 0, 1)
            out.append((edges[j - 1] + f / per_decade) * np.log(10))
        lx.append(np.stack(out, axis=1))
    return np.array(lx)


def _quantile_exponent(Ls: Sequence[int], lx: np.ndarray) -> tuple[Extrapolation, list[tuple[Estimate, int]]]:
    """Local D_p = d ln x_p / d ln L on the pairs (column 0 quoted, the others its sys) and their
    extrapolation, exactly like the moment exponents."""
    lL = np.log(np.asarray(Ls, float))
    Dp = np.diff(lx, axis=0) / np.diff(lL)[:, None, None]    # (pairs, R+1, n_p)
    L_eff = np.exp(0.5 * (lL[:-1] + lL[1:]))
    locs = []
    for i in range(Dp.shape[0]):
        s = systematic(Dp[i, 0], Dp[i, 1:])
        locs.append((Estimate(float(Dp[i, 0, 0]), float(_std(Dp[i, 1:, 0])), float(s)), i))
    err = [e.error for e, _ in locs]
    ext = extrapolate(L_eff, Dp[:, :, 0].T, err, [(L_eff, Dp[:, :, j].T, err) for j in range(1, lx.shape[2])])
    return ext, locs


def quantile_growth(chains_by_L: Mapping[int, Sequence[np.ndarray]], blocks: int = BLOCKS,
                    replicates: int = BOOTSTRAP, seed: int = SEED, per_decade: int = 40) -> dict[str, Any] | None:
    """The D cross-check at fixed p: ln x_p per L (P(X >= x_p) = p), local D_p = d ln x_p / d ln L
    on the pairs, extrapolated like D.  Biased: at fixed p the quantile slides along the cutoff
    (module docstring); `scaled_quantile_growth` is the consistent one.  None where the largest
    L has fewer than QUANTILE_MIN_TAIL events above x_p for the smallest p."""
    Ls = check_sizes(chains_by_L)
    lx = _log_quantiles(chains_by_L, np.tile(QUANTILE_P, (len(Ls), 1)), blocks, replicates, seed, per_decade)
    if lx is None:
        return None
    ext, locs = _quantile_exponent(Ls, lx)
    return {"p": QUANTILE_P[0], "D": ext.value.to_dict(), "how": ext.how,
            "local": [{"L": [Ls[i], Ls[i + 1]], "D": e.to_dict()} for e, i in locs]}


SCALED_P0 = (1e-2, 10 ** -1.5, 10 ** -2.5)   # P(X >= x_p) at the smallest L; first: the quoted one


def scaled_quantile_growth(chains_by_L: Mapping[int, Sequence[np.ndarray]], kappa: Estimate,
                           blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED,
                           per_decade: int = 40) -> dict[str, Any] | None:
    """The D cross-check from the position of the cutoff: the quantile x_p with
    P(X >= x_p) = p0 (L / L_min)^-kappa, where kappa = D (tau - 1) is the scaling of the
    weight of the cutoff region (for P = X^-tau G(X / L^D), the fraction of events above
    y L^D falls as L^-D (tau - 1)).  So x_p = y* L^D at a fixed point y* of the scaling
    function, and d ln x_p / d ln L = D with corrections L^-omega only, extrapolated like
    the moment exponents.  kappa (from the moments) enters only through the slope of ln G
    at y*: in the cutoff region that slope is steep, so an error in kappa moves D_p by
    that error divided by it.  sys: p0 over SCALED_P0 and kappa moved by +- 2 total
    errors (in quadrature).  None where some L has too few events above its x_p."""
    Ls = check_sizes(chains_by_L)
    rel = np.asarray(Ls, float) / Ls[0]
    k0 = max(0.0, float(kappa.value))
    dk = 2 * kappa.error if np.isfinite(kappa.error) else 0.0
    kappas = (k0, max(0.0, k0 - dk), k0 + dk)
    cols = [(p0, k0) for p0 in SCALED_P0] + [(SCALED_P0[0], k) for k in kappas[1:]]
    ps = np.array([[p0 * r ** -k for p0, k in cols] for r in rel])
    lx = _log_quantiles(chains_by_L, ps, blocks, replicates, seed, per_decade)
    if lx is None:
        return None
    ext, locs = _quantile_exponent(Ls, lx)
    return {"p0": SCALED_P0[0], "kappa": k0, "kappa_range": [kappas[1], kappas[2]], "D": ext.value.to_dict(),
            "how": ext.how, "local": [{"L": [Ls[i], Ls[i + 1]], "D": e.to_dict()} for e, i in locs]}


def _tau_at_fixed_D(q: np.ndarray, fam: Mapping[tuple, np.ndarray], subsets: Sequence[tuple],
                    D_inf: np.ndarray, k: int = 0) -> np.ndarray:
    """Local tau read at the extrapolated D, (R + 1, n_subsets): tau(L) = 1 + q* - sigma_L(q*) / D_inf,
    with sigma_L(q*) the subset's line of q range k at the middle q* of that range.

    A pair's own tau = 1 + q* - sigma(q*) / D(L) couples the pair's noise (and correction) in
    D into tau.  A correction that shifts sigma(q) by the same amount at every q (one to the
    amplitude: at mu0 = 1 sigma(1) = 1 exactly, and sigma(q) lies 0.03 above the exact line at
    L = 32 .. 64 and 0.013 above it at 512 .. 1024) then hides in a flat tau(L) that
    extrapolates 0.009 low; read at a fixed D the same moments show it as the trend it is.
    Row r uses replicate r's D_inf, so D's error reaches tau."""
    lo, hi = Q_RANGES[k]
    qs = q[(q >= lo - 1e-9) & (q <= hi + 1e-9)].mean()
    return np.stack([1.0 + qs - fam[t][k, :, 0] * (qs + 1.0 - fam[t][k, :, 1]) / D_inf for t in subsets], axis=1)


def fss_observable(chains_by_L: Mapping[int, Sequence[np.ndarray]], q: Sequence[float] = MOMENT_Q,
                   blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED,
                   cutoff: bool = True, c_paper: Estimate | None = None,
                   bracket: tuple[float, float] = OMEGA_BRACKET,
                   events_per_grain: Mapping[int, float] | None = None) -> ObservableFSS:
    """Local exponents, extrapolation, cutoff cross-check, convergence, the growth of the mean (per grain
    with events_per_grain {L: events / grains}) and the verdict against c_paper of one observable."""
    Ls = check_sizes(chains_by_L)
    q = np.asarray(q, float)
    _, logm, boot = log_moments({L: chains_by_L[L] for L in Ls}, q, blocks, replicates, seed)
    lm = np.concatenate([logm[None], np.moveaxis(boot, 1, 0)], axis=0)   # (R+1, nL, nq)
    lL = np.log(np.array(Ls, float))
    n = len(Ls)
    pairs = [(i, i + 1) for i in range(n - 1)]
    triples = [(i, i + 1, i + 2) for i in range(n - 2)]
    fam = {s: _local_family(q, lL, lm, s) for s in pairs + triples}    # (nQ, R+1, 3)

    def local(s, versus):
        f = fam[s]
        values = [f[:, 0]] + [fam[t][0, 0][None] for t in versus]       # rows: q ranges, then subsets
        boots = [f[:, 1:]] + [fam[t][0, 1:][None] for t in versus]
        vals, bts = np.concatenate(values), np.concatenate(boots)        # (family, 3), (family, R, 3)
        ests = []
        for j in range(3):
            s_j = systematic(vals[:, j], bts[:, :, j].T)
            ests.append(Estimate(float(vals[0, j]), float(_std(bts[0, :, j])), float(s_j)))
        return Local(tuple(Ls[i] for i in s), *ests)

    loc_pairs = [local(p, [t for t in triples if set(p) <= set(t)]) for p in pairs]
    loc_triples = [local(t, [p for p in pairs if set(p) <= set(t)]) for t in triples]

    def eff(subsets):
        return np.exp([lL[list(s)].mean() for s in subsets])

    def spread(rows):
        return [float(_std(rows[1:, i])) for i in range(rows.shape[1])]

    ext, pair_rows = [], {}
    for j, attr in enumerate(("D", "tau", "curvature")):
        if attr == "tau":   # read at the extrapolated D (`_tau_at_fixed_D`); each pair's own tau is a sys source
            def local_rows(subsets, k=0):
                return _tau_at_fixed_D(q, fam, subsets, ext[0].rows, k)
        else:
            def local_rows(subsets, k=0):
                return np.stack([fam[t][k, :, j] for t in subsets], axis=1)   # (R+1, n_subsets)
        rows = local_rows(pairs)
        pair_rows[attr] = rows
        err = spread(rows) if attr == "tau" else [getattr(x, attr).error for x in loc_pairs]
        alts = [(eff(pairs), local_rows(pairs, k), err, f"q in [{Q_RANGES[k][0]:g}, {Q_RANGES[k][1]:g}]")
                for k in range(1, len(Q_RANGES))]
        if len(triples) >= 2:
            tri = local_rows(triples)
            alts.append((eff(triples), tri, spread(tri) if attr == "tau"
                         else [getattr(x, attr).error for x in loc_triples], "triples"))
        if len(pairs) >= 3:
            alts.append((eff(pairs)[1:], rows[:, 1:], err[1:], "without the smallest pair"))
        if attr == "tau":
            alts.append((eff(pairs), np.stack([fam[p][0, :, 1] for p in pairs], axis=1),
                         [x.tau.error for x in loc_pairs], "each pair's own tau"))
        e = extrapolate(eff(pairs), rows, err, alts, bracket)
        if attr == "tau":   # D's stat reaches tau through the replicates; its sys is carried here
            D = ext[0].value
            moved = extrapolate(eff(pairs), _tau_at_fixed_D(q, fam, pairs, ext[0].rows + D.sys), err,
                                bracket=bracket).value.value
            carried = abs(moved - e.value.value)
            e = Extrapolation(Estimate(e.value.value, e.value.stat, float(np.hypot(e.value.sys, carried))),
                              e.omega, e.how + "; D's sys carried into tau", e.rows, e.family, e.omega_curve,
                              e.omega_width, float(carried))
        ext.append(e)
    def at_D(subsets, locs):   # each subset's tau at D_inf, its sys from the other q ranges
        fams = [_tau_at_fixed_D(q, fam, subsets, ext[0].rows, k) for k in range(len(Q_RANGES))]
        return [Local(x.L, x.D, x.tau, x.curvature, Estimate(
            float(fams[0][0, i]), float(_std(fams[0][1:, i])),
            float(systematic(np.array([f[0, i] for f in fams]), np.stack([f[1:, i] for f in fams], axis=1)))))
            for i, x in enumerate(locs)]
    loc_pairs, loc_triples = at_D(pairs, loc_pairs), at_D(triples, loc_triples)
    pair_rows["tau"] = _tau_at_fixed_D(q, fam, pairs, ext[0].rows)
    verdict, reason = scaling_verdict(ext[2].value, loc_pairs, c_paper, pair_rows["curvature"])
    cut = quantile_growth({L: chains_by_L[L] for L in Ls}, blocks, replicates, seed) if cutoff else None
    omega_lo = {a: (e.omega.value - 2 * e.omega.stat if e.omega is not None else bracket[0])
                for a, e in zip(("D", "tau"), ext)}
    conv = {"D": convergence(pair_rows["D"], loc_pairs[-1].D, ext[0], omega_lo["D"], "D"),
            "tau": convergence(pair_rows["tau"], loc_pairs[-1].tau_at_D, ext[1], omega_lo["tau"], "tau")}
    gamma, gamma_local = None, ()
    k1 = np.flatnonzero(np.isclose(q, 1.0))
    if k1.size:
        gamma, gamma_local = mean_growth(Ls, lm[:, :, k1[0]], events_per_grain, bracket)
    return ObservableFSS(tuple(Ls), tuple(loc_pairs + loc_triples), ext[0], ext[1], ext[2], verdict, reason, cut,
                         convergence=conv, gamma=gamma, gamma_local=gamma_local, pair_rows=pair_rows,
                         c_paper=c_paper)


def mean_growth(Ls: Sequence[int], log_mean: np.ndarray, events_per_grain: Mapping[int, float] | None = None,
                bracket: tuple[float, float] = OMEGA_BRACKET) -> tuple[Extrapolation, tuple]:
    """gamma of <X> ~ L^gamma, from ln <X>_L per L (log_mean: (R + 1, nL), central then the
    replicates of `log_moments`, so they are those of every other exponent): local slopes on
    the pairs, extrapolated like D (sys: the triples, without the smallest pair); per grain with
    events_per_grain (that fraction's binomial noise, over millions of grains, left out)."""
    lL = np.log(np.asarray(Ls, float))
    lm = np.array(log_mean, float)
    if events_per_grain is not None:
        lm = lm + np.log([events_per_grain[L] for L in Ls])[None]
    n = len(Ls)
    pr = np.stack([(lm[:, i + 1] - lm[:, i]) / (lL[i + 1] - lL[i]) for i in range(n - 1)], axis=1)
    tr = np.stack([np.polyfit(lL[i:i + 3], lm[:, i:i + 3].T, 1)[0] for i in range(n - 2)], axis=1) \
        if n >= 3 else None
    err = [float(_std(pr[1:, i])) for i in range(n - 1)]
    eff = np.exp(0.5 * (lL[:-1] + lL[1:]))
    alts = []
    if tr is not None and tr.shape[1] >= 2:
        alts.append((np.exp([lL[i:i + 3].mean() for i in range(n - 2)]), tr,
                     [float(_std(tr[1:, i])) for i in range(n - 2)], "triples"))
    if n - 1 >= 3:
        alts.append((eff[1:], pr[:, 1:], err[1:], "without the smallest pair"))
    ext = extrapolate(eff, pr, err, alts, bracket)
    local = tuple(((Ls[i], Ls[i + 1]), Estimate(float(pr[0, i]), err[i], 0.0)) for i in range(n - 1))
    return ext, local


FSS_OBSERVABLES = ("duration", "size", "mass", "outflow", "length")
COLLAPSED = ("duration", "size", "outflow")   # collapse scores kept as supporting evidence


def fss_pools(pools: Mapping[int, Any], observables: Sequence[str] = FSS_OBSERVABLES,
              replicates: int = BOOTSTRAP, c_paper: Mapping[str, Estimate] | None = None,
              bracket: tuple[float, float] = OMEGA_BRACKET) -> dict[str, ObservableFSS]:
    """`fss_observable` of every observable recorded at every L of `pools` ({L: Pool}, as
    `pooling.group_runs` gives), with the collapse at the fitted D (`scaling.collapse`) for
    COLLAPSED; observables recorded at some L only are skipped."""
    check_sizes(pools)
    out = {}
    for k in observables:
        if not all(p.has(k) for p in pools.values()):
            continue
        per_L = {L: p.tally(k) for L, p in pools.items()}
        if any(t.n == 0 for t in per_L.values()):
            continue
        per_grain = {L: p.n_avalanches / p.grains for L, p in pools.items()} if k != "outflow" else None
        r = fss_observable(per_L, replicates=replicates, c_paper=(c_paper or {}).get(k), bracket=bracket,
                           events_per_grain=per_grain)
        c = None
        if k in COLLAPSED:
            c = collapse(per_L, beta0=r.tau.value.value * r.D.value.value, D0=r.D.value.value).to_dict()
        D, tau = r.D.value, r.tau.value
        kappa = Estimate(D.value * (tau.value - 1), float(np.hypot(D.stat * (tau.value - 1), D.value * tau.stat)),
                         float(np.hypot(D.sys * (tau.value - 1), D.value * tau.sys)))
        scaled = scaled_quantile_growth(per_L, kappa, replicates=replicates)
        out[k] = dataclasses.replace(r, collapse=c, cutoff_scaled=scaled)
    if not out:
        raise AnalysisError("none of " + ", ".join(observables) + " was recorded at every L")
    return out

