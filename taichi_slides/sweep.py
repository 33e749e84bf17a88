"""Parameter sweeps on Dask: one `simulate` run per grid point, in parallel.

    python -m taichi_slides.sweep --scene fig6 --set mu0=1,0.8,0.6,0.4,0.2 --dir runs/fig6
    python -m taichi_slides.sweep --scene fig4 --set L=12,24,48,96,192 --scheduler tcp://host:8786

Each grid point runs `python -m taichi_slides.simulate` in its own process (a
Taichi runtime per process), with the scene, the extra flags and its grid
values, writing DIR/NAME.h5.  Without --scheduler a local cluster of
--workers processes is started; with it, the runs go to that (remote) cluster.
Existing complete files are skipped, so a cut sweep is resumed by running it again.
"""
from __future__ import annotations

import argparse
import itertools
import os
import subprocess
import sys

from .config import ConfigError
from .recorder import RunFileError, read_run


def grid_points(settings: list[str]) -> list[dict[str, str]]:
    """['mu0=1,0.5', 'L=12,24'] -> the cartesian product as dicts of flag values."""
    axes = []
    for item in settings:
        key, sep, values = item.partition("=")
        if not sep or not key or not values:
            raise ConfigError(f"--set must look like KEY=V1,V2,..., got {item!r}")
        axes.append([(key.strip().replace("_", "-"), v.strip()) for v in values.split(",") if v.strip()])
    return [dict(point) for point in itertools.product(*axes)]


def run_name(point: dict[str, str]) -> str:
    return "_".join(f"{k.replace('-', '')}{v}" for k, v in point.items()) or "run"


def simulate_command(scene: str, extra: list[str], point: dict[str, str], out: str) -> list[str]:
    flags = [f for k, v in point.items() for f in (f"--{k}", v)]
    return [sys.executable, "-m", "taichi_slides.simulate", "--scene", scene, *extra, *flags,
            "--out", out, "--quiet"]


def run_one(command: list[str]) -> tuple[list[str], int, str]:
    """Executed on a worker: one simulate process."""
    proc = subprocess.run(command, capture_output=True, text=True)
    return command, proc.returncode, (proc.stdout + proc.stderr)[-2000:]


def is_complete(path: str) -> bool:
    try:
        return read_run(path, records=False).status == "complete"
    except RunFileError:
        return False


def sweep(scene: str, settings: list[str], directory: str, extra: list[str] | None = None,
          scheduler: str | None = None, workers: int = 2) -> list[str]:
    """Run every grid point; returns the output paths (raises if a run failed).

    workers = 0 without a scheduler runs the points one after the other, without Dask.
    """
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        if workers or scheduler:
            raise ConfigError("sweeps need Dask: pip install 'taichi_slides[sweep]' (or --workers 0)") from None
    os.makedirs(directory, exist_ok=True)
    points = grid_points(settings)
    outs = [os.path.join(directory, run_name(p) + ".h5") for p in points]
    todo = [simulate_command(scene, list(extra or []), p, o) for p, o in zip(points, outs)
            if not is_complete(o)]
    if todo and workers == 0 and not scheduler:  # no Dask: one run after the other
        results = [run_one(cmd) for cmd in todo]
        _raise_on_failure(results)
    elif todo:
        if scheduler:
            client = Client(scheduler)
        else:  # one single-threaded Taichi process per worker
            client = Client(LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                         dashboard_address=None))
        with client:
            results = client.gather(client.map(run_one, todo, pure=False))
        _raise_on_failure(results)
    return outs


def _raise_on_failure(results) -> None:
    failed = [(cmd, code, log) for cmd, code, log in results if code != 0]
    if failed:
        cmd, code, log = failed[0]
        raise RuntimeError(f"{len(failed)} run(s) failed; first: exit {code}: {' '.join(cmd)}\n{log}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m taichi_slides.sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="default")
    p.add_argument("--set", action="append", default=[], metavar="KEY=V1,V2",
                   help="a grid axis (repeat for a product grid)")
    p.add_argument("--dir", required=True, help="folder of the output files")
    p.add_argument("--workers", type=int, default=2, help="local Dask workers; 0: one run after the other")
    p.add_argument("--scheduler", help="address of a running Dask scheduler")
    args, extra = p.parse_known_args(argv)
    try:
        outs = sweep(args.scene, args.set, args.dir, extra, args.scheduler, args.workers)
    except ConfigError as exc:
        print(f"sweep: error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(outs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
