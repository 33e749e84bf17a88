"""Exact bounds as checks of the error budget of the finite-size extrapolation (issue 29, §2).

The L -> infinity exponents of `fss` must satisfy relations that hold exactly for this
model (docs/analysis.md, "Exact bounds"):

* D_duration >= 1 (an avalanche that reaches row r lasted at least r steps, and the
  length cutoff grows as L), and D_length = 1;
* D_mass >= D_size (mass >= size on every record);
* D_mass (2 - tau_mass) = gamma_mass = 1 (the q = 1 moment: grains moved per grain is
  L - O(sqrt L), grains per toppling are bounded), and gamma_mass measured directly from
  the mean mass per grain (`fss.mean_growth`);
* D_size (2 - tau_size) <= gamma_mass = 1 (the mean size is at most the mean mass);
* at mu0 = 1 (Dhar-Ramaswamy) the exact D_t = 1, tau_t = 3/2, D_s = 3/2, tau_s = 4/3.

Each relation's value is a function of extrapolated exponents, and its distance from the
limit is counted in total errors of that function (`combine`): stat from the bootstrap
replicates of the function itself (the observables share records and replicates, so a
difference of two correlated exponents has a smaller spread than its parts in quadrature),
sys from the same alternative choices applied to every input at once (each q range, the
triples, ...), the omega brackets of the inputs taken independently (each observable has
its own correction), and whatever sys an input carried from outside in quadrature.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .bootstrap import BLOCKS, BOOTSTRAP, SEED, Estimate, _std, systematic
from .fss import Q_RANGES, Extrapolation, ObservableFSS, check_sizes
from .scaling import MOMENT_Q, linear_part, log_moments, sigma_of

BOUND_SIGMAS = 2.0
EXACT_DR = {("duration", "D"): 1.0, ("duration", "tau"): 1.5, ("size", "D"): 1.5, ("size", "tau"): 4 / 3}


def combine(f: Callable[..., np.ndarray], inputs: Sequence[Extrapolation]) -> Estimate:
    """f of extrapolated values, with stat from the replicates of f itself and sys from the
    inputs' shared alternatives (module docstring).  Inputs without their parts (no family)
    fall back to the inputs' sys propagated linearly, in quadrature."""
    rows = [np.asarray(e.rows, float) for e in inputs]
    value = float(f(*[r[0] for r in rows]))
    stat = float(_std(f(*[r[1:] for r in rows])))
    if any(e.family is None for e in inputs):
        parts = []
        for k, e in enumerate(inputs):
            args = [r[0] for r in rows]
            args[k] = args[k] + e.value.sys
            parts.append(float(f(*args)) - value)
        return Estimate(value, stat, float(np.hypot.reduce(parts)) if parts else 0.0)
    names = ["quoted"] + sorted({n for e in inputs for n in e.family} - {"quoted"})
    vals, boots = [], []
    for n in names:
        v = [e.family.get(n, e.family["quoted"]) for e in inputs]
        vals.append(float(f(*[x[0] for x in v])))
        boots.append(f(*[x[1] for x in v]))
    alt = systematic(np.array(vals), np.stack(boots, axis=1)) if len(names) > 1 else 0.0
    alt = alt if np.isfinite(alt) else 0.0
    # omega: the bracketed inputs over the product of their grids (one grid per distinct input: the
    # same extrapolation given twice moves as one), each fitted one by its band
    distinct = []
    for k, e in enumerate(inputs):
        if e.omega_curve is not None and not any(e is inputs[j] for j in distinct):
            distinct.append(k)
    om = 0.0
    if distinct:
        outs = []
        for combo in itertools.product(*[inputs[k].omega_curve for k in distinct]):
            args = [r[0] for r in rows]
            for k, x in zip(distinct, combo):
                for j, e in enumerate(inputs):
                    if e is inputs[k]:
                        args[j] = x
            outs.append(float(f(*args)))
        om = 0.5 * (max(outs) - min(outs))
    fitted = []
    for k, e in enumerate(inputs):
        if e.omega_curve is None and e.omega_width:
            args = [r[0] for r in rows]
            args[k] = args[k] + e.omega_width
            fitted.append(float(f(*args)) - value)
    carried = []
    for k, e in enumerate(inputs):
        if e.extra_sys:
            args = [r[0] for r in rows]
            args[k] = args[k] + e.extra_sys
            carried.append(float(f(*args)) - value)
    sys = float(np.sqrt(alt ** 2 + om ** 2 + sum(x * x for x in fitted) + sum(x * x for x in carried)))
    return Estimate(value, stat, sys)


