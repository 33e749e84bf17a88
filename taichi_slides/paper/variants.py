"""VARIANT READINGS of the paper's rules: a study tool of the reproduction.

This is NOT the project's engine.  The project's reading of the rules is
MODEL.md, implemented once in `taichi_slides.rules` and run by
`taichi_slides.engine`.  This stepper exists to measure how other plausible
readings of the paper's text move the exponents.  With every switch at
"model" it reproduces `FastEngine` bit for bit (same random streams, same
records; `tests/test_variants.py`), so a difference it shows comes from the
switch alone.  Each decision still goes through `rules.decide`.

Switches (compiled in):

rule_order
    "model"        rule (ii) works on the local view after rule (i) (MODEL.md)
    "slope_first"  rule (ii) works on the heights at time t, before rule (i);
                   the grains of both rules are sent together
affected (which sites become candidates when heights change)
    "model"        the site's own height or a downward neighbour's height changed
                   (net change; docs/MODEL.md, "Decision (net change)")
    "own"          only a change of the site's own height
    "gross"        the site, or a downward neighbour, sent or received a grain
                   (a site that sends and receives the same number counts)
stop
    "model"        the first step in which no candidate topples (MODEL.md)
    "stable"       only when no candidate could topple any more (h < hc and both
                   slopes < sigma_c): a rejected draw waits for the next step

Only memory = inf.  Records: the eight observables of MODEL.md, with
`duration` counting the steps in which something toppled.
"""

import numpy as np
import taichi as ti

from taichi_slides import rng, runtime
from taichi_slides.config import ConfigError, ModelConfig
from taichi_slides.lattice import BOTTOM_SINK, build_neighbours
from taichi_slides.rules import RULE_I_DRAWN, Neighbourhood, decide, is_unstable
from taichi_slides.state import random_heights
from taichi_slides.workspace import CPU_REPLICA_PAD

# The parameters rules.decide reads (the engines pass their RunParams struct).
Params = ti.types.struct(mu0_threshold=ti.i64, hc=ti.i32, sigma_c=ti.i32)

SWITCHES = {"rule_order": ("model", "slope_first"), "affected": ("model", "own", "gross"),
            "stop": ("model", "stable")}
FIELDS = ("duration", "size", "mass", "grains_moved", "outflow_bottom", "outflow_side", "length", "width")
NEVER = 1 << 30          # a critical slope no height reaches: rule (ii) off
STEP_CAP = 1 << 22       # stop = "stable" at mu0 = 0 could wait forever on h >= hc


def variant_name(rule_order="model", affected="model", stop="model") -> str:
    parts = [f"{k}={v}" for k, v in (("rule_order", rule_order), ("affected", affected), ("stop", stop))
             if v != "model"]
    return ",".join(parts) or "model"


