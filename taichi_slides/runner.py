"""Carries out a validated run: claim, engine, transient, recording, progress, interruption.

Compute happens in the engine and all file I/O in `recorder`; this module only
sequences them.  Everything it needs was validated before (see `simulate.plan`).
"""
from __future__ import annotations

import collections
import os
import signal
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from . import memory, runtime
from .config import ConfigError, ModelConfig, RunConfig
from .dense import DenseEngine
from .engine import FastEngine
from .recorder.claim import OutputClaim, check_output
from .recorder.errors import RunFileError
from .recorder.layout import record_chunk
from .recorder.reader import RunData, read_run
from .recorder.writer import RunWriter
from .recorder.process import BackgroundWriter
from .replay import replay_largest
from .schema import TOTAL_FIELDS, split_records
from .state import check_heights, check_thresholds

# Automatic transient (documented in docs/cli.md, "Transient"): blocks of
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
# Records and state reach the file at most this often, and at the end or a stop:
# a run killed without a chance to clean up loses at most that much (docs/reliability.md,
# "Killed runs").  Between checkpoints records are appended whenever
# this many bytes wait: with larger appends a full disk (tested with a file size
# limit) left HDF5 unable to close the file, and the process crashed instead of
# reporting it.
FLUSH_SECONDS = 2.0
FLUSH_BYTES = 1 << 20
# A large state's checkpoint is slow (L = 4096, 2 replicas: 0.2 to 0.7 s to copy, hash and write
# 128 MB), so the interval grows with the checkpoints' cost: they take at most this share of a
# run's time.  The cost is the least of the last CHECKPOINT_COSTS (a stall in one, a full disk's
# retry or a suspended process, does not stretch the next interval), and the interval is at most
# CHECKPOINT_MAX_SECONDS: a kill loses at most that.
CHECKPOINT_SHARE = 0.02
CHECKPOINT_COSTS = 3
CHECKPOINT_MAX_SECONDS = 300.0


def checkpoint_interval(cost: float, least: float | None = None) -> float:
    """Seconds from the end of one checkpoint to the next, where they cost `cost` seconds;
    `least`: the run's --checkpoint (None: FLUSH_SECONDS)."""
    least = FLUSH_SECONDS if least is None else least
    return min(max(least, cost / CHECKPOINT_SHARE), max(least, CHECKPOINT_MAX_SECONDS))


# Record chunks are encoded on the run's threads, up to this many (h5chunk.encode_all).
ENCODE_THREADS = 8


@dataclass(frozen=True)
class Plan:
    """A validated run (see `simulate.plan`).  `out` is the path to write (a link's target)."""

    model: ModelConfig
    run: RunConfig
    out: str
    scene: str = "default"
    resume: bool = False
    force: bool = False
    quiet: bool = False
    init_state: tuple | None = None  # (heights, grains, thresholds or None) from --init PATH
    more: int | None = None  # --resume: grains per replica to add; None finishes the file's target
    stop_after_batches: int | None = None  # tests: behave as if interrupted after K batches


@dataclass
class Progress:
    """Where a run stands: built once, for a fresh run or from the file of a resume,
    and saved whole by every checkpoint (the file's /state and /transient)."""

    target: int                     # grains per replica to record in all
    transient: dict[str, Any]       # policy, grains, settled, mean_height, mean_outflow, ...
    recorded: int = 0               # grains recorded per replica so far
    transient_done: bool = False
    start_totals: dict[str, np.ndarray] | None = None  # totals when recording began
    wall_before: float = 0.0        # seconds of the earlier legs
    record_seconds_before: float = 0.0

    @classmethod
    def fresh(cls, plan: Plan) -> "Progress":
        return cls(target=plan.run.grains,
                   transient={"policy": str(plan.run.transient), "grains": 0, "settled": False,
                              "mean_height": [], "mean_outflow": []})

    @classmethod
    def from_file(cls, data: RunData, more: int | None) -> "Progress":
        st = data.state
        recorded = int(st["recorded"])
        return cls(target=int(st["target"]) if more is None else recorded + int(more),
                   transient=dict(data.transient), recorded=recorded,
                   transient_done=bool(st["transient_done"]), start_totals=st["start_totals"],
                   wall_before=float(data.summary.get("wall_seconds", 0.0)),
                   record_seconds_before=float(data.summary.get("record_seconds", 0.0)))

    def saved(self) -> dict[str, Any]:
        return {"recorded": self.recorded, "target": self.target,
                "transient_done": self.transient_done, "start_totals": self.start_totals}


