"""The dense reference stepper: every site decides in every synchronous step.

One kernel call per step and per phase, docs/MODEL.md read literally: each site
that is a candidate (affected within the memory window) decides from the
heights at time t, all moves are applied at once by each site *gathering*
what its upward neighbours sent (the fast engine scatters), and `affect_all`
marks a site affected when its own height or a downward neighbour's height
changed.  Python loops over steps.  Its records must equal the fast engine's
bit for bit.
"""

import numpy as np
import taichi as ti

from . import rng
from .base import EngineBase
from .lattice import BOTTOM_SINK, SIDE_SINK
from .rules import kernel_rule
from .schema import AVALANCHE_FIELDS, AVALANCHE_INDEX, record_buffers, records_from_buffers
from .workspace import (AVALANCHE_TYPES, Avalanche, RecordBuffer32, RecordBuffer64, Workspace, run_params,
                        run_params_struct)

A = AVALANCHE_INDEX  # column of each per-avalanche sum in `acc` (constant subscripts)
N_SUMS = len(AVALANCHE_FIELDS)


@ti.data_oriented
class DenseWorkspace(Workspace):
    def __init__(self, replicas: int, L: int, W: int, batch: int, capture: bool, check: bool,
                 ahead: bool = False, periodic: bool = False, timed: bool = False, held: bool = False):
        super().__init__(replicas, L, W, batch, capture, check, ahead, periodic, timed, held)
        n = self.N
        self.count = ti.field(ti.i32, shape=(replicas, n))      # topplings of the site in the last avalanche
        self.last_affected = ti.field(ti.i64, shape=(replicas, n))  # clock stamp when last affected (-1: never)
        self.to_left = ti.field(ti.i32, shape=(replicas, n))   # grains each site sends left this step
        self.to_right = ti.field(ti.i32, shape=(replicas, n))  # ... and right
        self.changed = ti.field(ti.i32, shape=(replicas, n))   # 1 if the height changed this step
        self.running = self.replica_scalar(ti.i32)      # 1 while the replica's avalanche goes on
        self.toppled_any = self.replica_scalar(ti.i32)  # topplers in this step
        self.start = self.replica_scalar(ti.i64)        # clock stamp T0 of the avalanche
        self.steps = self.replica_scalar(ti.i64)        # steps with topplings so far
        self.grain_k = self.replica_scalar(ti.u64)      # RNG key of the current grain
        self.place_replica_scalars()
        self.acc = ti.field(ti.i64, shape=(replicas, N_SUMS))  # per-avalanche sums, columns A
        self.row_count = ti.field(ti.i32, shape=(replicas, L))  # toppled sites per row

    def reset(self) -> None:
        super().reset()
        self.running.fill(0)

    @ti.func
    def reset_site_fields(self):
        for r, s in self.count:
            self.count[r, s] = 0
            self.last_affected[r, s] = -1

    @ti.kernel
    def drive(self, seed: ti.u64, mu0_threshold: ti.i64, hc: ti.i32, sigma_c: ti.i32, sigma_1: ti.i32,
              memory: ti.i64, column: ti.i32):
        """Drop the next grain on every replica (the arguments: `RunParams`)."""
        p = run_params_struct(seed, mu0_threshold, hc, sigma_c, sigma_1, memory, column)
        for r in range(self.R):
            self.grain_k[r] = rng.grain_key(p.seed, r, self.grain_index[r])
            landing = p.column
            if landing < 0:
                landing = rng.drive_column(self.grain_k[r], self.W)
            self.h[r, landing] += 1
            self.start[r] = self.clock[r] + 1
            self.last_affected[r, landing] = self.start[r]
            self.steps[r] = 0
            self.running[r] = 1
            for a in range(N_SUMS):
                self.acc[r, a] = 0
        for r, s in self.count:
            self.count[r, s] = 0

    @ti.kernel
    def decide_all(self, seed: ti.u64, mu0_threshold: ti.i64, hc: ti.i32, sigma_c: ti.i32, sigma_1: ti.i32,
                   memory: ti.i64, column: ti.i32, disorder: ti.template(), rule_i: ti.template()):
        """Every candidate decides from the heights at time t (the arguments: `RunParams`)."""
        p = run_params_struct(seed, mu0_threshold, hc, sigma_c, sigma_1, memory, column)
        for r in range(self.R):
            self.toppled_any[r] = 0
        for r, s in self.h:
            self.to_left[r, s] = 0
            self.to_right[r, s] = 0
            if self.running[r]:
                now = self.start[r] + self.steps[r]
                a = self.last_affected[r, s]
                if a >= self.start[r] and now - a < p.memory:  # a candidate
                    step_k = rng.step_key(self.grain_k[r], self.steps[r])
                    # always a drawn rule: the reference does not use the fast engine's shortcut
                    to_left, to_right, d, loose_next = self.decide_site(r, s, step_k, p, disorder, rule_i)
                    self.hold_threshold(r, s, loose_next)
                    self.to_left[r, s] = to_left
                    self.to_right[r, s] = to_right
                    if to_left + to_right > 0:
                        ti.atomic_add(self.toppled_any[r], 1)
                        ti.atomic_add(self.acc[r, A["diffusion_topplings"]], d)
                        ti.atomic_add(self.acc[r, A["slope_grains"]], to_left + to_right - 2 * d)

    @ti.func
    def received_from(self, r, u, s):
        """Grains site u sends to site s this step (0 if u does not feed s)."""
        got = 0
        if u >= 0:
            if self.neighbour(u, True, 0) == s:
                got += self.to_left[r, u]
            if self.neighbour(u, True, 1) == s:
                got += self.to_right[r, u]
        return got

    @ti.kernel
    def apply_all(self):
        for r, s in self.h:
            self.changed[r, s] = 0
            if self.running[r] and self.toppled_any[r] > 0:
                sent = self.to_left[r, s] + self.to_right[r, s]
                up_a = self.neighbour(s, False, 0)
                up_b = self.neighbour(s, False, 1)
                got = self.received_from(r, up_a, s)
                if up_b != up_a:
                    got += self.received_from(r, up_b, s)
                self.h[r, s] += got - sent
                self.changed[r, s] = ti.i32(got != sent)
                if sent > 0:
                    self.count[r, s] += 1
                    ti.atomic_add(self.acc[r, A["mass"]], 1)
                    ti.atomic_add(self.acc[r, A["grains_moved"]], sent)
                for side in ti.static(range(2)):
                    x = self.neighbour(s, True, side)
                    out = self.to_left[r, s] if side == 0 else self.to_right[r, s]
                    if x == BOTTOM_SINK:
                        ti.atomic_add(self.acc[r, A["outflow_bottom"]], out)
                    elif x == SIDE_SINK:
                        ti.atomic_add(self.acc[r, A["outflow_side"]], out)

    @ti.kernel
    def affect_all(self):
        for r, s in self.h:
            if self.running[r] and self.toppled_any[r] > 0:
                if self.changed[r, s] or self.at_site(self.changed, r, self.neighbour(s, True, 0)) or \
                        self.at_site(self.changed, r, self.neighbour(s, True, 1)):
                    self.last_affected[r, s] = self.start[r] + self.steps[r] + 1
        for r in range(self.R):
            if self.running[r]:
                if self.toppled_any[r] > 0:
                    self.steps[r] += 1
                else:  # the first step in which no candidate topples ends the avalanche
                    self.running[r] = 0
                    self.clock[r] = self.start[r] + self.steps[r] + 1

    @ti.kernel
    def finish(self, g: ti.i32, slot: ti.i32, out32: RecordBuffer32, out64: RecordBuffer64):
        for r, i in self.row_count:
            self.row_count[r, i] = 0
        for r, s in self.count:
            if self.count[r, s] > 0:
                ti.atomic_add(self.acc[r, A["size"]], 1)
                i = self.row_of(s)
                ti.atomic_max(self.acc[r, A["length"]], i + 1)
                ti.atomic_add(self.row_count[r, i], 1)
        for r, i in self.row_count:
            ti.atomic_max(self.acc[r, A["width"]], self.row_count[r, i])
        for r in range(self.R):
            self.acc[r, A["duration"]] = self.steps[r]
            av = Avalanche(0)
            for name in ti.static(AVALANCHE_FIELDS):
                av[name] = ti.cast(self.acc[r, A[name]], AVALANCHE_TYPES[name])
            self.capture_if_largest(r, av.size)
            self.finish_record(r, g, slot, av, out32, out64)


