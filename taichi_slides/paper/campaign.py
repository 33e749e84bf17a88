"""Does taichi_slides reproduce Tadić's paper?  Every figure, a results table beside
the paper's numbers, the study of the disagreements and the error against run time,
in one command.

    python scripts/reproduce.py [--quick | --full | --smoke] [--only fig2,fig6,...]
                                [--runs DIR] [--media DIR] [--workers N] [--scheduler ADDRESS]
    python scripts/reproduce.py --asymptotics [--smoke] [--runs DIR] [--media DIR] [--workers N]
    python scripts/reproduce.py ... --slurm [--partition P] [--walltime T] [--cpus-per-task N] [...]
    python -m taichi_slides.paper ...   (the same)

Writes MEDIA/fig1.png ... fig8.png, slope_vs_mu0.png, convergence.png, results.md
and results.json.

Modes (grains and replicas of every run: `SIZES` below, and docs/reproducing.md):
  --quick  (default) about 15 minutes on 2 cores; visibly noisier data.  The
           committed media/ are its output: it writes into media/ of the
           repository, which is the intent (same seeds, same numbers).
  --full   statistics at the paper's level (hours on 2 cores); also into media/.
  --smoke  every part at tiny sizes in under 3 minutes, for tests; its default
           media folder is RUNS/media, never the committed media/.
Default paths are resolved against the repository, not the current folder:
RUNS = runs/MODE, MEDIA = media (runs/smoke/media for --smoke).

--asymptotics: the finite-size campaign of issue 19 instead (`paper/asymptotics.py`,
`paper/asym_run.py`): L = 32 .. 8192, the mu0* grid, the density profile; writes
MEDIA/fss.md, fss.json and fss_local.png, fss_curvature.png, fss_collapse.png,
mu0_star.png, profile.png.  RUNS = runs/asymptotics (runs/smoke-asymptotics with
--smoke, L = 16 .. 64, whose MEDIA is RUNS/media).  docs/reproducing.md.

Runs go through the sweep runner (`taichi_slides.sweep`): each is a file named
by a hash of its configuration, reused when it is complete, so a second call
only analyses and redraws.  With --slurm the runs not done go to a SLURM job
array instead (`taichi_slides.slurm`, docs/sweeps.md "On a SLURM cluster") and
the command ends; run it again once the array has finished to go on (a campaign
that adds runs, as --asymptotics' extensions do, submits those in turn).  The variant readings of the rules (the disagreement
study) run in this process on `taichi_slides.paper.variants`, cached as .npz in
RUNS/variants by the same kind of hash.  `--only` makes single parts; the
results table keeps the rows of parts made earlier (results.json is merged).
Every number comes from `taichi_slides.analysis`.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from taichi_slides.paper import numbers as paper

# The repository (this file is REPO/taichi_slides/paper/campaign.py): default paths are its.
REPO = Path(__file__).resolve().parents[2]

PARTS = ("fig1", "fig2", "fig3", "fig4", "fig5", "fig6", "fig7", "fig8", "slope", "convergence", "study")
MODES = ("quick", "full", "smoke")

# Which groups of runs each part needs.
NEEDS = {"fig1": ["fig1"], "fig2": ["dist"], "fig3": ["dist"], "fig4": ["fss"], "fig5": ["fss"],
         "fig7": ["fss"], "fig6": ["fig6"], "fig8": ["fig8"], "slope": ["slope"],
         "convergence": ["conv", "dist"], "study": ["dist", "rules", "variants"]}

# mu0 grid of the L = 128 distributions: the paper's Fig. 2 list, 0.4, and the points
# the mu0* estimator and the mu0-shift study need around and below it.
DIST_MU0 = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.45, 0.4, 0.35, 0.3, 0.25, 0.2)
FIG6_MU0 = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2)   # inset: the exponential needs the grid
SLOPE_MU0 = (0.0, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6, 1.0)
CONV_L = (64, 128, 256)
VARIANTS = [dict(affected="own"), dict(affected="gross"), dict(rule_order="slope_first"), dict(stop="stable")]
RULES = {"memory=1": ["--memory", "1"], "disorder=global": ["--disorder", "global"]}

# grains and replicas per run, per mode and group ("L" where the group has one size)
SIZES = {
    "quick": {"fig1": dict(grains=50_000, replicas=2, L=128),
              "dist": dict(grains=500_000, replicas=2, L=128, mu0=DIST_MU0),
              "fss": dict(grains=400_000, replicas=2, L=paper.FIG4_L),
              "fig6": dict(grains=200_000, replicas=2, L=48, mu0=FIG6_MU0),
              "fig8": dict(grains=200_000, replicas=1, L=54, mu0=paper.FIG8_MU0),
              "slope": dict(grains=100_000, replicas=4, L=48, mu0=SLOPE_MU0),
              "conv": dict(grains={64: 2_000_000, 128: 1_000_000, 256: 500_000}, replicas=2, L=CONV_L),
              "rules": dict(grains=300_000, replicas=2, L=128),
              "variants": dict(grains=300_000, replicas=2, L=128, transient=200_000)},
    "full": {"fig1": dict(grains=200_000, replicas=2, L=128),
             "dist": dict(grains=5_000_000, replicas=4, L=128, mu0=DIST_MU0),
             "fss": dict(grains=4_000_000, replicas=4, L=paper.FIG4_L),
             "fig6": dict(grains=2_000_000, replicas=4, L=48, mu0=FIG6_MU0),
             "fig8": dict(grains=1_000_000, replicas=1, L=54, mu0=paper.FIG8_MU0),
             "slope": dict(grains=1_000_000, replicas=4, L=48, mu0=SLOPE_MU0),
             "conv": dict(grains={64: 16_000_000, 128: 8_000_000, 256: 4_000_000}, replicas=2, L=CONV_L),
             "rules": dict(grains=2_000_000, replicas=4, L=128),
             "variants": dict(grains=2_000_000, replicas=4, L=128, transient=500_000)},
    # smoke: short fixed transients (the automatic one would dominate), sizes just big enough
    # for every fit to have its points
    "smoke": {"flags": ["--transient", "3000"],
              "fig1": dict(grains=2_000, replicas=1, L=24),
              "dist": dict(grains=20_000, replicas=2, L=24, mu0=(1.0, 0.4, 0.3)),
              "fss": dict(grains=20_000, replicas=2, L=(12, 24)),
              "fig6": dict(grains=10_000, replicas=2, L=16, mu0=(1.0, 0.6, 0.2)),
              "fig8": dict(grains=45_000, replicas=1, L=16, mu0=(1.0, 0.3)),
              "slope": dict(grains=3_000, replicas=2, L=12, mu0=(0.0, 0.1, 0.2, 1.0)),
              "conv": dict(grains={16: 40_000, 32: 20_000}, replicas=2, L=(16, 32)),
              "rules": dict(grains=10_000, replicas=2, L=24),
              "variants": dict(grains=10_000, replicas=2, L=24, transient=3_000)},
}
DIST_RECORD = "duration,size,mass,grains_moved,length,width,outflow_bottom,outflow_side"


@dataclass
class Run:
    """One simulate run of a group: its sweep label, scene and flags; `file` once run."""
    group: str
    key: dict
    scene: str
    flags: list
    file: str | None = None


@dataclass
class Plan:
    mode: str
    runs_dir: Path
    media_dir: Path
    parts: list
    runs: list = field(default_factory=list)
    variants: list = field(default_factory=list)   # (key, ModelConfig kwargs, switches, sizes)

    def group(self, name: str) -> list:
        return [r for r in self.runs if r.group == name]


def _flags(grains, replicas, *more):
    return ["--grains", str(grains), "--replicas", str(replicas), *map(str, more)]


def build_plan(mode: str, parts: list, runs_dir: Path, media_dir: Path) -> Plan:
    """Every run the requested parts need, as sweep points (nothing runs yet)."""
    S = SIZES[mode]
    plan = Plan(mode, runs_dir, media_dir, parts)
    groups = sorted({g for p in parts for g in NEEDS[p]})
    for g in groups:
        s = S[g]
        if g == "fig1":
            for scene in ("fig1", "fig1-erosion"):
                plan.runs.append(Run(g, {"scene": scene}, scene,
                                     _flags(s["grains"], s["replicas"], "--L", s["L"])))
        elif g == "dist":
            for mu0 in s["mu0"]:
                plan.runs.append(Run(g, {"mu0": mu0}, "fig2", _flags(
                    s["grains"], s["replicas"], "--L", s["L"], "--mu0", mu0, "--record", DIST_RECORD)))
        elif g == "rules":
            for name, extra in RULES.items():
                plan.runs.append(Run(g, {"rule": name}, "fig2", _flags(
                    s["grains"], s["replicas"], "--L", s["L"], "--mu0", 0.4, "--record", DIST_RECORD, *extra)))
        elif g == "fss":
            for L in s["L"]:
                plan.runs.append(Run(g, {"L": L}, "fig4", _flags(
                    s["grains"], s["replicas"], "--L", L, "--mu0", 0.7, "--record", DIST_RECORD)))
        elif g == "fig6":
            for sigma_c in (8, 4):
                for mu0 in s["mu0"]:
                    plan.runs.append(Run(g, {"mu0": mu0, "sigma_c": sigma_c}, "fig6", _flags(
                        s["grains"], s["replicas"], "--L", s["L"], "--mu0", mu0, "--sigma-c", sigma_c)))
        elif g == "fig8":
            for mu0 in s["mu0"]:
                plan.runs.append(Run(g, {"mu0": mu0}, "fig8", _flags(
                    s["grains"], s["replicas"], "--L", s["L"], "--mu0", mu0)))
        elif g == "slope":
            for mu0 in s["mu0"]:
                plan.runs.append(Run(g, {"mu0": mu0}, "default", _flags(
                    s["grains"], s["replicas"], "--L", s["L"], "--mu0", mu0, "--boundary", "periodic",
                    "--record", "none")))
        elif g == "conv":
            for L in s["L"]:
                # mu0 = 1 from the random start: that *is* the steady state (MODEL.md), no transient
                plan.runs.append(Run(g, {"L": L}, "dhar-ramaswamy", _flags(
                    s["grains"][L], s["replicas"], "--L", L, "--transient", 0,
                    "--record", "duration,size,grains_moved,outflow_bottom,outflow_side")))
        elif g == "variants":
            for sw in VARIANTS:
                plan.variants.append((sw, dict(L=s["L"], mu0=0.4), s))
    for r in plan.runs:  # the mode's flags first: a group's own (conv: --transient 0) win
        r.flags = list(S.get("flags", [])) + r.flags + ["--seed", str(_seed(r))]
    return plan


def _seed(run: Run) -> int:
    """A fixed seed per run, different between runs (their random streams must not be shared)."""
    text = json.dumps([run.group, run.key], sort_keys=True)
    return int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)


# --- running ---------------------------------------------------------------------

class Progress:
    """One progress display for the whole job: sweep points, variant runs, analyses, figures."""

    def __init__(self, total: int, quiet: bool):
        from tqdm import tqdm
        self.bar = tqdm(total=total, unit=" tasks", desc="reproduce", disable=quiet, file=sys.stderr,
                        dynamic_ncols=True)
        self.t0 = time.perf_counter()

    def step(self, what: str, n: int = 1) -> None:
        self.bar.update(n)
        self.bar.set_postfix_str(what[:60])

    def note(self, what: str) -> None:
        self.bar.set_postfix_str(what[:60])

    def close(self) -> None:
        self.bar.close()


# With --slurm (cli.py): the sweeps of every mode go to SLURM job arrays instead of running here
# (`taichi_slides.slurm.SlurmOptions`); None: they run here, on Dask or one after the other.
SLURM = None


class Submitted(Exception):
    """The points not yet done went to a SLURM job array (or wait for one): the campaign goes
    on when the same command runs again after the array; the message says so."""


def sweep_with_progress(points: list, directory: str, header: dict, progress, workers: int,
                        scheduler: str | None) -> list:
    """Run sweep points as one sweep (one index), stepping the one progress display as they
    finish; returns the points with their final status.  With `SLURM` set, the points not done
    are prepared as one job array (`slurm.prepare`) and Submitted is raised, unless every
    point is done or failed already (then the campaign goes on, as after a local sweep)."""
    from taichi_slides import sweep as sw
    if SLURM is not None:
        from taichi_slides import slurm
        prepared = slurm.prepare(points, directory, header, SLURM)
        progress.step(f"runs: {sum(p.status in ('done', 'failed') for p in points)} of {len(points)}",
                      sum(p.status in ("done", "failed") for p in points))
        if any(p.status in ("pending", "running") for p in points):
            raise Submitted("\n".join(prepared.lines + [
                "reproduce: the campaign goes on when the same command runs again once the array has "
                f"finished (python -m taichi_slides.sweep --status {directory})"]))
        return points
    seen = {"n": 0}
    stop = threading.Event()

    def watch():  # the sweep rewrites index.json as points finish: follow it
        path = os.path.join(directory, sw.INDEX_NAME)
        while not stop.wait(0.5):
            try:
                with open(path) as fh:
                    counts = json.load(fh)["sweep"]["counts"]
            except (OSError, ValueError, KeyError):
                continue
            n = counts.get("done", 0) + counts.get("failed", 0)
            if n > seen["n"]:
                progress.step(f"runs: {n} of {len(points)}", n - seen["n"])
                seen["n"] = n

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    try:
        sw.run_sweep(points, directory, header, scheduler=scheduler, workers=workers, progress=False)
    finally:
        stop.set()
        t.join()
    n = sum(p.status in ("done", "failed") for p in points)
    if n > seen["n"]:
        progress.step(f"runs: {n} of {len(points)}", n - seen["n"])
    return points


def run_sweep(plan: Plan, progress: Progress, workers: int, scheduler: str | None) -> None:
    """All simulate runs of the plan as one sweep (one index), with the one progress display."""
    from taichi_slides import sweep as sw
    if not plan.runs:
        return
    directory = str(plan.runs_dir)
    points = []
    for r in plan.runs:
        label = r.group + "_" + "_".join(f"{k}{v}" for k, v in r.key.items())
        argv = ["--scene", r.scene, *r.flags]
        points.append(sw.Point(label.replace("=", "-"), dict(r.key), argv, []))
    sweep_with_progress(points, directory, {"by": "scripts/reproduce.py", "mode": plan.mode}, progress,
                        workers, scheduler)
    failed = [p for p in points if p.status != "done"]
    if failed:
        raise SystemExit(sw.summary_line(points, directory))
    for r, p in zip(plan.runs, points):
        r.file = p.file


def variant_key(switches: dict, model: dict, sizes: dict) -> str:
    spec = {"switches": switches, "model": model, "grains": sizes["grains"], "replicas": sizes["replicas"],
            "transient": sizes["transient"], "seed": 1}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:10]


def run_variants(plan: Plan, progress: Progress) -> list:
    """The variant readings (`variants`), cached as RUNS/variants/NAME_HASH.npz."""
    import numpy as np
    out = []
    if not plan.variants:
        return out
    from taichi_slides import ModelConfig, runtime
    from taichi_slides.paper.variants import VariantEngine, variant_name
    directory = plan.runs_dir / "variants"
    directory.mkdir(parents=True, exist_ok=True)
    started = False
    for switches, model, sizes in plan.variants:
        name = variant_name(**switches)
        path = directory / f"{name.replace(',', '+').replace('=', '-')}_{variant_key(switches, model, sizes)}.npz"
        if not path.exists():
            if not started:
                runtime.init("cpu")
                started = True
            progress.note(f"variant {name}")
            cfg = ModelConfig(**model)
            eng = VariantEngine(cfg, replicas=sizes["replicas"], seed=1, **switches)
            eng.initialize("random")
            eng.run(sizes["transient"])
            t0 = time.perf_counter()
            recs = eng.run(sizes["grains"])
            wall = time.perf_counter() - t0
            tmp = path.with_suffix(".partial.npz")
            np.savez_compressed(tmp, heights=eng.heights(), wall_seconds=wall, **recs)
            os.replace(tmp, path)
        progress.step(f"variant {name}")
        out.append((name, switches, ModelConfig(**model), sizes, path))
    return out


def _load() -> str:
    """The machine's 1-, 5- and 15-minute load averages: wall times mean little without them."""
    return " / ".join(f"{x:.1f}" for x in os.getloadavg())
