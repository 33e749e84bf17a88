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
still a candidate and could topple}.  The list is one array: every site on it
carries the LISTED flag, so it holds each site once and never more than L*W.

One avalanche, in phases (each a `ti.func` below):
  drop_grain -> repeat { decide, apply_moves, mark_affected, keep_candidates }
  -> unlist, close_record

Running ahead (`EngineBase.run_ahead`): a replica that has driven its share of a
call while another still works goes on driving grains, so that no thread idles
at the end of a call; its state at its share's end is kept (`save_state`).
"""

import numpy as np
import taichi as ti

from . import rng, runtime
from .base import EngineBase
from .config import HEIGHT_LIMIT
from .lattice import BOTTOM_SINK
from .memory import toppled_capacity
from .rules import kernel_rule
from .schema import record_buffers
from .workspace import (CALL_ROWS, TOTALS_STRIDE, Avalanche, CallCounts, RecordBuffer32, RecordBuffer64,
                        SavedHeights, SavedLoose, SavedRows, Workspace, run_params_struct)

NEED, CAP, FIRST, DONE, OVERFLOW = (CALL_ROWS.index(k) for k in ("need", "cap", "first", "done", "overflow"))
# Heights are int32; every accepted parameter set and state keeps a stable pile far below
# config.HEIGHT_LIMIT (2**30; the bound is in docs/MODEL.md, "Heights").  A step can at most
# triple a height below the limit, so one that reaches it inside an avalanche is caught
# before anything wraps: the call reports it (the OVERFLOW row) and the engine raises.


# `delta` holds a site's net change while a step's moves are scattered; once they are
# applied, a changed site holds CHANGED until `mark_affected` has listed the sites it
# affects and cleared it.  A real net change is never CHANGED (heights are < 2**30).
CHANGED = -(2**31)
# Heights are < HEIGHT_LIMIT = 2**30, so the two high bits of `h` are free for the avalanche's
# per-site flags: LISTED (the sign bit: the site is on the candidate list) and, without maps,
# TOPPLED (it toppled in this avalanche, for `size`).  Both are clear between avalanches, so
# the state read by the host is the plain heights.
LEVEL_MASK = HEIGHT_LIMIT - 1
TOPPLED_BIT = 2**30
LISTED_BIT = -(2**31)
UNLISTED_MASK = 2**31 - 1          # h & UNLISTED_MASK clears LISTED
UNTOPPLED_MASK = ~TOPPLED_BIT      # h & UNTOPPLED_MASK clears TOPPLED
FLAG_BITS = ~LEVEL_MASK            # both flags
# From this many sites (L = 1024) the fields get 2 MiB pages (`hugepages`): 8 % less per
# toppling at L = 4096, measured (docs/performance.md).
HUGE_PAGE_SITES = 2**20
# From this many sites each row also keeps the columns its toppled sites span, so that an
# avalanche too large for the toppled list clears its flags in those spans, not in its whole
# rows: at L = 4096 the whole rows cost 300 bytes of memory traffic per toppling (cachegrind:
# 5.2 misses of a 32 MiB L3 per toppling, 0.23 with the spans; docs/performance.md, "Large
# lattices").  Below it the rows fit the caches.
ROW_SPAN_SITES = 2**20


@ti.data_oriented
class FastWorkspace(Workspace):
    """Fields and kernels of the candidate-list engine (one compile per shape).

    Per site and replica: the height with the avalanche's two flags (4 bytes), the net
    change of the step (4) and one candidate list (4): 12 bytes; held thresholds (scsm,
    redraw = toppling) add one byte (`Workspace.loose`).  A finite memory adds each
    site's last-affected step (4); maps add the exact toppling counts (4, and the largest
    avalanche's map in `Workspace`, 4).  Per replica: the toppled list (`toppled_capacity`,
    at most 1/64 of the sites) and the toppled sites per row (on large lattices without maps,
    also their first and last columns: `ROW_SPAN_SITES`)."""

    def __init__(self, replicas: int, L: int, W: int, batch: int, capture: bool, check: bool,
                 ahead: bool = False, periodic: bool = False, timed: bool = False, held: bool = False):
        super().__init__(replicas, L, W, batch, capture, check, ahead, periodic, timed, held)
        n = self.N
        # The candidates that could topple, each once (its LISTED flag), in one list: a step
        # moves its topplers to the front, appends the newly affected sites behind the rest,
        # then drops those that can no longer topple.  One slack slot: branch-free appends
        # write one past the last entry.
        self.active = ti.field(ti.i32, shape=(replicas, n + 1))
        # The step (relative to the avalanche's start) at which each site was last affected:
        # only a finite memory needs it.
        self.stamp = ti.field(ti.i32, shape=(replicas, n if timed else 1))
        # The distinct sites toppled in this avalanche (the last slot is the appends' slack).
        self.toppled_cap = toppled_capacity(n) + 1
        self.toppled = ti.field(ti.i32, shape=(replicas, self.toppled_cap))
        self.n_rows = self.replica_scalar(ti.i32)  # `length` of the last avalanche
        self.delta = ti.field(ti.i32, shape=(replicas, n))  # net change in this step, see CHANGED (0 between steps)
        # with maps, the exact topplings of each site in the last avalanche (best_map copies
        # them); without, the TOPPLED flag of `h` is all that `size` needs
        self.count = ti.field(ti.i32, shape=(replicas, n if capture else 1))
        self.n_toppled = self.replica_scalar(ti.i32)  # distinct sites toppled in the last avalanche
        self.row_count = ti.field(ti.i32, shape=(replicas, L))   # toppled sites per row, for `width`
        # On large lattices without maps, the first and last toppled column of each row (W and
        # -1 when none): where `close_record` clears the flags of an avalanche the list missed.
        self.row_spans = not capture and n >= ROW_SPAN_SITES
        self.row_first = ti.field(ti.i32, shape=(replicas, L if self.row_spans else 1))
        self.row_last = ti.field(ti.i32, shape=(replicas, L if self.row_spans else 1))
        # Running ahead: replicas that have driven their share, counted atomically.
        self.finished = ti.field(ti.i32, shape=())
        self.place_replica_scalars()

    def reset(self) -> None:
        super().reset()
        self.active.fill(0)  # written once, so that its pages are resident for `hugepages`
        self.n_toppled.fill(0)
        self.delta.fill(0)
        self.row_count.fill(0)
        self.row_first.fill(self.W)
        self.row_last.fill(-1)

    @ti.func
    def reset_site_fields(self):
        for r, s in self.count:
            self.count[r, s] = 0

    @ti.func
    def level(self, r, s):
        return self.h[r, s] & LEVEL_MASK

    # --- list helpers ---------------------------------------------------------
    @ti.func
    def push(self, r, y, n, t1, p: ti.template()):
        """y is affected at step t1: list it if it is not listed and could topple
        (branch-free append); returns the list's new length."""
        if ti.static(self.timed):
            self.stamp[r, y] = t1
        hv = self.h[r, y]
        add = ti.i32(hv >= 0) & self.site_unstable(r, y, p)  # hv >= 0: the LISTED bit is clear
        self.active[r, n] = y
        if add:
            self.h[r, y] = hv | LISTED_BIT
        return n + add

    @ti.func
    def toppler_sites(self, s):
        """The sites a toppler s can change: itself and its two downward neighbours."""
        left, right = self.neighbour_pair(s, True)
        return s, left, right

    # --- the phases of one avalanche -------------------------------------------
    @ti.func
    def drop_grain(self, r, grain_k, p: ti.template()):
        """Drop the grain (with maps, first clear the previous avalanche's counts); returns the
        first list's length."""
        if ti.static(self.capture):
            if self.n_toppled[r] < self.toppled_cap:
                for k in range(self.n_toppled[r]):
                    self.count[r, self.toppled[r, k]] = 0
            else:  # the list ran full: clear the avalanche's rows
                for s in range(self.n_rows[r] * self.W):
                    self.count[r, s] = 0
        landing = p.column
        if landing < 0:
            landing = rng.drive_column(grain_k, self.W)
        self.h[r, landing] = self.h[r, landing] + 1  # not `+=`: that is atomic (see finish_record)
        return self.push(r, landing, 0, 0, p)  # affected at step 0

    @ti.func
    def topple(self, r, s, to_left, to_right, av: ti.template()):
        """Scatter a toppler's moves into `delta` (heights stay those of time t) and count it."""
        sent = to_left + to_right
        # plain read-modify-write, not `+=` (that is atomic, see finish_record)
        self.delta[r, s] = self.delta[r, s] - sent
        below = self.neighbour_pair(s, True)
        for side in ti.static(range(2)):
            x = below[side]
            got = to_left if side == 0 else to_right
            if x >= 0:
                self.delta[r, x] = self.delta[r, x] + got
            elif x == BOTTOM_SINK:
                av.outflow_bottom += got
            else:
                av.outflow_side += got
        first = 0  # first toppling of s in this avalanche
        if ti.static(self.capture):
            old = self.count[r, s]
            first = ti.i32(old == 0)
            self.count[r, s] = old + 1
        else:
            hv = self.h[r, s]
            first = ti.i32((hv & TOPPLED_BIT) == 0)
            self.h[r, s] = hv | TOPPLED_BIT
        self.toppled[r, ti.min(av.size, self.toppled_cap - 1)] = s  # valid while size < toppled_cap
        av.size += first
        i = self.row_of(s)
        av.length = ti.max(av.length, first * (i + 1))
        c = self.row_count[r, i] + first  # `width`: rows 0 .. length-1 are cleared at the end
        self.row_count[r, i] = c
        if ti.static(self.row_spans):
            if first:
                j = s - i * self.W
                self.row_first[r, i] = ti.min(self.row_first[r, i], j)
                self.row_last[r, i] = ti.max(self.row_last[r, i], j)
        av.width = ti.max(av.width, c)
        av.grains_moved += sent
        av.mass += 1

    @ti.func
    def decide(self, r, n_act, step_k, p: ti.template(), disorder: ti.template(), rule_i: ti.template(),
               av: ti.template()):
        """Every listed candidate decides from the heights at time t; the topplers are moved
        to the front of the list (swapped with the first non-toppler).  Returns their number."""
        n_top = 0
        for k in range(n_act):
            s = self.active[r, k]
            to_left, to_right, d, loose_next = self.decide_site(r, s, step_k, p, disorder, rule_i)
            self.hold_threshold(r, s, loose_next)
            top = ti.i32(to_left + to_right > 0)
            # branch-free swap of slots k and n_top <= k: the outcome of a draw is unpredictable
            a = self.active[r, n_top]
            self.active[r, k] = ti.select(top, a, s)
            self.active[r, n_top] = ti.select(top, s, a)
            n_top += top
            if top:
                self.topple(r, s, to_left, to_right, av)
            av.diffusion_topplings += d  # the slope grains follow in close_record
        return n_top

    @ti.func
    def apply_moves(self, r, n_top):
        """All moves at once: every changed site (a toppler or a downward neighbour of one)
        gets its net change, and is marked CHANGED.  Returns 1 if a height reached HEIGHT_LIMIT."""
        over = 0
        for k in range(n_top):
            s = self.active[r, k]
            sites = self.toppler_sites(s)
            for side in ti.static(range(3)):
                x = sites[side]
                if x >= 0:
                    dv = self.delta[r, x]
                    if dv != 0 and dv != CHANGED:
                        hv = self.h[r, x]
                        nh = ti.i64(hv & LEVEL_MASK) + ti.i64(dv)  # < 3 * HEIGHT_LIMIT: no wrap in i64
                        over |= ti.i32(nh >= HEIGHT_LIMIT)
                        self.h[r, x] = (ti.i32(nh) & LEVEL_MASK) | (hv & FLAG_BITS)
                        self.delta[r, x] = CHANGED
        return over

    @ti.func
    def mark_affected(self, r, n_top, n_list, t1, p: ti.template()):
        """Sites whose height changed, and the sites they feed from, are affected at t1: those
        not listed that could topple are appended.  Clears `delta` on the way (only topplers
        and their downward neighbours were written; a changed site is seen once: the first
        visit clears its CHANGED).  Returns the list's length.

        The sites that feed a toppler s's downward neighbours are s and its row neighbours:
        (i+1, j-1+o) is fed by (i, j-1) and (i, j), (i+1, j+o) by (i, j) and (i, j+1)."""
        for k in range(n_top):
            s = self.active[r, k]
            sites = self.toppler_sites(s)
            for side in ti.static(range(3)):
                x = sites[side]
                if x >= 0:
                    if self.delta[r, x] == CHANGED:
                        # s is affected (it, or a site it feeds, changed); as a toppler it is
                        # listed already, so only its stamp moves
                        if ti.static(self.timed):
                            self.stamp[r, s] = t1
                        if ti.static(side == 0):
                            above = self.neighbour_pair(s, False)
                            for up in ti.static(range(2)):
                                u = above[up]
                                if u >= 0:  # listed once: its LISTED flag (W = 1: one site above)
                                    n_list = self.push(r, u, n_list, t1, p)
                        else:
                            n_list = self.push(r, x, n_list, t1, p)
                            u = self.in_row(s, -1 if ti.static(side == 1) else 1)
                            if u >= 0:
                                n_list = self.push(r, u, n_list, t1, p)
                    self.delta[r, x] = 0
        return n_list

    @ti.func
    def keep_candidates(self, r, n_act, n_list, t1, p: ti.template()):
        """The next step's list: of this step's n_act candidates, those that still could
        topple (an unaffected one still can: its height and downward neighbours did not
        change) and, with a finite memory, were affected within it; then the appended ones
        (affected at t1, so they could topple).  Compacts in place, unlisting the dropped."""
        w = 0
        for k in range(n_act):
            s = self.active[r, k]
            keep = self.site_unstable(r, s, p)
            if ti.static(self.timed):
                keep &= ti.i32(t1 - self.stamp[r, s] < p.memory)
            self.active[r, w] = s  # w <= k: that slot was read already
            w += keep
            if not keep:
                self.h[r, s] = self.h[r, s] & UNLISTED_MASK
        for k in range(n_act, n_list):
            self.active[r, w] = self.active[r, k]
            w += 1
        return w

    @ti.func
    def unlist(self, r, n_act):
        """The avalanche stopped: its last list's sites are unlisted."""
        for k in range(n_act):
            s = self.active[r, k]
            self.h[r, s] = self.h[r, s] & UNLISTED_MASK

    @ti.func
    def close_record(self, r, g, slot, av: ti.template(), out32: ti.template(), out64: ti.template()):
        """Clear the avalanche's scratch (without maps, the TOPPLED flags), store its record."""
        av.slope_grains = av.grains_moved - 2 * av.diffusion_topplings  # moved by rule (ii)
        self.n_toppled[r] = av.size
        self.n_rows[r] = av.length
        if ti.static(not self.capture):
            if av.size < self.toppled_cap:
                for k in range(av.size):
                    x = self.toppled[r, k]
                    self.h[r, x] = self.h[r, x] & UNTOPPLED_MASK
            elif ti.static(self.row_spans):  # the list ran full: clear the rows' toppled spans
                for i in range(av.length):
                    for j in range(self.row_first[r, i], self.row_last[r, i] + 1):
                        x = i * self.W + j
                        self.h[r, x] = self.h[r, x] & UNTOPPLED_MASK
            else:  # the list ran full: clear the avalanche's rows
                for x in range(av.length * self.W):
                    self.h[r, x] = self.h[r, x] & UNTOPPLED_MASK
        for i in range(av.length):  # every toppled row is < length
            self.row_count[r, i] = 0
            if ti.static(self.row_spans):
                self.row_first[r, i] = self.W
                self.row_last[r, i] = -1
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
        over = 0
        while n_act > 0:
            t1 = av.duration + 1
            n_top = self.decide(r, n_act, rng.step_key(grain_k, av.duration), p, disorder, rule_i, av)
            if n_top == 0:
                break
            over |= self.apply_moves(r, n_top)
            n_list = self.mark_affected(r, n_top, n_act, t1, p)
            n_act = self.keep_candidates(r, n_act, n_list, t1, p)
            av.duration += 1
        self.unlist(r, n_act)
        self.close_record(r, g, slot, av, out32, out64)
        return over

    @ti.func
    def save_state(self, r, saved_h: ti.template(), saved_rows: ti.template(), saved_loose: ti.template()):
        """Copy replica r's state (what `EngineBase.state` returns while it leads) to the
        host arrays `saved_h` (heights), `saved_rows` (totals, then the grains driven) and
        `saved_loose` (held thresholds).  Only an engine built to run ahead copies (at every
        share's end, plain calls too)."""
        if ti.static(self.ahead):
            for s in range(self.N):
                saved_h[r, s] = self.h[r, s]
                if ti.static(self.held):
                    saved_loose[r, s] = self.loose[r, s]
            for col in ti.static(range(TOTALS_STRIDE)):
                saved_rows[r, col] = self.totals[r, col]
            saved_rows[r, TOTALS_STRIDE] = self.grain_index[r]

    @ti.kernel
    def run_batch(self, counts: CallCounts, saved_h: SavedHeights, saved_rows: SavedRows,
                  saved_loose: SavedLoose, seed: ti.u64, mu0_threshold: ti.i64, hc: ti.i32, sigma_c: ti.i32, sigma_1: ti.i32,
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
                        self.save_state(r, saved_h, saved_rows, saved_loose)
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
    compile_keeps_state = True  # `_compile` drives zero grains

    def toppling_map(self) -> np.ndarray:
        self._refuse_lead("toppling_map")
        if not self._ws.capture:
            raise RuntimeError("toppling_map: the fast engine keeps toppling counts only when built with "
                               "capture_largest=True (maps)")
        return super().toppling_map()

    def _compile(self) -> None:
        self._call(0, 0, -1, record_buffers(self.replicas, 1), 0)  # zero grains: compiles only

    def _wants_huge_pages(self) -> bool:
        return not runtime.is_gpu() and self.config.sites >= HUGE_PAGE_SITES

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