class DenseEngine(EngineBase):
    """The interface of `FastEngine`, stepping one synchronous update per kernel call.

    Besides `run`, it steps through one avalanche from Python (`begin_grain`,
    `step`, `avalanche_frames`), for movies."""

    name = "dense"
    workspace_class = DenseWorkspace

    def _params(self, column: int) -> tuple:
        """The reference's run parameters: those of a rule that always draws (`rules.kernel_rule`)."""
        return run_params(self.config, self.seed, column, reference=True)

    def _compile(self) -> None:
        # Every kernel runs once: one grain on the (empty) lattice and its record.
        self._run_batch(1, 0, record_buffers(self.replicas, 1), 0)

    def _run_batch(self, n: int, column: int, out: tuple[np.ndarray, np.ndarray], at: int) -> None:
        for g in range(n):
            self._drive(column)
            while self.step():
                pass
            self._ws.finish(g, at + g, *out)

    def _drive(self, column: int) -> None:
        self._ws.drive(*self._params(column))

    def begin_grain(self, column: int = -1) -> None:
        """Drop the next grain (for step-by-step use, e.g. movies)."""
        self._drive(column)

    def step(self) -> bool:
        """One synchronous step of every running replica; False once all have stopped."""
        ws = self._ws
        ws.decide_all(*self._params(-1), self.config.disorder, kernel_rule(self.config, reference=True).mode)
        ws.apply_all()
        ws.affect_all()
        return bool(np.any(ws.running.to_numpy()))

    def avalanche_frames(self, column: int = -1, replica: int = 0):
        """Drop the next grain and step through its avalanche.

        Returns (frames, record): frames[t] = (counts after step t, sites that
        toppled in step t), both (L, W) int arrays of `replica`; record is that
        grain's record (a dict of ints), the same the batch interface gives.
        """
        shape = (self.config.L, self.config.W)
        ws = self._ws
        self.begin_grain(column)
        frames = []
        while self.step():
            if ws.toppled_any.to_numpy()[replica] == 0:
                continue  # this replica stopped; others still run
            sent = ws.to_left.to_numpy()[replica] + ws.to_right.to_numpy()[replica]
            frames.append((ws.count.to_numpy()[replica].reshape(shape), (sent > 0).reshape(shape)))
        out = record_buffers(self.replicas, 1)
        ws.finish(0, 0, *out)
        record = {k: int(v[replica, 0]) for k, v in records_from_buffers(*out, 1).items()}
        return frames, record
