"""The benchmark's workloads, its targets, and how it starts its child processes."""
from __future__ import annotations

import os
import sys
import tempfile
from dataclasses import dataclass

import taichi_slides

TARGET_RATIO = 0.6
TARGET_SPEEDUP = 1.8
SPEEDUP_WORKLOADS = (2, 3)  # the target's two workloads (numbers in WORKLOADS, from 1)


@dataclass(frozen=True)
class Workload:
    label: str
    model: dict
    grains: int  # G: recorded grains per replica of the shorter run; the marginal G grains
    # cost the project about 2 s of CPU, so the noise of start-up (about 0.1 s) stays small


WORKLOADS = (
    Workload("L=32 mu0=0.7 open", dict(L=32, mu0=0.7), 500_000),
    Workload("L=64 mu0=0.7 open", dict(L=64, mu0=0.7), 300_000),
    Workload("L=128 mu0=0.4 open", dict(L=128, mu0=0.4), 150_000),
    Workload("L=128 mu0=1 periodic", dict(L=128, mu0=1.0, boundary="periodic"), 150_000),
    Workload("L=48 mu0=0.2 periodic", dict(L=48, mu0=0.2, boundary="periodic"), 300_000),
    Workload("L=512 mu0=0.7 open", dict(L=512, mu0=0.7), 30_000),
)
SEED = 1
# The package root, first on the children's path: a child imports the taichi_slides
# this process imported, whatever the folder it starts in.
_PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(taichi_slides.__file__)))
# A private Taichi offline cache: the shared one's lock, contended by other
# processes, sometimes fails and the kernel is then compiled from scratch.
CHILD_ENV = {**os.environ, "TI_OFFLINE_CACHE_FILE_PATH": os.path.join(
    tempfile.gettempdir(), f"taichi_slides_bench_ticache-{os.getuid()}"),
    "PYTHONPATH": os.pathsep.join([_PACKAGE_ROOT, *filter(None, [os.environ.get("PYTHONPATH")])])}
PARTS = ("kernel", "records", "hdf5", "writer", "python")
PART_NAMES = {"kernel": "kernel", "records": "record handling", "hdf5": "HDF5 / hand-off",
              "writer": "writer process", "python": "Python overhead"}


def child_command(*args: str) -> list[str]:
    """The command line of a child of the benchmark (`--child ...`, `--engine-child ...`)."""
    return [sys.executable, "-m", "taichi_slides.bench", *args]
