"""Sweeps as SLURM job arrays: one array task per point (docs/sweeps.md, "On a SLURM cluster").

    python -m taichi_slides.sweep SPEC.toml --dir DIR --slurm [--partition P] [--walltime T]
        [--cpus-per-task N] [--mem SIZE] [--array-cap N] [--signal-lead S] [--no-submit] [flags]
    python -m taichi_slides.sweep --task DIR [--task-index N]     (what each array task runs)
    python -m taichi_slides.sweep --status DIR

`prepare` resolves and probes the points as the local sweep does (`sweep.resolve`,
`sweep.probe`), writes DIR/slurm/points.json (the manifest: array index -> point) and
DIR/slurm/sweep.sbatch (one array of the points not done and not running), and submits it
with `sbatch` when that is on PATH (else it prints the command).  An index names one file
for good: a point keeps its index when the array is prepared again (a grown spec gets new
ones), so a task of an older array still finds its point.

`run_task` is one array task: the point of SLURM_ARRAY_TASK_ID (or --task-index), resolved,
adopted (`sweep.adopt_partial`: a dead run's partial, of this host or, when nobody holds the
claim, of another) and probed as the local sweep does, then run with `simulate --threads
$SLURM_CPUS_PER_TASK` (or --resume).  It holds the claim DIR/slurm/entries/N.json.lock while
it runs (a second task of the same index is refused in one line), writes its own entry
DIR/slurm/entries/N.json (atomically: temporary file and rename) and, at its end, merges
every entry into DIR/index.json (`merge`, under DIR/slurm/index.lock, written atomically).
SIGTERM or SIGINT is passed on to simulate, which stops at a checkpoint; the task then exits
REQUEUE_STATUS, and the batch script's trap requeues it (`batch_script`).
"""
from __future__ import annotations

import dataclasses
import fcntl
import json
import math
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time

from . import sweep as sw
from .recorder.claim import claimed_by

SLURM_DIR = "slurm"
MANIFEST = "points.json"
SCRIPT = "sweep.sbatch"
ENTRIES = "entries"
LOGS = "logs"
INDEX_LOCK = "index.lock"
MANIFEST_VERSION = 1

REQUEUE_STATUS = 75          # a task stopped before its point was done: the script requeues it
REFUSED_STATUS = 2           # a task that leaves its point alone (another task holds it, a bad index)
SIGNAL_LEAD = 120            # default seconds between SLURM's SIGTERM and the walltime
SIGNAL_LEAD_MAX = 65535      # sbatch --signal's limit on sig_time
MEM_SHARE = 0.25             # --mem = the largest point's memory estimate x (1 + MEM_SHARE) ...
MEM_EXTRA_MIB = 1024         # ... + this (the task's own Python, page cache, the fold), in MiB
HEARTBEAT_SECONDS = 60       # a running task touches its entry this often ...
STALE_SECONDS = 3 * HEARTBEAT_SECONDS  # ... and one untouched this long, its claim free, is gone
INDEX_LOCK_SECONDS = 30      # wait at most this long for DIR/slurm/index.lock, then merge anyway
DEFAULT_ARRAY_SIZE = 1001    # SLURM's default MaxArraySize: indices must stay below it


# --- options --------------------------------------------------------------------------------

@dataclasses.dataclass
class SlurmOptions:
    partition: str | None = None
    walltime: str | None = None          # as sbatch --time takes it (validated)
    walltime_seconds: int | None = None
    cpus_per_task: int = 1
    mem_mib: int | None = None           # None: from the points' memory estimate
    array_cap: int | None = None         # the %N of --array
    signal_lead: int = SIGNAL_LEAD
    submit: bool = True                  # False: write the files, print the sbatch command


FLAGS = ("partition", "walltime", "cpus_per_task", "mem", "array_cap", "signal_lead", "no_submit")