@ti.data_oriented
class _Workspace:
    def __init__(self, cfg: ModelConfig, replicas: int, batch: int, rule_order: str, affected: str,
                 stop: str):
        n = cfg.sites
        self.R, self.N, self.W, self.G = replicas, n, cfg.W, batch
        self.slope_first = rule_order == "slope_first"
        self.affected = affected
        self.wait = stop == "stable"
        self.pad = 1 if runtime.is_gpu() else CPU_REPLICA_PAD
        self.down_left = ti.field(ti.i32, n)   # site, or a sink code (< 0)
        self.down_right = ti.field(ti.i32, n)
        self.up_a = ti.field(ti.i32, n)        # feeding site, or -1
        self.up_b = ti.field(ti.i32, n)
        self.row = ti.field(ti.i32, n)
        self.h = ti.field(ti.i32, (replicas, n))           # heights
        self.cand = ti.field(ti.i64, (replicas, n))        # stamp: candidate since (>= T0: in this avalanche)
        self.seen = ti.field(ti.i64, (replicas, n))        # stamp: re-checked in this step
        self.delta = ti.field(ti.i32, (replicas, n))       # net change in this step (0 between steps)
        self.touched = ti.field(ti.i64, (replicas, n))     # stamp: sent or received in this step
        self.count = ti.field(ti.i32, (replicas, n))       # topplings in this avalanche
        self.active = ti.field(ti.i32, (replicas, 2, n + 1))  # candidates that could topple
        self.top_site = ti.field(ti.i32, (replicas, n + 1))
        self.top_left = ti.field(ti.i32, (replicas, n + 1))
        self.top_right = ti.field(ti.i32, (replicas, n + 1))
        self.toppled = ti.field(ti.i32, (replicas, n + 1))   # distinct toppled sites
        self.n_toppled = ti.field(ti.i32, replicas)
        self.row_count = ti.field(ti.i32, (replicas, cfg.L))
        self.clock = ti.field(ti.i64, replicas)
        self.grain_index = ti.field(ti.i64, replicas)
        self.rec = ti.field(ti.i64, (replicas, batch, len(FIELDS)))

    def reset(self, cfg: ModelConfig) -> None:
        """Neighbour tables of cfg, no stamps, grain counter 0 (a reused workspace starts clean)."""
        nb = build_neighbours(cfg)
        for name in ("down_left", "down_right", "up_a", "up_b", "row"):
            getattr(self, name).from_numpy(getattr(nb, name))
        for f in (self.cand, self.seen, self.touched):
            f.fill(-1)
        for f in (self.delta, self.count, self.n_toppled, self.row_count, self.clock, self.grain_index):
            f.fill(0)

    @ti.func
    def height(self, r, x):
        v = 0
        if x >= 0:
            v = self.h[r, x]
        return v

    @ti.func
    def unstable(self, r, s, hc, sigma_c):
        return is_unstable(self.h[r, s], self.height(r, self.down_left[s]),
                           self.height(r, self.down_right[s]), hc, sigma_c)

    @ti.func
    def decide_site(self, r, s, step_k, p: ti.template(), disorder: ti.template()):
        dl = self.down_left[s]
        dr = self.down_right[s]
        view = Neighbourhood(h=self.h[r, s], h_left=self.height(r, dl), h_right=self.height(r, dr),
                             left_is_sink=ti.i32(dl < 0), right_is_sink=ti.i32(dr < 0),
                             same_site=ti.i32(dl == dr and dl >= 0))
        to_left, to_right, d = decide(view, p, disorder, RULE_I_DRAWN, step_k, s)  # always drawn: switches vary p
        if ti.static(self.slope_first):
            # rule (ii) alone on the heights at t (no diffusion: threshold 0), then rule (i)
            # alone (no slope rule: a critical slope never reached), from the same draws
            sl, sr, _ = decide(view, Params(mu0_threshold=0, hc=p.hc, sigma_c=p.sigma_c), disorder, RULE_I_DRAWN,
                               step_k, s)
            _, _, d2 = decide(view, Params(mu0_threshold=p.mu0_threshold, hc=p.hc, sigma_c=NEVER), disorder,
                              RULE_I_DRAWN, step_k, s)
            to_left, to_right, d = sl + d2, sr + d2, d2
        return to_left, to_right, d

    @ti.func
    def recheck(self, r, y, T0, T1, nxt, n, hc, sigma_c):
        """List candidate y for the next step if it could topple (once per step)."""
        if y >= 0:
            if self.cand[r, y] >= T0 and self.seen[r, y] != T1:
                self.seen[r, y] = T1
                self.active[r, nxt, n] = y
                n += self.unstable(r, y, hc, sigma_c)
        return n

    @ti.func
    def avalanche(self, r, g, seed, p: ti.template(), disorder: ti.template()):
        hc, sigma_c = p.hc, p.sigma_c
        for k in range(self.n_toppled[r]):
            self.count[r, self.toppled[r, k]] = 0
        grain_k = rng.grain_key(seed, r, self.grain_index[r])
        landing = rng.drive_column(grain_k, self.W)
        self.h[r, landing] = self.h[r, landing] + 1
        T0 = self.clock[r] + 1
        self.cand[r, landing] = T0
        self.active[r, 0, 0] = landing
        n_act = self.unstable(r, landing, hc, sigma_c)
        cur = 0
        t = 0
        steps = 0
        size = 0
        mass = ti.i64(0)
        moved = ti.i64(0)
        out_bottom = ti.i64(0)
        out_side = ti.i64(0)
        length = 0
        while n_act > 0 and t < STEP_CAP:
            T1 = T0 + t + 1
            step_k = rng.step_key(grain_k, t)
            n_top = 0
            for k in range(n_act):
                s = self.active[r, cur, k]
                to_left, to_right, d = self.decide_site(r, s, step_k, p, disorder)
                self.top_site[r, n_top] = s
                self.top_left[r, n_top] = to_left
                self.top_right[r, n_top] = to_right
                n_top += ti.i32(to_left + to_right > 0)
            if n_top == 0 and not ti.static(self.wait):
                break
            for k in range(n_top):
                s = self.top_site[r, k]
                sent = self.top_left[r, k] + self.top_right[r, k]
                self.h[r, s] = self.h[r, s] - sent
                self.delta[r, s] = self.delta[r, s] - sent
                self.touched[r, s] = T1
                for side in ti.static(range(2)):
                    x = self.down_left[s] if side == 0 else self.down_right[s]
                    got = self.top_left[r, k] if side == 0 else self.top_right[r, k]
                    if x >= 0:
                        self.h[r, x] = self.h[r, x] + got
                        self.delta[r, x] = self.delta[r, x] + got
                        if got > 0:
                            self.touched[r, x] = T1
                    elif x == BOTTOM_SINK:
                        out_bottom += got
                    else:
                        out_side += got
                c = self.count[r, s] + 1
                self.count[r, s] = c
                first = ti.i32(c == 1)
                self.toppled[r, size] = s
                size += first
                length = ti.max(length, first * (self.row[s] + 1))
                moved += sent
            mass += n_top
            steps += ti.i32(n_top > 0)
            nxt = 1 - cur
            n_next = 0
            for k in range(n_top):
                s = self.top_site[r, k]
                for side in range(3):
                    x = s
                    if side == 1:
                        x = self.down_left[s]
                    elif side == 2:
                        x = self.down_right[s]
                    if x >= 0:
                        changed = self.delta[r, x] != 0
                        if ti.static(self.affected == "gross"):
                            changed = self.touched[r, x] == T1
                            self.touched[r, x] = -1  # each site once
                        self.delta[r, x] = 0  # each site once (and all zero between steps)
                        if changed:
                            self.cand[r, x] = T1  # its own height changed: affected in every reading
                            if ti.static(self.affected != "own"):
                                for u in ti.static(range(2)):
                                    y = self.up_a[x] if u == 0 else self.up_b[x]
                                    if y >= 0:
                                        self.cand[r, y] = T1
                            # whatever became a candidate, every candidate whose own or
                            # downward neighbour's height changed may have become (un)stable
                            n_next = self.recheck(r, x, T0, T1, nxt, n_next, hc, sigma_c)
                            n_next = self.recheck(r, self.up_a[x], T0, T1, nxt, n_next, hc, sigma_c)
                            n_next = self.recheck(r, self.up_b[x], T0, T1, nxt, n_next, hc, sigma_c)
            for k in range(n_act):  # untouched active sites could still topple
                s = self.active[r, cur, k]
                self.active[r, nxt, n_next] = s
                n_next += ti.i32(self.seen[r, s] != T1)
            cur = nxt
            n_act = n_next
            t += 1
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
        values = (steps, size, mass, moved, out_bottom, out_side, length, width)
        for f in ti.static(range(len(FIELDS))):
            self.rec[r, g, f] = ti.i64(values[f])
        self.grain_index[r] = self.grain_index[r] + 1

    @ti.kernel
    def run_batch(self, n: ti.i32, seed: ti.u64, thr: ti.i64, hc: ti.i32, sigma_c: ti.i32,
                  disorder: ti.template()):
        for r, pad in ti.ndrange(self.R, self.pad):
            if pad == 0:
                p = Params(mu0_threshold=thr, hc=hc, sigma_c=sigma_c)
                for g in range(n):
                    self.avalanche(r, g, seed, p, disorder)


