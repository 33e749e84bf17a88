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
from .config import HEIGHT_LIMIT
from .lattice import BOTTOM_SINK
from .rules import kernel_rule
from .schema import record_buffers
from .workspace import (CALL_ROWS, TOTALS_STRIDE, Avalanche, CallCounts, RecordBuffer32, RecordBuffer64,
                        SavedHeights, SavedRows, Workspace, run_params_struct)

NEED, CAP, FIRST, DONE, OVERFLOW = (CALL_ROWS.index(k) for k in ("need", "cap", "first", "done", "overflow"))
# Heights are int32; every accepted parameter set and state keeps a stable pile far below
# config.HEIGHT_LIMIT (2**30; the bound is in docs/MODEL.md, "Heights").  A step can at most
# triple a height below the limit, so one that reaches it inside an avalanche is caught
# before anything wraps: the call reports it (the OVERFLOW row) and the engine raises.


# `delta` holds a site's net change while a step's moves are scattered; once they are
# applied, a changed site holds CHANGED, then LISTED once the sites it affects are listed.
# A real net change is never one of them (heights are < 2**30).
CHANGED = -(2**31)
LISTED = -(2**31) + 1
COUNT_SATURATED = 255  # the u8 toppling counts (no maps kept) stop here
TOPPLED_SHARE = 8      # the toppled list holds 1/8 of the sites (and at least TOPPLED_MIN)
TOPPLED_MIN = 4096


