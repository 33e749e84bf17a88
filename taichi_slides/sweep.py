"""Parameter sweeps: one `simulate` run per grid point, on Dask or one after the other.

    python -m taichi_slides.sweep SPEC.toml --dir DIR [--workers N] [--scheduler ADDRESS] [flags]
    python -m taichi_slides.sweep --scene NAME --set KEY=V1,V2 [--set ...] --dir DIR [flags]
    python -m taichi_slides.sweep SPEC.toml --dir DIR --slurm [--partition P] [--walltime T] [...]
    python -m taichi_slides.sweep --status DIR

A spec is a TOML file: an optional `scene`, a `[base]` table and a `[grid]`
table of lists, in the keys of a `--config` file; every combination of the
grid's lists is one point.  Extra flags go to every `simulate` run (they must
not name a grid key).  Layering per point: scene < base < flags < grid value.

Each point writes DIR/LABEL_HASH.h5: LABEL names its grid values, HASH is a
short hash of its resolved configuration (model and run, without threads,
arch, engine and batch, which never change a result).  DIR/index.json lists
every point (configuration, file, status done/failed/pending/running, the
one-line error of a failed point, wall time, host) and is rewritten as points
finish.  A point whose file exists is

- skipped when the file is complete and holds exactly the requested
  configuration (so changing --grains or L makes new files, never reuses old ones);
- continued with `simulate --resume` when the file was interrupted, or when only
  a FILE.partial-PID of a dead process is there (renamed to FILE first);
- reported as failed, and left untouched, when the file is damaged or holds
  another configuration.

A failing point (a bad value, a crash) does not stop the others; the sweep ends
with one summary line naming every failure, and exit status 1 if any failed.
A point counts as done when its file is complete and holds its configuration,
whatever the exit status (a process that crashes while exiting, after writing a
complete file, has still made its point; the index notes the exit status).

With --slurm the points not done become one SLURM job array, one task per point
(`taichi_slides.slurm`; docs/sweeps.md, "On a SLURM cluster"); --status DIR shows
every point (a SLURM sweep's task entries merged into DIR/index.json first).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from typing import Any

from .config import ConfigError
from .recorder.claim import claimed_by, host_name
from .recorder.reader import read_run
from .recorder.recovery import recover_partial
from .scenes import SCENES

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

INDEX_NAME = "index.json"
POINTS_DIR = ".points"    # the TOML settings of each spec point, read by its simulate run
# Run keys that say how a run is carried out, never what it computes (docs/reliability.md, "Reproducibility").
EXECUTION_KEYS = ("threads", "arch", "engine", "batch")
# Flags the sweep sets itself, per point.
OWN_FLAGS = ("--out", "--force", "--resume", "--list-scenes")
SPEC_KEYS = ("scene", "base", "grid")
SCHEDULER_TIMEOUT = 10    # seconds to reach a --scheduler before the sweep refuses it


class SweepError(ConfigError):
    """The sweep as a whole cannot start (bad spec or flags): one line, exit status 2."""


class SweepFailed(RuntimeError):
    """Some points failed; the message is the one-line summary naming each of them."""


@dataclasses.dataclass
class Point:
    label: str                      # readable: the grid values
    grid: dict[str, Any]            # this point's grid values
    argv: list[str]                 # simulate arguments, without --out
    extra: list[str]                # the sweep's extra flags (they go to a resume too)
    threads_given: bool = False     # the settings name --threads: the sweep does not set it
    config: dict | None = None      # resolved configuration (None: invalid)
    file: str | None = None         # output path
    status: str = "pending"         # pending | running | done | failed
    error: str | None = None        # one line, for a failed point
    note: str | None = None         # e.g. a nonzero exit status after a complete file
    wall_seconds: float | None = None
    host: str | None = None
    resume_grains: int | None = None  # grains still to record when continuing an interrupted file
    task: dict | None = None        # on SLURM: its array index and task (`taichi_slides.slurm`)

    def entry(self, directory: str) -> dict[str, Any]:
        out = {"label": self.label, "grid": self.grid,
               "file": os.path.relpath(self.file, directory) if self.file else None,
               "status": self.status, "error": self.error, "note": self.note,
               "wall_seconds": None if self.wall_seconds is None else round(self.wall_seconds, 3),
               "host": self.host, "config": self.config}
        if self.task is not None:
            out["slurm"] = self.task
        return out


# --- the grid -------------------------------------------------------------------

def _key(name: str) -> str:
    return name.strip().replace("-", "_")


def grid_points(settings: list[str]) -> list[dict[str, str]]:
    """['mu0=1,0.5', 'L=12,24'] -> the cartesian product as dicts of (config key: flag value)."""
    axes = []
    for item in settings:
        key, sep, values = item.partition("=")
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not sep or not key.strip() or not vals:
            raise SweepError(f"--set must look like KEY=V1,V2,..., got {item!r}")
        axes.append([(_key(key), v) for v in vals])
    return [dict(point) for point in itertools.product(*axes)]


def _safe(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, (list, dict, bool)) else str(value)
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", text).strip("-") or "x"


def run_label(point: dict[str, Any]) -> str:
    """KEY-VALUE pairs joined by _: {mu0: 0.5, sigma_c: 8} -> mu0-0.5_sigma_c-8 (the key
    keeps its name, a '-' ends it, so a digit of the key never runs into the value)."""
    return "_".join(f"{k}-{_safe(v)}" for k, v in point.items()) or "run"


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:8]


def _canonical(model: dict, run: dict) -> dict:
    """What a run computes: the model and the run settings that change results.  The model's
    name is left out for the default model, tadic (its files before scsm existed had none),
    so that a tadic point keeps its hash; ModelConfig.to_dict stores no parameter of the
    model not chosen."""
    model = {k: v for k, v in model.items() if not (k == "model" and v == "tadic")}
    run = {k: v for k, v in run.items() if k not in EXECUTION_KEYS}
    return json.loads(json.dumps({"model": model, "run": run}, sort_keys=True))


def _flag_names(flags: list[str]) -> set[str]:
    return {_key(f[2:].split("=", 1)[0]) for f in flags if f.startswith("--")}


def _one_line(text: str) -> str:
    lines = [ln.strip() for ln in str(text).strip().splitlines() if ln.strip()]
    return (lines[-1] if lines else "no message")[:300]


# --- the points -----------------------------------------------------------------

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return ("inf" if v > 0 else "-inf") if math.isinf(v) else ("nan" if v != v else repr(v))
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise SweepError(f"spec: values must be strings, numbers, booleans or lists, got {v!r}")


def _write_if_changed(path: str, text: str) -> None:
    """Atomic, and not at all when the content is already there (a re-run rewrites nothing).
    The temporary name carries host and pid: processes of several hosts (SLURM tasks) may
    write the same file, and a pid is unique on one host only."""
    try:
        with open(path, encoding="utf-8") as fh:
            if fh.read() == text:
                return
    except OSError:
        pass
    tmp = f"{path}.tmp-{host_name()}-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, path)


def read_spec(path: str) -> tuple[str | None, dict[str, Any], dict[str, list]]:
    """(scene, base, grid) of a spec file; refuses a malformed one with a SweepError."""
    from .simulate import MODEL_KEYS, RUN_KEYS
    try:
        with open(path, "rb") as fh:
            spec = tomllib.load(fh)
    except FileNotFoundError:
        raise SweepError(f"spec {path} does not exist") from None
    except (tomllib.TOMLDecodeError, OSError, UnicodeDecodeError) as exc:
        raise SweepError(f"spec {path} is not valid TOML ({_one_line(exc)})") from None
    unknown = sorted(set(spec) - set(SPEC_KEYS))
    if unknown:
        raise SweepError(f"spec {path}: unknown key {unknown[0]!r}; a spec has scene, [base] and [grid]")
    scene = spec.get("scene")
    if scene is not None and not isinstance(scene, str):
        raise SweepError(f"spec {path}: scene must be a string, got {scene!r}")
    if scene is not None and scene not in SCENES:
        raise SweepError(f"spec {path}: scene must be one of {', '.join(SCENES)}, got {scene!r}")
    base, grid = spec.get("base", {}), spec.get("grid", {})
    if not isinstance(base, dict) or not isinstance(grid, dict):
        raise SweepError(f"spec {path}: base and grid must be tables")
    known = set(MODEL_KEYS + RUN_KEYS)
    for table, name in ((base, "base"), (grid, "grid")):
        for k in table:
            if _key(k) not in known:
                raise SweepError(f"spec {path}: unknown key {k!r} in [{name}]; known keys: "
                                 f"{', '.join(sorted(known))}")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise SweepError(f"spec {path}: grid.{k} must be a non-empty list, got {v!r}")
    both = sorted({_key(k) for k in base} & {_key(k) for k in grid})
    if both:
        raise SweepError(f"spec {path}: {both[0]} is in both [base] and [grid]")
    return scene, {_key(k): v for k, v in base.items()}, {_key(k): v for k, v in grid.items()}


def make_points(directory: str, scene: str, extra: list[str], settings: list[str] | None = None,
                spec: str | None = None) -> list[Point]:
    """The points of a --set grid or of a spec, with their simulate arguments (not yet resolved)."""
    if scene is not None and scene not in SCENES:  # every point would fail the same way
        raise SweepError(f"--scene must be one of {', '.join(SCENES)}, got {scene!r}")
    bad = [f for f in extra if f.split("=", 1)[0] in OWN_FLAGS]
    if bad:
        raise SweepError(f"{bad[0].split('=', 1)[0]} is set by the sweep for each point; drop it")
    points = []
    threads_flag = "threads" in _flag_names(extra)
    if spec is not None and "config" in _flag_names(extra):
        raise SweepError("--config: a spec's [base] is its configuration; give one or the other")
    if spec is not None:
        spec_scene, base, grid = read_spec(spec)
        scene = scene or spec_scene or "default"
        combos = [dict(zip(grid, vals)) for vals in itertools.product(*grid.values())]
        os.makedirs(os.path.join(directory, POINTS_DIR), exist_ok=True)
        labels = _unique([run_label(c) for c in combos])
        for label, combo in zip(labels, combos):
            toml_path = os.path.join(directory, POINTS_DIR, label + ".toml")
            _write_if_changed(toml_path, "".join(f"{k} = {_toml_value(v)}\n"
                                                 for k, v in {**base, **combo}.items()))
            points.append(Point(label, combo, ["--scene", scene, "--config", toml_path, *extra], extra,
                                "threads" in base or "threads" in combo))
        keys = set(grid)
    else:
        scene = scene or "default"
        combos = grid_points(settings or [])
        labels = _unique([run_label(c) for c in combos])
        for label, combo in zip(labels, combos):
            flags = [f for k, v in combo.items() for f in (f"--{k.replace('_', '-')}", v)]
            points.append(Point(label, combo, ["--scene", scene, *extra, *flags], extra,
                                "threads" in combo))
        keys = {k for c in combos for k in c}
    clash = sorted(keys & _flag_names(extra))
    if clash:
        raise SweepError(f"{clash[0]} is a grid axis and also a flag; give it in one place")
    for p in points:
        p.threads_given = p.threads_given or threads_flag
    return points


def _unique(labels: list[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for lab in labels:
        seen[lab] = seen.get(lab, 0) + 1
        out.append(lab if labels.count(lab) == 1 else f"{lab}-{seen[lab]}")
    return out


def resolve(point: Point, directory: str, check_memory: bool = True):
    """Resolve the point's settings as simulate would; a bad value marks it failed.  Returns
    simulate's plan (None for a failed point).  check_memory=False skips simulate's check of
    this machine's free memory (`memory.check`): a SLURM sweep is prepared on a login node
    for compute nodes, and its tasks check it where they run."""
    from . import memory
    from .simulate import UsageError, plan_from_args
    placeholder = os.path.join(directory, f".resolve-{host_name()}-{os.getpid()}.h5")  # never written
    real_check = memory.check
    if not check_memory:
        memory.check = lambda model, run: None
    try:
        plan = plan_from_args([*point.argv, "--out", placeholder, "--force", "--quiet"])
    except (UsageError, ConfigError, OSError) as exc:
        point.status, point.error = "failed", _one_line(exc)
        return None
    finally:  # should simulate ever claim its output while planning, drop that claim
        memory.check = real_check
        for name in os.listdir(directory):
            if name.startswith(os.path.basename(placeholder)):
                os.remove(os.path.join(directory, name))
    point.config = _canonical(plan.model.to_dict(), plan.run.to_dict())
    point.file = os.path.join(directory, f"{point.label}_{config_hash(point.config)}.h5")
    return plan


def adopt_partial(point: Point) -> str | None:
    """A point killed without a chance to clean up (SIGKILL, power loss, a node lost) leaves
    FILE.partial-HOST-PID; when its writer is gone (this host: its pid; another host: nobody
    holds FILE's claim), its last checkpoint becomes FILE (`recorder.recovery.recover_partial`:
    a journal is folded, an HDF5 partial of an older version renamed) so that it is continued.
    Returns the line saying what was done, or None."""
    if claimed_by(point.file) is not None:
        return None
    return recover_partial(point.file)


def probe(point: Point) -> None:
    """Look at the point's file: done, to continue, to run, or failed (left untouched)."""
    path = point.file
    if not os.path.lexists(path):
        point.status = "pending"
        return
    if not os.path.isfile(path):
        point.status, point.error = "failed", f"{path} exists and is not a regular file"
        return
    try:
        d = read_run(path, records=False)
        cfg = _canonical(d.model.to_dict(), d.run)
        recorded = int(d.state["recorded"])
        legs = json.loads(d.attrs.get("legs", "[]"))
    except Exception as exc:  # any damage: report it, run the other points
        point.status = "failed"
        point.error = f"{path} is damaged ({_one_line(exc)}); move it away to rerun this point"
        return
    point.resume_grains = None
    if cfg != point.config:
        diff = next((f"{part}.{k}" for part in ("model", "run")
                     for k in sorted(set(cfg[part]) | set(point.config[part]))
                     if cfg[part].get(k) != point.config[part].get(k)), "?")
        point.status = "failed"
        point.error = f"{path} holds another configuration ({diff} differs); move it away"
        return
    grains = int(point.config["run"]["grains"])
    if d.status == "complete" and recorded == grains:
        point.status, point.error = "done", None
        point.wall_seconds = float(d.summary.get("wall_seconds", 0.0))
        point.host = legs[-1].get("host") if legs else None
    elif d.status in ("interrupted", "running") and recorded <= grains:  # running: an adopted partial
        point.status, point.resume_grains = "pending", grains - recorded
    else:
        point.status = "failed"
        point.error = f"{path} has status {d.status!r} with {recorded} of {grains} grains; move it away"


