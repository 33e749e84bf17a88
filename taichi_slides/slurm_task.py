"""One SLURM array task, and the array's status (docs/sweeps.md, "On a SLURM cluster"): the
half of `slurm` that runs on the compute nodes.

`run_task` is one array task: the point of SLURM_ARRAY_TASK_ID (or --task-index), resolved,
adopted and probed as the local sweep does, then run with `simulate --threads
$SLURM_CPUS_PER_TASK` (or --resume), under the claim DIR/slurm/entries/N.json.lock, its entry
written atomically and every entry merged into DIR/index.json at its end (`slurm.merge`).
"""
from __future__ import annotations

import os
import platform
import signal
import subprocess
import sys
import threading
import time
from collections import deque

from . import sweep as sw
from .recorder.claim import OutputClaim, claimed_by
from .recorder.errors import RunFileError
from .slurm import (HEARTBEAT_SECONDS, MANIFEST, REFUSED_STATUS, REQUEUE_STATUS, SLURM_DIR, array_spec,
                    _int, _read_json, entry_path, merge, read_manifest, write_entry)

# --- one array task -------------------------------------------------------------------------

class _Signals:
    """SIGTERM and SIGINT: noted, and passed on to the simulate child once there is one."""

    def __init__(self):
        self.received: int | None = None
        self.child: subprocess.Popen | None = None
        self.old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
        for s in self.old:
            signal.signal(s, self._on)

    def _on(self, signum, frame):
        self.received = self.received or signum
        self.forward(signum)

    def forward(self, signum):
        child = self.child
        if child is not None and child.poll() is None:
            try:
                child.send_signal(signum)
            except OSError:
                pass

    def started(self, child: subprocess.Popen):
        self.child = child
        if self.received:   # it came while the child was being started
            self.forward(self.received)

    def restore(self):
        for s, h in self.old.items():
            signal.signal(s, h)


class TaskRefused(Exception):
    """The task leaves its point alone: one line, exit status 2."""


def _cpus() -> int:
    text = os.environ.get("SLURM_CPUS_PER_TASK", "")
    if text.isdigit() and int(text) > 0:
        return int(text)
    return sw.host_cores()


def _job() -> str | None:
    env = os.environ
    if env.get("SLURM_ARRAY_JOB_ID") and env.get("SLURM_ARRAY_TASK_ID"):
        return f"{env['SLURM_ARRAY_JOB_ID']}_{env['SLURM_ARRAY_TASK_ID']}"
    return env.get("SLURM_JOB_ID")


def _node() -> str:
    return os.environ.get("SLURMD_NODENAME") or platform.node()


def task_index(given: int | None) -> int:
    if given is not None:
        return given
    text = os.environ.get("SLURM_ARRAY_TASK_ID", "")
    if not text.strip().isdigit():
        raise TaskRefused("--task: no array index: run it as a SLURM array task (SLURM_ARRAY_TASK_ID) "
                          "or give --task-index N")
    return int(text)


def run_task(directory: str, index: int | None = None, echo=None) -> int:
    """One array task (see the module doc); returns its exit status: 0 the point is done,
    1 it failed, 2 refused (another task holds it, a bad index), REQUEUE_STATUS stopped by a
    signal before it was done."""
    echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    signals = _Signals()   # first: a TERM during the start-up is kept, and acted on
    try:
        return _run_task(os.path.abspath(directory), index, signals, echo)
    finally:
        signals.restore()


def _run_task(directory: str, index: int | None, signals: _Signals, echo) -> int:
    try:
        manifest = read_manifest(directory)
        if manifest is None:
            raise TaskRefused(f"--task: {directory} holds no SLURM sweep "
                              f"({os.path.join(SLURM_DIR, MANIFEST)} is missing or unreadable)")
        index = task_index(index)
        t = manifest["tasks"].get(str(index))
        if t is None:
            raise TaskRefused(f"--task-index: {index} is not a task of {directory} (its indices: "
                              f"{array_spec([int(i) for i in manifest['tasks']]) or 'none'})")
        claim = OutputClaim(entry_path(directory, index))
        try:
            claim.__enter__()
        except RunFileError as exc:
            holder = _holder(claim.lock_path)
            if "being written by another run" in str(exc):
                raise TaskRefused(f"task {index} ({t['label']}): another task is running this point "
                                  f"({holder}; claim {claim.lock_path}); this one leaves it to that task") from None
            why = str(exc).removeprefix("--out: ")
            raise TaskRefused(f"task {index} ({t['label']}): {why}; the sweep's folder needs a file "
                              "system with flock (docs/sweeps.md, \"On a SLURM cluster\")") from None
    except TaskRefused as exc:
        echo(f"sweep: {exc}")
        return REFUSED_STATUS
    try:
        return _run_claimed(directory, index, t, signals, echo)
    finally:
        claim.__exit__(None, None, None)


