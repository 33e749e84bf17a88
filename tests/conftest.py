import fcntl
import json
import os
import tempfile
import time

import pytest
import taichi as ti

from taichi_slides import runtime, workspace

THREADS = 2

# Taichi's offline cache keys a kernel by its code, its compile-time switches and
# the ids of the fields it touches, and field ids count up from each ti.init: a
# workspace of one shape gets one key only where the same fields were made before
# it since the last ti.init.  So that a kernel compiles once for every worker and
# every later run:
# - each test file starts from a fresh ti.init (`fresh_taichi_per_file`), and under
#   xdist a whole file runs on one worker, in order (`--dist loadfile`): the fields
#   made before any workspace, hence the keys, are the same in every run;
# - the test processes of all workers share one cache (TAICHI_SLIDES_TEST_CACHE,
#   the temporary directory by default).  Taichi guards its cache with a lock file
#   that it gives up on after 0.2 s (and then compiles again, or drops what it
#   compiled); every ti.init of a test process, where Taichi writes the kernels the
#   last program compiled and reads the cache's index (`_read_cache_index`), holds
#   a lock of ours instead, so two workers never meet on Taichi's;
# - command-line runs in child processes cannot take that lock: they inherit a
#   cache of their worker's own (TI_OFFLINE_CACHE_FILE_PATH), which only that
#   worker's children use, one at a time, as before.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
_CACHE_BASE = os.environ.get("TAICHI_SLIDES_TEST_CACHE") or tempfile.gettempdir()
_SHARED = os.path.join(_CACHE_BASE, f"taichi_slides-tests-ticache-{os.getuid()}-shared")
if _WORKER and "TI_OFFLINE_CACHE_FILE_PATH" not in os.environ:
    os.environ["TI_OFFLINE_CACHE_FILE_PATH"] = os.path.join(
        _CACHE_BASE, f"taichi_slides-tests-ticache-{os.getuid()}-{_WORKER}")
    os.makedirs(_SHARED, exist_ok=True)
    runtime._cache["folder"] = _SHARED  # this process's programs (runtime.offline_cache_folder)
else:
    _SHARED = None


def _shared_cache_lock():
    """Held around every ti.init of a worker (None: no shared cache)."""
    if _SHARED is None:
        return None
    lock = open(os.path.join(_SHARED, ".taichi_slides-tests.lock"), "a")
    fcntl.flock(lock, fcntl.LOCK_EX)
    return lock


@ti.kernel
def _read_cache_index():
    pass  # its compile makes the new program read the cache's index (Taichi does it at the first)


# --- kernel compiles, counted ------------------------------------------------------------
# Printed at the end of a run (pytest_terminal_summary; under xdist the workers send
# theirs through `workeroutput`):
#   compiled  kernels added to the Taichi caches (one file per compiled kernel; a kernel
#             loaded from a cache adds none): the test processes' and their command-line
#             children's
#   seconds   Taichi's own compile time of the test processes (Program's
#             get_total_compilation_time, summed over every ti.init; a load from the
#             cache counts its milliseconds)
#   built     workspaces built (a pool miss: their kernels compile or load), and reused
# TAICHI_SLIDES_COMPILE_LOG=DIR also writes one JSON line per test to DIR/WORKER.jsonl.

def _prog_seconds() -> float:
    prog = ti.lang.impl.get_runtime().prog
    return prog.get_total_compilation_time() if prog is not None else 0.0


def _cache_entries(folder: str | None) -> int:
    if not folder or not os.path.isdir(folder):
        return 0
    return sum(name.endswith(".tic") for _, _, names in os.walk(folder) for name in names)


# the caches the test processes write (shared by the workers; counted by the controller)
# and the one their children write (per worker; the same folder without xdist)
_OWN_CACHE = _SHARED or os.environ.get("TI_OFFLINE_CACHE_FILE_PATH") or runtime.offline_cache_folder()
_CHILD_CACHE = os.environ.get("TI_OFFLINE_CACHE_FILE_PATH") if _SHARED else None


