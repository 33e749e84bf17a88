"""Carries out a validated run: engine, transient, recording, progress, interruption.

Compute happens in the engine and all file I/O in `recorder`; this module only
sequences them.  Everything it needs was validated before (see `simulate.plan`).
"""
from __future__ import annotations

import signal
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from . import runtime
from .config import ModelConfig, RunConfig
from .dense import DenseEngine
from .engine import FastEngine
from .recorder import RunWriter, read_run
from .replay import replay_largest
from .schema import TOTAL_FIELDS

# Automatic transient (documented in README, "Transient"): blocks of
# max(1000, L*W/4) grains per replica, the mean height taken after each block.
# After at least MIN_BLOCKS blocks, the last half of the blocks is split in two
# quarters; the transient is over when the mean height of the later quarter
# equals that of the earlier one within SETTLE_SIGMAS standard errors (from the
# block-to-block scatter; floor: HEIGHT_FLOOR relative, for frozen piles), and
# the mean outflow over the last half is 1 within the same tolerance (floor
# OUTFLOW_FLOOR).  A slow fill drifts by more than its noise and keeps going.
MIN_BLOCKS = 16
SETTLE_SIGMAS = 2.0
HEIGHT_FLOOR = 1e-3
OUTFLOW_FLOOR = 0.01
MAX_TRANSIENT_BLOCKS = 2000
TARGET_CALL_SECONDS = 0.5  # kernel calls this long keep Ctrl-C responsive


@dataclass(frozen=True)
class Plan:
    model: ModelConfig
    run: RunConfig
    out: str
    scene: str = "default"
    resume: bool = False
    quiet: bool = False
    stop_after_batches: int | None = None  # tests: behave as if interrupted after K batches


class _Stop:
    """Asks the run to stop: a signal arrived, or (tests) `limit` batches were recorded."""

    def __init__(self, limit: int | None):
        self.signal, self.batches, self.limit = None, 0, limit

    def handler(self, signum, frame):
        self.signal = signum

    def __call__(self) -> bool:
        return self.signal is not None or (self.limit is not None and self.batches >= self.limit)


