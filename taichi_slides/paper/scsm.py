"""The first measurements of the stochastic critical-slope model (issue 22): which runs,
at which sizes, and the call that runs, analyses and writes them (`--scsm`).

    python scripts/reproduce.py --scsm [--smoke] [--runs DIR] [--media DIR] [--workers N]

Nothing here computes a number (`scsm_numbers`) or draws (`scsm_draw`); this module
lists sweep points and calls those two.  Runs go through the sweep runner (files
named by a hash of their configuration, reused when complete), so a second call
only analyses and redraws.

All runs: open sides, sigma_1 = 2, the `ramp` start (the stable pile at the loose
angle, h = (sigma_1 - 1) d).  From it the pile is already within a surface layer of
its steady state: the content in excess of the ramp was measured at 0.33, 0.11 and
0.07 grains per site at L = 64, 128 and 256 (p = 0.5, after 2 L^3, 16 L^2 and 4 L^2
grains), so the transient is stated in units of L^2 grains per replica
(TRANSIENT_L2), and the steady state is checked on every run afterwards
(`scsm_numbers.steady_state`: the mean height of the first and second half of the
record equal within 3 sigma, and <J> = 1 within 3 sigma).

Groups:
* ``p``: sigma_2 = 4, p in P_GRID, L = 32 .. 256 (and 512 at p = 0.5);
* ``gap``: p = 0.5, sigma_2 in GAP_SIGMA2 (sigma_2 - sigma_1 = 1 and 4), L = 32 .. 256.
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
TRANSIENT_L2 = 3.0


@dataclass(frozen=True)
class Size:
    """Grains per replica and replicas of one run."""
    grains: int
    replicas: int


def _grid(ps, gaps, Ls, size, extra=()):
    """{(p, sigma_2, L): Size}"""
    grid = {(p, SIGMA_2, L): size(L) for p in ps for L in Ls}
    grid.update({(0.5, s2, L): size(L) for s2 in gaps for L in Ls})
    for key in extra:
        grid[key] = size(key[2])
    return grid


PLANS = {
    # Cost per replica-grain measured at p = 0.5 on the shared 2-core host (loaded ~5):
    # 2.6, 6.7, 18 us at L = 64, 128, 256 (the mass per grain grows ~ L/2); p = 0.1 costs
    # about twice p = 0.9.  500 000 grains x 4 replicas at L <= 256 and 2 x 500 000 at
    # L = 512 fit the ~40 minutes of 2-core CPU this campaign was given (total: see scsm.md).
    "full": _grid(P_GRID, GAP_SIGMA2, (32, 64, 128, 256),
                  lambda L: Size(500_000, 4) if L <= 256 else Size(500_000, 2),
                  extra=[(0.5, SIGMA_2, 512)]),
    "smoke": _grid((0.5, 0.9), (3,), (8, 16, 32), lambda L: Size(4_000, 2)),
}


def transient_grains(L: int) -> int:
    return int(round(TRANSIENT_L2 * L * L))


def seed(p: float, sigma_2: int, L: int) -> int:
    """A fixed seed per point, different between points (no random stream is shared)."""
    text = json.dumps(["scsm", p, sigma_2, L])
    return int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)


def run_flags(p: float, sigma_2: int, L: int, size: Size) -> list[str]:
    """simulate's flags for one point after --scene scsm (the sweep adds --out).  This campaign
    measured the first rule, redraw = step, and names it: scsm's default is now toppling (a
    model stored without the key reads as step, so the points keep their hashes)."""
    return ["--L", str(L), "--sigma-1", str(SIGMA_1), "--sigma-2", str(sigma_2), "--p", str(p), "--redraw", "step",
            "--boundary", "open", "--init", "ramp", "--transient", str(transient_grains(L)),
            "--grains", str(size.grains), "--replicas", str(size.replicas), "--record", RECORD,
            "--seed", str(seed(p, sigma_2, L))]


def configurations(mode: str) -> list[tuple[float, int]]:
    """The (p, sigma_2) of the plan, each run at several L."""
    return sorted({(p, s2) for p, s2, _ in PLANS[mode]})


def plan_runs(mode: str) -> list:
    """The plan's runs as campaign `Run`s (scene scsm), small L first (the cheap ones finish first)."""
    from taichi_slides.paper.campaign import Run
    todo = sorted(PLANS[mode].items(), key=lambda kv: (kv[0][2], kv[0][1], kv[0][0]))
    return [Run("scsm", {"p": p, "s2": s2, "L": L}, "scsm", run_flags(p, s2, L, size))
            for (p, s2, L), size in todo]


def main(args) -> int:
    """reproduce.py --scsm: the sweep, the numbers, the figures, MEDIA/scsm.md (one progress bar)."""
    import matplotlib
    matplotlib.use("Agg")
    from taichi_slides.paper import campaign, scsm_draw, scsm_numbers, scsm_report
    mode = "smoke" if args.mode == "smoke" else "full"
    t0 = time.perf_counter()
    runs_dir = Path(args.runs_dir)
    media_dir = Path(args.media_dir)
    runs_dir.mkdir(parents=True, exist_ok=True)
    media_dir.mkdir(parents=True, exist_ok=True)
    plan = campaign.Plan(mode, runs_dir, media_dir, ["scsm"], runs=plan_runs(mode))
    configs = configurations(mode)
    progress = campaign.Progress(len(plan.runs) + len(configs) + len(scsm_draw.FIGURES) + 1, args.quiet)
    try:
        campaign.run_sweep(plan, progress, args.workers, args.scheduler)
        files = {(r.key["p"], r.key["s2"], r.key["L"]): r.file for r in plan.runs}
        data = scsm_numbers.analyse(files, configs, progress)
        data["cost"] = scsm_numbers.costs(files)
        data["mode"] = mode
        for name in scsm_draw.FIGURES:
            progress.note(f"drawing {name}")
            scsm_draw.draw(name, data, media_dir / name)
            progress.step(f"wrote {name}")
        text = scsm_report.report(data, wall=time.perf_counter() - t0, load=campaign._load())
        (media_dir / "scsm.md").write_text(text)
        (media_dir / "scsm.json").write_text(json.dumps(scsm_numbers.to_json(data), indent=1))
        progress.step("wrote scsm.md, scsm.json")
    finally:
        progress.close()
    print(f"reproduce: --scsm ({mode}): outputs in {media_dir} ({time.perf_counter() - t0:.0f} s wall, "
          f"load average {campaign._load()})")
    return 0
