"""Replicas that run ahead of each other inside a kernel call (`EngineBase.run_ahead`).

Running ahead changes only which call drives a grain, never its record: the
records, and the state at every set of records returned, must be those of a
plain run, bit for bit.  On one thread the replicas of a call run one after
another, so every replica but the last always leads: the tests see leads on
every call, whatever the host's timing.
"""
import numpy as np
import pytest

from taichi_slides import ModelConfig, runner, runtime, simulate
from taichi_slides.config import ConfigError, RunConfig
from taichi_slides.dense import DenseEngine
from taichi_slides.engine import FastEngine
from taichi_slides.recorder.reader import read_run
from taichi_slides.schema import RECORD_FIELDS

from .cli_helpers import restore_runtime  # noqa: F401 (fixture: main() re-inits Taichi)
from .conftest import THREADS

CFG = ModelConfig(L=10, W=7, mu0=0.45, sigma_c=3)
GRAINS = 300


def unequal_start(eng):
    """A random start, but replica 1 empty: its first avalanches are far smaller."""
    eng.initialize("random")
    h = eng.heights()
    h[1] = 0
    eng.set_state(h)


def plain_run():
    """Records, and the state after every grain, of a plain run."""
    with FastEngine(CFG, replicas=3, seed=123, batch=50) as eng:
        unequal_start(eng)
        states, parts = [eng.state()], []
        for _ in range(GRAINS):
            parts.append(eng.run(1))
            states.append(eng.state())
    return {k: np.concatenate([p[k] for p in parts], axis=1) for k in RECORD_FIELDS}, states


def ahead_run(calls):
    """run_ahead over `calls` ((grains, lead), cycled) to GRAINS records of each replica."""
    with FastEngine(CFG, replicas=3, seed=123, batch=50, ahead=True) as eng:
        unequal_start(eng)
        parts, states, leads, got, i = [], [], [], 0, 0
        while got < GRAINS:
            n, lead = calls[i % len(calls)]
            i += 1
            n = min(n, GRAINS - got)
            recs = eng.run_ahead(n, lead, until=GRAINS - got)
            got += recs["size"].shape[1]
            parts.append({k: v.copy() for k, v in recs.items()})
            states.append((got, eng.state()))
            leads.append(eng.leads())
        final = eng.state()
    return {k: np.concatenate([p[k] for p in parts], axis=1) for k in RECORD_FIELDS}, states, leads, final


def assert_same_state(a, b):
    np.testing.assert_array_equal(a["heights"], b["heights"])
    np.testing.assert_array_equal(a["grains"], b["grains"])
    for k in a["totals"]:
        np.testing.assert_array_equal(a["totals"][k], b["totals"][k], err_msg=k)


@pytest.fixture(scope="module")
def plain():
    return plain_run()


@pytest.mark.parametrize("threads", [1, THREADS])
# (grains, lead) per call; the last: leads capped by the buffers (two batches of 50)
@pytest.mark.parametrize("calls", [[(20, 25)], [(13, 7), (0, 40), (30, 0), (5, 50)], [(50, 80)]])
def test_running_ahead_gives_the_records_and_states_of_a_plain_run(plain, threads, calls):
    ref, ref_states = plain
    try:
        runtime.init("cpu", threads=threads)
        recs, states, leads, final = ahead_run(calls)
    finally:
        runtime.init("cpu", threads=THREADS)
    for k in RECORD_FIELDS:
        np.testing.assert_array_equal(recs[k], ref[k], err_msg=k)
    for got, state in states:  # the state at each set of records returned, replicas leading or not
        assert_same_state(state, ref_states[got])
    assert_same_state(final, ref_states[GRAINS])
    assert not leads[-1].any()  # no lead past the last grain asked for
    if threads == 1 and any(lead for _, lead in calls):  # replicas 0 and 1 ran before replica 2
        assert any(lead[:2].min() > 0 for lead in leads[:-1])