def _holder(lock_path: str) -> str:
    try:
        with open(lock_path, encoding="utf-8", errors="replace") as fh:
            words = fh.read(200).split()
    except OSError:
        words = []
    if not words:
        return "another process"
    return f"pid {words[0]}" + (f" on {words[1]}" if len(words) > 1 else "")


def _run_claimed(directory: str, index: int, t: dict, signals: _Signals, echo) -> int:
    p = sw.Point(t["label"], t["grid"], t["argv"], t["extra"], t["threads_given"])
    job, node = _job(), _node()
    attempt = int(os.environ.get("SLURM_RESTART_COUNT", "0") or 0)
    base = {"index": index, "label": p.label, "file": t["file"], "job": job, "node": node,
            "pid": os.getpid(), "attempt": attempt, "started": time.time()}

    def record(status: str, **more) -> None:
        write_entry(directory, index, {**base, "status": status, "error": p.error, "note": p.note,
                                       "host": p.host or node, "wall_seconds": p.wall_seconds, **more})

    def end(status: str, code: int, line: str, **more) -> int:
        record(status, exit_status=code, **more)
        try:
            merge(directory)
        except Exception as exc:  # noqa: BLE001 (the entry is written; --status merges again)
            echo(f"sweep: task {index}: the index was not merged ({sw._one_line(exc)}); --status merges it")
        echo(f"sweep: task {index} ({p.label}): {line}")
        return code

    sw.resolve(p, directory)
    if p.config is None:
        return end("failed", 1, f"failed: {p.error}")
    if os.path.relpath(p.file, directory) != t["file"]:
        p.status = "failed"
        p.error = (f"resolves to {os.path.basename(p.file)} now, not {t['file']} as when the array was "
                   "prepared (its settings changed); prepare the array again")
        return end("failed", 1, f"failed: {p.error}")
    holder = claimed_by(p.file)
    if holder is not None:   # a run outside this sweep's tasks (a local sweep, a simulate)
        echo(f"sweep: task {index} ({p.label}): {p.file} is being written by another run (pid {holder}); "
             "this task leaves it to that run")
        return REFUSED_STATUS
    adopted = sw.adopt_partial(p)
    if adopted:
        echo(f"sweep: task {index} ({p.label}): {adopted}")
    sw.probe(p)
    if adopted and adopted.startswith("adopted ") and p.status == "pending":
        p.note = f"continued from {adopted.split()[1].rstrip(',')}, left by a killed run"
    if p.status == "done":
        return end("done", 0, "done (its file was complete already)")
    if p.status == "failed":
        return end("failed", 1, f"failed: {p.error}")
    if signals.received:
        p.note = f"stopped by signal {signals.received} before it started; requeue it"
        return end("pending", REQUEUE_STATUS, p.note)
    if p.resume_grains is None:
        args = [*p.argv, "--out", p.file]
    else:
        args = [*p.extra, "--resume", "--out", p.file, "--grains", str(p.resume_grains)]
    cpus = _cpus()
    cmd, threads = sw.point_command(args, not p.threads_given, 1, cpus)
    p.status = "running"
    record("running", threads=threads)
    result = _run_child(cmd, signals, entry_path(directory, index), echo)
    result["host"] = node
    if "is being written by another run" in result["log"] and result["returncode"] == 2:
        p.status, p.note = "pending", "another run was writing its file when this task started"
        record("pending")
        echo(f"sweep: task {index} ({p.label}): {sw._one_line(result['log'])}; this task leaves it to that run")
        return REFUSED_STATUS
    sw.judge(p, result)
    if p.status == "done":
        return end("done", 0, f"done in {result['wall']:.1f} s on {node}" + (f" ({p.note})" if p.note else ""))
    if signals.received and (p.resume_grains is not None or not os.path.lexists(p.file)):
        grains = (f"{p.resume_grains:,} grains to go" if p.resume_grains is not None
                  else "its file not written yet")
        sig = signal.Signals(signals.received).name
        p.status, p.error = "pending", None
        p.note = f"stopped by {sig} ({job or 'no job'} on {node}) with {grains}; requeued to continue"
        p.wall_seconds = result["wall"]
        return end("pending", REQUEUE_STATUS, p.note, exit_status_simulate=result["returncode"])
    return end("failed", 1, f"failed: {p.error}")


