"""Pools of runs: the chains of every seed and replica of one model configuration
(`pool_runs`), or of each lattice size L (`group_runs`), kept apart for the bootstrap."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from .bootstrap import AnalysisError
from .outflow import outflow_current


def avalanches(records: Mapping[str, np.ndarray]) -> np.ndarray:
    """Mask of the records that are avalanches (size > 0; mass, duration or length where
    size was not recorded: each is > 0 exactly when something toppled)."""
    for name in ("size", "mass", "duration", "length"):
        if name in records:
            return np.asarray(records[name]) > 0
    raise AnalysisError("cannot tell avalanches apart: none of size, mass, duration, length was recorded")


@dataclass(frozen=True)
class Pool:
    """Runs of one model configuration (seeds, replicas) pooled for analysis.

    Each chain (one replica of one run) keeps its records in driving order, so
    the bootstrap cuts blocks inside chains and never joins two chains.
    `fields` are the observables every run recorded.
    """

    model: Any                               # the shared ModelConfig
    chains: tuple[Mapping[str, np.ndarray], ...]
    heights: np.ndarray                      # (chains, L, W) final states
    sources: tuple[str, ...]                 # the run (path) of each chain
    fields: tuple[str, ...]

    @property
    def L(self) -> int:
        return int(self.model.L)

    @property
    def grains(self) -> int:
        return int(sum(next(iter(c.values())).size for c in self.chains)) if self.fields else 0

    def has(self, name: str) -> bool:
        if name == "outflow":
            return {"outflow_bottom", "outflow_side"} <= set(self.fields)
        return name in self.fields

    def values(self, name: str, avalanches_only: bool = True) -> list[np.ndarray]:
        """Per chain: one observable of every avalanche ("outflow": J of every outflow event)."""
        if not self.has(name):
            raise AnalysisError(f"{name} was not recorded in {', '.join(sorted(set(self.sources)))}")
        if name == "outflow":
            return [j[j > 0] for j in self.current()]
        return [np.asarray(c[name])[avalanches(c)] if avalanches_only else np.asarray(c[name])
                for c in self.chains]

    def current(self) -> list[np.ndarray]:
        """Per chain: J of every record (time series)."""
        return [outflow_current(c) for c in self.chains]


def _model_dict(model: Any) -> dict[str, Any]:
    return model.to_dict() if hasattr(model, "to_dict") else dict(model)


def pool_runs(runs: Sequence[Any]) -> Pool:
    """Pool runs (objects with .model, .records, .state["heights"], .run["seed"], .path, as
    `recorder.read_run` returns them) of the same model configuration.

    Refuses runs with different model parameters, and two runs with the same seed
    (their random numbers are the same, so they are not independent).
    """
    runs = list(runs)
    if not runs:
        raise AnalysisError("no runs to pool")
    ref = _model_dict(runs[0].model)
    seeds: dict[Any, str] = {}
    for r in runs:
        m = _model_dict(r.model)
        diff = [k for k in sorted(set(ref) | set(m)) if ref.get(k) != m.get(k)]
        if diff:
            k = diff[0]
            raise AnalysisError(f"{r.path} and {runs[0].path} have different model parameters "
                                f"({k} = {m.get(k)!r} and {ref.get(k)!r}); a pool needs one configuration")
        seed = r.run.get("seed") if isinstance(getattr(r, "run", None), Mapping) else None
        if seed is not None and seed in seeds:
            raise AnalysisError(f"{r.path} and {seeds[seed]} have the same seed {seed}: "
                                f"they are not independent runs")
        seeds[seed] = r.path
    fields = tuple(n for n in runs[0].records if all(n in r.records for r in runs))
    chains, sources, heights = [], [], []
    for r in runs:
        R = int(np.asarray(r.state["heights"]).shape[0])
        for k in range(R):
            chains.append({n: np.asarray(r.records[n])[k] for n in fields})
            sources.append(r.path)
        heights.append(np.asarray(r.state["heights"]))
    return Pool(runs[0].model, tuple(chains), np.concatenate(heights), tuple(sources), fields)


def group_runs(runs: Sequence[Any]) -> dict[int, Pool]:
    """Pools by lattice size L: runs may differ in L (and W with W/L fixed), nothing else."""
    runs = list(runs)
    if not runs:
        raise AnalysisError("no runs given")
    ref = _model_dict(runs[0].model)
    aspect = ref["W"] / ref["L"]
    by_L: dict[int, list] = {}
    for r in runs:
        m = _model_dict(r.model)
        diff = [k for k in sorted(set(ref) | set(m)) if k not in ("L", "W") and ref.get(k) != m.get(k)]
        if not diff and m["W"] / m["L"] != aspect:
            diff = ["W"]
        if diff:
            k = diff[0]
            raise AnalysisError(f"{r.path} and {runs[0].path} have different model parameters "
                                f"({k} = {m.get(k)!r} and {ref.get(k)!r}); only L may differ between runs "
                                f"given together")
        by_L.setdefault(int(m["L"]), []).append(r)
    return {L: pool_runs(rs) for L, rs in sorted(by_L.items())}