def test_a_call_returns_what_the_leading_replicas_hold_and_levels_with_no_lead():
    try:
        runtime.init("cpu", threads=1)  # replica 0 runs first, alone: it leads by all it may
        with FastEngine(CFG, replicas=2, seed=9, batch=64, ahead=True) as eng:
            eng.initialize("random")
            first = eng.run_ahead(10, 30)
            assert first["size"].shape == (2, 10)
            assert eng.leads().tolist() == [30, 0]
            level = eng.run_ahead(0, 0)  # replica 1 catches up; replica 0 drives nothing
            assert level["size"].shape == (2, 30)
            assert eng.leads().tolist() == [0, 0]
            assert eng.grains().tolist() == [40, 40]
            after = eng.run(5)  # plain runs again, from the level state
        with FastEngine(CFG, replicas=2, seed=9, batch=64) as eng:
            eng.initialize("random")
            ref = eng.run(45)
    finally:
        runtime.init("cpu", threads=THREADS)
    for k in RECORD_FIELDS:
        np.testing.assert_array_equal(np.concatenate([first[k], level[k], after[k]], axis=1), ref[k])


def test_heights_into_a_given_array_are_the_state_while_leading_and_level():
    """`heights(out)` (the checkpoint's reused array) holds what `heights()` returns: the
    saved state while a replica leads, the fields once level; for both engines."""
    try:
        runtime.init("cpu", threads=1)
        with FastEngine(CFG, replicas=2, seed=9, batch=64, ahead=True) as eng:
            eng.initialize("random")
            out = np.full((2, CFG.L, CFG.W), -1, np.int32)
            eng.run_ahead(10, 30)
            assert eng.leads().tolist() == [30, 0]
            assert eng.heights(out) is out
            np.testing.assert_array_equal(out, eng.heights())
            leading = out.copy()
            eng.run_ahead(0, 0)  # level: the fields themselves
            assert eng.leads().tolist() == [0, 0]
            np.testing.assert_array_equal(eng.state(out)["heights"], eng.heights())
            assert not np.array_equal(out, leading)  # replica 0's grains 10 .. 39 are in it now
            for bad in (np.empty((2, CFG.L, CFG.W), np.int64), np.empty((2, CFG.L * CFG.W), np.int32),
                        np.empty((2, CFG.W, CFG.L), np.int32).transpose(0, 2, 1)):
                with pytest.raises(ValueError, match="heights: out must be"):
                    eng.heights(bad)
        with DenseEngine(CFG, replicas=2, seed=9) as eng:
            eng.initialize("random")
            eng.run(20)
            out = np.zeros((2, CFG.L, CFG.W), np.int32)
            np.testing.assert_array_equal(eng.heights(out), eng.heights())
    finally:
        runtime.init("cpu", threads=THREADS)


def test_a_lead_is_held_within_two_batches():
    try:
        runtime.init("cpu", threads=1)
        with FastEngine(CFG, replicas=2, seed=9, batch=64, ahead=True) as eng:
            eng.initialize("random")
            assert eng.run_ahead(60, 1000)["size"].shape == (2, 60)
            assert eng.leads().tolist() == [2 * 64 - 60, 0]
            assert eng.run_ahead(0, 1000)["size"].shape == (2, 68)
            assert eng.leads().tolist() == [128, 0]  # its share was 0: it drove two batches
            assert eng.run_ahead(0, 0)["size"].shape == (2, 128)  # more than a batch: all it held
            assert eng.leads().tolist() == [0, 0]
    finally:
        runtime.init("cpu", threads=THREADS)


def test_no_replica_drives_past_until():
    """`until` bounds every lead: a run that stops there holds no grain back."""
    try:
        runtime.init("cpu", threads=1)  # every replica but the last leads on every call
        with FastEngine(CFG, replicas=3, seed=5, batch=64, ahead=True) as eng:
            eng.initialize("random")
            got = 0
            for n, lead, until in ((10, 64, 25), (10, 64, 15), (0, 64, 5)):
                recs = eng.run_ahead(n, lead, until=until)
                got += recs["size"].shape[1]
                assert eng.leads().max() + recs["size"].shape[1] <= until
            assert got == 25 and eng.leads().tolist() == [5, 5, 0]
            assert eng.run_ahead(0, 0, until=5)["size"].shape == (3, 5)
            assert not eng.leads().any() and eng.grains().tolist() == [30, 30, 30]
    finally:
        runtime.init("cpu", threads=THREADS)


