"""The fast engine: candidate lists, one kernel call per batch of grains.

Each replica's avalanches run serially inside the kernel (the outermost,
parallel loop runs over replicas).  A step visits only the candidate sites
that could topple ("active" sites), which docs/MODEL.md allows because it equals
the dense sweep; `taichi_slides.dense` is that sweep, and the tests compare
the two bit for bit.

Why the active list is exact: a candidate that cannot topple (h < hc and both
slopes < sigma_c) keeps that property until its own height or a downward
neighbour's height changes, and such a change makes it affected, which puts
it back on the list.  So active(t+1) = {s in active(t) or affected at t+1 :
still a candidate and could topple}.

One avalanche, in phases (each a `ti.func` below):
  drop_grain -> repeat { decide, apply_moves, mark_affected, carry_active } -> close_record

Running ahead (`EngineBase.run_ahead`): a replica that has driven its share of a
call while another still works goes on driving grains, so that no thread idles
at the end of a call; its state at its share's end is kept (`save_state`).
"""

import numpy as np
import taichi as ti

from . import rng
from .base import EngineBase
from .lattice import BOTTOM_SINK
from .rules import kernel_rule
from .schema import record_buffers
from .workspace import (CALL_ROWS, TOTALS_STRIDE, Avalanche, CallCounts, RecordBuffer32, RecordBuffer64,
                        SavedHeights, SavedRows, Workspace, run_params_struct)

NEED, CAP, FIRST, DONE = (CALL_ROWS.index(k) for k in ("need", "cap", "first", "done"))


