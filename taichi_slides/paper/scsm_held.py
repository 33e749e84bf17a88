"""The two-dimensional critical-slope model with held thresholds, measured (issue 30, section 3):
which runs, at which sizes, and the call that runs, analyses and writes them.

    python scripts/reproduce.py --scsm-held [--smoke] [--runs DIR] [--media DIR] [--workers N]

scsm with `redraw = toppling` (docs/MODEL.md, "When the critical slope is redrawn"); sigma_1 = 2.
Groups (all through one sweep: files named by a hash of their configuration, reused):
* ``p``: sigma_2 = 4, p in P_GRID, open sides, L = 32 .. 256, and L = 512 at p = 0.5;
* ``gap``: p = 0.5, sigma_2 in GAP_SIGMA2 (sigma_2 - sigma_1 = 1 and 4), open, L = 32 .. 256;
* ``periodic``: p = 0.5, sigma_2 = 4, periodic sides, L = 32 .. 256.

The start (`ramp:S`): the ramp at the pile's steady larger slope S, measured in a pilot
(STEADY_SLOPE: the bulk mean of the larger downward slope, L = 64, 2 x 40 L^2 grains from a
ramp at 2.5, last half; it moved by less than 0.02 over that half).  From the loose ramp
(slope 1) the fill takes about 1.7 L^3 grains at L = 32 (p = 0.5, sigma_2 = 4: the mean height
rose from 13.5 to 27.3 over 55 000 grains); from ramp:S the mean height stays within its
fluctuations from the first L^2 grains.  The transient is TRANSIENT_L2 L^2 grains (8 L^2 at L = 512), and the
analysis drops the first half of each record as well (`scsm_numbers.DISCARD`), then proves the
steady state on the rest (`scsm_numbers.steady_state`).
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

SIGMA_1 = 2
SIGMA_2 = 4
P_GRID = (0.1, 0.3, 0.5, 0.7, 0.9)
GAP_SIGMA2 = (3, 6)
RECORD = "duration,size,mass,outflow_bottom,outflow_side"
TRANSIENT_L2 = 20.0
# (p, sigma_2, boundary) -> the ramp's slope S (the pilot, see above)
STEADY_SLOPE = {(0.1, 4, "open"): 2.9, (0.3, 4, "open"): 2.8, (0.5, 4, "open"): 2.5, (0.7, 4, "open"): 2.2,
                (0.9, 4, "open"): 1.7, (0.5, 3, "open"): 1.7, (0.5, 6, "open"): 3.9,
                (0.5, 4, "periodic"): 2.5}


@dataclass(frozen=True)
class Size:
    grains: int
    replicas: int


def _grid(ps, gaps, Ls, size, periodic_Ls, extra=()):
    """{(p, sigma_2, boundary, L): Size}"""
    grid = {(p, SIGMA_2, "open", L): size(L) for p in ps for L in Ls}
    grid.update({(0.5, s2, "open", L): size(L) for s2 in gaps for L in Ls})
    grid.update({(0.5, SIGMA_2, "periodic", L): size(L) for L in periodic_Ls})
    for key in extra:
        grid[key] = size(key[3])
    return grid


PLANS = {
    # mass per grain is about L / 2 (open; L periodic): 2 x 2 x 10^6 grains at L <= 256 and
    # 2 x 10^6 at L = 512 are about 1.2 x 10^10 topplings in all
    "full": _grid(P_GRID, GAP_SIGMA2, (32, 64, 128, 256),
                  lambda L: Size(2_000_000, 2) if L <= 256 else Size(1_000_000, 2),
                  (32, 64, 128, 256), extra=[(0.5, SIGMA_2, "open", 512)]),
    "smoke": _grid((0.5,), (3,), (8, 16, 32), lambda L: Size(4_000, 2), (8, 16, 32)),
}


# L = 512 (the one point there) costs 2.7 x 10^8 topplings per L^2 of transient: it takes 8 L^2,
# still eight times the time in which the pilot's mean height settled from the ramp at S
TRANSIENT_L2_AT = {512: 8.0}


def transient_grains(L: int) -> int:
    return int(round(TRANSIENT_L2_AT.get(L, TRANSIENT_L2) * L * L))


def seed(p: float, sigma_2: int, boundary: str, L: int) -> int:
    text = json.dumps(["scsm-held", p, sigma_2, boundary, L])
    return int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)


def run_flags(p: float, sigma_2: int, boundary: str, L: int, size: Size) -> list[str]:
    """simulate's flags for one point after --scene scsm (the sweep adds --out)."""
    slope = STEADY_SLOPE.get((p, sigma_2, boundary), SIGMA_1 - 1)
    return ["--L", str(L), "--sigma-1", str(SIGMA_1), "--sigma-2", str(sigma_2), "--p", str(p),
            "--redraw", "toppling", "--boundary", boundary, "--init", f"ramp:{slope}",
            "--transient", str(transient_grains(L)), "--grains", str(size.grains),
            "--replicas", str(size.replicas), "--record", RECORD, "--seed", str(seed(p, sigma_2, boundary, L))]


