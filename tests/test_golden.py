"""Golden runs: today's results pinned bit for bit.

Each case in `CASES` is a small run (a few hundred grains) whose records and
final state were written to `tests/data/golden/NAME.npz` by an earlier version.
The engines, and a whole command-line run, must reproduce them exactly.  A
change that moves any number here is a change of results: it needs a
deliberate, documented version change (tests/data/golden/README.md) and a
regeneration with

    python -m tests.test_golden --regenerate

which is never done by the tests themselves.  `--regenerate NAME ...` writes only the
named cases (how a new case is added without touching the others' files).
"""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from taichi_slides import ModelConfig, runtime
from taichi_slides.dense import DenseEngine
from taichi_slides.engine import FastEngine
from taichi_slides.schema import RECORD_FIELDS, TOTAL_FIELDS

DATA = os.path.join(os.path.dirname(__file__), "data", "golden")
GOLDEN_VERSION = 1  # bump, with a note in tests/data/golden/README.md, whenever results change on purpose

# name -> (model parameters, run parameters)
CASES = {
    "open_mu04": (dict(L=16, W=12, mu0=0.4), dict(replicas=2, seed=11, init="random", grains=400)),
    "periodic_mu1": (dict(L=12, W=10, mu0=1.0, boundary="periodic"),
                     dict(replicas=2, seed=12, init="random", grains=400)),
    "open_mu07_memory1": (dict(L=14, mu0=0.7, memory=1),
                          dict(replicas=2, seed=13, init="random", grains=300)),
    "periodic_mu07_global": (dict(L=10, mu0=0.7, boundary="periodic", disorder="global"),
                             dict(replicas=2, seed=14, init="empty", grains=300)),
    "open_mu04_steep": (dict(L=10, W=9, mu0=0.4, hc=3, sigma_c=2, memory=3),
                        dict(replicas=3, seed=15, init="empty", grains=300)),
    "open_mu0_slope_only": (dict(L=9, W=7, mu0=0.0, sigma_c=3),
                            dict(replicas=2, seed=16, init="empty", grains=300)),
    # the second model (docs/MODEL.md, "A second model"), added with it; its first rule,
    # redraw = step, named since redraw = toppling became scsm's default
    "scsm_open_p05": (dict(L=14, W=12, model="scsm", sigma_1=2, sigma_2=4, p=0.5, redraw="step"),
                      dict(replicas=2, seed=17, init="ramp", grains=400)),
    "scsm_periodic_global_memory2": (dict(L=10, model="scsm", sigma_1=1, sigma_2=3, p=0.3, boundary="periodic",
                                          disorder="global", memory=2, redraw="step"),
                                     dict(replicas=2, seed=18, init="random", grains=300)),
    # redraw = toppling (held thresholds, "When the critical slope is redrawn"), added with it:
    # the thresholds are pinned with the state
    "scsm_toppling_open_p05": (dict(L=14, W=12, model="scsm", sigma_1=2, sigma_2=4, p=0.5, redraw="toppling"),
                               dict(replicas=2, seed=19, init="ramp", grains=400)),
    "scsm_toppling_periodic_p03": (dict(L=10, W=8, model="scsm", sigma_1=2, sigma_2=3, p=0.3,
                                        boundary="periodic", redraw="toppling"),
                                   dict(replicas=2, seed=20, init="random", grains=300)),
    "oslo_1d": (dict(L=24, W=1, model="scsm", sigma_1=2, sigma_2=3, p=0.5, boundary="periodic",
                     redraw="toppling"),
                dict(replicas=2, seed=21, init="empty", grains=600)),
}
DENSE_GRAINS = 40  # the dense stepper is slow: it checks a prefix of every case
CLI_ARGS = ["--L", "16", "--width", "12", "--mu0", "0.6", "--transient", "300", "--grains", "500",
            "--replicas", "2", "--seed", "7", "--init", "random", "--batch", "128"]


