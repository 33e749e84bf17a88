"""The fast engine: candidate lists, one kernel call per batch of grains.

Each replica's avalanches run serially inside the kernel (the outermost,
parallel loop runs over replicas).  A step visits only the candidate sites
that could topple ("active" sites), which MODEL.md allows because it equals
the dense sweep; `taichi_slides.dense` is that sweep, and the tests compare
the two bit for bit.

Why the active list is exact: a candidate that cannot topple (h < hc and both
slopes < sigma_c) keeps that property until its own height or a downward
neighbour's height changes, and such a change makes it affected, which puts
it back on the list.  So active(t+1) = {s in active(t) or affected at t+1 :
still a candidate and could topple}.
"""

import time

import numpy as np
import taichi as ti

from . import rng, runtime
from .config import ConfigError, ModelConfig
from .lattice import BOTTOM_SINK, build_neighbours
from .rules import DISORDER_GLOBAL, DISORDER_SITE, decide, is_unstable, slope_possible
from .schema import (AVALANCHE, AVALANCHE_FIELDS, GRAIN, RECORD_FIELDS, RECORD_INDEX, TOTAL_FIELDS,
                     TOTAL_INDEX, TOTAL_SOURCES, concat_records, records_from_raw, totals_from_rows,
                     totals_to_rows)
from .state import INIT_KINDS, POOL, check_grains, check_heights, random_heights

# The CPU backend hands a range-for to its threads in chunks of about 512
# iterations, so a loop over R replicas alone runs on one thread.  Padding the
# replica loop to (R, 512), with only k == 0 working, spreads replicas over the
# threads (checked by scripts/bench.py).  GPU threads need no padding.
CPU_REPLICA_PAD = 512
NO_STAMP = -1
# Each replica's scalars (clock, counters, totals) fill whole 128-byte blocks:
# replicas on different threads then never write to one cache line (false sharing).
REPLICA_BLOCK_BYTES = 128
TOTALS_STRIDE = 16  # i64 columns per replica row of `totals` (len(TOTAL_FIELDS) used)
assert len(TOTAL_FIELDS) <= TOTALS_STRIDE

# What one avalanche measured (schema.AVALANCHE_FIELDS), handed to `finish_record`.
Avalanche = ti.types.struct(**{name: ti.i64 for name in AVALANCHE_FIELDS})