@ti.data_oriented
class FastWorkspace(Workspace):
    """Fields and kernels of the candidate-list engine (one compile per shape)."""

    def __init__(self, replicas: int, L: int, W: int, batch: int, capture: bool, check: bool,
                 ahead: bool = False):
        super().__init__(replicas, L, W, batch, capture, check, ahead)
        n = self.N
        # Lists get one slack slot: branch-free appends write one past the last entry.
        self.active = ti.field(ti.i32, shape=(replicas, 2, n + 1))   # active sites, two buffers (now, next)
        self.top_site = ti.field(ti.i32, shape=(replicas, n + 1))    # topplers of this step ...
        self.top_left = ti.field(ti.i32, shape=(replicas, n + 1))    # ... grains each sends left
        self.top_right = ti.field(ti.i32, shape=(replicas, n + 1))   # ... and right
        self.toppled = ti.field(ti.i32, shape=(replicas, n + 1))     # distinct sites toppled in this avalanche
        self.delta = ti.field(ti.i32, shape=(replicas, n))  # net height change in this step (all 0 between steps)
        self.n_toppled = self.replica_scalar(ti.i32)  # distinct sites toppled in the last avalanche
        self.row_count = ti.field(ti.i32, shape=(replicas, L))   # scratch for `width`
        # Running ahead: replicas that have driven their share, counted atomically.
        self.finished = ti.field(ti.i32, shape=())
        self.place_replica_scalars()

    def reset(self) -> None:
        super().reset()
        self.n_toppled.fill(0)
        self.delta.fill(0)
        self.row_count.fill(0)

    # --- list helpers ---------------------------------------------------------
    @ti.func
    def push_if_unstable(self, r, y, nxt, n, p: ti.template()):
        self.active[r, nxt, n] = y
        return n + self.site_unstable(r, y, p)

    @ti.func
    def affect(self, r, y, T1, nxt, n, p: ti.template()):
        """Mark y affected at T1 and list it if it could topple (once per site and step)."""
        if y >= 0:
            # branch-free: whether y was already affected in this step is unpredictable
            fresh = ti.i32(self.last_affected[r, y] != T1)
            self.last_affected[r, y] = T1
            self.active[r, nxt, n] = y
            n += fresh & self.site_unstable(r, y, p)
        return n

    # --- the phases of one avalanche -------------------------------------------
    @ti.func
    def drop_grain(self, r, grain_k, T0, p: ti.template()):
        """Clear the previous avalanche's map, drop the grain; returns the first active count."""
        for k in range(self.n_toppled[r]):
            self.count[r, self.toppled[r, k]] = 0
        landing = p.column
        if landing < 0:
            landing = rng.drive_column(grain_k, self.W)
        self.h[r, landing] = self.h[r, landing] + 1  # not `+=`: that is atomic (see finish_record)
        self.last_affected[r, landing] = T0
        return self.push_if_unstable(r, landing, 0, 0, p)

    @ti.func
    def decide(self, r, cur, n_act, step_k, p: ti.template(), disorder: ti.template(),
               rule_i: ti.template(), av: ti.template()):
        """Every active candidate decides from the heights at time t; returns the topplers.

        Appends are branch-free: the outcome of a draw is unpredictable."""
        n_top = 0
        for k in range(n_act):
            s = self.active[r, cur, k]
            to_left, to_right, d = self.decide_site(r, s, step_k, p, disorder, rule_i)
            self.top_site[r, n_top] = s
            self.top_left[r, n_top] = to_left
            self.top_right[r, n_top] = to_right
            n_top += ti.i32(to_left + to_right > 0)
            av.diffusion_topplings += d  # the slope grains follow in close_record
        return n_top

    @ti.func
    def apply_moves(self, r, n_top, av: ti.template()):
        """All moves at once; `delta` collects each site's net change of this step
        (it is all zero between steps)."""
        for k in range(n_top):
            s = self.top_site[r, k]
            to_left = self.top_left[r, k]
            to_right = self.top_right[r, k]
            sent = to_left + to_right
            # plain read-modify-write, not `+=` (that is atomic, see finish_record)
            self.h[r, s] = self.h[r, s] - sent
            self.delta[r, s] = self.delta[r, s] - sent
            for side in ti.static(range(2)):
                x = self.down_left[s] if side == 0 else self.down_right[s]
                got = to_left if side == 0 else to_right
                if x >= 0:
                    self.h[r, x] = self.h[r, x] + got
                    self.delta[r, x] = self.delta[r, x] + got
                elif x == BOTTOM_SINK:
                    av.outflow_bottom += got
                else:
                    av.outflow_side += got
            c = self.count[r, s] + 1
            self.count[r, s] = c
            first = ti.i32(c == 1)  # first toppling of s in this avalanche (branch-free)
            self.toppled[r, av.size] = s
            av.size += first
            av.length = ti.max(av.length, first * (self.row[s] + 1))
            av.grains_moved += sent
        av.mass += n_top

    @ti.func
    def mark_affected(self, r, n_top, T1, nxt, p: ti.template()):
        """Sites whose height changed, and the sites they feed from, are affected at T1;
        those that could topple go on the next list.  Returns its length.

        Only topplers and their downward neighbours can change; clearing `delta`
        on the first visit also skips repeats of a site."""
        n_next = 0
        for k in range(n_top):
            s = self.top_site[r, k]
            for side in range(3):  # a runtime loop: unrolling it triples the compile time
                x = s
                if side == 1:
                    x = self.down_left[s]
                elif side == 2:
                    x = self.down_right[s]
                if x >= 0:
                    if self.delta[r, x] != 0:
                        self.delta[r, x] = 0
                        n_next = self.affect(r, x, T1, nxt, n_next, p)
                        n_next = self.affect(r, self.up_a[x], T1, nxt, n_next, p)
                        n_next = self.affect(r, self.up_b[x], T1, nxt, n_next, p)
        return n_next

    @ti.func
    def carry_active(self, r, cur, nxt, n_act, n_next, T1, p: ti.template()):
        """Unaffected active sites stay active while their memory lasts: their heights
        and downward neighbours did not change, so they still could topple."""
        for k in range(n_act):
            s = self.active[r, cur, k]
            a = self.last_affected[r, s]
            self.active[r, nxt, n_next] = s
            n_next += ti.i32(a != T1 and T1 - a < p.memory)  # branch-free append
        return n_next

    @ti.func
    def close_record(self, r, g, slot, T0, av: ti.template(), out32: ti.template(), out64: ti.template()):
        """Advance the clock past the avalanche, measure its width, store its record."""
        av.slope_grains = av.grains_moved - 2 * av.diffusion_topplings  # moved by rule (ii)
        self.clock[r] = T0 + av.duration + 1
        self.n_toppled[r] = av.size
        for k in range(av.size):
            i = self.row[self.toppled[r, k]]
            c = self.row_count[r, i] + 1
            self.row_count[r, i] = c
            av.width = ti.max(av.width, c)
        for k in range(av.size):
            self.row_count[r, self.row[self.toppled[r, k]]] = 0
        self.capture_if_largest(r, av.size)
        self.finish_record(r, g, slot, av, out32, out64)

    @ti.func
    def avalanche(self, r, g, slot, p: ti.template(), disorder: ti.template(), rule_i: ti.template(),
                  out32: ti.template(), out64: ti.template()):
        """Drive the call's grain g of replica r and relax it (docs/MODEL.md, "Relaxation");
        its record goes to column `slot`."""
        grain_k = rng.grain_key(p.seed, r, self.grain_index[r])
        T0 = self.clock[r] + 1
        n_act = self.drop_grain(r, grain_k, T0, p)
        av = Avalanche(0)
        cur = 0
        while n_act > 0:
            T1 = T0 + av.duration + 1
            n_top = self.decide(r, cur, n_act, rng.step_key(grain_k, av.duration), p, disorder, rule_i, av)
            if n_top == 0:
                break
            self.apply_moves(r, n_top, av)
            nxt = 1 - cur
            n_next = self.mark_affected(r, n_top, T1, nxt, p)
            n_act = self.carry_active(r, cur, nxt, n_act, n_next, T1, p)
            cur = nxt
            av.duration += 1
        self.close_record(r, g, slot, T0, av, out32, out64)

    @ti.func
    def save_state(self, r, saved_h: ti.template(), saved_rows: ti.template()):
        """Copy replica r's state (what `EngineBase.state` returns while it leads) to the
        host arrays `saved_h` (heights) and `saved_rows` (totals, then the grains driven).
        Only an engine built to run ahead copies (at every share's end, plain calls too)."""
        if ti.static(self.ahead):
            for s in range(self.N):
                saved_h[r, s] = self.h[r, s]
            for col in ti.static(range(TOTALS_STRIDE)):
                saved_rows[r, col] = self.totals[r, col]
            saved_rows[r, TOTALS_STRIDE] = self.grain_index[r]

    @ti.kernel
    def run_batch(self, counts: CallCounts, saved_h: SavedHeights, saved_rows: SavedRows,
                  seed: ti.u64, mu0_threshold: ti.i64, hc: ti.i32, sigma_c: ti.i32, sigma_1: ti.i32,
                  memory: ti.i64, column: ti.i32, disorder: ti.template(), rule_i: ti.template(),
                  out32: RecordBuffer32, out64: RecordBuffer64):
        """Drive and relax need[r] grains of replica r, then more while another replica is
        still short of its need, up to cap[r] in all (cap = need: exactly need); done[r]
        says how many; their records go to columns first[r], first[r] + 1, ... of the
        buffers (need, cap, first, done: the rows of `counts`, CALL_ROWS).  Running ahead,
        each state after its need[r] grains is saved (`save_state`).  (The arguments from
        seed to column: `RunParams`.)"""
        self.finished[None] = 0  # a serial task, before the replica loop starts
        for r, pad in ti.ndrange(self.R, self.pad):
            if pad == 0:
                p = run_params_struct(seed, mu0_threshold, hc, sigma_c, sigma_1, memory, column)
                g, n_need, n_cap, slot0 = 0, counts[NEED, r], counts[CAP, r], counts[FIRST, r]
                # one loop, one inlined avalanche: a second call site doubles the compile time
                while True:
                    if g == n_need:  # the share is driven
                        self.save_state(r, saved_h, saved_rows)
                        ti.atomic_add(self.finished[None], 1)
                    if g >= n_cap:
                        break
                    # past its share: go on while another replica is short of its own (an
                    # atomic read: the other threads' count, not a value hoisted out of the
                    # loop; nested, because Taichi's `and` evaluates both sides)
                    if g >= n_need:
                        if ti.atomic_add(self.finished[None], 0) >= self.R:
                            break
                    self.avalanche(r, g, slot0 + g, p, disorder, rule_i, out32, out64)
                    g += 1
                counts[DONE, r] = g


