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
from .schema import RECORD_FIELDS


class SearchInterrupted(Exception):
    """The search was stopped (Ctrl-C, SIGTERM) before it covered its grains."""


class NothingToReplay(ValueError):
    """No grain of the search toppled anything."""


def replay_largest(fast: FastEngine, search: int, progress=None, should_stop=None):
    """Drive `search` grains per replica on `fast` and replay the largest avalanche (by size).

    Returns (frames, record, replica, grain index); see `DenseEngine.avalanche_frames`.
    `fast` ends in the state after the search, as if it had only run it.
    """
    start = fast.state()
    recs = fast.run(search, progress=progress, should_stop=should_stop)
    if recs["size"].shape[1] < search:
        raise SearchInterrupted(f"stopped after {recs['size'].shape[1]} of {search} grains")
    if recs["size"].max(initial=0) == 0:
        raise NothingToReplay(f"movie: none of the {search} searched grains toppled a site; "
                              "raise --grains")
    end = fast.state()
    r, g = (int(v) for v in np.unravel_index(np.argmax(recs["size"]), recs["size"].shape))
    fast.set_state(**start)
    fast.run(g)
    before = fast.state()
    with DenseEngine(fast.config, replicas=fast.replicas, seed=fast.seed) as dense:
        dense.set_state(**before)
        frames, record = dense.avalanche_frames(replica=r)
    fast.set_state(**end)
    expected = {k: int(recs[k][r, g]) for k in RECORD_FIELDS}
    if record != expected:
        raise AssertionError(f"replay differs from the search: {record} != {expected}")
    return frames, record, r, int(before["grains"][r])


def largest_avalanche_frames(config: ModelConfig, seed: int, transient: int, search: int,
                             init: str = "random"):
    """(frames, record, grain index) of the largest of `search` grains after `transient`."""
    with FastEngine(config, replicas=1, seed=seed, batch=min(max(search, 1), 8192)) as fast:
        fast.initialize(init)
        fast.run(transient)
        frames, record, _, grain = replay_largest(fast, search)
    return frames, record, grain
