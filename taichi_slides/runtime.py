"""The one place that calls `ti.init`.

`ti.init` resets every field, so it is called from the command line entry
point, from scripts and from one pytest fixture, never at import time.  The
requested arch is passed explicitly; if Taichi starts on another arch (it
falls back to the CPU when no GPU is found) we refuse instead of running
silently on the wrong device.  Taichi's offline cache of compiled kernels is
put in a folder that can be written (see `offline_cache_folder`).
"""
from __future__ import annotations

import contextlib
import ctypes.util
import io
import os
import sys
import tempfile
import time

import taichi as ti

ARCHES = {"cpu": ti.cpu, "gpu": ti.cuda, "cuda": ti.cuda, "vulkan": ti.vulkan}


class RuntimeSetupError(RuntimeError):
    """Taichi could not start as asked."""


_state = {"arch": None, "threads": None, "generation": 0, "init_seconds": 0.0}
_cache: dict[str, str | None] = {}


def _writable_folder(path: str) -> str | None:
    """None if `path` is (or can be made) a folder we can write into, else why not."""
    try:
        os.makedirs(path, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".probe-")
        os.close(fd)
        os.remove(probe)
        return None
    except OSError as exc:
        return exc.strerror or exc.__class__.__name__


CACHE_MAX_BYTES = 1 << 30   # Taichi's kernel cache may grow to this (1 GiB; its setting is a 32-bit int) before it is pruned


def offline_cache_folder() -> str | None:
    """A writable folder for Taichi's offline cache, or None to run without one.

    Taichi's default folder is under HOME; where it cannot be written (a
    read-only HOME) Taichi crashes at exit while saving the cache.  Then a
    private folder in the temporary directory is used instead, and the run
    says so once.
    """
    if "folder" in _cache:
        return _cache["folder"]
    default = os.environ.get("TI_OFFLINE_CACHE_FILE_PATH") or \
        ti.lang.impl.default_cfg().offline_cache_file_path
    why = _writable_folder(default)
    folder = default
    if why is not None:
        folder = os.path.join(tempfile.gettempdir(), f"taichi_slides-ticache-{os.getuid()}")
        try:  # shared /tmp: only a folder of our own, not a link planted by someone else
            os.makedirs(folder, mode=0o700, exist_ok=True)
            info = os.lstat(folder)
            ours = os.path.isdir(folder) and not os.path.islink(folder) and info.st_uid == os.getuid()
        except OSError:
            ours = False
        if not ours or _writable_folder(folder) is not None:
            try:
                folder = tempfile.mkdtemp(prefix="taichi_slides-ticache-")
            except OSError:
                folder = None
        print(f"note: Taichi's kernel cache {default} is not writable ({why}); "
              + (f"using {folder} instead" if folder else "running without a kernel cache"),
              file=sys.stderr)
    _cache["folder"] = folder
    return folder


def init(arch: str = "cpu", threads: int | None = None, debug: bool = False) -> None:
    """Start (or restart) Taichi on `arch` with at most `threads` CPU threads."""
    if arch not in ARCHES:
        raise RuntimeSetupError(f"arch must be one of {', '.join(ARCHES)}, got {arch!r}")
    if threads is not None and threads < 1:
        raise RuntimeSetupError(f"threads must be >= 1, got {threads}")
    if "TI_ARCH" in os.environ:
        # TI_ARCH silently overrides the arch argument; refuse the ambiguity.
        raise RuntimeSetupError("unset TI_ARCH: taichi_slides chooses the arch with --arch")
    kwargs = {"arch": ARCHES[arch], "enable_fallback": False, "debug": debug, "log_level": ti.WARN,
              "default_ip": ti.i32, "default_fp": ti.f64, "random_seed": 0}
    if threads is not None:
        kwargs["cpu_max_num_threads"] = int(threads)
    folder = offline_cache_folder()
    if folder is None:
        kwargs["offline_cache"] = False
    elif folder != os.environ.get("TI_OFFLINE_CACHE_FILE_PATH"):
        # Taichi reads that variable itself, and warns when an argument repeats it
        kwargs["offline_cache_file_path"] = folder
    if folder is not None:
        # Taichi's default bound (100 MB; at exit, over it, the least recently used quarter is
        # deleted) is below what one test run or a campaign of many shapes compiles (90 MB,
        # ~2,500 kernels): the cache then deleted kernels every next run needed again
        kwargs["offline_cache_max_size_of_files"] = CACHE_MAX_BYTES
    if arch in ("gpu", "cuda") and ctypes.util.find_library("cuda") is None:
        raise RuntimeSetupError(f"arch {arch!r} needs an NVIDIA driver (libcuda), and none is installed here")
    start = time.perf_counter()
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # ti.init prints "[Taichi] Starting on ..."
            ti.init(**kwargs)
    except RuntimeError as exc:  # raised by enable_fallback=False when the arch is missing
        raise RuntimeSetupError(f"arch {arch!r} is not available on this machine ({exc})") from None
    got = ti.lang.impl.current_cfg().arch
    if got != ARCHES[arch]:
        ti.reset()
        raise RuntimeSetupError(f"arch {arch!r} is not available on this machine (Taichi offered {got.name})")
    _state.update(arch=arch, threads=threads, init_seconds=time.perf_counter() - start)
    _state["generation"] += 1


def ensure_initialized() -> None:
    if _state["arch"] is None:
        raise RuntimeSetupError("call taichi_slides.runtime.init(arch=...) before creating an engine")


def generation() -> int:
    """Bumped by every `init`; caches of compiled workspaces key on it."""
    return _state["generation"]


def is_gpu() -> bool:
    return _state["arch"] not in (None, "cpu")