# --- running --------------------------------------------------------------------

def _worker_host() -> str:
    """This worker's host as the scheduler names it (an address), or the node name."""
    try:
        from distributed import get_worker
        from urllib.parse import urlparse
        return urlparse(get_worker().address).hostname or platform.node()
    except (ImportError, ValueError):
        return platform.node()


def point_command(args: list[str], set_threads: bool, workers: int, cores: int) -> tuple[list[str], int]:
    """The simulate command of one point on a host with `workers` sweep workers and `cores`
    cores, and its threads.  The workers' kernels fill the cores, so unless the point
    names a --writer, its file is written inline: a background writer process would
    find no free core and only take turns with the kernels (docs/performance.md)."""
    threads = max(1, cores // max(1, workers))
    cmd = [sys.executable, "-m", "taichi_slides.simulate", *args, "--quiet"]
    if set_threads:
        cmd += ["--threads", str(threads)]
        if threads * max(1, workers) >= cores and "writer" not in _flag_names(args):
            cmd += ["--writer", "inline"]
    return cmd, threads


def host_cores() -> int:
    """The cores this process may run on: its CPU affinity (a SLURM job's or a container's
    cpuset), not every core of the machine."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def run_point(args: list[str], set_threads: bool, slots: dict[str, int]) -> dict[str, Any]:
    """Executed on a worker: one simulate process.  Its Taichi threads are this host's
    cores (those the worker may run on: `host_cores`) shared among the sweep's workers on it,
    so workers do not oversubscribe them."""
    cmd, threads = point_command(args, set_threads, slots.get(_worker_host(), 1), host_cores())
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    return {"returncode": proc.returncode, "log": (proc.stdout + proc.stderr)[-4000:],
            "wall": time.perf_counter() - t0, "host": platform.node(), "threads": threads}


def judge(point: Point, result: dict[str, Any]) -> None:
    """Done iff the file is complete with the point's configuration; the exit status is noted."""
    code = result["returncode"]
    probe(point)
    if point.status == "done":  # wall time and host from the file, as a later probe reads them
        point.note = None if code == 0 else f"exit status {code} after writing a complete file"
        return
    if point.status == "pending" and point.resume_grains is not None and code >= 128:  # interrupted
        point.status = "failed"
        point.error = (f"interrupted with {point.resume_grains} grains to go (exit status {code}); "
                       "run the sweep again to continue it")
        return
    point.wall_seconds, point.host = result["wall"], result["host"]
    if point.status != "failed":
        point.status = "failed"
        if code < 0:
            point.error = f"killed by signal {-code}: {_one_line(result['log'])}"
        else:
            point.error = f"exit status {code}: {_one_line(result['log'])}"


def _serial(todo: list[Point], task, on_start):
    for p in todo:
        on_start(p)
        try:
            yield p, run_point(*task(p, {}))
        except Exception as exc:  # e.g. no python to start: this point fails, the others run
            yield p, {"returncode": 1, "log": repr(exc), "wall": 0.0, "host": platform.node()}


def _on_dask(client, todo: list[Point], task, on_start):
    """At most one running point per worker thread, so `running` in the index is true."""
    from distributed import as_completed
    slots: dict[str, int] = {}
    for w in client.scheduler_info()["workers"].values():
        slots[w["host"]] = slots.get(w["host"], 0) + int(w.get("nthreads", 1))
    queue = list(todo)
    futures = {}

    def submit():
        p = queue.pop(0)
        on_start(p)
        fut = client.submit(run_point, *task(p, slots), pure=False)
        futures[fut] = p
        return fut

    pending = as_completed([submit() for _ in range(min(max(1, sum(slots.values())), len(queue)))])
    for fut in pending:
        p = futures.pop(fut)
        try:
            result = fut.result()
        except Exception as exc:  # the worker died or the task could not run
            result = {"returncode": 1, "log": f"{type(exc).__name__}: {exc}", "wall": 0.0,
                      "host": None}
        yield p, result
        if queue:
            pending.add(submit())


class _Index:
    """DIR/index.json, rewritten (atomically, only when it changes) as points change."""

    def __init__(self, directory: str, header: dict, points: list[Point]):
        self.path = os.path.join(directory, INDEX_NAME)
        self.directory, self.header, self.points = directory, header, points

    def write(self) -> None:
        counts = {s: sum(p.status == s for p in self.points) for s in ("done", "failed", "running", "pending")}
        data = {"sweep": {**self.header, "counts": counts},
                "points": [p.entry(self.directory) for p in self.points]}
        _write_if_changed(self.path, json.dumps(data, indent=1, sort_keys=False) + "\n")


def run_sweep(points: list[Point], directory: str, header: dict, scheduler: str | None = None,
              workers: int = 2, progress: bool = True) -> list[Point]:
    """Resolve, probe and run the points; returns them with their final status."""
    _make_dir(directory)
    # reach the scheduler before any point is touched: an address that answers nothing is refused
    client = _client(scheduler, workers) if scheduler else None
    try:
        return _run_points(points, directory, header, client, workers, progress)
    finally:
        if client is not None:
            client.close()


def _run_points(points: list[Point], directory: str, header: dict, client, workers: int,
                progress: bool) -> list[Point]:
    scheduler = client is not None
    for p in points:
        resolve(p, directory)
        if p.config is not None:
            adopted = adopt_partial(p) if not scheduler else None
            probe(p)
            if adopted and adopted.startswith("adopted ") and p.status == "pending":
                p.note = f"continued from {adopted.split()[1].rstrip(',')}, left by a killed run"
    index = _Index(directory, header, points)
    todo = [p for p in points if p.status == "pending"]
    index.write()
    if not todo:
        return points
    def task(p: Point, slots: dict[str, int]):
        if p.resume_grains is None:
            args = [*p.argv, "--out", p.file]
        else:  # continue the interrupted file: every setting comes from it
            args = [*p.extra, "--resume", "--out", p.file, "--grains", str(p.resume_grains)]
        return (args, not p.threads_given, slots)

    from tqdm import tqdm
    bar = tqdm(total=len(points), initial=sum(p.status in ("done", "failed") for p in points),
               desc="sweep", unit=" points", disable=not progress, file=sys.stderr, dynamic_ncols=True)

    def show():
        running = sum(p.status == "running" for p in points)
        left = sum(p.status == "pending" for p in points)
        failed = sum(p.status == "failed" for p in points)
        bar.set_postfix_str(f"running {running}, left {left}, failed {failed}")

    def on_start(p: Point):
        p.status = "running"
        index.write()
        show()

    try:
        if workers == 0 and not scheduler:
            results = _serial(todo, task, on_start)
            for p, result in results:
                judge(p, result)
                index.write()
                bar.update(1)
                show()
        else:
            with (client or _client(None, workers)) as c:
                for p, result in _on_dask(c, todo, task, on_start):
                    judge(p, result)
                    index.write()
                    bar.update(1)
                    show()
    except KeyboardInterrupt:
        for p in points:
            if p.status == "running":
                p.status = "pending"  # its file is interrupted (or absent): the next sweep continues it
        index.write()
        raise
    finally:
        bar.close()
    return points


def _client(scheduler: str | None, workers: int):
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise SweepError("sweeps on Dask need it: pip install 'taichi_slides[sweep]' (or --workers 0)") from None
    if scheduler:
        try:
            return Client(scheduler, timeout=SCHEDULER_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as exc:  # refused, unreachable, or not an address
            raise SweepError(f"--scheduler: cannot reach a Dask scheduler at {scheduler} within "
                             f"{SCHEDULER_TIMEOUT} s ({_one_line(exc)})") from None
    # one single-threaded worker process per slot; each runs one simulate process at a time
    return Client(LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None))


def summary_line(points: list[Point], directory: str) -> str:
    failed = [p for p in points if p.status == "failed"]
    done = sum(p.status == "done" for p in points)
    head = f"sweep: {done} of {len(points)} points done"
    if not failed:
        return f"{head}; index {os.path.join(directory, INDEX_NAME)}"
    return head + f", {len(failed)} failed: " + "; ".join(f"{p.label}: {p.error}" for p in failed)


def seed_groups(directory: str) -> list[tuple[dict, list[str]]]:
    """The done points of DIR/index.json grouped by configuration apart from the seed:
    [(configuration without the seed, [their files])], in the index's order."""
    with open(os.path.join(directory, INDEX_NAME), encoding="utf-8") as fh:
        points = json.load(fh)["points"]
    groups: dict[str, tuple[dict, list[str]]] = {}
    for p in points:
        if p["status"] != "done":
            continue
        cfg = {"model": p["config"]["model"],
               "run": {k: v for k, v in p["config"]["run"].items() if k != "seed"}}
        key = json.dumps(cfg, sort_keys=True)
        groups.setdefault(key, (cfg, []))[1].append(os.path.join(directory, p["file"]))
    return list(groups.values())


def pools(directory: str) -> list[tuple[dict, Any]]:
    """One `analysis.Pool` per configuration of a finished sweep: its seeds and replicas
    pooled, each chain kept apart for the errors (see `analysis.pool_runs`)."""
    from .analysis import pool_runs
    return [(cfg, pool_runs([read_run(f) for f in files])) for cfg, files in seed_groups(directory)]


def _make_dir(directory: str) -> None:
    if os.path.exists(directory) and not os.path.isdir(directory):
        raise SweepError(f"--dir: {directory} exists and is not a directory")
    try:
        os.makedirs(directory, exist_ok=True)
        if not os.access(directory, os.W_OK):
            raise PermissionError(13, "Permission denied")
    except OSError as exc:
        raise SweepError(f"--dir: cannot create or write {directory} ({exc.strerror or _one_line(exc)})") from None


def sweep(scene: str | None, settings: list[str] | None, directory: str, extra: list[str] | None = None,
          scheduler: str | None = None, workers: int = 2, spec: str | None = None,
          progress: bool = True) -> list[str]:
    """Run every grid point; returns the output paths in grid order.

    Raises SweepFailed (the summary line) if any point failed, SweepError for a
    bad grid.  workers = 0 without a scheduler runs the points one after the other.
    """
    if workers < 0:
        raise SweepError(f"workers must be >= 0, got {workers}")
    _make_dir(directory)
    extra = list(extra or [])
    points = make_points(directory, scene, extra, settings, spec)
    header = {"spec": spec, "scene": points[0].argv[1] if points else scene,
              "set": settings if spec is None else None, "flags": extra}
    run_sweep(points, directory, header, scheduler, workers, progress)
    if any(p.status != "done" for p in points):
        raise SweepFailed(summary_line(points, directory))
    return [p.file for p in points]


def main(argv: list[str] | None = None) -> int:
    from . import slurm, slurm_task
    argv = list(sys.argv[1:] if argv is None else argv)
    # the spec comes first; taken by hand, since argparse would hand it a value of an extra flag
    spec = argv.pop(0) if argv and not argv[0].startswith("-") else None
    # no abbreviations: an extra flag of simulate must never be taken for one of the sweep's
    # (simulate's --p would read as --partition)
    p = argparse.ArgumentParser(prog="python -m taichi_slides.sweep [SPEC.toml]", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    p.add_argument("--scene", default=None, help="scene of every point (default: default)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=V1,V2",
                   help="a grid axis (repeat for a product grid)")
    p.add_argument("--dir", help="folder of the output files and index.json (required but with "
                                 "--status and --task)")
    p.add_argument("--workers", type=int, default=None,
                   help="local Dask workers; 0: one run after the other (default 2)")
    p.add_argument("--scheduler", help="address of a running Dask scheduler")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--status", metavar="DIR", help="print the sweep in DIR: done, running, failed and "
                   "pending per point (a SLURM sweep's task entries merged into DIR/index.json first)")
    p.add_argument("--task", metavar="DIR", help="run one task of the SLURM job array prepared in DIR: "
                   "the point of SLURM_ARRAY_TASK_ID (what DIR/slurm/sweep.sbatch runs)")
    p.add_argument("--task-index", dest="task_index", metavar="N",
                   help="with --task: the array index to run, instead of SLURM_ARRAY_TASK_ID")
    slurm.add_arguments(p)
    args, extra = p.parse_known_args(argv)
    try:
        if args.status or args.task:
            return slurm_task.main(args, spec, extra)
        if args.task_index is not None:
            raise SweepError("--task-index: applies only with --task")
        opts = slurm.options_from_args(args)   # refused before anything is written
        if args.dir is None:
            raise SweepError("--dir: required (the folder of the output files and index.json)")
        if spec and args.set:
            raise SweepError("give a spec file or --set axes, not both")
        if not spec and not args.set:
            raise SweepError("give a spec file (first) or at least one --set KEY=V1,V2")
        if opts is not None:
            if args.scheduler or args.workers is not None:
                raise SweepError(f"--slurm: runs its points as array tasks; drop "
                                 f"{'--scheduler' if args.scheduler else '--workers'}")
            prepared = slurm.prepare_sweep(args.scene, args.set, args.dir, opts, extra, spec=spec)
            for line in prepared.lines:
                bad = line.startswith("sweep: sbatch failed") or " failed (not in the array)" in line
                print(line, file=sys.stderr if bad else sys.stdout)
            return 1 if prepared.submit_failed or any(q.status == "failed" for q in prepared.points) else 0
        sweep(args.scene, args.set, args.dir, extra, args.scheduler, 2 if args.workers is None else args.workers,
              spec=spec, progress=not args.no_progress)
    except SweepError as exc:
        print(f"sweep: error: {exc}", file=sys.stderr)
        return 2
    except SweepFailed as exc:
        print(str(exc), file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("sweep: interrupted; run it again to continue", file=sys.stderr)
        return 130
    print(f"sweep: all points done; index {os.path.join(args.dir, INDEX_NAME)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