_WORKSPACES: dict = {}


class VariantEngine:
    """The FastEngine interface the study needs: initialize("random"), run(grains), heights()."""

    def __init__(self, config: ModelConfig, replicas: int = 1, seed: int = 0, batch: int = 4096,
                 rule_order: str = "model", affected: str = "model", stop: str = "model"):
        runtime.ensure_initialized()
        for key, value in (("rule_order", rule_order), ("affected", affected), ("stop", stop)):
            if value not in SWITCHES[key]:
                raise ConfigError(f"{key} must be one of {', '.join(SWITCHES[key])}, got {value!r}")
        if config.memory != "inf":
            raise ConfigError(f"memory must be inf for the variant stepper, got {config.memory!r}")
        self.config, self.replicas, self.seed, self.batch = config, replicas, int(seed), batch
        self.name = variant_name(rule_order, affected, stop)
        key = (runtime.generation(), config.L, config.W, replicas, batch, rule_order, affected, stop)
        if key not in _WORKSPACES:  # a workspace compiles once per shape and switch set
            _WORKSPACES[key] = _Workspace(config, replicas, batch, rule_order, affected, stop)
        self._ws = _WORKSPACES[key]
        self._ws.reset(config)

    def initialize(self, kind: str = "random") -> None:
        h = np.zeros((self.replicas, self.config.L, self.config.W), np.int32) if kind == "empty" \
            else random_heights(self.config, self.replicas, self.seed)
        self._ws.h.from_numpy(h.reshape(self.replicas, -1))

    def heights(self) -> np.ndarray:
        return self._ws.h.to_numpy().reshape(self.replicas, self.config.L, self.config.W)

    def run(self, grains: int) -> dict[str, np.ndarray]:
        c = self.config
        parts = []
        done = 0
        while done < grains:
            n = min(self.batch, grains - done)
            self._ws.run_batch(n, self.seed, c.mu0_threshold, c.hc, c.sigma_c, c.disorder)
            parts.append(self._ws.rec.to_numpy()[:, :n])
            done += n
        raw = np.concatenate(parts, axis=1) if parts else np.zeros((self.replicas, 0, len(FIELDS)), np.int64)
        return {name: raw[:, :, k] for k, name in enumerate(FIELDS)}
