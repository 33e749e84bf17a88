"""The control of scsm's held-threshold rule (issue 30, section 2): the one-dimensional Oslo
model, as this project's lattice holds it (W = 1, periodic sides: a chain of L sites above
the bottom sink; sigma_1 = 2, sigma_2 = 3, p = 1/2, redraw = toppling: thresholds z_c in
{1, 2}; docs/MODEL.md, "When the critical slope is redrawn").

    python scripts/reproduce.py --oslo [--smoke] [--runs DIR] [--media DIR] [--workers N]

Two parts, both cached in RUNS:
* the distributions: one `simulate` run per L (scene oslo-1d) through the sweep (files named
  by a hash of their configuration, resumed and reused), analysed by `taichi_slides.analysis`
  (`scsm_numbers.analyse_config`: per-L exponents, moments, local-in-L exponents);
* the slope: `sample_chain` drives a `FastEngine` and reads the top height h(0) every
  `every` grains (in 1D the slopes telescope, so the mean slope is exactly h(0) / L), and
  checks the potential identity mass = P_before + L - P_after, P = sum_i (L - i) h(i), on
  `identity_grains` consecutive records.  Cached as RUNS/slope_L<L>_<hash>.npz.

Compute only here and in `oslo_numbers`; `oslo_report` writes MEDIA/oslo.md and oslo.json.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CHAIN = dict(W=1, boundary="periodic", sigma_1=2, sigma_2=3, p=0.5)
RECORD = "duration,size,mass,outflow_bottom,outflow_side"
# The chain holds about z L^2 / 2 = 0.87 L^2 grains at the steady slope z ~ 1.73; from the
# empty chain 4 L^2 grains fill it and leave 3 L^2 to settle (the steady-state check on the
# record's halves proves it, `scsm_numbers.steady_state`).
TRANSIENT_L2 = 4.0


@dataclass(frozen=True)
class Size:
    grains: int        # recorded grains per replica
    replicas: int
    samples: int       # slope samples per replica
    every_l2: float    # grains between slope samples, in units of L^2


PLANS = {
    # 2 x 2 x 10^6 grains per L: mass per grain is L, so about 4 x 10^9 topplings in all
    "full": {L: Size(2_000_000, 2, 160, 0.125) for L in (32, 64, 128, 256, 512)},
    "smoke": {L: Size(20_000, 2, 20, 0.25) for L in (8, 16, 32)},
}


def seed(L: int, part: str) -> int:
    return int(hashlib.sha256(json.dumps(["oslo", part, L]).encode()).hexdigest()[:8], 16)


def transient_grains(L: int) -> int:
    return int(round(TRANSIENT_L2 * L * L))


def run_flags(L: int, size: Size) -> list[str]:
    """simulate's flags for one L after --scene oslo-1d (the sweep adds --out)."""
    return ["--L", str(L), "--transient", str(transient_grains(L)), "--grains", str(size.grains),
            "--replicas", str(size.replicas), "--record", RECORD, "--seed", str(seed(L, "run"))]


def plan_runs(mode: str) -> list:
    from taichi_slides.paper.campaign import Run
    return [Run("oslo", {"L": L}, "oslo-1d", run_flags(L, size)) for L, size in sorted(PLANS[mode].items())]


def chain_config(L: int):
    from taichi_slides.config import ModelConfig
    return ModelConfig(L=L, model="scsm", redraw="toppling", **CHAIN)


def sample_chain(L: int, size: Size, identity_grains: int = 2000, threads: int | None = None) -> dict:
    """Top heights h(0) of `size.replicas` chains every every_l2 L^2 grains after the transient,
    and the potential identity on `identity_grains` records.  Compute only."""
    from taichi_slides import runtime
    from taichi_slides.engine import FastEngine
    t0 = time.perf_counter()
    runtime.init("cpu", threads)
    cfg = chain_config(L)
    every = max(1, int(round(size.every_l2 * L * L)))
    weight = (L - np.arange(L)).astype(np.int64)
    with FastEngine(cfg, replicas=size.replicas, seed=seed(L, "slope"), batch=min(65536, max(every, 1024))) as eng:
        eng.initialize("empty")
        eng.run(transient_grains(L))
        potential = eng.heights()[:, :, 0].astype(np.int64) @ weight
        broken = 0
        for _ in range(identity_grains):
            mass = eng.run(1)["mass"][:, 0].astype(np.int64)
            after = eng.heights()[:, :, 0].astype(np.int64) @ weight
            broken += int(np.count_nonzero(mass != potential + L - after))
            potential = after
        top = np.empty((size.replicas, size.samples), np.int64)
        for k in range(size.samples):
            eng.run(every)
            top[:, k] = eng.heights()[:, 0, 0]
    return {"L": L, "top": top, "every": every, "transient": transient_grains(L),
            "identity_grains": identity_grains * size.replicas, "identity_broken": broken,
            "wall_seconds": time.perf_counter() - t0}


def slope_path(runs_dir: Path, L: int, size: Size) -> Path:
    key = hashlib.sha256(json.dumps([L, size.samples, size.every_l2, size.replicas, TRANSIENT_L2,
                                     seed(L, "slope")]).encode()).hexdigest()[:10]
    return runs_dir / f"slope_L{L}_{key}.npz"


def slopes(mode: str, runs_dir: Path, progress=None) -> dict[int, dict]:
    """`sample_chain` for every L of the plan, cached (a cached file is read, not recomputed)."""
    out = {}
    for L, size in sorted(PLANS[mode].items()):
        path = slope_path(runs_dir, L, size)
        if path.exists():
            with np.load(path) as z:
                out[L] = {k: (z[k] if k == "top" else z[k].item()) for k in z.files}
        else:
            if progress is not None:
                progress.note(f"slope samples at L = {L}")
            out[L] = sample_chain(L, size)
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, **out[L])
            tmp.replace(path)
        if progress is not None:
            progress.step(f"slope at L = {L}")
    return out


def main(args) -> int:
    """reproduce.py --oslo: the sweep, the slope samples, the numbers, MEDIA/oslo.md and oslo.json."""
    import matplotlib
    matplotlib.use("Agg")
    from taichi_slides.paper import campaign, oslo_numbers, oslo_report
    mode = "smoke" if args.mode == "smoke" else "full"
    t0 = time.perf_counter()
    runs_dir, media_dir = Path(args.runs_dir), Path(args.media_dir)
    runs_dir.mkdir(parents=True, exist_ok=True)
    media_dir.mkdir(parents=True, exist_ok=True)
    plan = campaign.Plan(mode, runs_dir, media_dir, ["oslo"], runs=plan_runs(mode))
    progress = campaign.Progress(len(plan.runs) + len(PLANS[mode]) + len(oslo_report.FIGURES) + 2, args.quiet)
    try:
        campaign.run_sweep(plan, progress, args.workers, args.scheduler)
        samples = slopes(mode, runs_dir, progress)
        files = {r.key["L"]: r.file for r in plan.runs}
        data = oslo_numbers.analyse(files, samples)
        data["mode"] = mode
        progress.step("analysed")
        for name in oslo_report.FIGURES:
            oslo_report.draw(name, data, media_dir / name)
            progress.step(f"wrote {name}")
        oslo_report.write(data, media_dir, wall=time.perf_counter() - t0, load=campaign._load())
        progress.step("wrote oslo.md, oslo.json")
    finally:
        progress.close()
    print(f"reproduce: --oslo ({mode}): outputs in {media_dir} ({time.perf_counter() - t0:.0f} s wall, "
          f"load average {campaign._load()})")
    return 0
