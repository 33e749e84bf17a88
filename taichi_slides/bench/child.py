"""The benchmark's child processes: the project's command line with timers around its
parts, and the fast engine alone."""
from __future__ import annotations

import json
import os
import resource
import time

from taichi_slides.bench.floor import floor_engine

class _Timers:
    """CPU and wall seconds spent inside wrapped methods, by part.

    A call inside a call of the same part is not counted twice; everything
    inside `compile` (which runs the kernels once) counts as compile only."""

    def __init__(self):
        self.cpu = {}
        self.wall = {}
        self.active = set()
        self.first_kernel = None  # time.monotonic() when the first grain's kernel call began

    def wrap(self, cls, name: str, part: str) -> None:
        inner = getattr(cls, name)
        timers = self

        def timed(*args, **kwargs):
            # the old engine compiled with a kernel call of 0 grains
            key = "compile" if part == "kernel" and isinstance(args[1], int) and args[1] == 0 else part
            if key in timers.active or "compile" in timers.active:
                return inner(*args, **kwargs)
            timers.active.add(key)
            if key == "kernel" and timers.first_kernel is None:
                timers.first_kernel = time.monotonic()
            c0, w0 = time.process_time(), time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                timers.active.discard(key)
                timers.cpu[key] = timers.cpu.get(key, 0.0) + time.process_time() - c0
                timers.wall[key] = timers.wall.get(key, 0.0) + time.perf_counter() - w0

        setattr(cls, name, timed)


def seconds_since_process_start(at: float) -> float:
    """Wall seconds from this process's start (/proc/self/stat, in clock ticks since boot)
    to the time.monotonic() value `at` (Linux; NaN elsewhere)."""
    try:
        with open("/proc/self/stat") as fh:
            start_ticks = int(fh.read().rsplit(")", 1)[1].split()[19])
        return at - start_ticks / os.sysconf("SC_CLK_TCK") - (time.monotonic() - time.clock_gettime(
            time.CLOCK_BOOTTIME))
    except (OSError, ValueError, IndexError, AttributeError):
        return float("nan")


def peak_rss_kib() -> int:
    """This process's peak resident size in KiB, as /usr/bin/time -f %M reports it: VmHWM of
    /proc/self/status, which exec resets.  (ru_maxrss is not: it keeps the peak of the
    process before exec, and a child forked from the benchmark starts with the parent's
    resident pages, so it reported the parent's peak.)  ru_maxrss where there is no /proc."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def child(profile_path: str, argv: list[str]) -> int:
    """Run the command line as `python -m taichi_slides.simulate` would, timing its parts."""
    from taichi_slides import engine, recorder, simulate
    timers = _Timers()
    cls = engine.FastEngine
    if hasattr(cls, "compile"):
        timers.wrap(cls, "compile", "compile")
    timers.wrap(cls, "_run_batch" if hasattr(cls, "_run_batch") else "_run_chunk", "kernel")
    timers.wrap(cls, "run", "engine_run")      # kernel + record handling
    if hasattr(cls, "run_ahead"):              # replicas that run ahead (2 x 2)
        timers.wrap(cls, "_run_ahead_batch", "kernel")
        timers.wrap(cls, "run_ahead", "engine_run")
    from taichi_slides import runner
    timers.wrap(runner._Run, "record", "recording")  # the recording phase, whole
    writers = [recorder.RunWriter]
    try:  # the background writer: in this process only the hand-off is timed
        from taichi_slides.recorder import process as recorder_process
        writers.append(recorder_process.BackgroundWriter)
    except ImportError:
        pass
    for cls in writers:
        for name in ("append_records", "write_state", "write_summary", "write_transient", "update_maps",
                     "checkpoint", "flush", "commit"):
            if hasattr(cls, name):
                timers.wrap(cls, name, "hdf5")
    code = simulate.main(argv)
    # the writer process (if any) has been reaped: its CPU time is this process's children's
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    timers.cpu["writer"] = kids.ru_utime + kids.ru_stime
    rss = peak_rss_kib()
    to_first = seconds_since_process_start(timers.first_kernel) if timers.first_kernel else float("nan")
    with open(profile_path, "w") as fh:
        json.dump({"cpu": timers.cpu, "wall": timers.wall, "maxrss_kib": rss, "to_first_grain_s": to_first}, fh)
    return code


def engine_child(spec: str) -> int:
    """Print the wall seconds per replica-grain of the fast engine alone (no file), with
    THREADS threads and as many replicas, after a transient; spec = JSON of
    {"threads", "model", "grains"}.  A process of its own: the thread count is fixed
    when Taichi starts.  Calls as the recording phase makes them: the run's batch, and
    with more than one replica, replicas that run ahead (by up to a batch)."""
    from taichi_slides import ModelConfig, runtime
    from taichi_slides.config import DEFAULT_RUN_BATCH
    a = json.loads(spec)
    runtime.init("cpu", threads=a["threads"])
    ahead = a["threads"] > 1
    eng = floor_engine(ModelConfig(hc=2, sigma_c=8, **a["model"]), a["grains"], null=False,
                       replicas=a["threads"], batch=DEFAULT_RUN_BATCH, ahead=ahead)
    t0 = time.perf_counter()
    if ahead:
        done, most = 0, DEFAULT_RUN_BATCH
        while done < a["grains"]:
            n = min(most, a["grains"] - done)
            done += eng.run_ahead(n, most, until=a["grains"] - done)["size"].shape[1]
    else:
        eng.run(a["grains"])
    print(json.dumps({"wall": (time.perf_counter() - t0) / (a["grains"] * a["threads"])}))
    eng.close()
    return 0