@ti.data_oriented
class FastWorkspace(Workspace):
    """Fields and kernels of the candidate-list engine (one compile per shape).

    Per site and replica: the height (4 bytes), the net change of the step (4), the
    toppling count of the avalanche (1 byte, saturating; 4 bytes with maps), the two
    candidate lists (4 + 4), a list of toppled sites for 1/8 of them (0.5) and, for a
    finite memory only, each listed candidate's stamp (4 + 4): 17.5 bytes by default."""

    def __init__(self, replicas: int, L: int, W: int, batch: int, capture: bool, check: bool,
                 ahead: bool = False, periodic: bool = False, timed: bool = False):
        super().__init__(replicas, L, W, batch, capture, check, ahead, periodic, timed)
        n = self.N
        # Lists get one slack slot: branch-free appends write one past the last entry.
        # active[r, cur]: this step's candidates that could topple; in a step the topplers are
        # moved to its front.  active[r, 1 - cur]: the next step's.
        self.active = ti.field(ti.i32, shape=(replicas, 2, n + 1))
        # The step (relative to the avalanche's start) at which each listed candidate was last
        # affected, beside it in the list: only a finite memory needs it.
        self.stamp = ti.field(ti.i32, shape=(replicas, 2, n + 1 if timed else 1))
        # The distinct sites toppled in this avalanche, to clear their counts: a list of
        # TOPPLED_SHARE of the sites (the last slot is the branch-free appends' slack).  A larger
        # avalanche is cleared by its rows instead (0 .. length-1 hold every toppled site).
        self.toppled_cap = min(n, max(TOPPLED_MIN, n // TOPPLED_SHARE)) + 1
        self.toppled = ti.field(ti.i32, shape=(replicas, self.toppled_cap))
        self.n_rows = self.replica_scalar(ti.i32)  # `length` of the last avalanche
        self.delta = ti.field(ti.i32, shape=(replicas, n))  # net change in this step, see CHANGED (0 between steps)
        # topplings of each site in this avalanche: exact with maps (best_map copies them),
        # else a byte that saturates (enough for `size`; toppling_map refuses a saturated one)
        self.count = ti.field(ti.i32 if capture else ti.u8, shape=(replicas, n))
        self.n_toppled = self.replica_scalar(ti.i32)  # distinct sites toppled in the last avalanche
        self.row_count = ti.field(ti.i32, shape=(replicas, L))   # toppled sites per row, for `width`
        # Running ahead: replicas that have driven their share, counted atomically.
        self.finished = ti.field(ti.i32, shape=())
        self.place_replica_scalars()

    def reset(self) -> None:
        super().reset()
        self.n_toppled.fill(0)
        self.delta.fill(0)
        self.row_count.fill(0)

    @ti.func
    def reset_site_fields(self):
        for r, s in self.count:
            self.count[r, s] = ti.cast(0, self.count.dtype)

    # --- list helpers ---------------------------------------------------------
    @ti.func
    def push(self, r, y, nxt, n, t1, p: ti.template()):
        """y is affected at step t1: list it if it could topple (branch-free append)."""
        self.active[r, nxt, n] = y
        if ti.static(self.timed):
            self.stamp[r, nxt, n] = t1
        return n + self.site_unstable(r, y, p)

    @ti.func
    def changed(self, r, x):
        """Did site x's height change in this step (after `apply_moves`; a sink: no)."""
        return ti.i32(self.at_site(self.delta, r, x) != 0)

    @ti.func
    def affected(self, r, s):
        """Is site s affected in this step: its height or a downward neighbour's changed."""
        return self.changed(r, s) | self.changed(r, self.neighbour(s, True, 0)) | \
            self.changed(r, self.neighbour(s, True, 1))

    @ti.func
    def step_site(self, s, side):
        """The sites a toppler s can change: itself (side 0) and its downward neighbours."""
        x = s
        if side > 0:
            x = self.neighbour(s, True, side - 1)
        return x

    # --- the phases of one avalanche -------------------------------------------
    @ti.func
    def drop_grain(self, r, grain_k, p: ti.template()):
        """Clear the previous avalanche's counts, drop the grain; returns the first active count."""
        if self.n_toppled[r] < self.toppled_cap:
            for k in range(self.n_toppled[r]):
                self.count[r, self.toppled[r, k]] = ti.cast(0, self.count.dtype)
        else:  # the list ran full: clear the avalanche's rows
            for s in range(self.n_rows[r] * self.W):
                self.count[r, s] = ti.cast(0, self.count.dtype)
        landing = p.column
        if landing < 0:
            landing = rng.drive_column(grain_k, self.W)
        self.h[r, landing] = self.h[r, landing] + 1  # not `+=`: that is atomic (see finish_record)
        return self.push(r, landing, 0, 0, 0, p)  # affected at step 0

    @ti.func
    def topple(self, r, s, to_left, to_right, av: ti.template()):
        """Scatter a toppler's moves into `delta` (heights stay those of time t) and count it."""
        sent = to_left + to_right
        # plain read-modify-write, not `+=` (that is atomic, see finish_record)
        self.delta[r, s] = self.delta[r, s] - sent
        for side in ti.static(range(2)):
            x = self.neighbour(s, True, side)
            got = to_left if side == 0 else to_right
            if x >= 0:
                self.delta[r, x] = self.delta[r, x] + got
            elif x == BOTTOM_SINK:
                av.outflow_bottom += got
            else:
                av.outflow_side += got
        old = self.count[r, s]
        first = ti.i32(old == 0)  # first toppling of s in this avalanche
        if ti.static(self.capture):
            self.count[r, s] = old + 1
        else:
            self.count[r, s] = ti.cast(ti.min(ti.i32(old) + 1, COUNT_SATURATED), ti.u8)
        self.toppled[r, ti.min(av.size, self.toppled_cap - 1)] = s  # valid while size < toppled_cap
        av.size += first
        i = self.row_of(s)
        av.length = ti.max(av.length, first * (i + 1))
        c = self.row_count[r, i] + first  # `width`: rows 0 .. length-1 are cleared at the end
        self.row_count[r, i] = c
        av.width = ti.max(av.width, c)
        av.grains_moved += sent
        av.mass += 1

    @ti.func
    def decide(self, r, cur, nxt, n_act, step_k, p: ti.template(), disorder: ti.template(),
               rule_i: ti.template(), av: ti.template()):
        """Every active candidate decides from the heights at time t; returns (topplers,
        others).  In place: the topplers move to the front of this list (slot n_top <= k was
        read already), the others go to the next list, provisionally carried (`carry`)."""
        n_top = 0
        n_kept = 0
        for k in range(n_act):
            s = self.active[r, cur, k]
            to_left, to_right, d = self.decide_site(r, s, step_k, p, disorder, rule_i)
            top = ti.i32(to_left + to_right > 0)
            self.active[r, cur, n_top] = s  # branch-free: the outcome of a draw is unpredictable
            self.active[r, nxt, n_kept] = s
            if ti.static(self.timed):
                a = self.stamp[r, cur, k]
                self.stamp[r, cur, n_top] = a
                self.stamp[r, nxt, n_kept] = a
            n_top += top
            n_kept += 1 - top
            if top:
                self.topple(r, s, to_left, to_right, av)
            av.diffusion_topplings += d  # the slope grains follow in close_record
        return n_top, n_kept

    @ti.func
    def apply_moves(self, r, cur, n_top):
        """All moves at once: every changed site (a toppler or a downward neighbour of one)
        gets its net change, and is marked CHANGED.  Returns 1 if a height reached HEIGHT_LIMIT."""
        over = 0
        for k in range(n_top):
            s = self.active[r, cur, k]
            for side in range(3):  # a runtime loop: unrolling it triples the compile time
                x = self.step_site(s, side)
                if x >= 0:
                    dv = self.delta[r, x]
                    if dv != 0 and dv != CHANGED:
                        nh = ti.i64(self.h[r, x]) + ti.i64(dv)  # < 3 * HEIGHT_LIMIT: no wrap in i64
                        over |= ti.i32(nh >= HEIGHT_LIMIT)
                        self.h[r, x] = ti.i32(nh)
                        self.delta[r, x] = CHANGED
        return over

    @ti.func
    def carry(self, r, cur, nxt, n_top, n_kept, t1, p: ti.template()):
        """Unaffected candidates stay while their memory lasts: their heights and downward
        neighbours did not change, so they still could topple.  Filters the provisional
        carries in place, then adds the unaffected topplers; returns the next list's length."""
        w = 0
        for k in range(n_kept + n_top):
            s = 0
            a = 0
            if k < n_kept:
                s = self.active[r, nxt, k]
                if ti.static(self.timed):
                    a = self.stamp[r, nxt, k]
            else:
                s = self.active[r, cur, k - n_kept]
                if ti.static(self.timed):
                    a = self.stamp[r, cur, k - n_kept]
            keep = 1 - self.affected(r, s)
            if ti.static(self.timed):
                keep &= ti.i32(t1 - a < p.memory)
                self.stamp[r, nxt, w] = a
            self.active[r, nxt, w] = s  # w <= k: that slot was read already
            w += keep
        return w

    @ti.func
    def mark_affected(self, r, cur, nxt, n_top, n_next, t1, p: ti.template()):
        """Sites whose height changed, and the sites they feed from, are affected at t1;
        those that could topple go on the next list, each once: a changed site lists itself
        (CHANGED -> LISTED on its first visit), and an unchanged site above is listed by its
        first changed downward neighbour (left before right).  Returns the list's length."""
        for k in range(n_top):
            s = self.active[r, cur, k]
            for side in range(3):
                x = self.step_site(s, side)
                if x >= 0:
                    if self.delta[r, x] == CHANGED:
                        self.delta[r, x] = LISTED
                        n_next = self.push(r, x, nxt, n_next, t1, p)
                        up_a = self.neighbour(x, False, 0)
                        for up in ti.static(range(2)):
                            u = self.neighbour(x, False, up)
                            fresh = u >= 0
                            if ti.static(up == 1):
                                fresh = fresh and u != up_a  # periodic W = 1: one site above
                            if fresh:
                                if self.delta[r, u] == 0:  # a changed u lists itself
                                    first_down = self.neighbour(u, True, 0)
                                    if first_down == x or self.changed(r, first_down) == 0:
                                        n_next = self.push(r, u, nxt, n_next, t1, p)
        return n_next

    @ti.func
    def clear_changes(self, r, cur, n_top):
        """`delta` back to all zero: only topplers and their downward neighbours were written."""
        for k in range(n_top):
            s = self.active[r, cur, k]
            for side in range(3):
                x = self.step_site(s, side)
                if x >= 0:
                    self.delta[r, x] = 0

    @ti.func
    def close_record(self, r, g, slot, av: ti.template(), out32: ti.template(), out64: ti.template()):
        """Clear the avalanche's scratch, store its record."""
        av.slope_grains = av.grains_moved - 2 * av.diffusion_topplings  # moved by rule (ii)
        self.n_toppled[r] = av.size
        self.n_rows[r] = av.length
        for i in range(av.length):  # every toppled row is < length
            self.row_count[r, i] = 0
        self.capture_if_largest(r, av.size)
        self.finish_record(r, g, slot, av, out32, out64)

    @ti.func
    def avalanche(self, r, g, slot, p: ti.template(), disorder: ti.template(), rule_i: ti.template(),
                  out32: ti.template(), out64: ti.template()):
        """Drive the call's grain g of replica r and relax it (docs/MODEL.md, "Relaxation");
        its record goes to column `slot`.  Step t's affected sites get the stamp t + 1
        (the landing site 0).  Returns 1 if a height reached HEIGHT_LIMIT."""
        grain_k = rng.grain_key(p.seed, r, self.grain_index[r])
        n_act = self.drop_grain(r, grain_k, p)
        av = Avalanche(0)
        cur = 0
        over = 0
        while n_act > 0:
            nxt = 1 - cur
            t1 = av.duration + 1
            n_top, n_kept = self.decide(r, cur, nxt, n_act, rng.step_key(grain_k, av.duration), p, disorder,
                                        rule_i, av)
            if n_top == 0:
                break
            over |= self.apply_moves(r, cur, n_top)
            n_next = self.carry(r, cur, nxt, n_top, n_kept, t1, p)
            n_act = self.mark_affected(r, cur, nxt, n_top, n_next, t1, p)
            self.clear_changes(r, cur, n_top)
            cur = nxt
            av.duration += 1
        self.close_record(r, g, slot, av, out32, out64)
        return over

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
                    if self.avalanche(r, g, slot0 + g, p, disorder, rule_i, out32, out64):
                        counts[OVERFLOW, r] = 1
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

    def toppling_map(self) -> np.ndarray:
        maps = super().toppling_map()
        if not self._ws.capture and maps.max(initial=0) >= COUNT_SATURATED:
            raise RuntimeError(f"toppling_map: a site toppled {COUNT_SATURATED} times or more; its count is "
                               "exact only in an engine built with capture_largest=True")
        return maps.astype(np.int32)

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
        if counts[OVERFLOW].any():
            raise RuntimeError(f"a height reached {HEIGHT_LIMIT} inside an avalanche (replicas "
                               f"{np.flatnonzero(counts[OVERFLOW]).tolist()}); the int32 heights cannot go on")
        return counts[DONE]

    def _switches(self) -> tuple[str, str]:
        """The compile-time switches: the disorder kind and the rule's mode (`rules.kernel_rule`)."""
        return self.config.disorder, kernel_rule(self.config).mode
