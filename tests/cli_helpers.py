"""Helpers of the command-line tests (test_cli, test_faults): run `simulate.main` in-process."""
import hashlib

import pytest

from taichi_slides import runtime, simulate

from .conftest import THREADS


@pytest.fixture(autouse=True)
def restore_runtime():
    yield
    runtime.init("cpu", threads=THREADS)  # main() re-inits Taichi; give later tests theirs back


def run_cli(*args):
    return simulate.main([str(a) for a in args])


def digest(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()
