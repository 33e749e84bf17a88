"""The run journal (recorder.journal, format 3): a kill at any byte of any write leaves the last
complete checkpoint readable, whole and exact; before the first checkpoint it holds nothing
and says so; recovery folds it, and removes one that never checkpointed."""
from __future__ import annotations

import os

import numpy as np
import pytest

from taichi_slides import ModelConfig, RunConfig
from taichi_slides.recorder import journal
from taichi_slides.recorder.fold import fold
from taichi_slides.recorder.journal import NoCheckpoint
from taichi_slides.recorder.reader import iter_records, read_run
from taichi_slides.recorder.recovery import recover_partial
from taichi_slides.recorder.writer import RunWriter
from taichi_slides.schema import RECORD_DTYPES, TOTAL_FIELDS

L, R = 8, 2
STEP = 64   # grains per record chunk here (small files: every cut is read back)


@pytest.fixture(autouse=True)
def small_chunks(monkeypatch):
    from taichi_slides.recorder import fold, writer
    monkeypatch.setattr(writer, "record_chunk", lambda replicas: STEP)
    monkeypatch.setattr(fold, "record_chunk", lambda replicas: STEP)


def dead_pid() -> int:
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    return int(p.stdout)


FIELDS = ("size", "mass")   # two of the records (an int32 and an int64): fewer writes to cut


def records(rng, n):
    return {k: rng.integers(0, 1 << (40 if np.dtype(RECORD_DTYPES[k]).itemsize == 8 else 20),
                            (R, n)).astype(RECORD_DTYPES[k]) for k in FIELDS}


def state(rng, recorded):
    return {"heights": rng.integers(0, 8, (R, L, L)).astype(np.int32), "grains": np.full(R, recorded, np.int64),
            "totals": {k: rng.integers(0, 1000, R).astype(np.int64) for k in TOTAL_FIELDS},
            "start_totals": {k: np.zeros(R, np.int64) for k in TOTAL_FIELDS}, "recorded": recorded,
            "target": 10 ** 6, "transient_done": True}


def new_writer(path):
    run = RunConfig(grains=10 ** 6, replicas=R, seed=1, record=FIELDS).to_dict()
    return RunWriter.create(str(path), ModelConfig(L=L, mu0=0.7), run, "test", FIELDS, maps=False)


class Log:
    """Every write the journal makes, in order, with a mark after each complete checkpoint."""

    def __init__(self, monkeypatch):
        self.writes, self.marks = [], []
        real_write, real_cp = journal._pwrite_all, journal.JournalWriter.checkpoint

        def write(fd, pieces, at):
            self.writes.append((at, b"".join(bytes(memoryview(p).cast("B")) for p in pieces)))
            real_write(fd, pieces, at)

        def checkpoint(jw, meta, arrays):
            real_cp(jw, meta, arrays)
            self.marks.append(len(self.writes))   # complete once this many writes are done
        monkeypatch.setattr(journal, "_pwrite_all", write)
        monkeypatch.setattr(journal.JournalWriter, "checkpoint", checkpoint)

    def file_at(self, i: int, m: int) -> bytes:
        """The journal as a kill leaves it after writes[:i] and m bytes of writes[i]."""
        buf = bytearray()
        for at, data in self.writes[:i] + ([(self.writes[i][0], self.writes[i][1][:m])] if m else []):
            if len(buf) < at + len(data):
                buf.extend(b"\0" * (at + len(data) - len(buf)))
            buf[at:at + len(data)] = data
        return bytes(buf)


