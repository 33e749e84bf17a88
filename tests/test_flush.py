"""Records reach the file in few large writes (runner.FLUSH_SECONDS), whatever the batch.

The flush interval decides only when the file is written, never what it holds:
a run flushed after every batch and one flushed once at the end write the same
records and state, and `--batch 1` no longer writes the file once per grain.
"""
import time

import numpy as np
import pytest

from taichi_slides import runner, simulate
from taichi_slides.recorder.reader import read_run
from taichi_slides.recorder.writer import RunWriter

ARGS = ["--L", "12", "--mu0", "0.6", "--transient", "40", "--grains", "120", "--replicas", "2",
        "--seed", "5", "--init", "random", "--quiet"]


def run(tmp_path, name, monkeypatch, flush_seconds, *extra):
    flushes = []  # checkpoints: each writes the state and summary and flushes the file
    plain = RunWriter.checkpoint
    monkeypatch.setattr(RunWriter, "checkpoint", lambda self, *a, **k: (flushes.append(1), plain(self, *a, **k))[1])
    monkeypatch.setattr(runner, "FLUSH_SECONDS", flush_seconds)
    monkeypatch.setattr(runner, "CHECKPOINT_SHARE", float("inf"))  # the interval is FLUSH_SECONDS alone
    out = tmp_path / name
    assert simulate.main([*ARGS, *extra, "--out", str(out)]) == 0
    return read_run(str(out)), len(flushes)


@pytest.mark.parametrize("batch", ["1", "64"])
def test_flush_interval_changes_when_the_file_is_written_not_what_it_holds(tmp_path, monkeypatch, batch):
    rare, n_rare = run(tmp_path, "rare.h5", monkeypatch, 1e9, "--batch", batch)
    every, n_every = run(tmp_path, "every.h5", monkeypatch, 0.0, "--batch", batch)
    # when the file is created, when the transient ends, at the end (the last batch's records
    # are appended just before the end's checkpoint, which saves them: one state write, not two)
    assert n_rare == 3
    # at creation, after every transient block and recorded batch, at the transient's end, at the end
    assert n_every >= 3 + (40 + 120) // int(batch)
    for k, v in every.records.items():
        np.testing.assert_array_equal(rare.records[k], v, err_msg=k)
    np.testing.assert_array_equal(rare.state["heights"], every.state["heights"])
    assert rare.state["recorded"] == every.state["recorded"] == 120
    assert rare.status == every.status == "complete"


def test_a_slow_checkpoint_stretches_the_interval(tmp_path, monkeypatch):
    """Checkpoints take at most runner.CHECKPOINT_SHARE of the run: one that takes 0.05 s is
    followed by 2.5 s without one, so a short run asked to checkpoint after every batch
    checkpoints only where it must (creation, the transient's end, the end),
    and still holds what a rarely flushed run holds."""
    flushes = []
    plain = RunWriter.checkpoint

    def slow(self, *a, **k):
        flushes.append(1)
        time.sleep(0.05)
        return plain(self, *a, **k)

    monkeypatch.setattr(RunWriter, "checkpoint", slow)
    monkeypatch.setattr(runner, "FLUSH_SECONDS", 0.0)
    monkeypatch.setattr(runner, "CHECKPOINT_SHARE", 0.02)
    out = tmp_path / "slow.h5"
    t0 = time.perf_counter()
    assert simulate.main([*ARGS, "--batch", "1", "--out", str(out)]) == 0
    elapsed = time.perf_counter() - t0
    # 160 batches: one checkpoint each without the share; with it, the three that are due
    # plus at most one per 2.5 s of the run
    assert 3 <= len(flushes) <= 3 + elapsed / 2.5, (len(flushes), elapsed)
    rare, _ = run(tmp_path, "rare.h5", monkeypatch, 1e9, "--batch", "1")
    slow_run = read_run(str(out))
    for k, v in rare.records.items():
        np.testing.assert_array_equal(slow_run.records[k], v, err_msg=k)
    np.testing.assert_array_equal(rare.state["heights"], slow_run.state["heights"])