def add_arguments(parser) -> None:
    """The --slurm flags (of `sweep` and of scripts/reproduce.py); values are validated by
    `options_from_args`, in one line each (argparse's own errors take two)."""
    g = parser.add_argument_group("SLURM job arrays (docs/sweeps.md, \"On a SLURM cluster\")")
    g.add_argument("--slurm", action="store_true",
                   help="prepare the points as one SLURM job array (one task per point not done), "
                        "write DIR/slurm/sweep.sbatch and submit it with sbatch if it is on PATH")
    g.add_argument("--partition", help="with --slurm: the partition (sbatch --partition)")
    g.add_argument("--walltime", help="with --slurm: time limit per task, HH:MM:SS or D-HH:MM:SS "
                                      "(default: the partition's)")
    g.add_argument("--cpus-per-task", dest="cpus_per_task", metavar="N",
                   help="with --slurm: cores per task, each point's --threads (default 1)")
    g.add_argument("--mem", metavar="SIZE", help="with --slurm: memory per task, e.g. 8G or 6000M "
                   "(default: the largest point's estimate + 25 %% + 1 GiB)")
    g.add_argument("--array-cap", dest="array_cap", metavar="N",
                   help="with --slurm: at most N tasks at a time (the %%N of --array)")
    g.add_argument("--signal-lead", dest="signal_lead", metavar="SECONDS",
                   help=f"with --slurm: SIGTERM this many seconds before the walltime, to stop at a "
                        f"checkpoint and requeue (default {SIGNAL_LEAD})")
    g.add_argument("--no-submit", dest="no_submit", action="store_true",
                   help="with --slurm: write the script, print the sbatch command, submit nothing")


def _int(flag: str, text: str, lo: int, hi: int | None = None) -> int:
    rng = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
    try:
        v = int(str(text).strip())
    except ValueError:
        raise sw.SweepError(f"{flag}: must be {rng}, got {text!r}") from None
    if v < lo or (hi is not None and v > hi):
        raise sw.SweepError(f"{flag}: must be {rng}, got {v}")
    return v


WALLTIME_RE = re.compile(r"(?:(?P<d>\d+)-)?(?P<h>\d{1,2}):(?P<m>\d{2}):(?P<s>\d{2})")


def parse_walltime(text: str) -> int:
    """HH:MM:SS or D-HH:MM:SS -> seconds (> 0); SweepError naming --walltime otherwise."""
    bad = sw.SweepError(f"--walltime: must be HH:MM:SS or D-HH:MM:SS (minutes and seconds 00 to 59, "
                        f"hours 00 to 23 after D-), more than 0, got {text!r}")
    m = WALLTIME_RE.fullmatch(str(text).strip())
    if m is None:
        raise bad
    d, h, mi, s = (int(m.group(k) or 0) for k in "dhms")
    if mi > 59 or s > 59 or (m.group("d") is not None and h > 23):
        raise bad
    total = ((d * 24 + h) * 60 + mi) * 60 + s
    if total <= 0:
        raise bad
    return total


MEM_RE = re.compile(r"(?P<n>\d+)(?P<u>[KMGT]?)B?", re.I)
MEM_UNIT_MIB = {"K": 1 / 1024, "": 1, "M": 1, "G": 1024, "T": 1024 ** 2}


def parse_mem(text: str) -> int:
    """sbatch's SIZE (a number, unit K, M (default), G or T) -> MiB, at least 1."""
    m = MEM_RE.fullmatch(str(text).strip())
    mib = math.ceil(int(m.group("n")) * MEM_UNIT_MIB[m.group("u").upper()]) if m else 0
    if mib < 1:
        raise sw.SweepError(f"--mem: must be a size of at least 1M, a number with unit K, M (default), "
                            f"G or T (e.g. 6000M, 8G), got {text!r}")
    return mib


PARTITION_RE = re.compile(r"[A-Za-z0-9_.-]+(,[A-Za-z0-9_.-]+)*")


def options_from_args(args) -> SlurmOptions | None:
    """The validated options of parsed `args` (None without --slurm); SweepError, one line
    naming the flag and its valid values, for a bad one (before anything is written)."""
    given = [f for f in FLAGS if getattr(args, f, None) not in (None, False)]
    if not getattr(args, "slurm", False):
        if given:
            raise sw.SweepError(f"--{given[0].replace('_', '-')}: applies only with --slurm")
        return None
    o = SlurmOptions(submit=not args.no_submit)
    if args.partition is not None:
        if not PARTITION_RE.fullmatch(args.partition):
            raise sw.SweepError(f"--partition: must be a partition name (letters, digits, _ . -; a list "
                                f"joined by commas), got {args.partition!r}")
        o.partition = args.partition
    if args.walltime is not None:
        o.walltime_seconds = parse_walltime(args.walltime)
        o.walltime = args.walltime.strip()
    if args.cpus_per_task is not None:
        o.cpus_per_task = _int("--cpus-per-task", args.cpus_per_task, 1)
    if args.mem is not None:
        o.mem_mib = parse_mem(args.mem)
    if args.array_cap is not None:
        o.array_cap = _int("--array-cap", args.array_cap, 1)
    if args.signal_lead is not None:
        hi = SIGNAL_LEAD_MAX if o.walltime_seconds is None else min(SIGNAL_LEAD_MAX, o.walltime_seconds - 1)
        if hi < 1:
            raise sw.SweepError(f"--signal-lead: must be in [1, walltime - 1 s]; --walltime {o.walltime} "
                                f"leaves no room")
        o.signal_lead = _int("--signal-lead", args.signal_lead, 1, hi)
    elif o.walltime_seconds is not None and o.walltime_seconds <= o.signal_lead:
        raise sw.SweepError(f"--walltime: must be longer than the signal lead ({o.signal_lead} s; "
                            f"--signal-lead sets it), got {o.walltime}")
    return o