def test_a_kill_at_any_byte_leaves_the_last_complete_checkpoint(tmp_path, monkeypatch):
    """Every write of a run's journal (header, whole chunks, trace, checkpoints in their slots)
    cut after its first byte and before its last: the journal reads back as the newest
    checkpoint that was complete, with exactly its records and state."""
    log = Log(monkeypatch)
    rng = np.random.default_rng(1)
    step = STEP
    w = new_writer(tmp_path / "run.h5")
    appended, saved = [], []
    for n in (100, step + 50, 2 * step - 7, 3, step):
        appended.append(records(rng, n))
        w.append_records(appended[-1])
        recorded = sum(a["size"].shape[1] for a in appended)
        st = state(rng, recorded)
        w.checkpoint(st, {"grains_recorded": recorded * R}, {"mean_height": [1.0, 2.0], "policy": "auto"}
                     if len(saved) == 1 else None)
        saved.append(st)
    w.journal.close()
    whole = {k: np.concatenate([a[k] for a in appended], axis=1) for k in FIELDS}
    cut = tmp_path / "cut.h5.partial-host-1"
    checked = 0
    for i, (_, data) in enumerate(log.writes):
        for m in sorted({1, len(data) - 1} - {0}):
            cut.write_bytes(log.file_at(i, m))
            done = sum(mark <= i for mark in log.marks)   # checkpoints complete before this write
            if done == 0:
                with pytest.raises(NoCheckpoint):
                    read_run(str(cut))
                continue
            want = saved[done - 1]
            d = read_run(str(cut))
            n = want["recorded"]
            assert d.state["recorded"] == n and d.status == "running", (i, m)
            assert np.array_equal(d.state["heights"], want["heights"]), (i, m)
            assert all(np.array_equal(d.state["totals"][k], want["totals"][k]) for k in TOTAL_FIELDS), (i, m)
            assert all(np.array_equal(d.records[k], whole[k][:, :n]) for k in FIELDS), (i, m)
            assert d.summary == {"grains_recorded": n * R}
            checked += 1
    assert checked > 20 and len(log.marks) == 5


def test_streamed_records_of_a_journal_equal_its_records(tmp_path):
    rng = np.random.default_rng(2)
    step = STEP
    w = new_writer(tmp_path / "run.h5")
    recs = records(rng, 3 * step + 11)
    w.append_records(recs)
    w.checkpoint(state(rng, 3 * step + 11), {})
    w.journal.close()
    for chunk_values in (1000, 10 ** 7):
        got = {r: [] for r in range(R)}
        for r, block in iter_records(w.temp_path, ["size", "mass"], chunk_values):
            got[r].append(block)
        for r in range(R):
            for k in ("size", "mass"):
                np.testing.assert_array_equal(np.concatenate([b[k] for b in got[r]]), recs[k][r])


def test_a_journal_folds_into_the_file_and_recovery_removes_one_that_never_checkpointed(tmp_path):
    rng = np.random.default_rng(3)
    out = tmp_path / "run.h5"
    w = new_writer(out)
    recs = records(rng, 1234)
    w.append_records(recs)
    st = state(rng, 1234)
    w.checkpoint(st, {"avalanches": 5})
    w.journal.close()
    dead = str(out) + ".partial-elsewhere-1"       # another host's, with nobody holding the claim
    os.rename(w.temp_path, dead)
    never = new_writer(out)                          # a run killed before its first checkpoint
    never.journal.close()
    from taichi_slides.recorder.claim import host_name
    os.rename(never.temp_path, f"{out}.partial-{host_name()}-{dead_pid()}")
    note = recover_partial(str(out))
    assert "adopted run.h5.partial-elsewhere-1" in note and "before its first checkpoint" in note, note
    assert sorted(os.listdir(tmp_path)) == ["run.h5"]
    d = read_run(str(out))
    assert d.status == "interrupted" and d.state["recorded"] == 1234 and d.attrs["format"] == 3
    np.testing.assert_array_equal(d.state["heights"], st["heights"])
    assert all(np.array_equal(d.records[k], recs[k]) for k in FIELDS)