@contextmanager
def _interruptible(stop: _Stop):
    """Ctrl-C and SIGTERM end the run after the current batch, with a valid file."""
    old = {s: signal.signal(s, stop.handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def auto_block(model: ModelConfig) -> int:
    return max(1000, model.sites // 4)


def transient_settled(mean_height: list[float], mean_outflow: list[float]) -> bool:
    k = len(mean_height)
    if k < MIN_BLOCKS:
        return False
    half_h = np.asarray(mean_height[k - k // 2:])
    half_j = np.asarray(mean_outflow[k - k // 2:])
    early, late = np.array_split(half_h, 2)
    drift = late.mean() - early.mean()
    se_drift = np.sqrt(early.var(ddof=1) / early.size + late.var(ddof=1) / late.size)
    se_j = half_j.std(ddof=1) / np.sqrt(half_j.size)
    height_ok = abs(drift) <= max(SETTLE_SIGMAS * se_drift, HEIGHT_FLOOR * abs(half_h.mean()))
    outflow_ok = abs(half_j.mean() - 1.0) <= max(SETTLE_SIGMAS * se_j, OUTFLOW_FLOOR)
    return bool(height_ok and outflow_ok)


def _engine_for(plan: Plan):
    cls = FastEngine if plan.run.engine == "fast" else DenseEngine
    return cls(plan.model, replicas=plan.run.replicas, seed=plan.run.seed, batch=plan.run.batch,
               capture_largest=plan.run.maps)


def _bar(plan: Plan, total, desc: str, initial: int = 0):
    return tqdm(total=total, initial=initial, desc=desc, unit=" grains", unit_scale=True,
                disable=plan.quiet, file=sys.stderr, dynamic_ncols=True, smoothing=0.1)


def execute(plan: Plan) -> dict[str, Any]:
    """Run `plan`; returns the summary.  The output file is complete or cleanly interrupted."""
    runtime.init(plan.run.arch, plan.run.threads)
    wall0 = time.perf_counter()
    eng = _engine_for(plan)
    R = plan.run.replicas
    if plan.resume:
        old = read_run(plan.out, records=False)
        st = old.state
        eng.set_state(st["heights"], st["grains"], st["totals"])
        recorded = int(st["recorded"])
        transient_done = bool(st["transient_done"])
        transient = dict(old.transient)
        # totals when recording began; absent while the transient is not over
        start_totals = ({n: np.asarray(old.summary[f"start_{n}"], np.int64) for n in TOTAL_FIELDS}
                        if transient_done and "start_grains" in old.summary else None)
        wall_before = float(old.summary.get("wall_seconds", 0.0))
        record_seconds_before = float(old.summary.get("record_seconds", 0.0))
        writer = RunWriter.reopen(plan.out, plan.run.to_dict())
    else:
        start_engine(eng, plan.run)
        recorded, transient_done, wall_before, record_seconds_before = 0, False, 0.0, 0.0
        transient = {"policy": str(plan.run.transient), "grains": 0, "settled": False,
                     "mean_height": [], "mean_outflow": []}
        start_totals = None
        writer = RunWriter.create(plan.out, plan.model, plan.run.to_dict(), plan.scene,
                                  plan.run.recorded_fields, plan.run.maps)
        writer.write_transient(transient)  # a consistent file from the start, should it be cut off
        writer.write_state(eng.heights(), eng.grains(), eng.totals(), 0, False)
        writer.flush()
    stop_now = _Stop(plan.stop_after_batches)

    try:
        with _interruptible(stop_now):
            # --- transient: driven, not recorded --------------------------------
            if not transient_done:
                def checkpoint(done: bool) -> None:  # after every transient block
                    writer.write_transient(transient)
                    writer.write_state(eng.heights(), eng.grains(), eng.totals(), recorded, done)
                    writer.flush()
                transient_done = _run_transient(plan, eng, transient, stop_now, checkpoint)
            if transient_done and start_totals is None:
                start_totals = eng.totals()
                writer.write_summary(_summary(eng, recorded, start_totals, 0.0, 0.0,
                                              eng.compile_seconds, transient))
            if plan.run.maps:
                eng.reset_largest()  # maps are of recorded grains, not of the transient
            # --- recording ---------------------------------------------------------
            target = recorded + (plan.run.grains if transient_done else 0)
            record_start = time.perf_counter()
            if plan.run.movie and transient_done and not stop_now():
                with _bar(plan, target * R, "searching") as bar:
                    frames, record, replica, grain = replay_largest(
                        eng, plan.run.grains, progress=lambda n: bar.update(n * R),
                        should_stop=stop_now)
                writer.write_frames(frames, record, replica, grain)
                recorded = target
                writer.write_state(eng.heights(), eng.grains(), eng.totals(), recorded, True)
            elif transient_done:
                recorded = _record(plan, eng, writer, recorded, target, stop_now,
                                   lambda rec, secs: _summary(eng, rec, start_totals,
                                                              wall_before + time.perf_counter() - wall0,
                                                              record_seconds_before + secs,
                                                              eng.compile_seconds, transient))
            record_seconds = record_seconds_before + time.perf_counter() - record_start
            finished = transient_done and recorded >= target
            summary = _summary(eng, recorded, start_totals, wall_before + time.perf_counter() - wall0,
                               record_seconds, eng.compile_seconds, transient)
            writer.write_summary(summary)
            writer.commit("complete" if finished else "interrupted")
    except BaseException:
        writer.abandon()
        raise
    finally:
        eng.close()
    summary.update(status="complete" if finished else "interrupted", out=plan.out,
                   signal=stop_now.signal)
    return summary


def _record(plan: Plan, eng, writer: RunWriter, recorded: int, target: int, stop_now: _Stop,
            summary_now) -> int:
    """Record grains in batches until `target` per replica (or a stop); returns the count.

    State and summary are written with every batch, so a file cut off without
    a chance to clean up is still consistent up to its last flushed batch.
    """
    R = plan.run.replicas
    chunk = min(plan.run.batch, 1024)
    started = time.perf_counter()
    with _bar(plan, target * R, "recording", recorded * R) as bar:
        while recorded < target and not stop_now():
            n = int(min(chunk, target - recorded))
            t0 = time.perf_counter()
            recs = eng.run(n)
            # batches of about TARGET_CALL_SECONDS keep Ctrl-C responsive; records do not
            # depend on the batch size
            chunk = int(np.clip(n / max(time.perf_counter() - t0, 1e-6) * TARGET_CALL_SECONDS,
                                64, plan.run.batch))
            writer.append_records(recs)
            recorded += n
            if plan.run.maps:
                writer.update_maps(*eng.largest_map())
                eng.reset_largest()
            writer.write_state(eng.heights(), eng.grains(), eng.totals(), recorded, True)
            writer.write_summary(summary_now(recorded, time.perf_counter() - started))
            writer.flush()
            stop_now.batches += 1
            bar.update(n * R)
    return recorded


def _run_transient(plan: Plan, eng, transient: dict, stop_now, checkpoint) -> bool:
    """Drive the transient (continuing `transient`); True once it is over, False if interrupted.

    `checkpoint(over)` saves `transient` and the engine state after every block.
    """
    policy = plan.run.transient
    R = plan.run.replicas
    heights = [float(v) for v in transient["mean_height"]]
    outflow = [float(v) for v in transient["mean_outflow"]]
    done = int(transient["grains"])
    if policy == "auto":
        block, total = auto_block(plan.model), None
    else:
        block, total = max(1, min(int(policy), plan.run.batch)), int(policy)
    transient["block"] = block
    transient["criterion"] = (f"auto: >= {MIN_BLOCKS} blocks; last-half quarters' mean heights equal "
                              f"within {SETTLE_SIGMAS} s.e. (floor {HEIGHT_FLOOR} relative) and mean "
                              f"outflow 1 within {SETTLE_SIGMAS} s.e. (floor {OUTFLOW_FLOOR})"
                              if policy == "auto" else f"fixed: {total} grains")
    if policy == "auto" and plan.run.init == "empty" and done == 0:
        tqdm.write("warning: from an empty lattice the pile can fill too slowly for any finite-time "
                   "test to see (MODEL.md: at mu0=1, L=128 the mean height is still 0.44 after 10^6 "
                   "grains); prefer --init random or the state of an earlier run", file=sys.stderr)
    over = False
    with _bar(plan, None if total is None else total * R, "transient", done * R) as bar:
        while not over:
            if policy == "auto" and transient_settled(heights, outflow):
                transient["settled"] = over = True
            elif policy == "auto" and len(heights) >= MAX_TRANSIENT_BLOCKS:
                over = True
                tqdm.write(f"warning: the automatic transient did not settle within "
                           f"{MAX_TRANSIENT_BLOCKS} blocks ({done} grains); recording anyway",
                           file=sys.stderr)
            elif policy != "auto" and done >= total:
                transient["settled"] = over = True
            elif stop_now():
                break
            else:
                n = block if total is None else min(block, total - done)
                recs = eng.run(n)
                done += n
                heights.append(float(eng.heights().mean()))
                outflow.append(float((recs["outflow_bottom"] + recs["outflow_side"]).mean()))
                transient.update(grains=done, mean_height=heights, mean_outflow=outflow)
                checkpoint(False)
                bar.update(n * R)
    transient.update(grains=done, mean_height=heights, mean_outflow=outflow)
    checkpoint(over)
    return over


def _summary(eng, recorded: int, start_totals, wall: float, record_seconds: float,
             compile_seconds: float, transient: dict) -> dict[str, Any]:
    now = eng.totals()
    R = eng.replicas
    start = start_totals if start_totals is not None else now
    d = {n: int((now[n] - start[n]).sum()) for n in TOTAL_FIELDS}
    grains = max(d["grains"], 1)
    out = {
        "grains_recorded": int(recorded * R),
        "grains_per_replica": int(recorded),
        "replicas": int(R),
        "avalanches": d["avalanches"],
        "mean_outflow": (d["outflow_bottom"] + d["outflow_side"]) / grains,
        "mean_mass": d["topplings"] / grains,
        "mean_height": float(eng.heights().mean()),
        "transient_grains": int(transient.get("grains", 0)),
        "transient_settled": bool(transient.get("settled", False)),
        "wall_seconds": float(wall),
        "record_seconds": float(record_seconds),
        "compile_seconds": float(compile_seconds),
        "grains_per_second": d["grains"] / max(record_seconds, 1e-9),
        "topplings_per_second": d["topplings"] / max(record_seconds, 1e-9),
    }
    if start_totals is not None:  # only once recording has begun
        for n in TOTAL_FIELDS:
            out[f"start_{n}"] = np.asarray(start_totals[n], np.int64)
    return out


def start_engine(eng, run: RunConfig) -> None:
    """Put `eng` in `run`'s initial state: empty, random, or an earlier run's final state."""
    if run.init_is_file:
        src = read_run(run.init, records=False).state
        heights = src["heights"]
        if heights.shape[0] == 1 and run.replicas > 1:
            heights = np.repeat(heights, run.replicas, axis=0)
        eng.set_state(heights, grains=np.resize(src["grains"], run.replicas))  # continue its RNG counter
    else:
        eng.initialize(run.init)


def drive_transient(plan: Plan, eng) -> bool:
    """Drive `plan`'s transient on `eng`, writing nothing (render); False if interrupted."""
    transient = {"policy": str(plan.run.transient), "grains": 0, "settled": False,
                 "mean_height": [], "mean_outflow": []}
    stop = _Stop(None)
    with _interruptible(stop):
        return _run_transient(plan, eng, transient, stop, lambda over: None)
