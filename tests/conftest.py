import os
import tempfile

import pytest

from taichi_slides import runtime

THREADS = 2

# Under pytest-xdist each worker keeps a Taichi kernel cache of its own (kept
# between sessions, so it stays warm): workers that share one contend for its
# lock, and a failed lock makes Taichi compile the kernel again from scratch
# (scripts/bench.py avoids the same contention the same way).  Command-line
# tests inherit the variable, so their runs use their worker's cache too.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
if _WORKER and "TI_OFFLINE_CACHE_FILE_PATH" not in os.environ:
    os.environ["TI_OFFLINE_CACHE_FILE_PATH"] = os.path.join(
        tempfile.gettempdir(), f"taichi_slides-tests-ticache-{os.getuid()}-{_WORKER}")


@pytest.fixture(scope="session", autouse=True)
def taichi_runtime():
    """The single ti.init of the test session (tests that re-init restore it)."""
    runtime.init("cpu", threads=THREADS)
    yield


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long statistical runs (deselect with -m 'not slow')")
