"""What every engine does the same way: validation, lifetime, state in and out, batches.

An engine owns one workspace (its Taichi fields and kernels, from the pool)
for one ModelConfig.  Subclasses (`engine.FastEngine`, `dense.DenseEngine`)
say how a batch of grains is relaxed (`_run_batch`) and how their kernels are
compiled (`_compile`); everything else is here, so both engines take and give
the same arrays.

Shapes: heights (replicas, L, W) int32; grains (replicas,) int64; records and
totals as in `schema`.
"""
from __future__ import annotations

import time

import numpy as np
from taichi._kernels import tensor_to_ext_arr  # Field.to_numpy's copy, into an array given

from . import hugepages, runtime
from .config import DEFAULT_BATCH, INIT_CHOICES, MAX_BATCH, MAX_REPLICAS, ConfigError, ModelConfig, ramp_slope
from .schema import record_buffers, records_from_buffers, totals_from_rows, totals_to_rows
from .state import (check_grains, check_heights, check_thresholds, ramp_heights, random_heights, relax_start,
                    start_thresholds)
from .workspace import POOL, TOTALS_STRIDE, run_params


# Running ahead, a replica may drive up to this many batches in one kernel call (its
# share and its lead): the record buffers hold that much.
AHEAD_BATCHES = 2
# The kernels index record columns with 32-bit integers.
MAX_RECORD_COLUMNS = 2**31 - 1
# A memory of at least this many steps is the infinite memory for every avalanche: a
# record's duration is an int32, so no window T1 - a reaches it.
MEMORY_INF_STEPS = 2**31


