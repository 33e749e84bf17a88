"""Find a large avalanche with the fast engine and replay it step by step.

Results are a pure function of (state, grain counter, seed), so the fast engine
can search a long stretch of grains, and the dense stepper can then replay the
chosen one from the state just before it, one synchronous step per frame.  The
replayed record is checked against the one the search found.
"""
from __future__ import annotations

import numpy as np

from .config import ModelConfig
from .dense import DenseEngine
from .engine import FastEngine
from .state import RECORD_FIELDS


def largest_avalanche_frames(config: ModelConfig, seed: int, transient: int, search: int,
                             init: str = "random"):
    """(frames, record, grain index) of the largest (by size) of `search` grains after `transient`."""
    with FastEngine(config, replicas=1, seed=seed, batch=min(max(search, 1), 8192)) as fast:
        fast.initialize(init)
        fast.run(transient)
        before_search = fast.state()
        recs = fast.run(search)
        g = int(np.argmax(recs["size"][0]))
        fast.set_state(**before_search)
        fast.run(g)
        before_grain = fast.state()
    expected = {k: int(recs[k][0, g]) for k in RECORD_FIELDS}
    with DenseEngine(config, replicas=1, seed=seed) as dense:
        dense.set_state(**before_grain)
        frames, record = dense.avalanche_frames()
    if record != expected:
        raise AssertionError(f"replay differs from the search: {record} != {expected}")
    return frames, record, transient + g