def configurations(mode: str) -> list[tuple[float, int, str]]:
    return sorted({(p, s2, b) for p, s2, b, _ in PLANS[mode]})


def plan_runs(mode: str) -> list:
    from taichi_slides.paper.campaign import Run
    todo = sorted(PLANS[mode].items(), key=lambda kv: (kv[0][3], kv[0][2], kv[0][1], kv[0][0]))
    return [Run("held", {"p": p, "s2": s2, "b": b, "L": L}, "scsm", run_flags(p, s2, b, L, size))
            for (p, s2, b, L), size in todo]


def main(args) -> int:
    """reproduce.py --scsm-held: the sweep, the numbers, the figures, MEDIA/scsm_held.md and .json."""
    import matplotlib
    matplotlib.use("Agg")
    from taichi_slides.paper import campaign, scsm_draw, scsm_held_report, scsm_numbers
    mode = "smoke" if args.mode == "smoke" else "full"
    t0 = time.perf_counter()
    runs_dir, media_dir = Path(args.runs_dir), Path(args.media_dir)
    runs_dir.mkdir(parents=True, exist_ok=True)
    media_dir.mkdir(parents=True, exist_ok=True)
    plan = campaign.Plan(mode, runs_dir, media_dir, ["held"], runs=plan_runs(mode))
    configs = configurations(mode)
    progress = campaign.Progress(len(plan.runs) + len(configs) + len(scsm_draw.FIGURES) + 1, args.quiet)
    try:
        campaign.run_sweep(plan, progress, args.workers, args.scheduler)
        files = {(r.key["p"], r.key["s2"], r.key["b"], r.key["L"]): r.file for r in plan.runs}
        data = {"configs": {}, "mode": mode}
        for p, s2, b in configs:
            progress.note(f"analysing p = {p}, sigma_2 = {s2}, {b}")
            paths = {L: f for (pp, ss, bb, L), f in files.items() if (pp, ss, bb) == (p, s2, b)}
            data["configs"][(p, s2, b)] = scsm_numbers.analyse_config(paths)
            progress.step(f"analysed p = {p}, sigma_2 = {s2}, {b}")
        data["cost"] = [{**row, "boundary": b} for b in ("open", "periodic")
                        for row in scsm_numbers.costs({(p, s2, L): f for (p, s2, bb, L), f in files.items()
                                                       if bb == b})]
        open_only = {"configs": {(p, s2): c for (p, s2, b), c in data["configs"].items() if b == "open"}}
        for name in scsm_draw.FIGURES:
            out = media_dir / name.replace("scsm_", "scsm_held_")
            scsm_draw.draw(name, open_only, out)
            progress.step(f"wrote {out.name}")
        scsm_held_report.write(data, media_dir, wall=time.perf_counter() - t0, load=campaign._load())
        progress.step("wrote scsm_held.md, scsm_held.json")
    finally:
        progress.close()
    print(f"reproduce: --scsm-held ({mode}): outputs in {media_dir} ({time.perf_counter() - t0:.0f} s wall, "
          f"load average {campaign._load()})")
    return 0