class SharedFields:
    """Fields both engines own, with the same names and meanings."""

    def allocate_shared(self, replicas: int, L: int, W: int, batch: int, capture: bool, check: bool):
        n = L * W
        self.R, self.L, self.W, self.N, self.G = replicas, L, W, n, batch
        self.capture, self.check = capture, check
        self.pad = 1 if runtime.is_gpu() else CPU_REPLICA_PAD
        self.down_left = ti.field(ti.i32, shape=n)    # site index, or a sink code (< 0)
        self.down_right = ti.field(ti.i32, shape=n)
        self.up_a = ti.field(ti.i32, shape=n)         # feeding site, or -1
        self.up_b = ti.field(ti.i32, shape=n)
        self.row = ti.field(ti.i32, shape=n)          # row index i of each site
        self.h = ti.field(ti.i32, shape=(replicas, n))          # height h(i, j)
        self.count = ti.field(ti.i32, shape=(replicas, n))      # topplings of the site in the last avalanche
        self.last_affected = ti.field(ti.i64, shape=(replicas, n))  # clock stamp when last affected
        self.replica_scalars = []               # (field, bytes), placed by place_replica_scalars
        self.clock = self.replica_scalar(ti.i64)        # internal-time stamp, grows across avalanches
        self.grain_index = self.replica_scalar(ti.i64)  # grains driven so far: the RNG counter
        self.totals = ti.field(ti.i64, shape=(replicas, TOTALS_STRIDE))  # 64-bit running totals
        self.rec = ti.field(ti.i64, shape=(replicas, batch, len(RECORD_FIELDS)))  # records of the batch
        self.content = ti.field(ti.i64, shape=(replicas, batch if check else 1))  # grains on the lattice after each record
        self.best_map = ti.field(ti.i32, shape=(replicas, n if capture else 1))  # counts of the largest avalanche
        self.best_size = self.replica_scalar(ti.i64)    # size of the largest avalanche so far
        self.best_grain = self.replica_scalar(ti.i64)   # ... and its grain index

    def replica_scalar(self, dtype):
        """A field with one value per replica; placed later, with the others."""
        f = ti.field(dtype)
        self.replica_scalars.append((f, 8 if dtype in (ti.i64, ti.u64, ti.f64) else 4))
        return f

    def place_replica_scalars(self) -> None:
        """Place the per-replica scalar fields together (one struct per replica), padded."""
        size = sum(nbytes for _, nbytes in self.replica_scalars)
        pads = [ti.field(ti.i32) for _ in range((-size % REPLICA_BLOCK_BYTES) // 4)]
        ti.root.dense(ti.i, self.R).place(*(f for f, _ in self.replica_scalars), *pads)

    def load_neighbours(self, config: ModelConfig) -> None:
        nb = build_neighbours(config)
        for name in ("down_left", "down_right", "up_a", "up_b", "row"):
            getattr(self, name).from_numpy(getattr(nb, name))

    @ti.func
    def at_site(self, f: ti.template(), r, x):
        """f[r, x] for a site, 0 for a sink (x < 0)."""
        v = ti.cast(0, f.dtype)
        if x >= 0:
            v = f[r, x]
        return v

    @ti.func
    def height(self, r, x):
        """Height of site x; a sink reads 0."""
        return self.at_site(self.h, r, x)

    @ti.func
    def site_unstable(self, r, s, hc, sigma_c):
        h = self.h[r, s]
        u = ti.i32(h >= hc)
        if not u and slope_possible(h, sigma_c):  # rare: only then read the neighbours
            u = is_unstable(h, self.height(r, self.down_left[s]),
                            self.height(r, self.down_right[s]), hc, sigma_c)
        return u

    @ti.func
    def decide_site(self, r, s, step_k, hc, sigma_c, thr, disorder):
        """`rules.decide` for site s of replica r, with its neighbours read from the lattice."""
        h_s = self.h[r, s]
        # The neighbours matter only if rule (ii) can fire; otherwise any heights
        # >= 0 give the same decision, so pass non-sink zeros and skip the reads.
        h_l = 0
        h_r = 0
        l_sink = 0
        r_sink = 0
        same = 0
        if slope_possible(h_s, sigma_c):
            dl = self.down_left[s]
            dr = self.down_right[s]
            h_l = self.height(r, dl)
            h_r = self.height(r, dr)
            l_sink = ti.i32(dl < 0)
            r_sink = ti.i32(dr < 0)
            if ti.static(self.W == 1):  # one site below: only possible for W == 1
                same = ti.i32(dl == dr and dl >= 0)
        return decide(h_s, h_l, h_r, l_sink, r_sink, same, hc, sigma_c, thr, disorder, step_k, s)

    @ti.func
    def finish_record(self, r, g, av):
        """Store the record of grain g (an `Avalanche`) and add it to the running totals."""
        for name in ti.static(RECORD_FIELDS):
            self.rec[r, g, ti.static(RECORD_INDEX[name])] = av[name]
        # Plain read-modify-write, not `+=`: Taichi compiles `field[...] += v` to an
        # atomic (a `lock`ed instruction on x64) even inside the serial per-replica
        # loop, and each replica owns its row of every field.
        for name in ti.static(TOTAL_FIELDS):
            col = ti.static(TOTAL_INDEX[name])
            add = ti.i64(1)  # GRAIN
            if ti.static(TOTAL_SOURCES[name] == AVALANCHE):
                add = ti.i64(av.size > 0)
            elif ti.static(TOTAL_SOURCES[name] != GRAIN):
                add = av[TOTAL_SOURCES[name]]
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
        for r, s in self.h:
            self.count[r, s] = 0
            self.last_affected[r, s] = NO_STAMP
        for r in self.clock:
            self.clock[r] = 0
            self.best_size[r] = 0
            self.best_grain[r] = -1
        for r, s in self.best_map:
            self.best_map[r, s] = 0


@ti.data_oriented
class FastWorkspace(SharedFields):
    """Fields and kernels of the candidate-list engine (one compile per shape)."""

    def __init__(self, replicas: int, L: int, W: int, batch: int, capture: bool, check: bool):
        self.allocate_shared(replicas, L, W, batch, capture, check)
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
        self.place_replica_scalars()

    def reset(self) -> None:
        self.reset_stamps()
        self.n_toppled.fill(0)
        self.delta.fill(0)
        self.row_count.fill(0)

    @ti.func
    def push_if_unstable(self, r, y, nxt, n, hc, sigma_c):
        self.active[r, nxt, n] = y
        return n + self.site_unstable(r, y, hc, sigma_c)

    @ti.func
    def affect(self, r, y, T1, nxt, n, hc, sigma_c):
        """Mark y affected at T1 and list it if it could topple (once per site and step)."""
        if y >= 0:
            # branch-free: whether y was already affected in this step is unpredictable
            fresh = ti.i32(self.last_affected[r, y] != T1)
            self.last_affected[r, y] = T1
            self.active[r, nxt, n] = y
            n += fresh & self.site_unstable(r, y, hc, sigma_c)
        return n

    @ti.func
    def avalanche(self, r, g, seed, thr, hc, sigma_c, memory, disorder, column):
        for k in range(self.n_toppled[r]):  # clear the previous avalanche's map
            self.count[r, self.toppled[r, k]] = 0
        grain_k = rng.grain_key(seed, r, self.grain_index[r])
        landing = column
        if landing < 0:
            landing = rng.drive_column(grain_k, self.W)
        self.h[r, landing] = self.h[r, landing] + 1  # not `+=`: that is atomic (see finish_record)
        T0 = self.clock[r] + 1
        self.last_affected[r, landing] = T0
        n_act = 0
        n_act = self.push_if_unstable(r, landing, 0, n_act, hc, sigma_c)
        cur = 0
        t = 0
        size = 0
        mass = ti.i64(0)
        moved = ti.i64(0)
        out_bottom = ti.i64(0)
        out_side = ti.i64(0)
        diffusion = ti.i64(0)
        length = 0
        while n_act > 0:
            T = T0 + t
            step_k = rng.step_key(grain_k, t)
            # 1. every active candidate decides from the heights at time t
            #    (appends are branch-free: the outcome of a draw is unpredictable)
            n_top = 0
            for k in range(n_act):
                s = self.active[r, cur, k]
                to_left, to_right, d = self.decide_site(r, s, step_k, hc, sigma_c, thr, disorder)
                self.top_site[r, n_top] = s
                self.top_left[r, n_top] = to_left
                self.top_right[r, n_top] = to_right
                n_top += ti.i32(to_left + to_right > 0)
                diffusion += d  # the slope grains follow at the end: moved - 2 * diffusion
            if n_top == 0:
                break
            # 2. all moves are applied at once; `delta` collects each site's net
            #    change of this step (it is all zero between steps)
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
                        out_bottom += got
                    else:
                        out_side += got
                c = self.count[r, s] + 1
                self.count[r, s] = c
                first = ti.i32(c == 1)  # first toppling of s in this avalanche (branch-free)
                self.toppled[r, size] = s
                size += first
                length = ti.max(length, first * (self.row[s] + 1))
                moved += sent
            mass += n_top
            # 3. sites whose height changed, and the sites they feed from, are affected.
            #    Only topplers and their downward neighbours can change; clearing
            #    `delta` on the first visit also skips repeats of a site.
            T1 = T + 1
            nxt = 1 - cur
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
                            n_next = self.affect(r, x, T1, nxt, n_next, hc, sigma_c)
                            n_next = self.affect(r, self.up_a[x], T1, nxt, n_next, hc, sigma_c)
                            n_next = self.affect(r, self.up_b[x], T1, nxt, n_next, hc, sigma_c)
            # 4. unaffected active sites stay active while their memory lasts; their
            #    heights and downward neighbours did not change, so they still could topple
            for k in range(n_act):
                s = self.active[r, cur, k]
                a = self.last_affected[r, s]
                self.active[r, nxt, n_next] = s
                n_next += ti.i32(a != T1 and T1 - a < memory)  # branch-free append
            cur = nxt
            n_act = n_next
            t += 1
        slope = moved - 2 * diffusion  # grains moved by rule (ii)
        self.clock[r] = T0 + t + 1
        self.n_toppled[r] = size
        width = 0
        for k in range(size):
            i = self.row[self.toppled[r, k]]
            c = self.row_count[r, i] + 1
            self.row_count[r, i] = c
            width = ti.max(width, c)
        for k in range(size):
            self.row_count[r, self.row[self.toppled[r, k]]] = 0
        self.capture_if_largest(r, size)
        self.finish_record(r, g, Avalanche(
            duration=t, size=size, mass=mass, grains_moved=moved, outflow_bottom=out_bottom,
            outflow_side=out_side, length=length, width=width, diffusion_topplings=diffusion,
            slope_grains=slope))

    @ti.kernel
    def run_batch(self, n: ti.i32, seed: ti.u64, thr: ti.i64, hc: ti.i32, sigma_c: ti.i32,
                  memory: ti.i64, disorder: ti.i32, column: ti.i32):
        for r, pad in ti.ndrange(self.R, self.pad):
            if pad == 0:
                for g in range(n):
                    self.avalanche(r, g, seed, thr, hc, sigma_c, memory, disorder, column)


class Engine:
    """Drive and relax grains on `replicas` independent lattices.

    >>> eng = FastEngine(ModelConfig(L=64, mu0=0.7), replicas=2, seed=1)
    >>> eng.initialize("random"); records = eng.run(10_000)
    """

    name = "fast"
    workspace_class = FastWorkspace

    def __init__(self, config: ModelConfig, replicas: int = 1, seed: int = 0, batch: int = 4096,
                 capture_largest: bool = False, check_conservation: bool = False):
        runtime.ensure_initialized()
        if not isinstance(config, ModelConfig):
            raise TypeError("config must be a ModelConfig")
        if not (isinstance(replicas, int) and 1 <= replicas <= 1 << 20):
            raise ConfigError(f"replicas must be in 1 .. {1 << 20}, got {replicas!r}")
        if not (isinstance(seed, (int, np.integer)) and 0 <= seed < 2**64):
            raise ConfigError(f"seed must be an integer in 0 .. 2**64-1, got {seed!r}")
        if not (isinstance(batch, int) and 1 <= batch <= 1 << 20):
            raise ConfigError(f"batch must be in 1 .. {1 << 20}, got {batch!r}")
        self.config, self.replicas, self.seed, self.batch = config, replicas, int(seed), batch
        self._key = (self.workspace_class.__name__, replicas, config.L, config.W, batch,
                     bool(capture_largest), bool(check_conservation))
        start = time.perf_counter()
        self._ws = POOL.acquire(self._key, lambda: self.workspace_class(
            replicas, config.L, config.W, batch, bool(capture_largest), bool(check_conservation)))
        self._ws.load_neighbours(config)
        self._ws.reset()
        self.setup_seconds = time.perf_counter() - start
        start = time.perf_counter()
        self._run_chunk(0, -1)  # compiles the kernels (once per workspace) and does nothing else
        self.compile_seconds = time.perf_counter() - start
        self._content_parts: list[np.ndarray] = []
        self.set_state()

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
    def set_state(self, heights=None, grains=None, totals=None) -> None:
        """Load heights (replicas, L, W) or (L, W); None means an empty lattice."""
        cfg = self.config
        h = np.zeros((self.replicas, cfg.L, cfg.W), np.int32) if heights is None \
            else check_heights(heights, cfg, self.replicas)
        self._ws.h.from_numpy(h.reshape(self.replicas, cfg.sites))
        self._ws.grain_index.from_numpy(check_grains(grains, self.replicas))
        self._ws.totals.from_numpy(totals_to_rows(totals, self.replicas, TOTALS_STRIDE))
        self._ws.reset()

    def initialize(self, kind: str = "empty") -> None:
        if kind not in INIT_KINDS:
            raise ConfigError(f"init must be one of {', '.join(INIT_KINDS)}, got {kind!r}")
        self.set_state(None if kind == "empty" else random_heights(self.config, self.replicas, self.seed))

    def heights(self) -> np.ndarray:
        return self._ws.h.to_numpy().reshape(self.replicas, self.config.L, self.config.W)

    def grains(self) -> np.ndarray:
        return self._ws.grain_index.to_numpy()

    def totals(self) -> dict[str, np.ndarray]:
        return totals_from_rows(self._ws.totals.to_numpy())

    def state(self) -> dict:
        return {"heights": self.heights(), "grains": self.grains(), "totals": self.totals()}

    def toppling_map(self) -> np.ndarray:
        """Per-site topplings of each replica's most recent grain, (replicas, L, W)."""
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

    # --- running ------------------------------------------------------------
    def run(self, grains: int, column: int | None = None, progress=None,
            should_stop=None) -> dict[str, np.ndarray]:
        """Drive `grains` grains per replica; returns their records, (replicas, grains) each.

        column: drop every grain on this column of row 0 (hand-worked tests)
        instead of a random one.  progress: callable(n_done) after each batch.
        should_stop: callable checked between batches; when it says True the run
        ends early and returns the records of the grains driven so far.
        """
        if not (isinstance(grains, (int, np.integer)) and grains >= 0):
            raise ConfigError(f"grains must be an integer >= 0, got {grains!r}")
        if column is not None and not (0 <= column < self.config.W):
            raise ConfigError(f"column must be in 0 .. {self.config.W - 1}, got {column}")
        parts = []
        done = 0
        while done < grains and not (should_stop is not None and should_stop()):
            n = int(min(self.batch, grains - done))
            self._run_chunk(n, -1 if column is None else int(column))
            raw = self._ws.rec.to_numpy()[:, :n]
            if self._ws.check:
                self._content_parts.append(self._ws.content.to_numpy()[:, :n])
            parts.append(records_from_raw(raw))
            done += n
            if progress is not None:
                progress(n)
        return concat_records(parts, self.replicas)

    def _kernel_args(self, column: int):
        c = self.config
        disorder = DISORDER_GLOBAL if c.disorder == "global" else DISORDER_SITE
        return (self.seed, c.mu0_threshold, c.hc, c.sigma_c, c.memory_steps, disorder, column)

    def _run_chunk(self, n: int, column: int) -> None:
        self._ws.run_batch(n, *self._kernel_args(column))


FastEngine = Engine