def test_a_leading_engine_refuses_what_would_mix_states():
    try:
        runtime.init("cpu", threads=1)
        with FastEngine(CFG, replicas=2, seed=9, batch=64, ahead=True) as eng:
            eng.initialize("random")
            eng.run_ahead(10, 30)
            with pytest.raises(RuntimeError, match="run_ahead"):
                eng.run(1)
            with pytest.raises(RuntimeError, match="run_ahead"):
                eng.toppling_map()
            with pytest.raises(ConfigError, match="grains must be in 0 .. 64"):
                eng.run_ahead(65, 0)
            with pytest.raises(ConfigError, match="lead must be"):
                eng.run_ahead(1, -1)
            with pytest.raises(ConfigError, match=r"until must be an integer >= 30"):
                eng.run_ahead(5, 0, until=29)  # replica 0 already holds 30 grains
            eng.set_state(eng.heights(), eng.grains(), eng.totals())  # a new state forgets the leads
            assert not eng.leads().any()
            eng.run(1)
    finally:
        runtime.init("cpu", threads=THREADS)


def test_ahead_is_refused_where_it_cannot_hold():
    with pytest.raises(ConfigError, match="ahead: the dense engine"):
        DenseEngine(CFG, replicas=2, ahead=True)
    with pytest.raises(ConfigError, match="ahead: not with capture_largest"):
        FastEngine(CFG, replicas=2, ahead=True, capture_largest=True)
    with FastEngine(CFG, replicas=2) as eng, pytest.raises(RuntimeError, match="ahead=True"):
        eng.run_ahead(1, 1)


def test_runs_ahead_where_each_replica_has_a_thread():
    assert RunConfig(replicas=2, threads=2).runs_ahead
    assert not RunConfig(replicas=3, threads=2).runs_ahead   # a replica would wait for a thread
    assert not RunConfig(replicas=1, threads=2).runs_ahead   # nothing to lead
    assert not RunConfig(replicas=2, threads=2, maps=True).runs_ahead
    assert not RunConfig(replicas=2, threads=2, engine="dense").runs_ahead
    assert not RunConfig(replicas=2, threads=2, movie=True).runs_ahead


ARGS = ["--L", "12", "--mu0", "0.6", "--transient", "40", "--replicas", "2", "--seed", "5",
        "--init", "random", "--quiet", "--batch", "64"]


def cli_run(tmp_path, monkeypatch, name, ahead, *extra):
    """A command-line run on one thread; `ahead` forces running ahead on or off (on one
    thread replica 0 always leads, so interrupted files are cut while it leads)."""
    monkeypatch.setattr(RunConfig, "runs_ahead", property(lambda self: ahead and self.engine == "fast"))
    out = tmp_path / name
    status = simulate.main([*ARGS, "--threads", "1", *extra, "--out", str(out)])
    return status, out


def test_a_run_that_leads_writes_the_file_of_one_that_does_not(tmp_path, monkeypatch):
    _, plain_out = cli_run(tmp_path, monkeypatch, "plain.h5", False, "--grains", "500")
    _, ahead_out = cli_run(tmp_path, monkeypatch, "ahead.h5", True, "--grains", "500")
    plain, ahead = read_run(str(plain_out)), read_run(str(ahead_out))
    for k in RECORD_FIELDS:
        np.testing.assert_array_equal(ahead.records[k], plain.records[k], err_msg=k)
    assert_same_state({"heights": ahead.state["heights"], "grains": ahead.state["grains"],
                       "totals": ahead.state["totals"]},
                      {"heights": plain.state["heights"], "grains": plain.state["grains"],
                       "totals": plain.state["totals"]})
    assert ahead.status == plain.status == "complete"


def test_a_run_cut_while_a_replica_leads_resumes_exactly(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "FLUSH_SECONDS", 0.0)  # a checkpoint after every call, each while leading
    monkeypatch.setattr(runner, "CHECKPOINT_SHARE", float("inf"))
    status, cut = cli_run(tmp_path, monkeypatch, "cut.h5", True, "--grains", "500", "--stop-after-batches", "3")
    assert status == 130
    part = read_run(str(cut))
    assert part.status == "interrupted" and 0 < part.state["recorded"] < 500
    assert part.state["grains"].tolist() == [part.state["recorded"] + 40] * 2  # the state at the records
    assert simulate.main(["--resume", "--out", str(cut), "--quiet", "--threads", "1"]) == 0
    _, whole = cli_run(tmp_path, monkeypatch, "whole.h5", False, "--grains", "500")
    done, ref = read_run(str(cut)), read_run(str(whole))
    for k in RECORD_FIELDS:
        np.testing.assert_array_equal(done.records[k], ref.records[k], err_msg=k)
    np.testing.assert_array_equal(done.state["heights"], ref.state["heights"])
