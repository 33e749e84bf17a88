"""Taichi fields and per-site functions that both engines own, and the workspace pool.

A workspace is one `@ti.data_oriented` object holding every field of an
engine, created in `__init__`; its kernels compile once per object and shape.
`Workspace` has what both engines share (the lattice by arithmetic, heights,
per-replica scalars, totals, the largest avalanche's map); stamps and counts are
each engine's own;
`engine.FastWorkspace` and `dense.DenseWorkspace` add their own fields and
kernels.  Every ti.func takes the run's parameters as one `RunParams` struct,
and every kernel takes the disorder kind as a compile-time switch.

Field shapes: per replica and site (R, L*W), per replica (R,).  The lattice has no
tables: `neighbour` computes a site's neighbours from its index (docs/MODEL.md, "Lattice"),
with L, W and the sides compiled in.
"""

import numpy as np
import taichi as ti

from . import runtime
from .lattice import BOTTOM_SINK, NO_SITE, SIDE_SINK
from .rules import (KEEP_THRESHOLD, RULE_SLOPE_HELD, Neighbourhood, decide, is_unstable, kernel_rule,
                    slope_possible, topple_held)
from .schema import (AVALANCHE, AVALANCHE_FIELDS, GRAIN, RECORD_DTYPES, RECORD_FIELDS, RECORD_ROW,
                     TOTAL_FIELDS, TOTAL_INDEX, TOTAL_SOURCES)

# The CPU backend hands a range-for to its threads in chunks of about 512
# iterations, so a loop over R replicas alone runs on one thread.  Padding the
# replica loop to (R, 512), with only k == 0 working, spreads replicas over the
# threads (checked by scripts/bench.py).  GPU threads need no padding.
CPU_REPLICA_PAD = 512
# Each replica's scalars (clock, counters, totals) fill whole 128-byte blocks:
# replicas on different threads then never write to one cache line (false sharing).
REPLICA_BLOCK_BYTES = 128
TOTALS_STRIDE = 16  # i64 columns per replica row of `totals` (len(TOTAL_FIELDS) used)
assert len(TOTAL_FIELDS) <= TOTALS_STRIDE

# The host buffers the kernels write records into (schema.record_buffers).
# A call's grain counts, one column per replica: rows CALL_ROWS (one array, not four: each
# array argument costs a few microseconds of Taichi's Python per call).
CallCounts = ti.types.ndarray(dtype=ti.i32, ndim=2)
CALL_ROWS = ("need", "cap", "first", "done", "overflow")  # overflow: see engine.HEIGHT_LIMIT
# The state kept while replicas run ahead (host arrays, `EngineBase._saved`): heights
# (R, N), and per replica the totals' row then the grains driven (R, TOTALS_STRIDE + 1).
SavedHeights = ti.types.ndarray(dtype=ti.i32, ndim=2)
SavedRows = ti.types.ndarray(dtype=ti.i64, ndim=2)
SavedLoose = ti.types.ndarray(dtype=ti.u8, ndim=2)  # held thresholds (a stub without them)
RecordBuffer32 = ti.types.ndarray(dtype=ti.i32, ndim=3)
RecordBuffer64 = ti.types.ndarray(dtype=ti.i64, ndim=3)
RECORD_IS_INT32 = {name: RECORD_DTYPES[name] is np.int32 for name in RECORD_FIELDS}

# The run's parameters (ModelConfig's values as the kernels use them), handed to
# every ti.func as one struct.  Kernels take them as scalar arguments, in this
# order, and build the struct once with `run_params_struct`: a struct kernel
# argument is re-read from memory in the inner loops (13 % slower, measured).
# (rules.kernel_rule says what each model puts in mu0_threshold, hc, sigma_c and sigma_1.)
RunParams = ti.types.struct(
    seed=ti.u64,           # the run's seed
    mu0_threshold=ti.i64,  # draw 0 succeeds iff a 32-bit uniform k < mu0_threshold (scsm: p's threshold)
    hc=ti.i32,             # critical height of rule (i)
    sigma_c=ti.i32,        # critical slope (scsm: the firm one)
    sigma_1=ti.i32,        # the smallest critical slope (tadic: sigma_c; scsm: the loose one)
    memory=ti.i64,         # correlation time t_c in steps (inf: 2**62)
    column=ti.i32)         # drop every grain on this column; -1: a random column per grain