class EngineBase:
    """Drive and relax grains on `replicas` independent lattices of one ModelConfig."""

    name: str                 # "fast" | "dense" (config.ENGINE_CHOICES)
    workspace_class: type     # a workspace.Workspace subclass
    can_run_ahead = False     # does `_run_ahead_batch` exist (see `run_ahead`)
    compile_keeps_state = False  # does `_compile` leave any state as it found it (no grain driven)

    def __init__(self, config: ModelConfig, replicas: int = 1, seed: int = 0, batch: int = DEFAULT_BATCH,
                 capture_largest: bool = False, check_conservation: bool = False, ahead: bool = False):
        runtime.ensure_initialized()
        if not isinstance(config, ModelConfig):
            raise TypeError("config must be a ModelConfig")
        if not (isinstance(replicas, int) and 1 <= replicas <= MAX_REPLICAS):
            raise ConfigError(f"replicas must be in 1 .. {MAX_REPLICAS}, got {replicas!r}")
        if not (isinstance(seed, (int, np.integer)) and 0 <= seed < 2**64):
            raise ConfigError(f"seed must be an integer in 0 .. 2**64-1, got {seed!r}")
        if not (isinstance(batch, int) and 1 <= batch <= MAX_BATCH):
            raise ConfigError(f"batch must be in 1 .. {MAX_BATCH}, got {batch!r}")
        if ahead and not self.can_run_ahead:
            raise ConfigError(f"ahead: the {self.name} engine cannot run ahead; use the fast engine")
        if ahead and (capture_largest or check_conservation):
            raise ConfigError("ahead: not with capture_largest or check_conservation (their per-grain "
                              "results would need to be held back too)")
        self.config, self.replicas, self.seed, self.batch = config, replicas, int(seed), batch
        self.ahead = bool(ahead)
        self.relax_steps = 0  # steps the last state set took to relax (held thresholds)
        # the sides and whether memory is finite are compiled in (neighbours by arithmetic;
        # the fast engine's stamps exist only for a finite memory)
        periodic, timed = config.boundary == "periodic", config.memory_steps < MEMORY_INF_STEPS
        held = config.held_thresholds  # scsm, redraw = toppling: a threshold per site (1 byte)
        # The batch sizes one field only, the grains on the lattice after each record (kept with
        # check_conservation): without it a workspace serves every batch, with it every batch up to
        # its power of two, so that engines of other batches reuse it (and its compiled kernels)
        content = 1 << max(0, batch - 1).bit_length() if check_conservation else 1
        self._key = (self.workspace_class.__name__, replicas, config.L, config.W, content,
                     bool(capture_largest), bool(check_conservation), self.ahead, periodic, timed, held)
        start = time.perf_counter()
        before = hugepages.mappings() if self._wants_huge_pages() else None
        self._ws = POOL.acquire(self._key, lambda: self.workspace_class(
            replicas, config.L, config.W, content, bool(capture_largest), bool(check_conservation), self.ahead,
            periodic, timed, held))
        self.setup_seconds = time.perf_counter() - start
        self._content_parts: list[np.ndarray] = []
        # Running ahead, a replica may drive up to AHEAD_BATCHES batches in one call.
        self._capacity = batch * (AHEAD_BATCHES if self.ahead else 1)
        # Running ahead: grains each replica has driven beyond the records returned, and
        # their records, held for the next call (record_buffers' layout).
        self._lead = np.zeros(replicas, np.int64)
        self._held = record_buffers(replicas, self._capacity) if self.ahead else None
        # ... and the state at the records returned, saved there by the kernel (a stub of
        # one column without running ahead): heights, totals and grains, held thresholds
        self._saved = (np.zeros((replicas, config.sites if self.ahead else 1), np.int32),
                       np.zeros((replicas, TOTALS_STRIDE + 1), np.int64),
                       np.zeros((replicas, config.sites if self.ahead and held else 1), np.uint8))
        self.compile_seconds = self.compile()
        # the fields exist and are written (compile loads a state): back them with huge pages
        self._huge_pages = hugepages.collapse_new_in_background(before) if before is not None else None

    def compile(self) -> float:
        """Compile every kernel for this config now; returns the seconds it took.

        A warm-up on an empty lattice (`_compile`), after which the lattice is
        empty again: __init__ calls it, before any state is loaded.  The kernels
        of a pooled workspace are compiled already; then it costs next to nothing.
        """
        if not self.compile_keeps_state:
            self.set_state()
        start = time.perf_counter()
        self._compile()
        seconds = time.perf_counter() - start
        self.set_state()
        return seconds

    # --- what a subclass provides --------------------------------------------------
    def _compile(self) -> None:
        """Call every kernel once (it may change the state; `compile` resets it)."""
        raise NotImplementedError

    def _run_batch(self, n: int, column: int, out: tuple[np.ndarray, np.ndarray], at: int) -> None:
        """Drive n <= batch grains per replica; their records go to columns at .. at + n - 1
        of the buffers `out` (`schema.record_buffers`)."""
        raise NotImplementedError

    def _run_ahead_batch(self, need: np.ndarray, cap: np.ndarray, out: tuple[np.ndarray, np.ndarray],
                         first: np.ndarray) -> np.ndarray:
        """Drive need[r] grains of replica r, and up to cap[r] while another is short of its
        need; save each state after its need (for `state`).  Replica r's records go to
        columns first[r], first[r] + 1, ... of `out`.  Returns the grains driven."""
        raise NotImplementedError

    @property
    def huge_page_bytes(self) -> int:
        """Bytes of this engine's fields in 2 MiB pages (`hugepages`; waits for the collapse)."""
        return self._huge_pages.bytes() if self._huge_pages is not None else 0

    def _wants_huge_pages(self) -> bool:
        """Should the fields get 2 MiB pages (`hugepages`)?  The fast engine's, on the CPU,
        for lattices that outgrow the caches."""
        return False

    def _params(self, column: int) -> tuple:
        """The kernels' run parameters, `workspace.RunParams` in order (column -1: random)."""
        return run_params(self.config, self.seed, column)

    # --- lifetime -----------------------------------------------------------
    def close(self) -> None:
        if self._ws is not None:
            POOL.release(self._key, self._ws)
            self._ws = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- state --------------------------------------------------------------
    def set_state(self, heights=None, grains=None, totals=None, thresholds=None) -> None:
        """Load heights (replicas, L, W) or (L, W); None means an empty lattice.

        thresholds: held thresholds (scsm, redraw = toppling; `state.check_thresholds`); None
        draws each site's first one (`state.start_thresholds`).  A start unstable under its
        thresholds is relaxed by the rule first, unrecorded (`state.relax_start`)."""
        self._lead[:] = 0  # grains driven ahead are forgotten with the state they led to
        cfg = self.config
        h = np.zeros((self.replicas, cfg.L, cfg.W), np.int32) if heights is None \
            else check_heights(heights, cfg, self.replicas)
        if cfg.held_thresholds:
            theta = start_thresholds(cfg, self.replicas, self.seed) if thresholds is None \
                else check_thresholds(thresholds, cfg, self.replicas)
            h, theta, self.relax_steps = relax_start(h, theta, cfg, self.seed)
            self._ws.loose.from_numpy((theta == cfg.sigma_1).astype(np.uint8).reshape(self.replicas, cfg.sites))
        elif thresholds is not None:
            raise ConfigError(f"thresholds apply only to scsm with redraw = toppling, not to {cfg.label}")
        self._ws.h.from_numpy(h.reshape(self.replicas, cfg.sites))
        self._ws.grain_index.from_numpy(check_grains(grains, self.replicas))
        self._ws.totals.from_numpy(totals_to_rows(totals, self.replicas, TOTALS_STRIDE))
        self._ws.reset()

    def initialize(self, kind: str = "empty") -> None:
        slope = ramp_slope(kind)
        if kind not in INIT_CHOICES and slope is None:
            raise ConfigError(f"init must be one of {', '.join(INIT_CHOICES)} or ramp:S, got {kind!r}")
        if kind == "ramp" or slope is not None:
            self.set_state(ramp_heights(self.config, self.replicas, slope))
        else:
            self.set_state(None if kind == "empty" else random_heights(self.config, self.replicas, self.seed))

    def heights(self, out: np.ndarray | None = None) -> np.ndarray:
        """The heights, (replicas, L, W): a new array, or written into `out` (int32, that shape,
        C-contiguous) and returned.  A checkpoint reuses one `out`: a fresh array of 64 MB
        (L = 4096) costs 0.12 s of first-touch page faults, the copy into a touched one 0.01 s."""
        shape = (self.replicas, self.config.L, self.config.W)
        if out is None:
            h = self._saved[0].copy() if self._lead.any() else self._ws.h.to_numpy()  # see run_ahead
            return h.reshape(shape)
        if out.shape != shape or out.dtype != np.int32 or not out.flags.c_contiguous:
            raise ValueError(f"heights: out must be a C-contiguous int32 array of shape {shape}")
        flat = out.reshape(self.replicas, self.config.sites)
        if self._lead.any():
            np.copyto(flat, self._saved[0])
        else:
            tensor_to_ext_arr(self._ws.h, flat)  # to_numpy's own kernel: no compile of its own
        return out

    def thresholds(self) -> np.ndarray | None:
        """Held thresholds (replicas, L, W) int32, sigma_1 or sigma_2 (None for the other rules)."""
        cfg = self.config
        if not cfg.held_thresholds:
            return None
        loose = self._saved[2] if self._lead.any() else self._ws.loose.to_numpy()
        theta = np.where(loose != 0, np.int32(cfg.sigma_1), np.int32(cfg.sigma_2))
        return theta.reshape(self.replicas, cfg.L, cfg.W)

    def grains(self) -> np.ndarray:
        if self._lead.any():
            return self._saved[1][:, TOTALS_STRIDE].copy()
        return self._ws.grain_index.to_numpy()

    def totals(self) -> dict[str, np.ndarray]:
        rows = self._saved[1][:, :TOTALS_STRIDE] if self._lead.any() else self._ws.totals.to_numpy()
        return totals_from_rows(rows)

    def leads(self) -> np.ndarray:
        """Grains each replica has driven beyond the records returned (see `run_ahead`)."""
        return self._lead.copy()

    def state(self, heights_out: np.ndarray | None = None) -> dict:
        """Heights (see `heights`: into `heights_out` when given), grains and totals; with held
        thresholds also `thresholds`."""
        out = {"heights": self.heights(heights_out), "grains": self.grains(), "totals": self.totals()}
        if self.config.held_thresholds:
            out["thresholds"] = self.thresholds()
        return out

    def toppling_map(self) -> np.ndarray:
        """Per-site topplings of each replica's most recent grain, (replicas, L, W)."""
        self._refuse_lead("toppling_map")
        return self._ws.count.to_numpy().reshape(self.replicas, self.config.L, self.config.W)

    def largest_map(self):
        """(maps, sizes, grain indices) of the largest avalanche since the last `reset_largest`."""
        if not self._ws.capture:
            raise RuntimeError("create the engine with capture_largest=True")
        maps = self._ws.best_map.to_numpy().reshape(self.replicas, self.config.L, self.config.W)
        return maps, self._ws.best_size.to_numpy(), self._ws.best_grain.to_numpy()

    def reset_largest(self) -> None:
        self._ws.best_size.fill(0)
        self._ws.best_grain.fill(-1)

    def take_content(self) -> np.ndarray:
        """Grains on each lattice after every record since the last call (check_conservation)."""
        parts, self._content_parts = self._content_parts, []
        return np.concatenate(parts, axis=1) if parts else np.zeros((self.replicas, 0), np.int64)

    def _refuse_lead(self, what: str) -> None:
        if self._lead.any():
            raise RuntimeError(f"{what}: replicas lead their records (run_ahead); bring them level "
                               "with run_ahead(0, 0) first")

    # --- running ------------------------------------------------------------
    def run(self, grains: int, column: int | None = None, progress=None,
            should_stop=None) -> dict[str, np.ndarray]:
        """Drive `grains` grains per replica; returns their records, (replicas, grains) each.

        column: drop every grain on this column of row 0 (hand-worked tests)
        instead of a random one.  progress: callable(n_done) after each batch.
        should_stop: callable checked between batches; when it says True the run
        ends early and returns the records of the grains driven so far.  The
        returned arrays are views of buffers made for this call, which the kernels
        filled in place and nothing writes to afterwards: callers may keep them.
        """
        if not (isinstance(grains, (int, np.integer)) and grains >= 0):
            raise ConfigError(f"grains must be an integer >= 0, got {grains!r}")
        if column is not None and not (0 <= column < self.config.W):
            raise ConfigError(f"column must be in 0 .. {self.config.W - 1}, got {column}")
        if grains > MAX_RECORD_COLUMNS:
            raise ConfigError(f"grains must be at most {MAX_RECORD_COLUMNS} per call of run, got {grains}")
        self._refuse_lead("run")
        out = record_buffers(self.replicas, grains, empty=True)
        # On the CPU the kernels write the records in place (they get the arrays' memory); a
        # GPU copies each array argument both ways on every call, so it gets one batch's.
        window = record_buffers(self.replicas, min(self.batch, grains), empty=True) if runtime.is_gpu() else None
        column = -1 if column is None else int(column)
        done = 0
        while done < grains and not (should_stop is not None and should_stop()):
            n = int(min(self.batch, grains - done))
            self._run_batch(n, column, *((out, done) if window is None else (window, 0)))
            if window is not None:
                for whole, part in zip(out, window):
                    whole[:, :, done:done + n] = part[:, :, :n]
            if self._ws.check:
                self._content_parts.append(self._ws.content.to_numpy()[:, :n])
            done += n
            if progress is not None:
                progress(n)
        return records_from_buffers(*out, done)

    def run_ahead(self, grains: int, lead: int, until: int | None = None) -> dict[str, np.ndarray]:
        """Records of the next max(grains, leads().max()) grains of every replica, in one
        kernel call (grains <= batch), for engines built with ahead=True.

        A replica that has driven its share while another is still short of its own
        goes on, up to `lead` grains past the records returned (and AHEAD_BATCHES
        batches in the call at most), so that no thread waits at the end of the call;
        it keeps those records for the next call.  until: the grains still wanted from
        here (a run's target less its records): no replica drives past them, so a run
        that ends there holds nothing back.  Records never depend on how grains fall
        into calls.  `state()` is the state at the records returned (saved by the
        kernel); `run` refuses while a replica leads.  `run_ahead(0, 0)` brings every
        replica level.  The returned arrays are views of buffers made for this call
        (the kernel writes the records in place; nothing writes to them afterwards):
        callers may keep them.
        """
        if not self.ahead:
            raise RuntimeError("run_ahead: create the engine with ahead=True")
        if not (isinstance(grains, (int, np.integer)) and 0 <= grains <= self.batch):
            raise ConfigError(f"grains must be in 0 .. {self.batch} (the batch), got {grains!r}")
        if not (isinstance(lead, (int, np.integer)) and lead >= 0):
            raise ConfigError(f"lead must be an integer >= 0, got {lead!r}")
        had = self._lead
        m = int(max(grains, had.max()))
        if until is not None:
            if not (isinstance(until, (int, np.integer)) and until >= m):
                raise ConfigError(f"until must be an integer >= {m} (max(grains, leads().max())), "
                                  f"got {until!r}")
            lead = min(lead, int(until) - m)
        need = m - had  # <= capacity, as every lead is
        cap = np.minimum(self._capacity, need + lead)
        # Replica r's records of this call go after the had[r] it led by: the first m columns
        # are what is returned, and the kernel writes them in place (no copy of the batch).
        out = record_buffers(self.replicas, max(1, int((had + cap).max())), empty=True)
        for held, rows in zip(self._held, out):  # the int32 and the int64 rows
            for r in np.flatnonzero(had):
                rows[r, :, :had[r]] = held[r, :, :had[r]]
        done = self._run_ahead_batch(need, cap, out, had).astype(np.int64)
        self._lead = done - need
        for held, rows in zip(self._held, out):  # records beyond m are held for the next call
            for r in np.flatnonzero(self._lead):
                held[r, :, :self._lead[r]] = rows[r, :, m:m + self._lead[r]]
        return records_from_buffers(*out, m)
