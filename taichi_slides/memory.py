"""What a run needs in memory, and what the machine has: checked before anything is allocated.

A run that cannot fit is refused in one line naming the estimate, instead of
growing for minutes and ending in a MemoryError (or the kernel's OOM killer).
The estimate is an upper bound built from what the run allocates; the
per-site constants below were measured (peak resident size, docs/performance.md,
"Memory"), and the engine part is checked against the engines' real fields
by the tests.  Only the standard library is used: the check runs before
Taichi starts.
"""
from __future__ import annotations

import os

from .config import ConfigError, ModelConfig, RunConfig

MiB, GiB = 1 << 20, 1 << 30
BASE_BYTES = 300 * MiB       # Python, NumPy, h5py, Taichi and LLVM with compiled kernels
LATTICE_SITE_BYTES = 24      # per site: the ramp start's int64 sink distances (no neighbour tables)
HOST_SITE_BYTES = 8          # per site and replica: the start state, and the state read back for the file
#                              (random draws and slope checks work in slabs of lattice.SLAB_SITES)
MAPS_SITE_BYTES = 12         # ... and with --maps, the map read back each batch
AHEAD_SITE_BYTES = 4         # ... and running ahead, the heights at the records returned
# Taichi fields per site and replica.  fast: heights 4 (with the avalanche's flags in
# their high bits), net changes 4 and one candidate list 4; a finite memory adds each site's
# last-affected step (4); per replica, at most 1/64 of the sites, the toppled list
# (`toppled_list_bytes`).  dense: heights, counts, 8-byte stamps, moves and changes.  The
# lattice needs no tables (neighbours by arithmetic).
ENGINE_SITE_BYTES = {"fast": 12, "dense": 28}
TIMED_SITE_BYTES = {"fast": 4, "dense": 0}
# with maps: the largest avalanche's map, and (fast) exact 4-byte counts
CAPTURE_SITE_BYTES = {"fast": 4 + 4, "dense": 4}
# held thresholds (scsm, redraw = toppling): one byte per site in either engine
HELD_SITE_BYTES = 1
HELD_HOST_SITE_BYTES = 4 + 1 + 1  # the thresholds read back (int32), their flags, and running ahead
RAW_RECORD_BYTES = 48        # one record in the host buffers the kernels write: 4 int32 + 4 int64
HOST_RECORD_BYTES = RAW_RECORD_BYTES + 2 * 48  # ... plus the named arrays and the runner's join
# The record buffer holds `batch` grains of every replica.  With many replicas
# it is capped to this size (down to MIN_ENGINE_BATCH grains): a smaller batch
# never changes a record, and the runner's calls stay short anyway.
RECORD_BUFFER_BYTES = 256 * MiB
MIN_ENGINE_BATCH = 64