class RunStopped(Exception):
    """A signal arrived before the run's first checkpoint (or during a resume's check): the
    run ends with nothing written, its file as it was."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Stop:
    """Asks the run to stop: a signal arrived, or (tests) `limit` batches were recorded."""

    def __init__(self, limit: int | None):
        self.signal, self.batches, self.limit, self.count = None, 0, limit, 0

    def handler(self, signum, frame):
        self.signal = signum
        self.count += 1

    def since(self):
        """A callable that says whether a signal arrived after this call (what abandons the fold
        of the end: the signal that stopped the run does not)."""
        seen = self.count
        return lambda: self.count > seen

    def __call__(self) -> bool:
        return self.signal is not None or (self.limit is not None and self.batches >= self.limit)

    def check(self) -> None:
        """Before the first checkpoint nothing can be lost: a signal ends the run at once."""
        if self.signal is not None:
            raise RunStopped(self.signal)

    def signalled(self) -> bool:
        """A signal arrived (what abandons a copy, a check or a fold in progress)."""
        return self.signal is not None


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
    return cls(plan.model, replicas=plan.run.replicas, seed=plan.run.seed,
               batch=memory.engine_batch(plan.run), capture_largest=plan.run.maps, ahead=plan.run.runs_ahead)


def _bar(plan: Plan, total, desc: str, initial: int = 0):
    # grains per replica, as the summary and --grains count them
    return tqdm(total=total, initial=initial, desc=f"{desc}, per replica", unit=" grains",
                unit_scale=True, disable=plan.quiet, file=sys.stderr, dynamic_ncols=True,
                smoothing=0.1)


def writer_mode(run: RunConfig) -> str:
    """"process" or "inline": where the file is written (docs/performance.md).

    auto takes a background process only when the run leaves a core free for it:
    with every core running kernels the child would only take turns with them.
    """
    if run.writer != "auto":
        return run.writer
    cores = os.cpu_count() or 1
    return "process" if (run.threads or cores) < cores else "inline"


def _open_writer(plan: Plan, recorded: int, child: BackgroundWriter | None, stop=None):
    """The run's writer: a RunWriter, or the started writer process `child` (see execute)."""
    run = plan.run.to_dict()
    if child is None:
        if plan.resume:
            writer = RunWriter.reopen(plan.out, run, recorded, should_stop=stop)
        else:
            writer = RunWriter.create(plan.out, plan.model, run, plan.scene, plan.run.recorded_fields,
                                      plan.run.maps)
        # the kernels' threads idle while records are written: the chunks are encoded on as many
        # (at most ENCODE_THREADS: an append has a few dozen chunks, each in flight a chunk's copy)
        writer.encode_threads = min(ENCODE_THREADS, plan.run.threads or os.cpu_count() or 1)
        return writer
    if plan.resume:
        child.open_copy(run, recorded, should_stop=stop)
    else:
        child.open_new(plan.model, run, plan.scene, plan.run.recorded_fields, plan.run.maps)
    return child


def execute(plan: Plan) -> dict[str, Any]:
    """Run `plan`; returns the summary.  The output file is complete or cleanly interrupted.

    The output name is claimed first and checked again under the claim, so a
    second run on it is refused and the file read for a resume is the one continued.
    """
    stop = _Stop(plan.stop_after_batches)
    # signals are taken from here on: a SIGTERM while the run sets up still ends it cleanly
    with _interruptible(stop), OutputClaim(plan.out) as claim:
        check_output(plan.out, force=plan.force, resume=plan.resume)
        if plan.resume:
            old = read_run(plan.out, records=False)
            if old.model != plan.model or old.run["replicas"] != plan.run.replicas \
                    or old.run["seed"] != plan.run.seed:
                raise RunFileError(f"--resume: {plan.out} was replaced while this run started; try again")
            progress = Progress.from_file(old, plan.more)
        else:
            progress = Progress.fresh(plan)
        # A writer process is started before Taichi, so that its start (about 0.3 s) overlaps
        # Taichi's; it keeps the claim until it exits.  It is committed or abandoned, always.
        child = BackgroundWriter(plan.out, claim.fd) if writer_mode(plan.run) == "process" else None
        try:
            stop.check()
            runtime.init(plan.run.arch, plan.run.threads)
            stop.check()
            eng = _engine_for(plan)
            try:
                stop.check()
                if plan.resume:
                    st = old.state
                    eng.set_state(st["heights"], st["grains"], st["totals"], thresholds=st.get("thresholds"))
                else:
                    start_engine(eng, plan.run, plan.init_state)
                stop.check()
                try:
                    writer = _open_writer(plan, progress.recorded, child, stop.signalled)
                except KeyboardInterrupt:   # a signal abandoned the resume's check
                    if stop.signal is None:
                        raise
                    raise RunStopped(stop.signal) from None
                return _Run(plan, eng, writer, progress, stop).go()
            finally:
                eng.close()
        except BaseException:
            if child is not None:
                child.abandon()  # a no-op once go() has committed or abandoned it
            raise


