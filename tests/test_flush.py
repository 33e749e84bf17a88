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


def run(tmp_path, name, monkeypatch, flush_seconds, *extra, share=float("inf"), delay=0.0):
    """The run's file and its checkpoints' count.  share: runner.CHECKPOINT_SHARE (infinite: the
    interval is FLUSH_SECONDS alone); delay: seconds each checkpoint is made to take more."""
    flushes = []  # checkpoints: each writes the state and summary and flushes the file
    plain = RunWriter.checkpoint

    def counted(self, *a, **k):
        flushes.append(1)
        time.sleep(delay)
        return plain(self, *a, **k)

    monkeypatch.setattr(RunWriter, "checkpoint", counted)
    monkeypatch.setattr(runner, "FLUSH_SECONDS", flush_seconds)
    monkeypatch.setattr(runner, "CHECKPOINT_SHARE", share)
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
    rare, _ = run(tmp_path, "rare.h5", monkeypatch, 1e9, "--batch", "1")
    t0 = time.perf_counter()
    slow, n_slow = run(tmp_path, "slow.h5", monkeypatch, 0.0, "--batch", "1", share=0.02, delay=0.05)
    elapsed = time.perf_counter() - t0
    # 160 batches: one checkpoint each without the share; with it, the three that are due
    # plus at most one per 2.5 s of the run
    assert 3 <= n_slow <= 3 + elapsed / 2.5, (n_slow, elapsed)
    for k, v in rare.records.items():
        np.testing.assert_array_equal(slow.records[k], v, err_msg=k)
    np.testing.assert_array_equal(rare.state["heights"], slow.state["heights"])
