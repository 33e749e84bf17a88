"""The finite-size campaign behind `media/fss.md` (issue 19): which runs, at which sizes.

Nothing here runs or reads anything: `asymptotics_points(mode)` returns sweep points
(`taichi_slides.sweep.Point`), one simulate run each, and the reproduction runs them
through the sweep (resumable, files named by a hash of their configuration), so a
run started once is reused by every later call.

Three groups of runs, all open sides, hc = 2, sigma_c = 8, random start:
* ``fss``: mu0 = 1 (the exact control), 0.7 and 0.4 at L = 32 .. 1024, and L = 2048
  at mu0 = 0.7; the transient is stated in units of L^2 grains per replica;
* ``star``: the mu0 grid 0.1 .. 0.6 (step 0.05) at L = 32 .. 512 for the transition;
* the density profile is not a sweep (it needs the heights at many times; see
  `taichi_slides.paper.profile`).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

FSS_MU0 = (1.0, 0.7, 0.4)
FSS_RECORD = "duration,size,mass,length,outflow_bottom,outflow_side"
STAR_MU0 = tuple(round(0.1 + 0.05 * k, 2) for k in range(11))   # 0.1 .. 0.6
STAR_RECORD = "size,length,outflow_bottom,outflow_side"


@dataclass(frozen=True)
class Size:
    """Grains per replica, replicas, and the transient in units of L^2 grains per replica."""
    grains: int
    replicas: int
    transient_l2: float


# (mode -> group -> {(mu0, L): Size}); the keys list every point of the group
def _fss_grid(Ls, grains, replicas, transient_l2, extra=(), grains_at=None):
    grid = {(mu0, L): Size(grains(L), replicas, transient_l2) for mu0 in FSS_MU0 for L in Ls}
    for mu0, L in extra:
        grid[(mu0, L)] = Size(grains(L), replicas, transient_l2)
    for key, n in (grains_at or {}).items():   # points that need more grains than the rule gives
        grid[key] = Size(n, replicas, transient_l2)
    return grid


def _star_grid(Ls, grains, replicas, transient_l2):
    return {(mu0, L): Size(grains, replicas, transient_l2) for mu0 in STAR_MU0 for L in Ls}


PLANS = {
    # The q = 4 moment of size at L = 1024 needs about 4 x 10^6 grains for a relative stat
    # error of 1 % (measured: 1.1 % with 10^6 grains at L = 256, and the error grows about
    # like L^(D (tau - 1) / 2) ~ L^0.25); the transient of one L^2 is checked afterwards
    # (first half of the record against its second half), and extended where it fails.
    # At mu0 = 1 (the heaviest tail, tau_s = 4/3 and D_s = 3/2) 2 x 2 x 10^6 grains gave
    # 1.36 % at L = 1024, so that point takes 2 x 4 x 10^6 (1.36 % / sqrt(2) = 0.96 %).
    "full": {
        "fss": _fss_grid((32, 64, 128, 256, 512, 1024),
                         lambda L: 2_000_000 if L <= 1024 else 3_000_000, 2, 1.0,
                         extra=[(0.7, 2048)], grains_at={(1.0, 1024): 4_000_000}),
        "star": _star_grid((32, 64, 128, 256, 512), 500_000, 2, 4.0),
    },
    "smoke": {
        "fss": {(mu0, L): Size(20_000, 2, 1.0) for mu0 in (1.0, 0.7) for L in (16, 32, 64)},
        "star": {(mu0, L): Size(10_000, 2, 4.0) for mu0 in (0.2, 0.4, 0.6) for L in (16, 32)},
    },
}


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