class InitReplicasError(RunFileError):
    """--init names a file of another replica count (render, which has no --replicas, words its own advice)."""

    def __init__(self, path: str, held: int):
        super().__init__(f"--init: {path} holds {held} replicas; use --replicas {held} or 1")
        self.path, self.held = path, held


def initial_state(run: RunConfig, model: ModelConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The one reader of `--init PATH`: its final heights, RNG counters and, where `model` holds
    thresholds (redraw = toppling) and the file has them, its thresholds (else None: the run
    draws its own and relaxes the start, `EngineBase.set_state`), as `run.replicas` copies,
    validated for `model` (RunFileError, in one line, if they do not fit)."""
    path, replicas = run.init, run.replicas
    state = read_run(path, records=False).state
    h = state["heights"]
    if h.shape[1:] != (model.L, model.W):
        raise RunFileError(f"--init: {path} holds a {h.shape[1]}x{h.shape[2]} lattice, "
                           f"not {model.L}x{model.W}")
    if h.shape[0] not in (1, replicas):
        raise InitReplicasError(path, h.shape[0])
    copies = replicas // h.shape[0]
    thresholds = None
    try:
        heights = check_heights(np.repeat(h, copies, axis=0), model, replicas)
        if model.held_thresholds and state.get("thresholds") is not None:
            thresholds = check_thresholds(np.repeat(state["thresholds"], copies, axis=0), model, replicas)
    except ConfigError as exc:
        raise RunFileError(f"--init: {path}: {exc}") from None
    return heights, np.resize(np.asarray(state["grains"], np.int64), replicas), thresholds  # continue its RNG counter


def start_engine(eng, run: RunConfig, init_state: tuple | None = None) -> None:
    """Put `eng` in `run`'s initial state: empty, random, or an earlier run's final state
    (`init_state`, as `initial_state` returns it; read here when not given)."""
    if run.init_is_file:
        heights, grains, thresholds = init_state if init_state is not None else initial_state(run, eng.config)
        eng.set_state(heights, grains, thresholds=thresholds)
    else:
        eng.initialize(run.init)


def drive_transient(plan: Plan, eng) -> bool:
    """Drive `plan`'s transient on `eng`, writing nothing (render); False if interrupted."""
    stop = _Stop(None)
    run = _Run(plan, eng, None, Progress.fresh(plan), stop)
    with _interruptible(stop):
        run.transient()
    return run.progress.transient_done


class _Run:
    """One invocation: the engine, the writer and the progress, and the steps between them."""

    def __init__(self, plan: Plan, eng, writer: RunWriter | BackgroundWriter | None, progress: Progress,
                 stop: _Stop):
        self.plan, self.eng, self.writer, self.progress, self.stop = plan, eng, writer, progress, stop
        self.batch = memory.engine_batch(plan.run)
        self.wall0 = time.perf_counter()
        self.next_checkpoint = self.wall0 + checkpoint_interval(0.0, plan.run.checkpoint)  # see `checkpoint_due`
        self.checkpoint_costs: collections.deque = collections.deque(maxlen=CHECKPOINT_COSTS)
        self.heights_buffer: np.ndarray | None = None  # see `checkpoint`
        self.record_started: float | None = None

    def go(self) -> dict[str, Any]:
        p = self.progress
        try:
            self.checkpoint(transient=True)  # a consistent file from the start, should it be cut off
            if not p.transient_done:
                self.transient()
            if p.transient_done:
                if p.start_totals is None:  # a format 1 file cut off right after its transient
                    p.start_totals = self.eng.totals()
                if self.plan.run.maps:
                    self.eng.reset_largest()  # maps are of recorded grains, not of the transient
                self.record_started = time.perf_counter()
                if self.plan.run.movie:
                    if not self.stop():
                        self.movie()
                else:
                    self.record()
            finished = p.transient_done and p.recorded >= p.target
            summary = self.checkpoint()
            note = self.writer.commit("complete" if finished else "interrupted", self.stop.since())
        except BaseException:
            self.writer.abandon()
            raise
        if note:   # a stop left the fold to the next --resume (or cut it off): the journal holds it all
            finished = False
            print(f"simulate: interrupted; {note}", file=sys.stderr)
        summary.update(status="complete" if finished else "interrupted", out=self.plan.out,
                       signal=self.stop.signal, note=note)
        return summary

    def checkpoint(self, transient: bool = False) -> dict[str, Any]:
        """Save state, progress, summary (and the transient trace): the one write of a step."""
        if self.writer is None:  # a transient driven for render: nothing is written
            return {}
        t0 = time.perf_counter()
        state = {**self.eng.state(self.host_heights()), **self.progress.saved()}
        summary = self.summary(state)
        self.writer.checkpoint(state, summary, self.progress.transient if transient else None)
        done = time.perf_counter()
        self.checkpoint_costs.append(done - t0)
        self.next_checkpoint = done + checkpoint_interval(min(self.checkpoint_costs), self.plan.run.checkpoint)
        return summary

    def host_heights(self) -> np.ndarray:
        """One host array for every read of the heights (EngineBase.heights(out)): a fresh one
        of 64 MB (L = 4096) costs 0.12 s of page faults.  Its readers are done with it when they
        return (the writers have written or sent it, the transient has taken its mean)."""
        if self.heights_buffer is None:
            self.heights_buffer = np.empty((self.eng.replicas, self.plan.model.L, self.plan.model.W), np.int32)
        return self.heights_buffer

    def checkpoint_due(self) -> bool:
        """Is the interval since the last checkpoint over (`checkpoint_interval`)?"""
        return time.perf_counter() >= self.next_checkpoint

    def record(self) -> None:
        """Record grains in batches until the target (or a stop).

        Batches are kept in memory, appended every FLUSH_BYTES, and saved with a
        checkpoint every `checkpoint_interval` and at the end or a stop: a file cut off
        without a chance to clean up is consistent up to its last checkpoint and
        loses at most that interval; few large writes compress each chunk once,
        and `--batch 1` does not write the file per grain.
        """
        p, plan, eng = self.progress, self.plan, self.eng
        chunk = min(self.batch, 1024)
        pending: list[dict[str, np.ndarray]] = []
        pending_bytes, saved = 0, p.recorded
        step = record_chunk(eng.replicas)  # appends end on a chunk boundary: compressed once

        def flush(checkpoint: bool = True) -> None:
            nonlocal pending, pending_bytes, saved
            self.writer.append_records(pending)
            pending, pending_bytes, saved = [], 0, p.recorded
            if plan.run.maps:
                self.writer.update_maps(*eng.largest_map())
                eng.reset_largest()
            if checkpoint:
                self.checkpoint()

        with _bar(plan, p.target, "recording", p.recorded) as bar:
            while p.recorded < p.target and not self.stop():
                n = int(min(chunk, p.target - p.recorded))
                t0 = time.perf_counter()
                if eng.ahead:  # RunConfig.runs_ahead: n grains or more (what a replica led by);
                    # the replicas that finish first may lead by a batch, never past the target
                    recs = eng.run_ahead(n, self.batch, until=p.target - p.recorded)
                    n = recs["size"].shape[1]
                else:
                    recs = eng.run(n)
                # batches of about TARGET_CALL_SECONDS keep Ctrl-C responsive; records do not
                # depend on the batch size
                chunk = int(np.clip(n / max(time.perf_counter() - t0, 1e-6) * TARGET_CALL_SECONDS,
                                    64, self.batch))
                pending.append(recs)
                pending_bytes += sum(v.nbytes for v in recs.values())
                p.recorded += n  # saved by the next checkpoint, with these records
                self.stop.batches += 1
                bar.update(n)
                if self.checkpoint_due():
                    flush()
                elif pending_bytes >= FLUSH_BYTES:  # whole chunks only; the checkpoint follows
                    waiting = sum(part["size"].shape[1] for part in pending)
                    end = (p.recorded // step) * step - (p.recorded - waiting)
                    if end > 0:
                        head, pending = split_records(pending, end)
                        self.writer.append_records(head)
                        pending_bytes = sum(v.nbytes for part in pending for v in part.values())
            if p.recorded > saved:
                flush(checkpoint=False)  # `go` checkpoints next: one state write, not two

    def movie(self) -> None:
        p = self.progress
        with _bar(self.plan, p.target, "searching") as bar:
            frames, record, replica, grain = replay_largest(
                self.eng, p.target - p.recorded, progress=bar.update, should_stop=self.stop)
        self.writer.write_frames(frames, record, replica, grain)
        p.recorded = p.target

    def transient(self) -> None:
        """Drive the transient (continuing the saved trace), checkpointing after the block
        that completes each `checkpoint_interval`, and at the end."""
        plan, eng, p = self.plan, self.eng, self.progress
        tr = p.transient
        policy = plan.run.transient
        heights = [float(v) for v in tr["mean_height"]]
        outflow = [float(v) for v in tr["mean_outflow"]]
        done = int(tr["grains"])
        if policy == "auto":
            block, total = auto_block(plan.model), None
        else:
            block, total = max(1, min(int(policy), plan.run.batch)), int(policy)
        tr["block"] = block
        tr["criterion"] = (f"auto: >= {MIN_BLOCKS} blocks; last-half quarters' mean heights equal "
                           f"within {SETTLE_SIGMAS} s.e. (floor {HEIGHT_FLOOR} relative) and mean "
                           f"outflow 1 within {SETTLE_SIGMAS} s.e. (floor {OUTFLOW_FLOOR})"
                           if policy == "auto" else f"fixed: {total} grains")
        if policy == "auto" and plan.run.init == "empty" and done == 0:
            tqdm.write("warning: from an empty lattice the pile can fill too slowly for any finite-time "
                       "test to see (MODEL.md: at mu0=1, L=128 the mean height is still 0.44 after 10^6 "
                       "grains); prefer --init random or the state of an earlier run", file=sys.stderr)
        over = False
        with _bar(plan, total, "transient", done) as bar:
            while not over:
                if policy == "auto" and transient_settled(heights, outflow):
                    tr["settled"] = over = True
                elif policy == "auto" and len(heights) >= MAX_TRANSIENT_BLOCKS:
                    over = True
                    tqdm.write(f"warning: the automatic transient did not settle within "
                               f"{MAX_TRANSIENT_BLOCKS} blocks ({done} grains); recording anyway",
                               file=sys.stderr)
                elif policy != "auto" and done >= total:
                    tr["settled"] = over = True
                elif self.stop():
                    break
                else:
                    n = block if total is None else min(block, total - done)
                    recs = eng.run(n)
                    done += n
                    heights.append(float(eng.heights(self.host_heights()).mean()))
                    outflow.append(float((recs["outflow_bottom"] + recs["outflow_side"]).mean()))
                    tr.update(grains=done, mean_height=heights, mean_outflow=outflow)
                    if self.checkpoint_due():
                        self.checkpoint(transient=True)
                    bar.update(n)
        tr.update(grains=done, mean_height=heights, mean_outflow=outflow)
        if over:
            p.transient_done = True
            p.start_totals = eng.totals()
        self.checkpoint(transient=True)

    def summary(self, state: dict[str, Any]) -> dict[str, Any]:
        p, now = self.progress, state["totals"]
        R = self.eng.replicas
        start = p.start_totals if p.start_totals is not None else now
        d = {n: int((now[n] - start[n]).sum()) for n in TOTAL_FIELDS}
        grains = max(d["grains"], 1)
        record_seconds = p.record_seconds_before + (
            0.0 if self.record_started is None else time.perf_counter() - self.record_started)
        return {
            "grains_recorded": int(p.recorded * R),
            "grains_per_replica": int(p.recorded),
            "target_per_replica": int(p.target),
            "replicas": int(R),
            "avalanches": d["avalanches"],
            "mean_outflow": (d["outflow_bottom"] + d["outflow_side"]) / grains,
            "mean_mass": d["topplings"] / grains,
            "mean_height": float(state["heights"].mean()),
            "transient_grains": int(p.transient.get("grains", 0)),
            "transient_settled": bool(p.transient.get("settled", False)),
            "wall_seconds": float(p.wall_before + time.perf_counter() - self.wall0),
            "record_seconds": float(record_seconds),
            "compile_seconds": float(self.eng.compile_seconds),
            "grains_per_second": d["grains"] / max(record_seconds, 1e-9),
            "topplings_per_second": d["topplings"] / max(record_seconds, 1e-9),
        }
