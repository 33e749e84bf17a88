import json
import os
import tempfile
import time

import pytest

from taichi_slides import runtime, workspace

THREADS = 2

# Under pytest-xdist each worker keeps a Taichi kernel cache of its own (kept
# between sessions, so it stays warm): workers that share one contend for its
# lock, and a failed lock makes Taichi compile the kernel again from scratch
# (scripts/bench.py avoids the same contention the same way).  Command-line
# tests inherit the variable, so their runs use their worker's cache too.
# TAICHI_SLIDES_TEST_CACHE names the folder the per-worker caches go in (the
# temporary directory by default): an empty one measures a fresh clone.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
_CACHE_BASE = os.environ.get("TAICHI_SLIDES_TEST_CACHE") or tempfile.gettempdir()
if _WORKER and "TI_OFFLINE_CACHE_FILE_PATH" not in os.environ:
    os.environ["TI_OFFLINE_CACHE_FILE_PATH"] = os.path.join(
        _CACHE_BASE, f"taichi_slides-tests-ticache-{os.getuid()}-{_WORKER}")


# --- kernel compiles, counted ------------------------------------------------------------
# Printed at the end of a run (pytest_terminal_summary; under xdist the workers send
# theirs through `workeroutput`):
#   compiles  kernels this process and its command-line children added to the Taichi
#             cache (one file per compiled kernel; a kernel loaded from the cache adds none)
#   seconds   Taichi's own compile time of the test processes (Program's
#             get_total_compilation_time, summed over every ti.init; loads from the
#             cache count their few milliseconds)
#   built     workspaces built (a pool miss: its kernels compile or load), and reused
# TAICHI_SLIDES_COMPILE_LOG=DIR also writes one JSON line per test to DIR/WORKER.jsonl.

def _prog_seconds() -> float:
    import taichi as ti
    prog = ti.lang.impl.get_runtime().prog
    return prog.get_total_compilation_time() if prog is not None else 0.0


def _cache_folder() -> str | None:
    return os.environ.get("TI_OFFLINE_CACHE_FILE_PATH") or runtime.offline_cache_folder()


def _cache_entries() -> int:
    folder = _cache_folder()
    if not folder or not os.path.isdir(folder):
        return 0
    return sum(name.endswith(".tic") for _, _, names in os.walk(folder) for name in names)


class _CompileCount:
    def __init__(self):
        self.banked = {}     # Taichi's compile seconds of each program, by runtime generation
        self.built, self.reused = 0, 0
        self.keys = []       # the workspaces built by the current test
        self.entries0 = _cache_entries()

    def seconds(self) -> float:
        if runtime.generation() > 0:
            self.banked[runtime.generation()] = _prog_seconds()
        return sum(self.banked.values())

    def install(self):
        init, acquire = runtime.init, workspace.POOL.acquire

        def counted_init(*args, **kwargs):
            self.seconds()  # bank the program that this init ends
            return init(*args, **kwargs)

        def counted_acquire(key, factory):
            built = []

            def build():
                built.append(key)
                self.keys.append(repr(key))
                return factory()
            ws = acquire(key, build)
            self.built += len(built)
            self.reused += not built
            return ws

        runtime.init = counted_init
        workspace.POOL.acquire = counted_acquire


_COUNT = _CompileCount()
_COUNT.install()
_LOG = os.environ.get("TAICHI_SLIDES_COMPILE_LOG")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if not _LOG:
        yield
        return
    _COUNT.keys = []
    s0, e0, t0 = _COUNT.seconds(), _cache_entries(), time.perf_counter()
    yield
    row = {"test": item.nodeid, "worker": _WORKER or "main", "wall": round(time.perf_counter() - t0, 3),
           "compile_s": round(_COUNT.seconds() - s0, 3), "child_entries": _cache_entries() - e0,
           "built": _COUNT.keys}
    os.makedirs(_LOG, exist_ok=True)
    with open(os.path.join(_LOG, f"{_WORKER or 'main'}.jsonl"), "a") as f:
        f.write(json.dumps(row) + "\n")


def _own_numbers() -> dict:
    """This process's numbers, its compiled kernels written to the cache first."""
    seconds = _COUNT.seconds()
    if runtime.generation() > 0:
        import taichi as ti
        ti.reset()  # writes the kernels compiled here to the offline cache (as at exit)
    return {"compiles": _cache_entries() - _COUNT.entries0, "seconds": seconds,
            "built": _COUNT.built, "reused": _COUNT.reused}


def pytest_sessionfinish(session):
    numbers = _own_numbers()
    if hasattr(session.config, "workeroutput"):  # an xdist worker: to the controller
        session.config.workeroutput["taichi_compiles"] = json.dumps(numbers)
    elif not session.config.pluginmanager.has_plugin("taichi_compiles"):  # no workers
        session.config._taichi_compiles = {"main": numbers}


class _XdistCompiles:
    def __init__(self, config):
        self.config = config
        config._taichi_compiles = {}

    def pytest_testnodedown(self, node, error):
        data = getattr(node, "workeroutput", {}).get("taichi_compiles")
        if data:
            self.config._taichi_compiles[node.gateway.id] = json.loads(data)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    per = getattr(config, "_taichi_compiles", None)
    if not per:
        return
    total = {k: sum(n[k] for n in per.values()) for k in ("compiles", "seconds", "built", "reused")}
    workers = ", ".join(f"{w} {n['compiles']}" for w, n in sorted(per.items())) if len(per) > 1 else ""
    terminalreporter.write_line(
        f"taichi kernels: {total['compiles']} compiled into the cache (test processes and their "
        f"command-line runs{'; ' + workers if workers else ''}), {total['seconds']:.1f} s of Taichi "
        f"compile time in the test processes, {total['built']} workspaces built, {total['reused']} reused")


@pytest.fixture(scope="session", autouse=True)
def taichi_runtime():
    """The single ti.init of the test session (tests that re-init restore it)."""
    runtime.init("cpu", threads=THREADS)
    yield


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long statistical runs (deselect with -m 'not slow')")
    if getattr(config.option, "numprocesses", None) and not hasattr(config, "workerinput"):
        config.pluginmanager.register(_XdistCompiles(config), "taichi_compiles")
