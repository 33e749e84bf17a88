"""Pick an avalanche with the fast engine and replay it step by step with the dense stepper.

Results are a pure function of (state, grain counter, seed), so the fast engine
can search a long stretch of grains, and the dense stepper can then replay the
chosen one from the state just before it, one synchronous step per frame.  The
replayed record is checked against the one the search found.  This is the one
movie pipeline: `simulate --movie` (the largest of N grains, stored as frames)
and `render` (by size, duration or the largest of K, drawn at once) both use it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import ConfigError
from .dense import DenseEngine
from .engine import FastEngine
from .schema import RECORD_FIELDS

CRITERIA = ("min_size", "min_duration", "largest_in")


class SearchInterrupted(Exception):
    """The search was stopped (Ctrl-C, SIGTERM) before it covered its grains."""


class NothingToReplay(ValueError):
    """No grain of the search met the criterion (one line, for the command line)."""


@dataclass(frozen=True)
class Criterion:
    """Which avalanche to pick: the first of size >= value, the first of duration >= value,
    or the largest (by size; the first of equal ones) of the next `value` grains."""

    kind: str
    value: int

    def __post_init__(self):
        if self.kind not in CRITERIA:
            raise ConfigError(f"criterion must be one of {', '.join(CRITERIA)}, got {self.kind!r}")
        if isinstance(self.value, bool) or not isinstance(self.value, (int, np.integer)) or self.value < 1:
            raise ConfigError(f"--{self.kind.replace('_', '-')} must be an integer >= 1, got {self.value!r}")

    def __str__(self) -> str:
        return {"min_size": f"size >= {self.value}", "min_duration": f"duration >= {self.value}",
                "largest_in": f"the largest of {self.value} grains"}[self.kind]

    def first_hit(self, recs: dict[str, np.ndarray]):
        """(replica, grain offset) of the first record meeting a threshold, or None."""
        field = "size" if self.kind == "min_size" else "duration"
        hits = recs[field] >= self.value
        if not hits.any():
            return None
        g = int(np.flatnonzero(hits.any(axis=0))[0])
        return int(np.flatnonzero(hits[:, g])[0]), g


@dataclass
class Replay:
    frames: list            # [(counts after step t, sites toppling in step t)], each (L, W)
    record: dict[str, int]  # the grain's record, equal in both engines
    replica: int
    grain: int              # the grain's index: grains driven before it on that replica
    searched: int           # grains per replica the search drove, the chosen one included


def find_and_replay(fast: FastEngine, criterion: Criterion, limit: int, progress=None,
                    should_stop=None) -> Replay:
    """Search on `fast` from its current state and replay the chosen avalanche exactly.

    A threshold criterion searches at most `limit` grains per replica, in batches;
    `largest_in` searches exactly its K grains.  Raises NothingToReplay when no
    grain qualifies, SearchInterrupted when `should_stop` ends the search early.
    `fast` ends in the state after the stretch of grains it searched.
    """
    if criterion.kind == "largest_in":
        start = fast.state()
        recs = fast.run(criterion.value, progress=progress, should_stop=should_stop)
        if recs["size"].shape[1] < criterion.value:
            raise SearchInterrupted(f"stopped after {recs['size'].shape[1]} of {criterion.value} grains")
        if recs["size"].max(initial=0) == 0:
            raise NothingToReplay(f"none of the {criterion.value} searched grains toppled a site")
        r, g = (int(v) for v in np.unravel_index(np.argmax(recs["size"]), recs["size"].shape))
        searched = criterion.value
    else:
        searched = 0
        while True:
            if searched >= limit:
                raise NothingToReplay(f"no avalanche with {criterion} within the search limit of "
                                      f"{limit:,} grains")
            if should_stop is not None and should_stop():
                raise SearchInterrupted(f"stopped after {searched} of at most {limit} grains")
            n = int(min(fast.batch, limit - searched))
            start = fast.state()
            recs = fast.run(n, progress=progress)
            searched += n
            hit = criterion.first_hit(recs)
            if hit is not None:
                r, g = hit
                searched += g + 1 - n
                break
    end = fast.state()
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
    return Replay(frames, record, r, int(before["grains"][r]), searched)


def replay_largest(fast: FastEngine, search: int, progress=None, should_stop=None):
    """The largest of `search` grains: (frames, record, replica, grain index); see `find_and_replay`."""
    rep = find_and_replay(fast, Criterion("largest_in", search), search, progress, should_stop)
    return rep.frames, rep.record, rep.replica, rep.grain
