"""The whole analysis of one pool (`analyze_pool`: exponents, geometry, outflow, state),
and of pools across L (`analyze_sizes`: moments and collapses); what
`taichi_slides.analyze` prints."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from .bootstrap import AnalysisError, Estimate, _num
from .distributions import ExponentFit, fit_exponent
from .geometry import ScalingFit, fit_conditional
from .histograms import log_binned_density
from .outflow import CurrentSeries, current_series, mean_interval
from .pooling import Pool, PoolTallies
from .tally import Tally
from .scaling import collapse, moment_analysis
from .state import state_means


OBSERVABLES = ("duration", "size", "mass", "length", "outflow")   # the exponents the analysis quotes


GEOMETRY = {"D_par": "size", "zeta": "width"}   # <y | length> ~ length^exponent


@dataclass
class PoolAnalysis:
    """Everything `analyze_pool` measured; `to_dict` gives the JSON shape of the command."""

    L: int
    exponents: dict[str, ExponentFit | None]
    geometry: dict[str, ScalingFit | None]
    mean_interval: Estimate | None
    current: CurrentSeries | None
    height: Estimate
    slope: Estimate
    spanning: float | None
    notes: list[str]
    outflow_density: tuple[np.ndarray, np.ndarray] | None = None   # P(J) over outflow events (log bins)

    def to_dict(self) -> dict[str, Any]:
        null = Estimate(np.nan, np.nan, np.nan).to_dict()
        return {"L": self.L,
                "exponents": {k: (f.to_dict() if f is not None else None) for k, f in self.exponents.items()},
                **{k: (g.to_dict() if g is not None else None) for k, g in self.geometry.items()},
                "outflow": {"mean_interval": self.mean_interval.to_dict() if self.mean_interval else null,
                            "mean_current": self.current.mean.to_dict() if self.current else null,
                            "current_slope": self.current.slope.to_dict() if self.current else null,
                            "distribution": None if self.outflow_density is None else
                            {"J": [float(v) for v in self.outflow_density[0]],
                             "P": [float(v) for v in self.outflow_density[1]]}},
                "state": {"mean_height": self.height.to_dict(), "mean_slope": self.slope.to_dict()},
                "spanning_fraction": _num(self.spanning) if self.spanning is not None else None,
                "notes": list(self.notes)}


def spanning_fraction(lengths: Tally, L: int) -> float | None:
    """The fraction of avalanches whose length reaches L (the bottom row)."""
    n = lengths.n
    return float(int(lengths.count[lengths.value >= L].sum()) / n) if n else None


def analyze_pool(pool: Pool | PoolTallies, windows: Mapping[str, tuple[int, int]] | None = None,
                 small_windows: Mapping[str, tuple[int, int]] | None = None,
                 observables: Sequence[str] | None = None) -> PoolAnalysis:
    """Exponents (OBSERVABLES), D_par, zeta, outflow and state of one pool (of records, or
    of their tallies: the same numbers to the last bit).

    `windows` / `small_windows` override the rule per observable (D_par and zeta
    take windows of length).  Observables that were not recorded are skipped
    with a note, unless named in `observables` or in a window, which is an error.
    """
    windows, small_windows = dict(windows or {}), dict(small_windows or {})
    asked = set(observables or ()) | set(windows) | set(small_windows)
    known = set(OBSERVABLES) | set(GEOMETRY)
    unknown = sorted(asked - known)
    if unknown:
        raise AnalysisError(f"unknown observable {unknown[0]!r}; known: {', '.join(OBSERVABLES + tuple(GEOMETRY))}")
    for k in small_windows:
        if k in GEOMETRY:
            raise AnalysisError(f"--small-window {k}: only distributions have a small-avalanche window")
    needs = {k: ([k] if k in OBSERVABLES else ["length", GEOMETRY[k]]) for k in known}
    for k in sorted(asked):
        missing = [n for n in needs[k] if not pool.has(n)]
        if missing:
            files = ", ".join(sorted(set(pool.sources)))
            raise AnalysisError(f"{k} was not recorded in {files}" if missing == [k] else
                                f"{k} needs {' and '.join(missing)}, not recorded in {files}")
    todo = list(observables) if observables else list(known)
    if pool.grains == 0 and any(pool.has(n) for n in needs["size"] + ["outflow"]):
        raise AnalysisError(f"{', '.join(sorted(set(pool.sources)))}: no recorded grains")
    if any(pool.has(n) for n in needs["size"] + ["mass", "duration", "length"]):
        if pool.n_avalanches == 0:  # every table entry would be empty: say so instead
            raise AnalysisError(f"{', '.join(sorted(set(pool.sources)))}: no avalanches in {pool.grains} "
                                f"recorded grains (nothing toppled); nothing to analyse")
    notes: list[str] = []
    L = pool.L
    exps: dict[str, ExponentFit | None] = {}
    for k in OBSERVABLES:
        if k not in todo:
            continue
        if not pool.has(needs[k][0]):
            exps[k] = None
            notes.append(f"{k}: not recorded")
            continue
        try:
            exps[k] = fit_exponent(pool.tally(k), windows.get(k), small_windows.get(k),
                                   x_limit=L if k == "length" else None, name=k)
        except AnalysisError as exc:
            if k in windows or k in small_windows:
                raise
            exps[k] = None
            notes.append(f"{k}: {exc}")
    geo: dict[str, ScalingFit | None] = {}
    # scaling relations: P(l >= x) = P(s >= x^D) gives tau_l - 1 = D_par (tau_s - 1); compact
    # avalanches (size ~ length x width, as the paper's D_par = 1 + zeta) give zeta = D_par - 1
    relation: dict[str, tuple | None] = {"D_par": None, "zeta": None}
    tl, ts = exps.get("length"), exps.get("size")
    if tl is not None and ts is not None and ts.tau > 1 and tl.boot is not None and ts.boot is not None:
        # the same avalanches, hence the same blocks and bootstrap replicates
        relation["D_par"] = ((tl.tau - 1) / (ts.tau - 1), (tl.boot - 1) / (ts.boot - 1))
    for k, y in GEOMETRY.items():
        if k not in todo:
            continue
        if not (pool.has("length") and pool.has(y)):
            geo[k] = None
            notes.append(f"{k}: length or {y} not recorded")
            continue
        try:
            if k == "zeta" and geo.get("D_par") is not None and geo["D_par"].boot is not None:
                relation["zeta"] = (geo["D_par"].estimate.value - 1, geo["D_par"].boot - 1)
            geo[k] = fit_conditional(pool.joint(y), None, windows.get(k), x_limit=L - 1,
                                     name="length", relation=relation[k], window_name=k)
        except AnalysisError as exc:
            if k in windows:
                raise
            geo[k] = None
            notes.append(f"{k}: {exc}")
    interval = current = density = None
    if pool.has("outflow"):
        interval = mean_interval(pool.intervals())
        events = pool.tally("outflow")
        density = log_binned_density(events) if events.n else None
        try:
            current = current_series(pool.windows())
        except AnalysisError as exc:
            notes.append(f"J(t): {exc}")
    height, slope = state_means(pool.heights, pool.model.boundary == "periodic")
    spanning = None
    if pool.has("length"):
        spanning = spanning_fraction(pool.tally("length"), L)
    return PoolAnalysis(L, exps, geo, interval, current, height, slope, spanning, notes, density)


def analyze_sizes(pools: Mapping[int, Pool], observables: Sequence[str] = ("duration", "size", "mass",
                                                                            "outflow")) -> dict[str, Any]:
    """Moment analysis and both collapses, per observable, across the pools' L."""
    moments, collapses = {}, {}
    for k in observables:
        if not all(p.has(k) for p in pools.values()):
            continue
        per_L = {L: p.tally(k) for L, p in pools.items()}
        m = moment_analysis(per_L)
        moments[k] = m
        if k in ("duration", "size", "outflow"):
            collapses[k] = collapse(per_L,
                                    beta0=m.tau.value * m.D.value, D0=m.D.value)
    return {"moments": moments, "collapse": collapses}
