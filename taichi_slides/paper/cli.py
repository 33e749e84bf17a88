"""The command line of scripts/reproduce.py (and python -m taichi_slides.paper): the modes and
their paths, and the dispatch to each campaign.  The dispatch lives here, above every mode:
the modes import the helpers of `campaign` (the plan, the sweep, the progress display), and
nothing they import imports them back (no import circle).  What each mode does: `campaign`'s
docstring and docs/reproducing.md."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from taichi_slides.paper.campaign import MODES, PARTS, REPO, Progress, _load, build_plan, run_sweep, run_variants


def campaign_doc() -> str:
    from taichi_slides.paper import campaign
    return campaign.__doc__


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="reproduce.py", description=campaign_doc(),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    m = p.add_mutually_exclusive_group()
    for mode in MODES:
        m.add_argument(f"--{mode}", dest="mode", action="store_const", const=mode)
    p.add_argument("--asymptotics", action="store_true",
                   help="the finite-size campaign (issue 19): media/fss.md, fss.json and its figures; "
                        "with --smoke at tiny sizes")
    p.add_argument("--no-run", action="store_true",
                   help="with --asymptotics: start no run; outputs from the done points of RUNS/index.json "
                        "(read only), marked partial where points are missing")
    p.add_argument("--paper-runs", dest="paper_runs", metavar="DIR",
                   help="with --asymptotics: the folder of the paper-size runs (fss group of --quick or --full: "
                        "L = 12 .. 192 at mu0 = 0.7) that c_paper, the margin of the scaling verdict, is measured "
                        "on (default: REPO/runs/full if it holds them, else REPO/runs/quick)")
    p.add_argument("--only", help=f"comma-separated parts: {', '.join(PARTS)} (default: all)")
    p.add_argument("--runs", help="folder of the run files (default: REPO/runs/MODE)")
    p.add_argument("--media", help="folder of the outputs (default: REPO/media; REPO/runs/smoke/media "
                                   "for --smoke)")
    p.add_argument("--workers", type=int, default=2, help="parallel runs (Dask); 0: one after the other")
    p.add_argument("--scheduler", help="a Dask scheduler address, to run on a cluster")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--scsm", action="store_true", help="instead of the paper: the first measurements of the "
                   "stochastic critical-slope model (taichi_slides.paper.scsm; runs in REPO/runs/scsm, "
                   "REPO/runs/scsm-smoke with --smoke)")
    p.add_argument("--oslo", action="store_true", help="instead of the paper: the 1D Oslo model, the control "
                   "of the critical-slope model's held thresholds (taichi_slides.paper.oslo; runs in REPO/runs/oslo, "
                   "REPO/runs/oslo-smoke with --smoke)")
    p.add_argument("--scsm-held", dest="scsm_held", action="store_true", help="instead of the paper: the 2D "
                   "critical-slope model with held thresholds, redraw = toppling (taichi_slides.paper.scsm_held; "
                   "runs in REPO/runs/scsm-held, REPO/runs/scsm-held-smoke with --smoke)")
    from taichi_slides import slurm
    slurm.add_arguments(p)
    a = p.parse_args(argv)
    try:
        a.slurm_opts = slurm.options_from_args(a)
    except slurm.sw.SweepError as exc:
        p.exit(2, f"reproduce.py: error: {exc}\n")
    if a.slurm_opts is not None and a.scheduler:
        p.exit(2, "reproduce.py: error: --slurm: runs the points as SLURM array tasks; drop --scheduler\n")
    if a.slurm_opts is not None and a.no_run:
        p.exit(2, "reproduce.py: error: --slurm: --no-run starts no run; give one or the other\n")
    own = [name for name in ("asymptotics", "scsm", "oslo", "scsm_held") if getattr(a, name)]
    if len(own) > 1:
        p.exit(2, "reproduce.py: error: --asymptotics, --scsm, --scsm-held and --oslo are campaigns of their own: "
                  "give one\n")
    if (a.oslo or a.scsm_held) and a.mode not in (None, "smoke"):
        p.exit(2, f"reproduce.py: error: --{own[0].replace('_', '-')} runs its own plan: combine it with --smoke "
                  f"or nothing, got --{a.mode}\n")
    if a.asymptotics:
        if a.mode not in (None, "smoke"):
            p.exit(2, f"reproduce.py: error: --asymptotics runs its own plan: combine it with --smoke or nothing, "
                      f"got --{a.mode}\n")
        if a.only:
            p.exit(2, "reproduce.py: error: --only does not apply to --asymptotics (it makes every output)\n")
        a.mode = a.mode or "full"
    if a.no_run and not a.asymptotics:
        p.exit(2, "reproduce.py: error: --no-run applies only to --asymptotics\n")
    a.mode = a.mode or "quick"
    if a.only:
        a.parts = [x.strip() for x in a.only.split(",") if x.strip()]
        bad = [x for x in a.parts if x not in PARTS]
        if bad or not a.parts:
            p.exit(2, f"reproduce.py: error: --only must name parts among {', '.join(PARTS)}, got {a.only!r}\n")
    else:
        a.parts = list(PARTS)
    if a.workers < 0:
        p.exit(2, f"reproduce.py: error: --workers must be >= 0, got {a.workers}\n")
    if a.asymptotics:
        folder = "asymptotics" if a.mode == "full" else "smoke-asymptotics"
    elif a.scsm:
        folder = "scsm-smoke" if a.mode == "smoke" else "scsm"
    elif a.oslo:
        folder = "oslo-smoke" if a.mode == "smoke" else "oslo"
    elif a.scsm_held:
        folder = "scsm-held-smoke" if a.mode == "smoke" else "scsm-held"
    else:
        folder = a.mode
    a.runs_dir = Path(a.runs).resolve() if a.runs else REPO / "runs" / folder
    if a.paper_runs:
        a.paper_runs = Path(a.paper_runs).resolve()
    else:   # the reproduction's own runs: --full's where it made the fss group, else --quick's
        full = REPO / "runs" / "full"
        a.paper_runs = full if full.is_dir() and any(full.rglob("*.h5")) else REPO / "runs" / "quick"
    a.media_dir = Path(a.media).resolve() if a.media else (
        a.runs_dir / "media" if a.mode == "smoke" else REPO / "media")
    for name, path in (("--runs", a.runs_dir), ("--media", a.media_dir)):
        if path.exists() and not path.is_dir():
            p.exit(2, f"reproduce.py: error: {name} {path} exists and is not a folder\n")
    return a


def main(argv=None) -> int:
    from taichi_slides.paper import campaign
    a = parse_args(argv)
    campaign.SLURM = a.slurm_opts
    try:
        return _main(a)
    except campaign.Submitted as done:
        print(str(done))
        return 0
    finally:
        campaign.SLURM = None


def _main(a) -> int:
    if a.scsm:
        from taichi_slides.paper import scsm
        return scsm.main(a)
    if a.oslo:
        from taichi_slides.paper import oslo
        return oslo.main(a)
    if a.scsm_held:
        from taichi_slides.paper import scsm_held
        return scsm_held.main(a)
    import matplotlib
    matplotlib.use("Agg")
    if a.asymptotics:
        from taichi_slides.paper import asym_run
        return asym_run.main(a, Progress, _load)
    from taichi_slides.paper import draw, experiments, results
    t0 = time.perf_counter()
    plan = build_plan(a.mode, a.parts, a.runs_dir, a.media_dir)
    a.runs_dir.mkdir(parents=True, exist_ok=True)
    a.media_dir.mkdir(parents=True, exist_ok=True)
    draws = draw.outputs(a.parts)
    progress = Progress(len(plan.runs) + len(plan.variants) + len(a.parts) + len(draws) + 1, a.quiet)
    try:
        run_sweep(plan, progress, a.workers, a.scheduler)
        variants = run_variants(plan, progress)
        data = experiments.analyse(plan, variants, progress)
        figures = {}
        for name in draws:
            progress.note(f"drawing {name}")
            figures[name] = draw.draw(name, data, plan, a.media_dir / name)
            progress.step(f"wrote {name}")
        results.write(data, plan, a.media_dir, wall=time.perf_counter() - t0, load=_load(), figures=figures)
        progress.step("wrote results.md, results.json")
    finally:
        progress.close()
    print(f"reproduce: {a.mode} mode, parts {', '.join(a.parts)}: outputs in {a.media_dir} "
          f"({time.perf_counter() - t0:.0f} s wall, load average {_load()})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