_TI_INT = {"int32": ti.i32, "int64": ti.i64}
# What one avalanche measured (schema.AVALANCHE_FIELDS); record quantities keep
# their schema dtype, the two totals-only sums are 64-bit.
AVALANCHE_TYPES = {name: _TI_INT[RECORD_DTYPES[name].__name__] if name in RECORD_DTYPES else ti.i64
                   for name in AVALANCHE_FIELDS}
Avalanche = ti.types.struct(**AVALANCHE_TYPES)


def run_params(config, seed: int, column: int = -1, reference: bool = False) -> tuple:
    """The kernel arguments of `RunParams` for a ModelConfig, in field order (reference:
    the dense stepper's, `rules.kernel_rule`)."""
    rule = kernel_rule(config, reference)
    return (seed, rule.threshold, rule.hc, rule.sigma_c, rule.sigma_1, config.memory_steps, column)


@ti.func
def run_params_struct(seed: ti.u64, mu0_threshold: ti.i64, hc: ti.i32, sigma_c: ti.i32, sigma_1: ti.i32,
                      memory: ti.i64, column: ti.i32):
    return RunParams(seed=seed, mu0_threshold=mu0_threshold, hc=hc, sigma_c=sigma_c, sigma_1=sigma_1,
                     memory=memory, column=column)


