import pytest

from taichi_slides import runtime

THREADS = 2


@pytest.fixture(scope="session", autouse=True)
def taichi_runtime():
    """The single ti.init of the test session (tests that re-init restore it)."""
    runtime.init("cpu", threads=THREADS)
    yield


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long statistical runs (deselect with -m 'not slow')")
