"""The control of the transition study (issue 32, section 1): 1+1-dimensional directed SITE
percolation on the project's own rotated lattice, whose transition is known
(p_c = 0.705489, nu_par = 1.7338, nu_perp = 1.0969, beta = 0.2765).

Validation code, not the user's run path: pure NumPy, no Taichi.

The lattice is MODEL.md's brick lattice with periodic columns: rows i = 0 .. L-1, W columns;
the upward neighbours of (i, j) are (i-1, j), (i-1, j+1) for odd i and (i-1, j-1), (i-1, j)
for even i.  A site of row i >= 1 is wet with probability p when at least one of its upward
neighbours is wet.

All p at once (coupled samples).  Each site draws one uniform u; it is wet at p when u < p
and an upward neighbour is wet at p.  So it is wet at p exactly when p exceeds its threshold
T = max(u, min(T(up1), T(up2))) (T = 0 on the wet start, inf elsewhere on row 0), and one
pass over the lattice gives every observable at every p of the grid, with the same random
numbers: the curves against p are smooth (no independent noise between grid points), and a
sample's observables are monotone in p.  Sites with T >= p_max are never read and are set to
inf, and the random numbers are drawn only where an upward neighbour has T < p_max, so the
cost is that of the clusters at p_max.  Results are a pure function of (parameters, seed):
numpy's Generator(PCG64(seed)), samples in batches of fixed size.

Two starts, and which estimator uses which:
* `single_seed`: one wet site (row 0, column 0; periodic columns make every column equal).
  Per sample and p: `length` = the number of rows the cluster reaches (1 + its deepest wet
  row, capped at L, as the sandpile's avalanche length), `mass` = its wet sites.  Means per
  row: the survival P(t) and the mean number of wet sites N(t) (spreading).  The ratios
  and their crossings (`transition_scan.moment_ratio`, `spanning_ratio`) use these lengths:
  the avalanche of the sandpile is the cluster of one seed.
* `wet_row`: every site of row 0 wet.  Per sample and p: the `bulk` density of wet sites in
  rows L/4 .. 3L/4 (the rows where the sandpile's bulk quantities are measured), and the mean
  density rho(t) per row.  The susceptibility (`transition_scan.susceptibility`) uses `bulk`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .transition_scan import moment_ratio, peak_drift, survival_ratio, susceptibility, transition_verdict

P_C = 0.705489          # site DP, square lattice (Jensen 1999)
NU_PAR = 1.7338
NU_PERP = 1.0969
BETA = 0.2765
BATCH = 2048            # samples per pass: fixes the stream of random numbers, and the memory


@dataclass(frozen=True)
class SeedRun:
    """One start of one wet site at L rows, W columns, for every p of `p` (sorted)."""

    L: int
    W: int
    p: np.ndarray          # (n_p,)
    length: np.ndarray     # (samples, n_p) int: rows reached, 1 .. L
    mass: np.ndarray       # (samples, n_p) int: wet sites of the cluster
    survival: np.ndarray   # (L, n_p): P(row t holds a wet site)
    wet: np.ndarray        # (L, n_p): N(t), mean wet sites on row t (over all samples)


@dataclass(frozen=True)
class RowRun:
    """One start of a fully wet row 0 at L rows, W columns, for every p of `p` (sorted)."""

    L: int
    W: int
    p: np.ndarray
    bulk: np.ndarray       # (samples, n_p): density of wet sites in rows L//4 .. 3L//4 - 1
    rows: tuple[int, int]  # the bulk rows, [start, stop)
    rho: np.ndarray        # (L, n_p): mean density of row t


def _step(T: np.ndarray, i: int, p_max: float, rng: np.random.Generator) -> np.ndarray:
    """Thresholds of row i from those of row i-1 (T: (n, W) float32, inf where dry at p_max)."""
    if i % 2:          # odd row: (i-1, j), (i-1, j+1)
        up = np.minimum(T, np.roll(T, -1, axis=1))
    else:              # even row: (i-1, j-1), (i-1, j)
        up = np.minimum(np.roll(T, 1, axis=1), T)
    live = np.flatnonzero(up < p_max)              # only these can be wet at some p < p_max
    out = np.full(T.shape, np.inf, np.float32)
    if live.size:
        t = np.maximum(up.ravel()[live], rng.random(live.size, dtype=np.float32))
        out.ravel()[live] = np.where(t < p_max, t, np.inf)
    return out


def _wet_counts(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(n, n_p) number of sites per sample with T < p[k] (a histogram per sample, cumulated)."""
    n, W = T.shape
    k = np.searchsorted(p, T, side="right")        # wet at p[m] for m >= k
    h = np.bincount((np.arange(n)[:, None] * (p.size + 1) + k).ravel(), minlength=n * (p.size + 1))
    return np.cumsum(h.reshape(n, p.size + 1)[:, :p.size], axis=1)