class FastEngine(EngineBase):
    """Drive and relax grains on `replicas` independent lattices, one kernel call per batch.

    >>> eng = FastEngine(ModelConfig(L=64, mu0=0.7), replicas=2, seed=1)
    >>> eng.initialize("random"); records = eng.run(10_000)
    """

    name = "fast"
    workspace_class = FastWorkspace
    can_run_ahead = True

    def _compile(self) -> None:
        self._call(0, 0, -1, record_buffers(self.replicas, 1), 0)  # zero grains: compiles only

    def _run_batch(self, n: int, column: int, out: tuple[np.ndarray, np.ndarray], at: int) -> None:
        self._call(n, n, column, out, at)

    def _run_ahead_batch(self, need: np.ndarray, cap: np.ndarray, out: tuple[np.ndarray, np.ndarray],
                         first: np.ndarray) -> np.ndarray:
        return self._call(need, cap, -1, out, first)

    def _call(self, need, cap, column: int, out: tuple[np.ndarray, np.ndarray], first) -> np.ndarray:
        """One kernel call (need, cap and first: per replica, or one count for all); returns done."""
        counts = np.zeros((len(CALL_ROWS), self.replicas), np.int32)
        counts[NEED], counts[CAP], counts[FIRST] = need, cap, first
        self._ws.run_batch(counts, *self._saved, *self._params(column), *self._switches(), *out)
        return counts[DONE]

    def _switches(self) -> tuple[str, str]:
        """The compile-time switches: the disorder kind and the rule's mode (`rules.kernel_rule`)."""
        return self.config.disorder, kernel_rule(self.config).mode