@ti.data_oriented
class Workspace:
    """Fields both engines own, with the same names and meanings."""

    def __init__(self, replicas: int, L: int, W: int, batch: int, capture: bool, check: bool,
                 ahead: bool = False, periodic: bool = False, timed: bool = False, held: bool = False):
        n = L * W
        self.R, self.L, self.W, self.N, self.G = replicas, L, W, n, batch
        self.capture, self.check, self.ahead = capture, check, ahead
        self.periodic = periodic  # the sides, compiled into `neighbour`
        self.timed = timed        # finite memory (t_c < inf): the fast engine keeps stamps
        self.held = held          # scsm, redraw = toppling: each site holds its threshold
        self.pad = 1 if runtime.is_gpu() else CPU_REPLICA_PAD
        self.h = ti.field(ti.i32, shape=(replicas, n))          # height h(i, j)
        # held thresholds: 1 where the site's critical slope is the loose sigma_1, 0 the firm
        # sigma_2 (one byte per site; a stub without them)
        self.loose = ti.field(ti.u8, shape=(replicas, n if held else 1))
        self._replica_scalars = []              # (field, bytes), placed by place_replica_scalars
        self.clock = self.replica_scalar(ti.i64)        # internal-time stamp, grows across avalanches
        self.grain_index = self.replica_scalar(ti.i64)  # grains driven so far: the RNG counter
        self.totals = ti.field(ti.i64, shape=(replicas, TOTALS_STRIDE))  # running totals, TOTAL_INDEX
        self.content = ti.field(ti.i64, shape=(replicas, batch if check else 1))  # grains on the lattice after each record
        self.best_map = ti.field(ti.i32, shape=(replicas, n if capture else 1))  # counts of the largest avalanche
        self.best_size = self.replica_scalar(ti.i64)    # size of the largest avalanche so far
        self.best_grain = self.replica_scalar(ti.i64)   # ... and its grain index

    def replica_scalar(self, dtype):
        """A field with one value per replica; placed with the others by `place_replica_scalars`."""
        f = ti.field(dtype)
        self._replica_scalars.append((f, 8 if dtype in (ti.i64, ti.u64, ti.f64) else 4))
        return f

    def place_replica_scalars(self) -> None:
        """Place the per-replica scalar fields together (one struct per replica), padded.

        Called once at the end of each subclass's __init__, after its own scalars."""
        size = sum(nbytes for _, nbytes in self._replica_scalars)
        pads = [ti.field(ti.i32) for _ in range((-size % REPLICA_BLOCK_BYTES) // 4)]
        ti.root.dense(ti.i, self.R).place(*(f for f, _ in self._replica_scalars), *pads)

    def reset(self) -> None:
        """Forget the last avalanche and the largest one (the state is set separately)."""
        self.reset_stamps()

    @ti.func
    def reset_site_fields(self):
        """Clear the subclass's per-site bookkeeping (in `reset_stamps`)."""
        pass

    # --- the lattice, by arithmetic (docs/MODEL.md, "Lattice") ----------------
    @ti.func
    def row_of(self, s):
        return s // ti.static(self.W)  # W is a constant: a multiply and a shift

    @ti.func
    def column_site(self, row_start, jj, miss):
        """The site in column jj of the row that starts at row_start: jj wraps with periodic
        sides; past an open side it is `miss`."""
        W = ti.static(self.W)
        c = jj
        x = miss
        if ti.static(self.periodic):
            if c < 0:
                c += W
            elif c >= W:
                c -= W
            x = row_start + c
        elif 0 <= c < W:
            x = row_start + c
        return x

    @ti.func
    def neighbour_pair(self, s, below: ti.template()):
        """Site s's two downward (below) or upward neighbours, (left, right) / (up_a, up_b):
        row i +- 1, columns jl and jl + 1 with jl = j - 1 + (i odd) (the same for both
        directions).  A downward one may be BOTTOM_SINK (below row L-1, first) or SIDE_SINK
        (open sides); a missing upward one is NO_SITE."""
        W = ti.static(self.W)
        i = s // W
        j = s - i * W
        start = s - j + (W if ti.static(below) else -W)  # first site of the next (previous) row
        jl = j - 1 + (i & 1)
        miss = SIDE_SINK if ti.static(below) else NO_SITE
        a = self.column_site(start, jl, miss)
        b = self.column_site(start, jl + 1, miss)
        edge = (i == self.L - 1) if ti.static(below) else (i == 0)
        if edge:
            a = BOTTOM_SINK if ti.static(below) else NO_SITE
            b = a
        return a, b

    @ti.func
    def neighbour(self, s, below: ti.template(), side):
        """One of `neighbour_pair`: side 0 (left / up_a) or 1 (right / up_b)."""
        a, b = self.neighbour_pair(s, below)
        return a if side == 0 else b

    @ti.func
    def in_row(self, s, step):
        """The site `step` (-1 or +1) columns from s in its row: NO_SITE past an open side."""
        j = s - (s // ti.static(self.W)) * ti.static(self.W)
        return self.column_site(s - j, j + step, NO_SITE)

    # --- per-site functions -------------------------------------------------
    @ti.func
    def at_site(self, f: ti.template(), r, x):
        """f[r, x] for a site, 0 for a sink (x < 0)."""
        v = ti.cast(0, f.dtype)
        if x >= 0:
            v = f[r, x]
        return v

    @ti.func
    def level(self, r, s):
        """The height of site s >= 0 (the fast engine keeps flags in the high bits of h)."""
        return self.h[r, s]

    @ti.func
    def height(self, r, x):
        """Height of site x; a sink reads 0."""
        v = 0
        if x >= 0:
            v = self.level(r, x)
        return v

    @ti.func
    def threshold(self, r, s, p: ti.template()):
        """The smallest critical slope site s can have now: its held threshold, else p.sigma_1
        (the loose slope, or the one slope of the other rules)."""
        sigma = p.sigma_1
        if ti.static(self.held):
            sigma = ti.select(self.loose[r, s] != 0, p.sigma_1, p.sigma_c)
        return sigma

    @ti.func
    def site_unstable(self, r, s, p: ti.template()):
        h = self.level(r, s)
        u = ti.i32(h >= p.hc)
        if not u and slope_possible(h, p.sigma_1):  # rare: only then read the neighbours
            dl, dr = self.neighbour_pair(s, True)
            u = is_unstable(h, self.height(r, dl), self.height(r, dr), p.hc, self.threshold(r, s, p))
        return u

    @ti.func
    def decide_site(self, r, s, step_k, p: ti.template(), disorder: ti.template(), rule_i: ti.template()):
        """`rules.decide` (or `rules.topple_held`) for site s of replica r, with its neighbourhood
        read from the lattice: (to_left, to_right, d, loose_next).  loose_next is the threshold
        a held-threshold toppler draws (KEEP_THRESHOLD: none); the caller stores it."""
        # The neighbours matter only if rule (ii) can fire; otherwise any heights
        # >= 0 give the same decision, so pass non-sink zeros and skip the reads.
        view = Neighbourhood(h=self.level(r, s), h_left=0, h_right=0, left_is_sink=0, right_is_sink=0,
                             same_site=0)
        if slope_possible(view.h, p.sigma_1):
            dl, dr = self.neighbour_pair(s, True)
            view.h_left = self.height(r, dl)
            view.h_right = self.height(r, dr)
            view.left_is_sink = ti.i32(dl < 0)
            view.right_is_sink = ti.i32(dr < 0)
            if ti.static(self.W == 1):  # one site below: only possible for W == 1
                view.same_site = ti.i32(dl == dr and dl >= 0)
        to_left, to_right, d, loose_next = 0, 0, 0, KEEP_THRESHOLD
        if ti.static(rule_i == RULE_SLOPE_HELD):
            to_left, to_right, loose_next = topple_held(view, self.threshold(r, s, p), p, step_k, s)
        else:
            to_left, to_right, d = decide(view, p, disorder, rule_i, step_k, s)
        return to_left, to_right, d, loose_next

    @ti.func
    def hold_threshold(self, r, s, loose_next):
        """A held-threshold toppler keeps the threshold it drew (only its own decision reads it,
        so it may change while the others of the step still decide)."""
        if ti.static(self.held):
            if loose_next != KEEP_THRESHOLD:
                self.loose[r, s] = ti.u8(loose_next)

    # --- closing an avalanche -------------------------------------------------
    @ti.func
    def finish_record(self, r, g, slot, av: ti.template(), out32: ti.template(), out64: ti.template()):
        """Store the record of the call's grain g (an `Avalanche`) at column `slot` of the
        host buffers (schema.record_buffers, in their stored dtypes) and add it to the
        running totals."""
        for name in ti.static(RECORD_FIELDS):
            if ti.static(RECORD_IS_INT32[name]):
                out32[r, ti.static(RECORD_ROW[name]), slot] = av[name]
            else:
                out64[r, ti.static(RECORD_ROW[name]), slot] = av[name]
        # Plain read-modify-write, not `+=`: Taichi compiles `field[...] += v` to an
        # atomic (a `lock`ed instruction on x64) even inside the serial per-replica
        # loop, and each replica owns its row of every field.
        for name in ti.static(TOTAL_FIELDS):
            col = ti.static(TOTAL_INDEX[name])
            add = ti.i64(1)  # GRAIN
            if ti.static(TOTAL_SOURCES[name] == AVALANCHE):
                add = ti.i64(av.size > 0)
            elif ti.static(TOTAL_SOURCES[name] != GRAIN):
                add = ti.i64(av[TOTAL_SOURCES[name]])
            self.totals[r, col] = self.totals[r, col] + add
        if ti.static(self.check):
            total = ti.i64(0)
            for s in range(self.N):
                total += self.h[r, s]
            self.content[r, g] = total
        self.grain_index[r] = self.grain_index[r] + 1

    @ti.func
    def capture_if_largest(self, r, size):
        """Keep the toppling-count map of the largest avalanche since the last reset."""
        if ti.static(self.capture):
            if size > self.best_size[r]:
                for s in range(self.N):
                    self.best_map[r, s] = self.count[r, s]
                self.best_size[r] = size
                self.best_grain[r] = self.grain_index[r]

    @ti.kernel
    def reset_stamps(self):
        self.reset_site_fields()
        for r in self.clock:
            self.clock[r] = 0
            self.best_size[r] = 0
            self.best_grain[r] = -1
        for r, s in self.best_map:
            self.best_map[r, s] = 0


class WorkspacePool:
    """Reuses compiled workspaces of the same shape, one engine at a time.

    Kernels of a `@ti.data_oriented` object compile once per object; handing a
    released workspace to the next engine of the same shape skips that compile
    (tests and sweeps create many engines).  A workspace is never shared by
    two live engines.
    """

    def __init__(self):
        self._free: dict[tuple, list] = {}
        self._generation = -1

    def acquire(self, key: tuple, factory):
        if self._generation != runtime.generation():  # ti.init dropped every field
            self._free.clear()
            self._generation = runtime.generation()
        free = self._free.get(key)
        return free.pop() if free else factory()

    def release(self, key: tuple, workspace) -> None:
        if self._generation == runtime.generation():
            self._free.setdefault(key, []).append(workspace)


POOL = WorkspacePool()
