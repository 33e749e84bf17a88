"""Records reach the file in few large writes (runner.FLUSH_SECONDS), whatever the batch.

The flush interval decides only when the file is written, never what it holds:
a run flushed after every batch and one flushed once at the end write the same
records and state, and `--batch 1` no longer writes the file once per grain.
"""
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
    out = tmp_path / name
    assert simulate.main([*ARGS, *extra, "--out", str(out)]) == 0
    return read_run(str(out)), len(flushes)


@pytest.mark.parametrize("batch", ["1", "64"])
def test_flush_interval_changes_when_the_file_is_written_not_what_it_holds(tmp_path, monkeypatch, batch):
    rare, n_rare = run(tmp_path, "rare.h5", monkeypatch, 1e9, "--batch", batch)
    every, n_every = run(tmp_path, "every.h5", monkeypatch, 0.0, "--batch", batch)
    # when the file is created, when the transient ends, after the last batch, at the end
    assert n_rare == 4
    # at creation, after every transient block and recorded batch, at the transient's end, at the end
    assert n_every >= 3 + (40 + 120) // int(batch)
    for k, v in every.records.items():
        np.testing.assert_array_equal(rare.records[k], v, err_msg=k)
    np.testing.assert_array_equal(rare.state["heights"], every.state["heights"])
    assert rare.state["recorded"] == every.state["recorded"] == 120
    assert rare.status == every.status == "complete"