def run_case(name: str, engine=FastEngine, grains: int | None = None) -> dict[str, np.ndarray]:
    model, run = CASES[name]
    cfg = ModelConfig(**model)
    with engine(cfg, replicas=run["replicas"], seed=run["seed"], batch=128) as eng:
        eng.initialize(run["init"])
        records = eng.run(run["grains"] if grains is None else grains)
        out = {f"records/{k}": v for k, v in records.items()}
        out["state/height"] = eng.heights()
        out["state/grains"] = eng.grains()
        for k, v in eng.totals().items():
            out[f"state/totals/{k}"] = v
        if cfg.held_thresholds:
            out["state/threshold"] = eng.thresholds()
    return out


def run_cli_case(tmp_dir: str) -> dict[str, np.ndarray]:
    from taichi_slides import simulate
    from taichi_slides.recorder.reader import read_run
    path = os.path.join(tmp_dir, "golden_cli.h5")
    assert simulate.main([*CLI_ARGS, "--out", path, "--quiet"]) == 0
    data = read_run(path)
    out = {f"records/{k}": v for k, v in data.records.items()}
    out["state/height"] = data.state["heights"]
    out["state/grains"] = data.state["grains"]
    for k, v in data.state["totals"].items():
        out[f"state/totals/{k}"] = v
    return out


def load(name: str) -> dict[str, np.ndarray]:
    with np.load(os.path.join(DATA, f"{name}.npz")) as z:
        assert int(z["golden_version"]) == GOLDEN_VERSION, "golden files of another version"
        return {k: z[k] for k in z.files if k != "golden_version"}


def assert_same(got: dict[str, np.ndarray], want: dict[str, np.ndarray], prefix_grains=None) -> None:
    assert sorted(got) == sorted(want)
    for key, w in want.items():
        g = got[key]
        if prefix_grains is not None:
            if key.startswith("records/"):
                w = w[:, :prefix_grains]
            else:
                continue  # the final state belongs to the whole run
        assert g.dtype == w.dtype, key
        np.testing.assert_array_equal(g, w, err_msg=key)


def test_golden_files_cover_every_observable():
    for name in CASES:
        keys = set(load(name))
        assert {f"records/{k}" for k in RECORD_FIELDS} <= keys
        assert {f"state/totals/{k}" for k in TOTAL_FIELDS} <= keys


@pytest.mark.parametrize("name", sorted(CASES))
def test_fast_engine_reproduces_golden(name):
    assert_same(run_case(name), load(name))


@pytest.mark.parametrize("name", sorted(CASES))
def test_dense_engine_reproduces_golden_prefix(name):
    assert_same(run_case(name, DenseEngine, DENSE_GRAINS), load(name), prefix_grains=DENSE_GRAINS)


def test_command_line_run_reproduces_golden(tmp_path):
    try:
        got = run_cli_case(str(tmp_path))
    finally:
        from .conftest import THREADS
        runtime.init("cpu", threads=THREADS)  # main() re-inits Taichi
    assert_same(got, load("cli"))


def regenerate(names: list[str] | None = None) -> None:
    import tempfile
    runtime.init("cpu", threads=2)
    os.makedirs(DATA, exist_ok=True)
    unknown = sorted(set(names or ()) - set(CASES) - {"cli"})
    if unknown:
        sys.exit(f"no golden case {unknown[0]!r}; cases: {', '.join(sorted(CASES))}, cli")
    results = {name: run_case(name) for name in CASES if names is None or name in names}
    if names is None or "cli" in names:
        with tempfile.TemporaryDirectory() as tmp:
            results["cli"] = run_cli_case(tmp)
    for name, arrays in results.items():
        np.savez_compressed(os.path.join(DATA, f"{name}.npz"), golden_version=GOLDEN_VERSION, **arrays)
        print(f"wrote {name}.npz: {arrays['records/size'].shape} records, "
              f"{int(arrays['state/totals/topplings'].sum())} topplings")


if __name__ == "__main__":
    if sys.argv[1:2] != ["--regenerate"]:
        sys.exit("usage: python -m tests.test_golden --regenerate [NAME ...]   (changes the pinned results)")
    regenerate(sys.argv[2:] or None)
