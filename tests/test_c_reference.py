"""The plain C reference (scripts/c_reference/slides_ref.c) against the fast engine.

A third implementation of MODEL.md, written separately in C with the same
counter-based hash: its records, final heights and grain counters must equal
the fast engine's bit for bit, on every golden case (open and periodic sides,
memory 1 and 3, global disorder, steep hc / sigma_c, mu0 = 0 and 1) and on a
periodic W = 1 lattice.  Skipped where no C compiler is installed.
"""
import numpy as np
import pytest

from taichi_slides import ModelConfig
from taichi_slides import c_reference as ref
from taichi_slides.engine import FastEngine
from taichi_slides.schema import RECORD_DTYPES
from tests.test_golden import CASES

TRANSIENT = 60  # grains driven before the compared ones (the C program's transient)
EXTRA = {"periodic_W1": (dict(L=8, W=1, mu0=0.6, boundary="periodic"),
                         dict(replicas=2, seed=3, init="random", grains=300))}


@pytest.fixture(scope="module")
def exe():
    try:
        return ref.build()
    except ref.NoCompiler as exc:
        pytest.skip(str(exc))


# the C program knows the tadic model only (scsm is checked against the oracle, tests/test_scsm.py)
TADIC_CASES = [name for name, (model, _) in CASES.items() if model.get("model", "tadic") == "tadic"]


@pytest.mark.parametrize("name", [*TADIC_CASES, *EXTRA])
def test_c_reference_equals_the_fast_engine(exe, name):
    model, run = {**CASES, **EXTRA}[name]
    cfg = ModelConfig(**model)
    with FastEngine(cfg, replicas=run["replicas"], seed=run["seed"], batch=128) as eng:
        eng.initialize(run["init"])
        eng.run(TRANSIENT)
        records = eng.run(run["grains"])
        heights, grains = eng.heights(), eng.grains()
    c = ref.run(cfg, run["replicas"], run["seed"], run["init"], TRANSIENT, run["grains"], exe)
    assert records["mass"].sum() > 0  # something toppled
    for k, v in records.items():
        assert c[k].dtype == RECORD_DTYPES[k]
        np.testing.assert_array_equal(c[k], v, err_msg=k)
    np.testing.assert_array_equal(c["heights"], heights)
    np.testing.assert_array_equal(c["grains"], grains)
    assert int(grains[0]) == TRANSIENT + run["grains"]