def test_a_fold_stopped_midway_leaves_file_and_journal_whole(tmp_path):
    rng = np.random.default_rng(4)
    out = tmp_path / "run.h5"
    w = new_writer(out)
    w.append_records(records(rng, 3 * STEP))
    w.checkpoint(state(rng, 3 * STEP), {})
    w.journal.close()
    asked = []
    with pytest.raises(KeyboardInterrupt):
        fold(w.temp_path, str(out), "complete", should_stop=lambda: asked.append(1) or len(asked) > 3)
    assert sorted(os.listdir(tmp_path)) == [os.path.basename(w.temp_path)]   # no half-made file
    fold(w.temp_path, str(out), "complete")
    assert read_run(str(out)).state["recorded"] == 3 * STEP


def test_a_stop_abandons_a_resumes_check_and_a_fold_within_a_chunk(tmp_path):
    """SIGINT/SIGTERM during a resume's check of its file, or during the fold at its end: the
    check asks the stop before every chunk and the fold between chunks and 64 MiB pieces of its
    copy, so either is abandoned at once (well within 2 s), the file untouched, nothing half-made
    left beside it (a fold's journal stays, for the next --resume)."""
    import hashlib
    import time
    rng = np.random.default_rng(5)
    out = tmp_path / "big.h5"
    w = new_writer(out)
    n = 400 * STEP
    for _ in range(4):
        w.append_records(records(rng, n // 4))
    w.checkpoint(state(rng, n), {})
    w.commit("interrupted")
    before = hashlib.sha256(out.read_bytes()).hexdigest()
    run = RunConfig(grains=10 ** 6, replicas=R, seed=1, record=FIELDS).to_dict()
    for when in (1, 50, 700):   # the stop comes at the check's 1st, 50th or 700th look
        looks, stopped = [], []

        def should_stop():
            looks.append(1)
            if len(looks) >= when and not stopped:
                stopped.append(time.perf_counter())
            return bool(stopped)
        with pytest.raises(KeyboardInterrupt):
            RunWriter.reopen(str(out), run, n, should_stop=should_stop)
        assert time.perf_counter() - stopped[0] < 2.0
        assert os.listdir(tmp_path) == ["big.h5"]
    w = RunWriter.reopen(str(out), run, n)
    w.append_records(records(rng, 10))
    w.checkpoint(state(rng, n + 10), {})
    looks = []
    note = w.commit("complete", should_stop=lambda: looks.append(1) or len(looks) > 1)
    assert "which the next --resume folds into big.h5" in note
    assert sorted(os.listdir(tmp_path)) == sorted(["big.h5", os.path.basename(w.temp_path)])
    assert hashlib.sha256(out.read_bytes()).hexdigest() == before
    from taichi_slides.recorder.claim import host_name
    os.rename(w.temp_path, f"{out}.partial-{host_name()}-{dead_pid()}")   # the run has exited since
    assert recover_partial(str(out)).startswith("adopted ")   # the next resume folds it
    assert read_run(str(out)).state["recorded"] == n + 10 and os.listdir(tmp_path) == ["big.h5"]


def test_each_checkpoint_saves_its_own_partial_chunk_when_tails_have_one_length(tmp_path):
    """Appends of one size leave a partial chunk of the same length in chunk after chunk: the
    checkpoint's tail must be the records of its own chunk (the encoded tail was once cached by
    its length alone, and a stop after a few checkpoints saved the first one's records)."""
    rng = np.random.default_rng(8)
    out = tmp_path / "run.h5"
    w = new_writer(out)
    recs = {k: [] for k in FIELDS}
    n = 0
    for part in (10, STEP, STEP, STEP):   # tails of 10 columns, in chunks 0, 1, 2 and 3
        r = records(rng, part)
        for k in FIELDS:
            recs[k].append(r[k])
        w.append_records(r)
        n += part
        w.checkpoint(state(rng, n), {})
    w.commit("interrupted")
    d = read_run(str(out))
    assert d.state["recorded"] == 3 * STEP + 10
    for k in FIELDS:
        np.testing.assert_array_equal(d.records[k], np.concatenate(recs[k], axis=1), err_msg=k)