def engine_batch(run: RunConfig) -> int:
    """The batch the engine is built with: `run.batch`, capped for many replicas."""
    cap = max(MIN_ENGINE_BATCH, RECORD_BUFFER_BYTES // (run.replicas * RAW_RECORD_BYTES))
    return int(min(run.batch, cap))


# The fast engine lists the toppled sites of an avalanche to clear their flags (or counts) at
# its end, in a list of 1/64 of the sites (at least 64, at most 2**16 entries); a larger
# avalanche is cleared by its rows instead (0 .. length-1 hold every toppled site), which
# costs less than the topplings that filled the list.
TOPPLED_SHARE, TOPPLED_MIN, TOPPLED_MAX = 64, 64, 2**16


def toppled_capacity(sites: int) -> int:
    """Entries of the fast engine's toppled list (it adds one slack slot)."""
    return min(sites, max(TOPPLED_MIN, min(TOPPLED_MAX, sites // TOPPLED_SHARE)))


def toppled_list_bytes(sites: int) -> int:
    """The fast engine's list of toppled sites, per replica, with its slack slot."""
    return 4 * (toppled_capacity(sites) + 1)


def engine_bytes(model: ModelConfig, run: RunConfig) -> int:
    """Bytes of the engine's Taichi fields (an upper bound; the tests check it).  The
    record buffers are host arrays (schema.record_buffers), counted in `estimate_bytes`."""
    timed = model.memory_steps < 2**31  # base.MEMORY_INF_STEPS
    per_site = ENGINE_SITE_BYTES[run.engine] + (TIMED_SITE_BYTES[run.engine] if timed else 0) \
        + (CAPTURE_SITE_BYTES[run.engine] if run.maps else 0) \
        + (HELD_SITE_BYTES if model.held_thresholds else 0)
    # + per replica: padded scalars and totals (256 bytes), list slack, per-row (counts, and
    # on large lattices the toppled spans: 12 bytes) and per-avalanche scratch
    toppled = toppled_list_bytes(model.sites) if run.engine == "fast" else 0
    return run.replicas * (model.sites * per_site + toppled + 512 + 16 * model.L)


def estimate_bytes(model: ModelConfig, run: RunConfig) -> int:
    """Peak memory of the whole run, about (an upper estimate)."""
    R, n, batch = run.replicas, model.sites, engine_batch(run)
    host_site = HOST_SITE_BYTES + (MAPS_SITE_BYTES if run.maps else 0) \
        + (AHEAD_SITE_BYTES if run.runs_ahead else 0) + (HELD_HOST_SITE_BYTES if model.held_thresholds else 0)
    # running ahead: the kernels' buffers hold two batches, and the records held back as many
    held = 3 * RAW_RECORD_BYTES if run.runs_ahead else 0
    return (BASE_BYTES + engine_bytes(model, run) + n * LATTICE_SITE_BYTES + R * n * host_site
            + R * batch * (HOST_RECORD_BYTES + held))


def _read_int(path: str) -> int | None:
    try:
        with open(path) as fh:
            text = fh.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available() -> int | None:
    """Room left under this process's cgroup memory limits (containers, CI), if any.

    Page cache counts as usage there but is reclaimed under pressure, so the
    inactive file pages are added back.
    """
    try:
        with open("/proc/self/cgroup") as fh:
            lines = fh.read().splitlines()
    except OSError:
        return None
    room = []
    for line in lines:
        _, controllers, path = line.split(":", 2)
        if controllers == "":  # cgroup v2: the limits of every ancestor apply
            parts = [p for p in path.split("/") if p]
            for k in range(len(parts), -1, -1):
                base = os.path.join("/sys/fs/cgroup", *parts[:k])
                limit, used = _read_int(f"{base}/memory.max"), _read_int(f"{base}/memory.current")
                if limit is not None and used is not None:
                    room.append(limit - used + _stat_inactive_file(f"{base}/memory.stat"))
        elif "memory" in controllers.split(","):  # cgroup v1
            base = "/sys/fs/cgroup/memory" + path
            for b in (base, "/sys/fs/cgroup/memory"):
                limit = _read_int(f"{b}/memory.limit_in_bytes")
                used = _read_int(f"{b}/memory.usage_in_bytes")
                if limit is not None and used is not None and limit < 1 << 60:
                    room.append(limit - used + _stat_inactive_file(f"{b}/memory.stat",
                                                                   "total_inactive_file"))
    return min(room) if room else None


def _stat_inactive_file(path: str, key: str = "inactive_file") -> int:
    try:
        with open(path) as fh:
            for line in fh:
                name, _, value = line.partition(" ")
                if name == key:
                    return int(value)
    except (OSError, ValueError):
        pass
    return 0


def available_bytes() -> int | None:
    """Memory this process can still use without swapping: the smaller of the
    kernel's MemAvailable and the room under its cgroup limits.  None where
    neither is known (then nothing is refused).  Swap is not counted: a run
    that swaps does not finish."""
    known = [v for v in (_meminfo_available(), _cgroup_available()) if v is not None]
    return max(0, min(known)) if known else None


def check(model: ModelConfig, run: RunConfig) -> None:
    """Refuse, in one line naming the estimate, a run that will not fit in memory."""
    need, have = estimate_bytes(model, run), available_bytes()
    if have is not None and need > have:
        raise ConfigError(
            f"memory: this run needs about {need / GiB:.1f} GiB ({run.replicas} replicas of "
            f"{model.L}x{model.W} sites, {run.engine} engine, batch {engine_batch(run)}), but only "
            f"{have / GiB:.1f} GiB is available; use fewer --replicas or a smaller lattice")