def _run_child(cmd: list[str], signals: _Signals, heartbeat_path: str, echo) -> dict:
    """simulate as a child (its output passed on to this task's stderr, the last lines kept),
    with signals passed on and the entry's heartbeat touched while it runs."""
    t0 = time.perf_counter()
    stop = threading.Event()

    def beat():
        while not stop.wait(HEARTBEAT_SECONDS):
            try:
                os.utime(heartbeat_path)
            except OSError:
                pass

    beater = threading.Thread(target=beat, daemon=True)
    tail: deque[str] = deque(maxlen=200)
    try:
        child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                 errors="replace")
    except OSError as exc:
        return {"returncode": 1, "log": repr(exc), "wall": 0.0, "host": platform.node()}
    signals.started(child)
    beater.start()
    try:
        for line in child.stdout:
            tail.append(line)
            sys.stderr.write(line)
            sys.stderr.flush()
        code = child.wait()
    finally:
        stop.set()
        signals.child = None
    return {"returncode": code, "log": "".join(tail)[-4000:], "wall": time.perf_counter() - t0,
            "host": platform.node()}


# --- status ---------------------------------------------------------------------------------

def status_text(directory: str) -> str:
    """The sweep's points, one line each (status, label, host, wall or note), after a merge of a
    SLURM sweep's entries; a local sweep's index.json read as it is."""
    directory = os.path.abspath(directory)
    manifest = read_manifest(directory)
    if manifest is not None:
        rows = [p.entry(directory) for p in merge(directory)]
        jobs = [a["job"] for a in manifest.get("arrays", []) if a.get("job")]
        kind = "SLURM job array" + (f" {jobs[-1]}" if jobs else " (not submitted)")
    else:
        data = _read_json(os.path.join(directory, sw.INDEX_NAME))
        if data is None:
            raise sw.SweepError(f"--status: {directory} holds no sweep (no {sw.INDEX_NAME})")
        rows, kind = data["points"], "local sweep"
        for r in rows:  # a local sweep killed outright leaves "running" behind
            if r["status"] == "running" and r.get("file") and \
                    claimed_by(os.path.join(directory, r["file"])) is None:
                r["status"], r["note"] = "pending", "its run is gone (the sweep was stopped); run it again"
    counts = {s: sum(r["status"] == s for r in rows) for s in ("done", "running", "failed", "pending")}
    out = [f"sweep {directory} ({kind}): {len(rows)} points: "
           + ", ".join(f"{counts[s]} {s}" for s in counts)]
    width = max((len(r["label"]) for r in rows), default=5)
    for r in rows:
        task = r.get("slurm") or {}
        where = r.get("host") or "-"
        if r["status"] == "running" and task.get("job"):
            where += f" (task {task['job']})"
        info = r.get("error") if r["status"] == "failed" else r.get("note")
        wall = f"{r['wall_seconds']:.1f} s" if r.get("wall_seconds") is not None and r["status"] == "done" else ""
        idx = f"[{task['index']}]" if "index" in task else ""
        out.append(f"  {r['status']:<8} {idx:>6} {r['label']:<{width}}  {where}  {wall}"
                   + (f"  {info}" if info else "").rstrip())
    return "\n".join(line.rstrip() for line in out)


def main(args, spec: str | None, extra: list[str]) -> int:
    """`sweep --status DIR` or `sweep --task DIR [--task-index N]` (from sweep.main's parsed
    flags); raises sweep.SweepError for flags that do not go with them."""
    SweepError = sw.SweepError
    flag = "--status" if args.status else "--task"
    if args.status and args.task:
        raise SweepError("give --status or --task, not both")
    others = [f for f in ("dir", "scheduler", "workers", "scene") if getattr(args, f) is not None]
    stray = ([spec] if spec else []) + args.set + extra + [f"--{f}" for f in others]
    if args.slurm:
        stray.append("--slurm")
    if stray:
        raise SweepError(f"{flag} DIR takes no spec, grid or other flags, got {stray[0]}")
    if args.task_index is not None and not args.task:
        raise SweepError("--task-index: applies only with --task")
    if args.status:
        print(status_text(args.status))
        return 0
    index = None
    if args.task_index is not None:
        index = _int("--task-index", args.task_index, 0)
    return run_task(args.task, index)