# --- files ----------------------------------------------------------------------------------

def slurm_dir(directory: str) -> str:
    return os.path.join(directory, SLURM_DIR)


def entry_path(directory: str, index: int) -> str:
    return os.path.join(directory, SLURM_DIR, ENTRIES, f"{index}.json")


def write_atomic(path: str, text: str) -> None:
    """A whole file or none: a unique temporary file beside `path`, renamed over it (several
    hosts write into the folder, so the name carries none of its own guesses)."""
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".tmp-", dir=os.path.dirname(path))
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise


def _read_json(path: str) -> dict | None:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def read_manifest(directory: str) -> dict | None:
    data = _read_json(os.path.join(directory, SLURM_DIR, MANIFEST))
    if data is None or data.get("version") != MANIFEST_VERSION:
        return None
    return data


def read_entry(directory: str, index: int) -> dict | None:
    return _read_json(entry_path(directory, index))


def write_entry(directory: str, index: int, entry: dict) -> None:
    write_atomic(entry_path(directory, index), json.dumps({**entry, "updated": time.time()}, indent=1) + "\n")


def entry_alive(directory: str, index: int, entry: dict | None) -> bool:
    """Is the task that wrote a "running" entry still at work?  Its claim says so where flock
    reaches across the hosts; else its heartbeat (the entry's mtime, touched every
    HEARTBEAT_SECONDS) does, for STALE_SECONDS."""
    if entry is None or entry.get("status") != "running":
        return False
    path = entry_path(directory, index)
    if claimed_by(path) is not None:
        return True
    try:
        return time.time() - os.stat(path).st_mtime < STALE_SECONDS
    except OSError:
        return False


