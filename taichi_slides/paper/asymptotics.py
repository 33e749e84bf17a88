"""The finite-size campaign behind `media/fss.md` (issue 19): which runs, at which sizes.

Nothing here runs or reads anything: `asymptotics_points(mode)` returns sweep points
(`taichi_slides.sweep.Point`), one simulate run each, and the reproduction runs them
through the sweep (resumable, files named by a hash of their configuration), so a
run started once is reused by every later call.

Three groups of runs, all open sides, hc = 2, sigma_c = 8, random start:
* ``fss``: mu0 = 1 (the exact control), 0.85, 0.7, 0.55 and 0.4 at L = 32 .. 4096, and
  L = 8192 (the engine's ceiling) at mu0 = 0.7 and 0.4 (issue 29); grains and transient
  per point from measured errors and correlation times (`fss_size`);
* ``star``: the mu0 grid 0.1 .. 0.6 (step 0.05) at L = 32 .. 512 for the transition;
* the density profile is not a sweep (it needs the heights at many times; see
  `taichi_slides.paper.profile`).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

FSS_MU0 = (1.0, 0.85, 0.7, 0.55, 0.4)
FSS_L = (32, 64, 128, 256, 512, 1024, 2048, 4096)
FSS_CEILING = {0.7: 8192, 0.4: 8192}       # L = 8192, the engine's ceiling, at two mu0 only
FSS_RECORD = "duration,size,mass,length,outflow_bottom,outflow_side"
STAR_MU0 = tuple(round(0.1 + 0.05 * k, 2) for k in range(11))   # 0.1 .. 0.6
STAR_RECORD = "size,length,outflow_bottom,outflow_side"


@dataclass(frozen=True)
class Size:
    """Grains per replica, replicas, and the transient in units of L^2 grains per replica."""
    grains: int
    replicas: int
    transient_l2: float


# --- sizing the fss points (issue 29) ---------------------------------------------------
# Transient: TRANSIENT_TAU integrated times of the mean height, at least TRANSIENT_FLOOR_L2.
# tau_int / L^2 as issue 19's campaign measured it from the random start (media/fss.json,
# `steady_state.tau_int_L2`, the larger where a point ran twice; mu0 = 0.55 from the star
# group).  It
# falls with L (1.26 L^2 at L = 32 to 0.017 L^2 at L = 1024, mu0 = 1), so beyond the
# largest measured L the last value is held (errs long).  An unmeasured mu0 takes the
# larger of its measured neighbours.  The fill is no extra cost: the random start's mean
# height (0.5) is the steady one within 0.002 (fss.md's profiles), and the top rows'
# excess (a tail i^-kappa, kappa 0.9 .. 1.2) holds of order L ln L grains, far below
# 0.1 L^2.  So at L >= 1024 the floor decides: 0.1 L^2 is 6 to 30 measured tau.  Those tau
# are blocking values, lower bounds of a longer memory (docs/analysis.md, "The
# steady-state check"), so the check still proves every point, and extends a fail once.
TRANSIENT_TAU = 10.0
TRANSIENT_FLOOR_L2 = 0.1
TAU_L2 = {
    1.0: {32: 1.257, 64: 0.756, 128: 0.378, 256: 0.134, 512: 0.0401, 1024: 0.0167},
    0.7: {32: 0.738, 64: 0.594, 128: 0.322, 256: 0.0956, 512: 0.0275, 1024: 0.0062, 2048: 0.0029},
    0.55: {32: 0.218, 64: 0.204, 128: 0.0867, 256: 0.0302, 512: 0.0065},
    0.4: {32: 0.234, 64: 0.332, 128: 0.207, 256: 0.0665, 512: 0.0253, 1024: 0.0035},
}
# Grains: the relative stat error of the q = 4 moment of size goes as N^-1/2 L^(D (tau - 1) / 2),
# at most L^0.25 (mu0 = 1: D_s = 3/2, tau_s = 4/3).  Measured by issue 19 at its largest L
# (fss.md, "Statistics"): (total grains, L, error).  An unmeasured mu0 takes the neighbour
# with the larger error (0.85: mu0 = 1's; 0.55: 0.7's, which at equal N and L is above 0.4's).
Q4_ERROR = {1.0: (8_000_000, 1024, 0.0093), 0.7: (6_000_000, 2048, 0.0075), 0.4: (4_000_000, 1024, 0.0060)}
Q4_TARGET = {4096: 0.01, 8192: 0.015}       # the largest L each target covers
Q4_MARGIN = 0.9                             # aim at 0.9 of the target: the calibration is one measurement
GRAIN_STEP = 250_000                        # grains per replica rounded up to this
MIN_GRAINS = 2_000_000                      # per replica, issue 19's size (small L: the curvature fits)
FSS_REPLICAS = 2


def _neighbours(table: dict, mu0: float) -> list:
    if mu0 in table:
        return [mu0]
    lo = max((m for m in table if m < mu0), default=None)
    hi = min((m for m in table if m > mu0), default=None)
    return [m for m in (lo, hi) if m is not None]


def tau_l2(mu0: float, L: int) -> float:
    """The measured tau_int / L^2 this point is sized by (held beyond the largest measured L)."""
    def at(m):
        t = TAU_L2[m]
        return t[max(l for l in t if l <= L)] if L >= min(t) else t[min(t)]
    return max(at(m) for m in _neighbours(TAU_L2, mu0))


def q4_error(mu0: float, L: int, grains: int) -> float:
    """The predicted relative stat error of <s^4> with `grains` in all replicas."""
    return max(e * (n / grains) ** 0.5 * (L / l) ** 0.25
               for n, l, e in (Q4_ERROR[m] for m in _neighbours(Q4_ERROR, mu0)))


def fss_size(mu0: float, L: int) -> Size:
    target = Q4_TARGET[min(l for l in Q4_TARGET if l >= L)]
    need = q4_error(mu0, L, 1) ** 2 / (Q4_MARGIN * target) ** 2          # total grains
    per = max(MIN_GRAINS, -(-int(need / FSS_REPLICAS) // GRAIN_STEP) * GRAIN_STEP)
    transient = max(TRANSIENT_FLOOR_L2, round(TRANSIENT_TAU * tau_l2(mu0, L), 3))
    return Size(per, FSS_REPLICAS, transient)


def fss_points_keys():
    keys = [(mu0, L) for mu0 in FSS_MU0 for L in FSS_L]
    return keys + [(mu0, L) for mu0, L in FSS_CEILING.items()]


def _star_grid(Ls, grains, replicas, transient_l2):
    return {(mu0, L): Size(grains, replicas, transient_l2) for mu0 in STAR_MU0 for L in Ls}


# (mode -> group -> {(mu0, L): Size}); the keys list every point of the group
PLANS = {
    "full": {
        "fss": {key: fss_size(*key) for key in fss_points_keys()},
        "star": _star_grid((32, 64, 128, 256, 512), 500_000, 2, 4.0),
    },
    "smoke": {
        "fss": {(mu0, L): Size(20_000, 2, 1.0) for mu0 in (1.0, 0.7) for L in (16, 32, 64)},
        "star": {(mu0, L): Size(10_000, 2, 4.0) for mu0 in (0.2, 0.4, 0.6) for L in (16, 32)},
    },
}


def topplings(mode: str = "full") -> dict:
    """The plan's cost, {group: topplings}: about L / 2 topplings per grain (recorded or
    transient; measured 2071 at L = 4096, docs/performance.md)."""
    out = {}
    for group, grid in PLANS[mode].items():
        out[group] = sum(L / 2 * s.replicas * (s.grains + transient_grains(L, s)) for (mu0, L), s in grid.items())
    return out


def transient_grains(L: int, size: Size) -> int:
    return int(round(size.transient_l2 * L * L))


def run_argv(group: str, mu0: float, L: int, size: Size, transient_scale: float = 1.0) -> list[str]:
    """simulate's arguments for one point (the sweep adds --out); `transient_scale` > 1 is
    the extended transient of a point whose steady-state check failed."""
    record = FSS_RECORD if group == "fss" else STAR_RECORD
    return ["--scene", "default", "--L", str(L), "--mu0", str(mu0), "--init", "random",
            "--transient", str(int(transient_grains(L, size) * transient_scale)),
            "--grains", str(size.grains), "--replicas", str(size.replicas),
            "--record", record, "--seed", str(seed(group, mu0, L))]


def seed(group: str, mu0: float, L: int) -> int:
    """A fixed seed per point, different between points (no random stream is shared)."""
    text = json.dumps(["asymptotics", group, mu0, L])
    return int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)


def label(group: str, mu0: float, L: int, transient_scale: float = 1.0) -> str:
    extended = "" if transient_scale == 1.0 else f"_transient-x{transient_scale:g}"
    return f"{group}_mu0-{mu0}_L-{L}{extended}"


def asymptotics_points(mode: str, groups=("fss", "star"), extended: dict | None = None):
    """The sweep points of `mode` ("full" or "smoke"), in order of cost (small L first).

    extended: {(group, mu0, L): scale} for points rerun with a longer transient.
    """
    from taichi_slides.sweep import Point
    extended = extended or {}
    todo = sorted(((L, group, -mu0, size) for group in groups
                   for (mu0, L), size in PLANS[mode][group].items()), key=lambda t: t[:3])
    points = []
    for L, group, neg_mu0, size in todo:
        mu0 = -neg_mu0
        scale = extended.get((group, mu0, L), 1.0)
        points.append(Point(label(group, mu0, L, scale), {"group": group, "mu0": mu0, "L": L},
                            run_argv(group, mu0, L, size, scale), []))
    return points
