"""Build and run the plain C reference (`scripts/c_reference/slides_ref.c`) from Python.

`build()` compiles it with the system `cc -O2` into a cache folder (once per
source version); `command()` gives the command line of one run, and
`read_output()` reads what it wrote back into the project's record layout, so
callers can compare it with the engines bit for bit.

The C source stays in the repository, beside the scripts (it is no part of the
package), found by its path from the repository root: a checkout or an editable
install has it; elsewhere `build()` says in one line that it is absent.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile

import numpy as np

from taichi_slides.config import ModelConfig
from taichi_slides.schema import RECORD_DTYPES, RECORD_FIELDS

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOURCE = os.path.join(REPO, "scripts", "c_reference", "slides_ref.c")
CFLAGS = ("-O2",)


class NoCompiler(RuntimeError):
    """No C compiler on this machine, no C source, or the build failed: the C comparison is skipped."""


def build(cache_dir: str | None = None) -> str:
    """Path of the compiled reference; compiles it when the source changed."""
    if not os.path.exists(SOURCE):
        raise NoCompiler(f"no C reference source at {SOURCE} (it is in the repository, not in an installed "
                         "package): the C reference is skipped")
    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        raise NoCompiler(f"no C compiler ({cc!r} not found): the C reference is skipped")
    with open(SOURCE, "rb") as fh:
        digest = hashlib.sha1(fh.read() + " ".join(CFLAGS).encode()).hexdigest()[:12]
    cache_dir = cache_dir or os.path.join(tempfile.gettempdir(), f"taichi_slides_cref-{os.getuid()}")
    os.makedirs(cache_dir, exist_ok=True)
    exe = os.path.join(cache_dir, f"slides_ref-{digest}")
    if not os.path.exists(exe):
        tmp = f"{exe}.{os.getpid()}"
        proc = subprocess.run([cc, *CFLAGS, "-o", tmp, SOURCE], capture_output=True, text=True)
        if proc.returncode != 0:
            raise NoCompiler(f"{cc} failed to build the C reference: {proc.stderr.strip()[:300]}")
        os.replace(tmp, exe)
    return exe


def command(exe: str, cfg: ModelConfig, replicas: int, seed: int, init: str, transient: int,
            grains: int, out: str) -> list[str]:
    if init not in ("empty", "random"):
        raise ValueError(f"the C reference starts from empty or random, not {init!r}")
    return [exe, str(cfg.L), str(cfg.W), str(int(cfg.boundary == "periodic")), str(cfg.hc),
            str(cfg.sigma_c), str(cfg.mu0_threshold), str(cfg.memory_steps),
            str(int(cfg.disorder == "global")), str(seed), str(replicas),
            str(int(init == "random")), str(transient), str(grains), out]


def read_output(path: str, cfg: ModelConfig, replicas: int, grains: int) -> dict[str, np.ndarray]:
    """Records (replicas, grains) by name, plus 'heights' (replicas, L, W) and 'grains'."""
    out, offset = {}, 0
    for name in RECORD_FIELDS:
        dt = np.dtype(RECORD_DTYPES[name])
        out[name] = np.fromfile(path, dt, replicas * grains, offset=offset).reshape(replicas, grains)
        offset += replicas * grains * dt.itemsize
    out["heights"] = np.fromfile(path, np.int32, replicas * cfg.sites, offset=offset).reshape(
        replicas, cfg.L, cfg.W)
    offset += replicas * cfg.sites * 4
    out["grains"] = np.fromfile(path, np.int64, replicas, offset=offset)
    return out


def run(cfg: ModelConfig, replicas: int, seed: int, init: str, transient: int, grains: int,
        exe: str | None = None) -> dict[str, np.ndarray]:
    """One run of the C reference; its records and final state."""
    exe = exe or build()
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "ref.bin")
        subprocess.run(command(exe, cfg, replicas, seed, init, transient, grains, out),
                       check=True, capture_output=True)
        return read_output(out, cfg, replicas, grains)