def array_spec(indices: list[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2,5,7-8'."""
    out, run = [], []
    for i in sorted(indices):
        if run and i == run[-1] + 1:
            run.append(i)
            continue
        if run:
            out.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
        run = [i]
    if run:
        out.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
    return ",".join(out)


# --- memory ---------------------------------------------------------------------------------

def task_mem_mib(estimate_bytes: int) -> int:
    """--mem of a task whose point needs `estimate_bytes` (memory.estimate_bytes: the engine's
    bytes per site and replica, the host arrays, the interpreter): + MEM_SHARE + MEM_EXTRA_MIB,
    rounded up to MiB."""
    return math.ceil(estimate_bytes * (1 + MEM_SHARE) / (1 << 20)) + MEM_EXTRA_MIB


# --- the batch script -----------------------------------------------------------------------

def batch_script(directory: str, indices: list[int], o: SlurmOptions, mem_mib: int,
                 python: str | None = None, cwd: str | None = None) -> str:
    """The array's batch script: one task per index, each `sweep --task DIR` in the
    background so that the shell's trap runs when SLURM sends it SIGTERM (--signal=B:TERM@LEAD,
    LEAD seconds before the walltime); the trap passes TERM on to the task, waits for it,
    and requeues the array task unless the point is done (exit 0), failed for good (1) or
    left to another task (2)."""
    python = python or sys.executable
    cwd = cwd or os.getcwd()
    q = shlex.quote
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", os.path.basename(os.path.normpath(directory))) or "sweep"
    spec = array_spec(indices) + (f"%{o.array_cap}" if o.array_cap else "")
    lines = ["#!/bin/bash",
             f"# taichi_slides sweep of {directory}: one array task per point, index -> point in",
             f"# {os.path.join(directory, SLURM_DIR, MANIFEST)}.  Written by `python -m taichi_slides.sweep "
             "--slurm`;",
             "# docs/sweeps.md, \"On a SLURM cluster\".  Options given to sbatch override these lines.",
             f"#SBATCH --job-name=sweep-{name}",
             f"#SBATCH --array={spec}"]
    if o.partition:
        lines.append(f"#SBATCH --partition={o.partition}")
    if o.walltime:
        lines.append(f"#SBATCH --time={o.walltime}")
    lines += [f"#SBATCH --cpus-per-task={o.cpus_per_task}",
              f"#SBATCH --mem={mem_mib}M",
              f"#SBATCH --signal=B:TERM@{o.signal_lead}",
              "#SBATCH --requeue",
              "#SBATCH --open-mode=append",
              f"#SBATCH --output={os.path.join(directory, SLURM_DIR, LOGS, '%A_%a.out')}",
              f"#SBATCH --chdir={cwd}",
              "",
              "# this array task, as scontrol names it",
              'task="${SLURM_ARRAY_JOB_ID:-$SLURM_JOB_ID}${SLURM_ARRAY_JOB_ID:+_$SLURM_ARRAY_TASK_ID}"',
              "child=",
              "on_term() {",
              "    # SIGTERM from SLURM (the walltime is near) or scancel: stop the point at a checkpoint",
              "    trap '' TERM",
              '    if [ -z "$child" ]; then exit "${rc:-143}"; fi',
              '    kill -TERM "$child" 2>/dev/null',
              '    wait "$child"',
              "    rc=$?",
              '    case "$rc" in',
              "        0|1|2) ;;   # done, failed for good, or left to another task",
              f'        *) echo "sweep task $task: stopped before its point was done (exit $rc); requeued" >&2',
              '           scontrol requeue "$task" ;;',
              "    esac",
              '    exit "$rc"',
              "}",
              "trap on_term TERM",
              f"{q(python)} -m taichi_slides.sweep --task {q(directory)} &",
              "child=$!",
              'wait "$child"',
              "rc=$?",
              "child=",
              'exit "$rc"',
              ""]
    return "\n".join(lines)


# --- preparing the array --------------------------------------------------------------------

@dataclasses.dataclass
class Prepared:
    points: list                  # sweep.Point, with status (pending: in the array)
    indices: list[int]            # the array's indices
    script: str | None            # its path (None: nothing to run)
    mem_mib: int | None
    job: str | None               # the job id sbatch gave (None: not submitted)
    command: str | None           # the sbatch command (printed where it was not run)
    lines: list[str]              # what to tell the user
    submit_failed: bool = False


def _task_record(p, directory: str) -> dict:
    return {"label": p.label, "grid": p.grid, "argv": p.argv, "extra": p.extra,
            "threads_given": p.threads_given, "file": os.path.relpath(p.file, directory),
            "config": p.config}


def prepare(points: list, directory: str, header: dict, o: SlurmOptions) -> Prepared:
    """Resolve and probe the points, give each resolved point an index, write the manifest and
    the script of the points to run, merge the index, submit (or print the command)."""
    directory = os.path.abspath(directory)
    sw._make_dir(directory)
    sdir = slurm_dir(directory)
    for sub in (ENTRIES, LOGS):
        os.makedirs(os.path.join(sdir, sub), exist_ok=True)
    old = read_manifest(directory) or {}
    tasks: dict[str, dict] = dict(old.get("tasks", {}))
    by_file = {t["file"]: int(i) for i, t in tasks.items()}
    nxt = max((int(i) for i in tasks), default=-1) + 1
    estimates: dict[int, tuple[int, str]] = {}
    records, todo, running = [], [], []
    from .memory import estimate_bytes
    for p in points:
        plan = sw.resolve(p, directory, check_memory=False)
        if p.config is None:
            records.append({"index": None, "label": p.label, "grid": p.grid, "argv": p.argv,
                            "error": p.error})
            continue
        rel = os.path.relpath(p.file, directory)
        if rel in by_file:
            idx = by_file[rel]
        else:
            idx, nxt = nxt, nxt + 1
            by_file[rel] = idx
        tasks[str(idx)] = _task_record(p, directory)
        records.append({"index": idx})
        p.task = {"index": idx}
        entry = read_entry(directory, idx)
        if entry_alive(directory, idx, entry):
            p.status, p.host = "running", entry.get("host")
            p.task.update({k: entry.get(k) for k in ("job", "node") if entry.get(k)})
            running.append(p)
            continue
        sw.probe(p)
        if p.status == "pending":
            todo.append((idx, p))
            estimates[idx] = (estimate_bytes(plan.model, plan.run), p.label)
    indices = [i for i, _ in todo]
    mem = None
    if indices:
        need, largest = max(estimates[i] for i in indices)
        mem = o.mem_mib or task_mem_mib(need)
    manifest = {"version": MANIFEST_VERSION, "directory": directory, "header": header,
                "prepared": time.time(), "tasks": dict(sorted(tasks.items(), key=lambda kv: int(kv[0]))),
                "points": records, "arrays": list(old.get("arrays", []))}
    lines = []
    n = len(points)
    done = sum(p.status == "done" for p in points)
    failed = [p for p in points if p.status == "failed"]
    head = f"sweep: {n} points: {done} done, {len(failed)} failed, {len(running)} running in earlier tasks"
    script_path = os.path.join(sdir, SCRIPT)
    if not indices:
        lines.append(head + "; nothing to submit")
        write_atomic(os.path.join(sdir, MANIFEST), json.dumps(manifest, indent=1) + "\n")
        merge(directory)
        return Prepared(points, [], None, None, None, None, lines + _failure_lines(failed))
    for i, _ in todo:  # an old entry of a point run again: the new task writes its own
        try:
            os.remove(entry_path(directory, i))
        except FileNotFoundError:
            pass
    lines.append(head + f"; {len(indices)} to run as array indices {array_spec(indices)} of "
                 f"{os.path.join(sdir, MANIFEST)} (points done or running get none)")
    if max(indices) >= DEFAULT_ARRAY_SIZE:
        lines.append(f"sweep: note: index {max(indices)} is at or above SLURM's default MaxArraySize "
                     f"({DEFAULT_ARRAY_SIZE}); sbatch refuses it where the cluster keeps that default")
    text = batch_script(directory, indices, o, mem)
    write_atomic(script_path, text)
    os.chmod(script_path, 0o755)
    command = f"sbatch {shlex.quote(script_path)}"
    mem_note = f"{mem}M" + ("" if o.mem_mib else f" (estimate of the largest point, {largest}, + "
                                                  f"{MEM_SHARE:.0%} + {MEM_EXTRA_MIB} MiB)")
    lines.append(f"sweep: wrote {script_path}: {len(indices)} tasks of {o.cpus_per_task} CPU(s), "
                 f"--mem {mem_note}, " + (f"walltime {o.walltime}, " if o.walltime else "")
                 + f"SIGTERM {o.signal_lead} s before it" + (f", at most {o.array_cap} at a time"
                                                            if o.array_cap else ""))
    # the manifest first: a task may start the moment sbatch returns
    manifest["arrays"].append({"job": None, "indices": array_spec(indices), "prepared": manifest["prepared"],
                               "mem_mib": mem, "cpus_per_task": o.cpus_per_task, "walltime": o.walltime})
    write_atomic(os.path.join(sdir, MANIFEST), json.dumps(manifest, indent=1) + "\n")
    job, failed_submit = None, False
    sbatch = shutil.which("sbatch") if o.submit else None
    if sbatch is None:
        why = "--no-submit" if not o.submit else "sbatch is not on PATH"
        lines.append(f"sweep: {why}; submit the array with: {command}")
    else:
        proc = subprocess.run([sbatch, "--parsable", script_path], capture_output=True, text=True)
        if proc.returncode == 0 and proc.stdout.strip():
            job = proc.stdout.strip().splitlines()[-1].split(";")[0]
            lines.append(f"sweep: submitted job array {job} ({len(indices)} tasks); follow it with: "
                         f"python -m taichi_slides.sweep --status {shlex.quote(directory)}")
        else:
            failed_submit = True
            lines.append(f"sweep: sbatch failed (exit status {proc.returncode}: "
                         f"{sw._one_line(proc.stderr or proc.stdout)}); submit the array with: {command}")
    if job is not None:
        manifest["arrays"][-1]["job"] = job
        write_atomic(os.path.join(sdir, MANIFEST), json.dumps(manifest, indent=1) + "\n")
    merge(directory)
    return Prepared(points, indices, script_path, mem, job, command, lines + _failure_lines(failed),
                    failed_submit)


def _failure_lines(failed: list) -> list[str]:
    if not failed:
        return []
    return [f"sweep: {len(failed)} failed (not in the array): "
            + "; ".join(f"{p.label}: {p.error}" for p in failed)]


# --- the index, merged ----------------------------------------------------------------------

class _Lock:
    """flock on DIR/slurm/index.lock around a merge, waited for at most INDEX_LOCK_SECONDS;
    where it cannot be had (flock missing, a stuck holder) the merge goes on: its index is
    written atomically anyway, and the next merge reads every entry again."""

    def __init__(self, path: str):
        self.path, self.fd = path, None

    def __enter__(self):
        try:
            self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError:
            return self
        deadline = time.monotonic() + INDEX_LOCK_SECONDS
        while True:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return self
            except BlockingIOError:
                if time.monotonic() > deadline:
                    return self
                time.sleep(0.05)
            except OSError:
                return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)   # drops the lock


def merged_points(directory: str, manifest: dict | None = None) -> list:
    """The points of the last prepared array, each with the status its entry and its file give:
    running while its task is alive (`entry_alive`); otherwise what the file says (done,
    pending, failed: `sweep.probe`), with a failed task's error where the file is not done."""
    directory = os.path.abspath(directory)
    manifest = manifest or read_manifest(directory)
    if manifest is None:
        raise sw.SweepError(f"--status: {directory} holds no SLURM sweep ({os.path.join(SLURM_DIR, MANIFEST)})")
    out = []
    for rec in manifest["points"]:
        idx = rec["index"]
        if idx is None:
            out.append(sw.Point(rec["label"], rec["grid"], rec.get("argv", []), [], status="failed",
                                error=rec.get("error")))
            continue
        t = manifest["tasks"][str(idx)]
        p = sw.Point(t["label"], t["grid"], t["argv"], t["extra"], t["threads_given"], config=t["config"],
                     file=os.path.join(directory, t["file"]), task={"index": idx})
        e = read_entry(directory, idx)
        if e is not None:
            p.task.update({k: e[k] for k in ("job", "node", "attempt") if e.get(k) is not None})
        if entry_alive(directory, idx, e):
            p.status, p.host, p.note = "running", e.get("host"), e.get("note")
            out.append(p)
            continue
        sw.probe(p)
        if e is not None and p.status != "done":
            if e.get("status") == "failed" and p.status == "pending":
                p.status, p.error = "failed", e.get("error")
            elif e.get("status") == "running":
                p.note = (f"its task ({e.get('job') or 'pid ' + str(e.get('pid'))} on {e.get('node')}) ended "
                          "without a word (killed?); prepare the array again to run it")
            elif e.get("note"):
                p.note = e["note"]
            p.host = p.host or e.get("host")
            p.wall_seconds = p.wall_seconds if p.wall_seconds is not None else e.get("wall_seconds")
        elif e is not None and e.get("note"):
            p.note = e["note"]
        out.append(p)
    return out


def merge(directory: str) -> list:
    """DIR/index.json from the manifest and every entry (under DIR/slurm/index.lock; the file
    itself written atomically); returns the points."""
    directory = os.path.abspath(directory)
    manifest = read_manifest(directory)
    with _Lock(os.path.join(slurm_dir(directory), INDEX_LOCK)):
        points = merged_points(directory, manifest)
        arrays = manifest.get("arrays", [])
        header = {**manifest.get("header", {}),
                  "slurm": {"manifest": os.path.join(SLURM_DIR, MANIFEST), "script": os.path.join(SLURM_DIR, SCRIPT),
                            "jobs": [a["job"] for a in arrays if a.get("job")]}}
        sw._Index(directory, header, points).write()
    return points


def prepare_sweep(scene: str | None, settings: list[str] | None, directory: str, opts,
                extra: list[str] | None = None, spec: str | None = None):
    """Prepare the grid as one SLURM job array (`taichi_slides.slurm.prepare`): the manifest,
    the batch script of the points not done, submitted with sbatch where it is on PATH."""
    directory = os.path.abspath(directory)
    sw._make_dir(directory)
    extra = list(extra or [])
    points = sw.make_points(directory, scene, extra, settings, spec)
    header = {"spec": spec, "scene": points[0].argv[1] if points else scene,
              "set": settings if spec is None else None, "flags": extra}
    return prepare(points, directory, header, opts)