def _grid(p) -> np.ndarray:
    p = np.asarray(p, np.float64)
    if p.ndim != 1 or p.size < 1 or np.any(np.diff(p) <= 0) or p[0] <= 0 or p[-1] >= 1:
        raise ValueError("p must be a strictly increasing grid inside (0, 1)")
    return p


def single_seed(L: int, p, samples: int, seed: int, W: int | None = None) -> SeedRun:
    """Clusters of one wet site (row 0, column 0) at every p of the grid; see the module."""
    p = _grid(p)
    W = L if W is None else int(W)
    p32 = p.astype(np.float32)
    p_max = float(p32[-1])                     # a site with T >= p[-1] is dry at every p of the grid
    rng = np.random.default_rng(seed)
    length = np.zeros((samples, p.size), np.int64)
    mass = np.zeros((samples, p.size), np.int64)
    surv = np.zeros((L, p.size))
    wet = np.zeros((L, p.size))
    for start in range(0, samples, BATCH):
        n = min(BATCH, samples - start)
        T = np.full((n, W), np.inf, np.float32)
        T[:, 0] = 0.0
        alive = np.arange(n)                       # samples with a site below p_max on the last row
        for i in range(L):
            if i:
                T = _step(T, i, p_max, rng)
            c = _wet_counts(T, p32)                # (n_alive, n_p)
            on = c > 0
            length[start + alive] += on
            mass[start + alive] += c
            surv[i] += on.sum(axis=0)
            wet[i] += c.sum(axis=0)
            keep = np.flatnonzero(np.isfinite(T).any(axis=1))
            if keep.size < alive.size:             # dead at every p: drop (the cost follows the clusters)
                T, alive = T[keep], alive[keep]
            if not alive.size:
                break
    return SeedRun(L, W, p, length, mass, surv / samples, wet / samples)


def wet_row(L: int, p, samples: int, seed: int, W: int | None = None) -> RowRun:
    """A fully wet row 0 at every p of the grid; see the module."""
    p = _grid(p)
    W = L if W is None else int(W)
    p32 = p.astype(np.float32)
    p_max = float(p32[-1])
    rows = (L // 4, max(L // 4 + 1, (3 * L) // 4))
    rng = np.random.default_rng(seed)
    bulk = np.zeros((samples, p.size))
    rho = np.zeros((L, p.size))
    for start in range(0, samples, BATCH):
        n = min(BATCH, samples - start)
        T = np.zeros((n, W), np.float32)
        for i in range(L):
            if i:
                T = _step(T, i, p_max, rng)
            c = _wet_counts(T, p32)
            rho[i] += c.sum(axis=0)
            if rows[0] <= i < rows[1]:
                bulk[start:start + n] += c
    return RowRun(L, W, p, bulk / (W * (rows[1] - rows[0])), rows, rho / (samples * W))


SEED_GRID = tuple(np.round(np.arange(0.690, 0.72001, 0.0025), 4))    # the ratio's grid around p_c
ROW_GRID = tuple(np.round(np.arange(0.60, 0.76001, 0.01), 3))         # the susceptibility's wider grid


def control_study(Ls, samples, row_samples, seed: int = 1, p_seed=SEED_GRID, p_row=ROW_GRID) -> dict:
    """The whole control: both starts at every L, then the estimators of `transition_scan`
    exactly as the sandpile will use them.  samples, row_samples: per L (a mapping) or one
    number.  Returns {"ratio": verdict of the survival ratio, "moment": verdict of the mass's
    moment ratio k = 2, "susceptibility": its peaks and drift, "nu_par": E, "seconds": {...}}."""
    import time
    n = samples if isinstance(samples, dict) else {L: samples for L in Ls}
    m = row_samples if isinstance(row_samples, dict) else {L: row_samples for L in Ls}
    t0 = time.perf_counter()
    runs = {L: single_seed(L, p_seed, n[L], seed=seed + L) for L in Ls}
    t1 = time.perf_counter()
    rows = {L: wet_row(L, p_row, m[L], seed=seed + 7919 + L) for L in Ls}
    t2 = time.perf_counter()
    ratio = survival_ratio({L: r.length for L, r in runs.items()}, p_seed)
    out = {"ratio": transition_verdict(ratio),
           "moment": transition_verdict(moment_ratio({L: r.mass for L, r in runs.items()}, p_seed)),
           "susceptibility": peak_drift(susceptibility(
               {L: r.bulk for L, r in rows.items()}, p_row, lambda L: rows[L].W * (rows[L].rows[1] - rows[L].rows[0])))}
    out["curves"] = ratio
    out["seconds"] = {"single_seed": t1 - t0, "wet_row": t2 - t1, "estimators": time.perf_counter() - t2}
    return out