class _CompileCount:
    def __init__(self):
        self.banked = {}     # Taichi's compile seconds of each program, by runtime generation
        self.built, self.reused = 0, 0
        self.keys = []       # the workspaces built by the current test
        self.own0, self.child0 = _cache_entries(_OWN_CACHE), _cache_entries(_CHILD_CACHE)

    def seconds(self) -> float:
        if runtime.generation() > 0:
            self.banked[runtime.generation()] = _prog_seconds()
        return sum(self.banked.values())

    def install(self):
        init, acquire = runtime.init, workspace.POOL.acquire

        def counted_init(*args, **kwargs):
            self.seconds()  # bank the program that this init ends
            lock = _shared_cache_lock()
            # the children's cache stays in the environment, but out of ti.init's sight: it
            # warns when its argument (the shared cache) overrides the variable
            children = os.environ.pop("TI_OFFLINE_CACHE_FILE_PATH", None) if lock is not None else None
            try:
                init(*args, **kwargs)  # writes the last program's kernels to the cache
                if lock is not None:
                    _read_cache_index()
            finally:
                if children is not None:
                    os.environ["TI_OFFLINE_CACHE_FILE_PATH"] = children
                if lock is not None:
                    lock.close()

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
    folder = _CHILD_CACHE or _OWN_CACHE
    s0, e0, t0 = _COUNT.seconds(), _cache_entries(folder), time.perf_counter()
    yield
    row = {"test": item.nodeid, "worker": _WORKER or "main", "wall": round(time.perf_counter() - t0, 3),
           "compile_s": round(_COUNT.seconds() - s0, 3), "child_entries": _cache_entries(folder) - e0,
           "built": _COUNT.keys}
    os.makedirs(_LOG, exist_ok=True)
    with open(os.path.join(_LOG, f"{_WORKER or 'main'}.jsonl"), "a") as f:
        f.write(json.dumps(row) + "\n")


def _own_numbers() -> dict:
    """This process's numbers, the kernels it compiled written to the cache first."""
    seconds = _COUNT.seconds()
    if runtime.generation() > 0:
        lock = _shared_cache_lock()
        ti.reset()  # writes the kernels compiled here to the offline cache (as at exit)
        if lock is not None:
            lock.close()
    own = 0 if _SHARED else _cache_entries(_OWN_CACHE) - _COUNT.own0  # shared: the controller counts
    return {"compiles": own + _cache_entries(_CHILD_CACHE) - _COUNT.child0, "seconds": seconds,
            "built": _COUNT.built, "reused": _COUNT.reused}


def pytest_sessionfinish(session):
    if hasattr(session.config, "workerinput") or not session.config.pluginmanager.has_plugin("taichi_compiles"):
        numbers = _own_numbers()
        if hasattr(session.config, "workeroutput"):  # an xdist worker: to the controller
            session.config.workeroutput["taichi_compiles"] = json.dumps(numbers)
        else:
            session.config._taichi_compiles = {"main": numbers}


class _XdistCompiles:
    """The controller's side: the workers' numbers, and the cache they share."""

    def __init__(self, config):
        self.config = config
        self.shared = os.path.join(_CACHE_BASE, f"taichi_slides-tests-ticache-{os.getuid()}-shared")
        self.shared0 = _cache_entries(self.shared)
        config._taichi_compiles = {}

    def pytest_testnodedown(self, node, error):
        data = getattr(node, "workeroutput", {}).get("taichi_compiles")
        if data:
            self.config._taichi_compiles[node.gateway.id] = json.loads(data)

    def shared_compiles(self) -> int:
        return _cache_entries(self.shared) - self.shared0


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    per = getattr(config, "_taichi_compiles", None)
    if not per:
        return
    total = {k: sum(n[k] for n in per.values()) for k in ("compiles", "seconds", "built", "reused")}
    plugin = config.pluginmanager.get_plugin("taichi_compiles")
    where = ""
    if plugin is not None:
        shared = plugin.shared_compiles()
        where = (f" ({shared} by the test processes into their shared cache, "
                 f"{total['compiles']} by command-line children into their workers' own)")
        total["compiles"] += shared
    if not (total["compiles"] or total["built"]):
        return  # nothing of Taichi's ran (a collection, or tests without engines)
    terminalreporter.write_line(
        f"taichi: {total['compiles']} kernels compiled{where}, {total['seconds']:.1f} s of Taichi "
        f"compile time in the test processes, {total['built']} workspaces built, {total['reused']} reused")


@pytest.fixture(scope="session", autouse=True)
def taichi_runtime():
    """The session's ti.init (tests that re-init restore it; each file starts afresh)."""
    runtime.init("cpu", threads=THREADS)
    yield


@pytest.fixture(scope="module", autouse=True)
def fresh_taichi_per_file(taichi_runtime):
    """Each test file starts from a fresh ti.init, so that its kernels' cache keys do not
    depend on the files run before it on the same worker (see the top of this file)."""
    prog = ti.lang.impl.get_runtime().prog
    untouched = prog is not None and prog.get_snode_tree_size() <= 1 and ti.lang.impl._root_fb.empty
    if not untouched or runtime._state["threads"] != THREADS:
        runtime.init("cpu", threads=THREADS)
    yield


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long statistical runs (deselect with -m 'not slow')")
    if getattr(config.option, "numprocesses", None) and not hasattr(config, "workerinput"):
        config.pluginmanager.register(_XdistCompiles(config), "taichi_compiles")
        if config.option.dist == "load":  # xdist's default: whole files to a worker instead
            config.option.dist = "loadfile"
