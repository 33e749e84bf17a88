"""Pools of runs: the chains of every seed and replica of one model configuration
(`pool_runs`), or of each lattice size L (`group_runs`), kept apart for the bootstrap;
and the same pool as tallies (`PoolTallies`), built from records that stream chunk by
chunk (`TallyBuilder`), which is what `analyze` does on files of any length."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from .bootstrap import BLOCKS, AnalysisError, block_layout
from .outflow import CURRENT_WINDOW, WindowSums, interval_tally, outflow_current, window_sums
from .tally import Counter, JointTally, Tally, joint_of, joint_tally, key_space, tally, tally_of  # noqa: F401

# the records the pipeline reads (grains_moved is not among them)
ANALYSED_FIELDS = ("duration", "size", "mass", "length", "width", "outflow_bottom", "outflow_side")
EVENT_FIELDS = ("duration", "size", "mass", "length", "width")   # observables of avalanches
JOINT_Y = ("size", "width")                                     # <y | length>: D_par, zeta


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
    _tallies: dict = field(default_factory=dict, compare=False, repr=False)   # computed once each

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

    # the tally interface (shared with PoolTallies): what `analyze_pool` reads
    def _once(self, key, make):
        if key not in self._tallies:
            self._tallies[key] = make()
        return self._tallies[key]

    def tally(self, name: str) -> Tally:
        """The `Tally` of `values(name)` (avalanches; outflow: J > 0 events)."""
        self.values(name)[:0]  # refuses an observable that was not recorded
        return self._once(("tally", name), lambda: tally(self.values(name)))

    def joint(self, y: str) -> JointTally:
        """(length, y) of the avalanches with length <= L - 1 (those cut by the bottom are left out)."""
        return self._once(("joint", y), lambda: joint_tally(self.values("length"), self.values(y), self.L - 1))

    def intervals(self) -> Tally:
        """Grains between successive outflow events (`outflow.interval_tally`)."""
        return self._once(("intervals",), lambda: interval_tally(self.current()))

    def windows(self, window: int = CURRENT_WINDOW) -> WindowSums:
        return self._once(("windows", window), lambda: WindowSums(tuple(window_sums(c, window)
                                                                          for c in self.current()), window))

    @property
    def n_avalanches(self) -> int:
        return sum(int(avalanches(c).sum()) for c in self.chains)


@dataclass(frozen=True)
class PoolTallies:
    """A pool as tallies (`TallyBuilder`): the interface of `Pool` that `analyze_pool`,
    `analyze_sizes` and `fss_pools` read, without the records themselves."""

    model: Any
    heights: np.ndarray
    sources: tuple[str, ...]
    fields: tuple[str, ...]
    grains: int
    n_avalanches: int
    tallies: Mapping[str, Tally]
    joints: Mapping[str, JointTally]
    gaps: Tally | None
    sums: WindowSums | None

    @property
    def L(self) -> int:
        return int(self.model.L)

    def has(self, name: str) -> bool:
        if name == "outflow":
            return {"outflow_bottom", "outflow_side"} <= set(self.fields)
        return name in self.fields

    def _refuse(self, name: str):
        raise AnalysisError(f"{name} was not recorded in {', '.join(sorted(set(self.sources)))}")

    def tally(self, name: str) -> Tally:
        return self.tallies[name] if name in self.tallies else self._refuse(name)

    def joint(self, y: str) -> JointTally:
        return self.joints[y] if y in self.joints else self._refuse(f"length or {y}")

    def intervals(self) -> Tally:
        return self.gaps if self.gaps is not None else self._refuse("outflow")

    def windows(self, window: int = CURRENT_WINDOW) -> WindowSums:
        if self.sums is None:
            self._refuse("outflow")
        if window != self.sums.window:
            raise AnalysisError(f"the pool holds J over windows of {self.sums.window} grains, not {window}")
        return self.sums


class _Events:
    """One kind of event of every chain: its block layout and where each chain has got to."""

    def __init__(self, counts: Sequence[int], blocks: int):
        self.n = np.asarray(counts, np.int64)
        first, ks, self.B = block_layout(list(self.n), blocks)
        self.first, self.k = np.asarray(first, np.int64), np.asarray(ks, np.int64)
        self.seen = np.zeros(self.n.size, np.int64)

    def labels(self, chain: int, m: int) -> np.ndarray:
        """Blocks of the next m events of `chain` (the labels of `bootstrap.block_index`)."""
        i = self.seen[chain] + np.arange(m, dtype=np.int64)
        self.seen[chain] += m
        if self.seen[chain] > self.n[chain]:   # the second pass must see what the first saw
            raise AnalysisError(f"chain {chain} streamed {self.seen[chain]} events, its scan counted {self.n[chain]}")
        return self.first[chain] + (i * self.k[chain]) // max(int(self.n[chain]), 1)


class TallyBuilder:
    """A pool's tallies from its records, fed chain by chain and chunk by chunk in driving
    order, twice: `scan` every chunk (counts and largest values, which fix the blocks and
    the key spaces), then `start`, then `add` every chunk again, then `result`.

    `records`: the grains of each chain, in the pool's chain order (run by run, replica
    by replica).  Everything is an integer count, so the result does not depend on how
    the records were cut into chunks: `Pool.tally` and the rest give the same entries.
    """

    def __init__(self, model: Any, fields: Sequence[str], records: Sequence[int], heights: np.ndarray,
                 sources: Sequence[str], blocks: int = BLOCKS, window: int = CURRENT_WINDOW):
        self.model, self.L = model, int(model.L)
        self.fields = tuple(fields)
        self.records = [int(n) for n in records]
        self.heights, self.sources, self.blocks, self.window = heights, tuple(sources), blocks, window
        self.outflow = {"outflow_bottom", "outflow_side"} <= set(self.fields)
        self.events = tuple(f for f in EVENT_FIELDS if f in self.fields)
        self.joint_y = tuple(y for y in JOINT_Y if "length" in self.fields and y in self.fields)
        R = len(self.records)
        self.n_aval, self.n_cut, self.n_out = (np.zeros(R, np.int64) for _ in range(3))
        self.vmax = {f: 0 for f in self.events + (("outflow",) if self.outflow else ())}
        self.started = False

    def _mask(self, chunk: Mapping[str, np.ndarray]) -> np.ndarray | None:
        return avalanches(chunk) if self.events else None

    def scan(self, chain: int, chunk: Mapping[str, np.ndarray]) -> None:
        mask = self._mask(chunk)
        if mask is not None:
            self.n_aval[chain] += int(mask.sum())
            for f in self.events:
                v = np.asarray(chunk[f])[mask]
                if v.size:
                    if v.min() < 0:
                        raise AnalysisError(f"{f} holds negative values: not a run's records")
                    self.vmax[f] = max(self.vmax[f], int(v.max()))
            if "length" in self.fields:
                self.n_cut[chain] += int((np.asarray(chunk["length"])[mask] <= self.L - 1).sum())
        if self.outflow:
            J = outflow_current(chunk)
            self.n_out[chain] += int((J > 0).sum())
            if J.size:
                self.vmax["outflow"] = max(self.vmax["outflow"], int(J.max()))

    def start(self) -> None:
        b = self.blocks
        self.aval, self.cut = _Events(self.n_aval, b), _Events(self.n_cut, b)
        self.out, self.grain = _Events(self.n_out, b), _Events(self.records, b)
        self.counters = {f: Counter(key_space(self.aval.B, self.vmax[f] + 1)) for f in self.events}
        if self.outflow:
            self.counters["outflow"] = Counter(key_space(self.out.B, self.vmax["outflow"] + 1))
            self.counters["gaps"] = Counter(key_space(self.grain.B, max(self.records, default=0) + 1))
        xmax = min(self.vmax.get("length", 0), self.L - 1)
        self.jspace = {y: (xmax + 1, self.vmax[y] + 1) for y in self.joint_y}
        self.jcounters = {y: Counter(key_space(self.cut.B, *self.jspace[y])) for y in self.joint_y}
        R = len(self.records)
        self.last = np.full(R, -1, np.int64)        # the grain of each chain's last outflow event so far
        self.partial = [np.zeros(0, np.int64) for _ in range(R)]   # J of a window not yet whole
        self.sums: list[list[np.ndarray]] = [[] for _ in range(R)]
        self.started = True

    def add(self, chain: int, chunk: Mapping[str, np.ndarray]) -> None:
        if not self.started:
            raise RuntimeError("TallyBuilder.add before start")
        mask = self._mask(chunk)
        if mask is not None:
            lab = self.aval.labels(chain, int(mask.sum()))
            for f in self.events:
                self.counters[f].add(lab * (self.vmax[f] + 1) + np.asarray(chunk[f])[mask].astype(np.int64))
            if self.joint_y:
                x = np.asarray(chunk["length"])[mask].astype(np.int64)
                keep = x <= self.L - 1
                jl = self.cut.labels(chain, int(keep.sum()))
                for y in self.joint_y:
                    nx, ny = self.jspace[y]
                    yv = np.asarray(chunk[y])[mask][keep].astype(np.int64)
                    self.jcounters[y].add((jl * nx + x[keep]) * ny + yv)
        if self.outflow:
            J = outflow_current(chunk)
            start = int(self.grain.seen[chain])
            glab = self.grain.labels(chain, J.size)
            t = np.flatnonzero(J > 0)
            self.counters["outflow"].add(self.out.labels(chain, t.size) * (self.vmax["outflow"] + 1) + J[t])
            if t.size:
                pos = np.concatenate([[self.last[chain]], start + t]) if self.last[chain] >= 0 else start + t
                gaps, ends = np.diff(pos), t[-(pos.size - 1):] if pos.size > 1 else t[:0]
                self.counters["gaps"].add(glab[ends] * (max(self.records) + 1) + gaps)
                self.last[chain] = start + t[-1]
            c = np.concatenate([self.partial[chain], J.astype(np.int64)])
            whole = c.size // self.window * self.window
            if whole:
                self.sums[chain].append(window_sums(c[:whole], self.window))
            self.partial[chain] = c[whole:]

    def result(self) -> PoolTallies:
        tallies = {f: tally_of(self.counters[f], self.aval.B, self.vmax[f]) for f in self.events}
        gaps = sums = None
        if self.outflow:
            tallies["outflow"] = tally_of(self.counters["outflow"], self.out.B, self.vmax["outflow"])
            gaps = tally_of(self.counters["gaps"], self.grain.B, max(self.records))
            sums = WindowSums(tuple(np.concatenate(s) if s else np.zeros(0, np.int64) for s in self.sums),
                              self.window)
        joints = {y: joint_of(self.jcounters[y], self.cut.B, self.jspace[y][0] - 1, self.jspace[y][1] - 1,
                              self.L - 1) for y in self.joint_y}
        return PoolTallies(self.model, self.heights, self.sources, self.fields, sum(self.records),
                           int(self.n_aval.sum()), tallies, joints, gaps, sums)


def tally_pool(model: Any, fields: Sequence[str], records: Sequence[int], heights: np.ndarray,
               sources: Sequence[str], chunks: Callable[[], Iterable[tuple[int, Mapping[str, np.ndarray]]]],
               blocks: int = BLOCKS) -> PoolTallies:
    """A pool's tallies from `chunks()`, an iterable of (chain, records of a stretch of that
    chain) in driving order within each chain, called twice (the two passes of `TallyBuilder`)."""
    b = TallyBuilder(model, fields, records, heights, sources, blocks)
    for chain, chunk in chunks():
        b.scan(chain, chunk)
    b.start()
    for chain, chunk in chunks():
        b.add(chain, chunk)
    return b.result()


def _model_dict(model: Any) -> dict[str, Any]:
    return model.to_dict() if hasattr(model, "to_dict") else dict(model)


def pool_fields(runs: Sequence[Any]) -> tuple[str, ...]:
    """The observables every run recorded, once the runs are checked to pool: the same
    model configuration, no seed twice (`pool_runs`)."""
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
    return tuple(n for n in _fields(runs[0]) if all(n in _fields(r) for r in runs))


def _fields(run: Any) -> tuple[str, ...]:
    return tuple(getattr(run, "fields", ()) or run.records)


def pool_runs(runs: Sequence[Any]) -> Pool:
    """Pool runs (objects with .model, .records, .state["heights"], .run["seed"], .path, as
    `recorder.read_run` returns them) of the same model configuration.

    Refuses runs with different model parameters, and two runs with the same seed
    (their random numbers are the same, so they are not independent).
    """
    runs = list(runs)
    fields = pool_fields(runs)
    chains, sources, heights = [], [], []
    for r in runs:
        R = int(np.asarray(r.state["heights"]).shape[0])
        for k in range(R):
            chains.append({n: np.asarray(r.records[n])[k] for n in fields})
            sources.append(r.path)
        heights.append(np.asarray(r.state["heights"]))
    return Pool(runs[0].model, tuple(chains), np.concatenate(heights), tuple(sources), fields)


def group_runs(runs: Sequence[Any], pool: Callable[[Sequence[Any]], Any] | None = None) -> dict[int, Any]:
    """Pools by lattice size L: runs may differ in L (and W with W/L fixed, or W = 1 for all:
    the one-dimensional chains), nothing else.
    `pool` makes a pool of runs (default `pool_runs`; `analyze` streams them into `PoolTallies`)."""
    runs = list(runs)
    if not runs:
        raise AnalysisError("no runs given")
    ref = _model_dict(runs[0].model)
    models = [_model_dict(r.model) for r in runs]
    fixed_width = all(m["W"] == 1 for m in models)  # chains; a strip of fixed W > 1 is no FSS family
    aspect = ref["W"] / ref["L"]
    by_L: dict[int, list] = {}
    for r, m in zip(runs, models):
        diff = [k for k in sorted(set(ref) | set(m)) if k not in ("L", "W") and ref.get(k) != m.get(k)]
        if not diff and not fixed_width and m["W"] / m["L"] != aspect:
            diff = ["W"]
        if diff:
            k = diff[0]
            raise AnalysisError(f"{r.path} and {runs[0].path} have different model parameters "
                                f"({k} = {m.get(k)!r} and {ref.get(k)!r}); only L may differ between runs "
                                f"given together (W with it, at a fixed W/L, or W = 1 for all)")
        by_L.setdefault(int(m["L"]), []).append(r)
    return {L: (pool or pool_runs)(rs) for L, rs in sorted(by_L.items())}