@dataclass(frozen=True)
class Bound:
    """One relation: value (an Estimate), its kind (">=", "<=", "="), the limit, the signed
    distance (value - limit) / total error, and whether it holds within BOUND_SIGMAS."""

    relation: str
    value: Estimate
    kind: str
    limit: float
    distance: float
    holds: bool
    why: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"relation": self.relation, "value": self.value.to_dict(), "kind": self.kind, "limit": self.limit,
                "distance": None if not np.isfinite(self.distance) else float(self.distance),
                "holds": bool(self.holds), "why": self.why}


def bound(relation: str, value: Estimate, kind: str, limit: float, why: str = "") -> Bound:
    e = value.error
    d = (value.value - limit) / e if e > 0 else (0.0 if value.value == limit else np.inf * np.sign(value.value - limit))
    holds = {">=": d >= -BOUND_SIGMAS, "<=": d <= BOUND_SIGMAS, "=": abs(d) <= BOUND_SIGMAS}[kind]
    return Bound(relation, value, kind, float(limit), float(d), bool(holds), why)


def exact_bounds(res: Mapping[str, ObservableFSS], mu0: float | None = None) -> list[Bound]:
    """Every relation of the module docstring that the observables of `res` (one mu0, as
    `fss_pools` gives them) allow; the mu0 = 1 exact values where mu0 == 1."""
    out = []
    if "duration" in res:
        out.append(bound("D_duration >= 1", combine(lambda d: d, [res["duration"].D]), ">=", 1.0,
                         "an avalanche reaching row r lasted >= r steps; the length cutoff grows as L"))
    if "length" in res:
        out.append(bound("D_length = 1", combine(lambda d: d, [res["length"].D]), "=", 1.0,
                         "the length cutoff is the lattice's L"))
    if "mass" in res and "size" in res:
        out.append(bound("D_mass - D_size >= 0", combine(lambda a, b: a - b, [res["mass"].D, res["size"].D]),
                         ">=", 0.0, "mass >= size on every record"))
    if "mass" in res:
        m = res["mass"]
        out.append(bound("D_mass (2 - tau_mass) = 1", combine(lambda d, t: d * (2 - t), [m.D, m.tau]), "=", 1.0,
                         "the q = 1 moment of the fitted line against gamma_mass = 1"))
        if m.gamma is not None:
            out.append(bound("gamma_mass = 1 (mean mass per grain)", combine(lambda g: g, [m.gamma]), "=", 1.0,
                             "grains moved per grain L - O(sqrt L), grains per toppling bounded"))
    if "size" in res:
        s = res["size"]
        out.append(bound("D_size (2 - tau_size) <= 1", combine(lambda d, t: d * (2 - t), [s.D, s.tau]), "<=", 1.0,
                         "mean size <= mean mass, which grows as L^1"))
    if mu0 is not None and float(mu0) == 1.0:
        for (obs, name), exact in EXACT_DR.items():
            if obs in res:
                out.append(bound(f"{name}_{obs} = {exact:.4g} (mu0 = 1, exact)",
                                 combine(lambda x: x, [getattr(res[obs], name)]), "=", exact, "Dhar-Ramaswamy"))
    return out

def paper_curvature(chains_by_L: Mapping[int, Sequence[np.ndarray]], q: Sequence[float] = MOMENT_Q,
                    blocks: int = BLOCKS, replicates: int = BOOTSTRAP, seed: int = SEED) -> Estimate:
    """c_paper: the curvature of sigma(q) that the paper's own analysis sees, i.e. one fit of
    ln <X^q> against ln L over all the given sizes at once (the paper: L = 12 .. 192 at
    mu0 = 0.7, Figs. 4, 5 and 7), then the q^2 coefficient on q >= LINEAR_Q_MIN, the same
    estimator as every local c.  stat: the block bootstrap; sys: the other q ranges (Q_RANGES)
    and the fit without the smallest L (Barlow, `systematic`).  It is the effect the paper
    called multifractal: `scaling_verdict` asks whether c_inf is shown to be less than half of it."""
    Ls = check_sizes(chains_by_L)
    q = np.asarray(q, float)
    _, logm, boot = log_moments({L: chains_by_L[L] for L in Ls}, q, blocks, replicates, seed)
    lm = np.concatenate([logm[None], np.moveaxis(boot, 1, 0)], axis=0)    # (R+1, nL, nq)
    lL = np.log(np.array(Ls, float))
    fams = [linear_part(q, sigma_of(lL, lm), lo, hi)[2] for lo, hi in Q_RANGES]
    fams.append(linear_part(q, sigma_of(lL[1:], lm[:, 1:]), *Q_RANGES[0])[2])
    vals = np.array([f[0] for f in fams])
    boots = np.stack([f[1:] for f in fams], axis=1)
    s = systematic(vals, boots)
    return Estimate(float(vals[0]), float(_std(boots[:, 0])), float(s if np.isfinite(s) else 0.0))
