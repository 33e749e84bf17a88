"""The one HDF5 writer and the one reader of run files, and the claim on an output name.

Layout (format 2; also in README.md, "The HDF5 file"):

    /                attrs: model="tadic-landslide", format, taichi_slides_version,
                     config (resolved configuration of the first leg, JSON), scene,
                     seed (a decimal string: seeds go up to 2**64-1), created,
                     versions (JSON: python, taichi, numpy, h5py, hdf5,
                     record_deflate: the compressor of the record chunks), legs (JSON: one
                     entry per invocation, the first and each resume: when, how
                     many grains, threads, arch, engine, batch, writer), status
                     ("running" | "interrupted" | "complete")
    /records/NAME    (replicas, grains) integer, one per recorded observable, in
                     driving order; chunked, gzip-compressed, grows along axis 1
    /state/height    (replicas, L, W) int32 after the last recorded grain
    /state/grains    (replicas,) int64 grains driven so far (the RNG counter)
    /state/totals/N  (replicas,) int64 running totals (topplings, outflow, ...)
    /state/start_totals/N  (replicas,) int64 the totals when recording began
                     (absent while the transient runs)
    /state           attrs: recorded (grains recorded per replica), target (grains
                     per replica the run aims at), transient_done, sha256 (of all
                     of the above)
    /transient       mean_height, mean_outflow per block; attrs policy, block, grains, settled
    /maps            count (replicas, L, W), size, grain: largest avalanche per replica
    /frames          count, toppling (steps, L, W); attrs replica, grain, record (movie runs)
    /summary         attrs (scalars only): grains_recorded, avalanches, mean_outflow,
                     mean_height, wall_seconds, topplings_per_second, ...

Nothing per replica is kept in an attribute (HDF5 limits those to 64 KiB).
Every dataset carries HDF5's Fletcher-32 checksum and the metadata its own
(file format v110), and the state its SHA-256: the reader refuses a file whose
bytes changed.

A run never writes into an existing file in place: it writes a sibling
`NAME.partial-PID` (a copy of the old file, for a resume) and renames it over
NAME only when the run completes or is interrupted cleanly.  A run that fails
leaves NAME as it was.  While it runs it holds `NAME.lock` (an flock, which
the kernel drops when the process dies), so a second run on NAME is refused.
"""
from __future__ import annotations

import datetime
import errno as errno_codes
import fcntl
import functools
import hashlib
import importlib.metadata
import json
import os
import platform
import re
import shutil
import stat
import sys
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np

from . import __version__, h5chunk
from .config import ConfigError, ModelConfig
from .schema import RECORD_DTYPES, RECORD_FIELDS, TOTAL_FIELDS

MODEL_NAME = "tadic-landslide"
# The root `model` attribute names the model of the file (a file without `model` in its
# config is tadic): ModelConfig.model -> attribute.
MODEL_NAMES = {"tadic": MODEL_NAME, "scsm": "scsm-landslide"}
FORMAT = 2  # 2: checksums, start totals as datasets, target; format 1 files are still read
LIBVER = ("v110", "v110")  # checksummed metadata, no 64 KiB limit on attributes; HDF5 >= 1.10 reads it
# Records: gzip level 1 with shuffle, chosen by measurement (docs/PERFORMANCE.md):
# about 40 % cheaper to write than level 4, files about 15 % larger, and any HDF5
# reader decodes it (lzf was a little faster but is an h5py-only filter).
RECORD_GZIP_LEVEL = 1
CHUNK_VALUES = 1 << 21  # values per chunk (16 MiB of int64): far below HDF5's 4 GiB chunk limit
STATE_CHUNK_BYTES = 1 << 22
CLAIM_SUFFIX = ".lock"


def record_chunk(replicas: int) -> int:
    """Grains per chunk of the /records datasets (the runner appends whole chunks)."""
    return max(1, min(16384, CHUNK_VALUES // replicas))


class RunFileError(ConfigError):
    """A run file is missing, unreadable, damaged or incompatible (a one-line message)."""


class RunWriteError(Exception):
    """Writing a run file failed (disk full, file size limit, I/O error); the old file is unchanged."""


def reason(exc: BaseException) -> str:
    """One line saying why an OS or HDF5 call failed ("No space left on device", ...)."""
    code = getattr(exc, "errno", None)
    text = str(exc)
    if code is None:
        found = re.search(r"errno = (\d+)", text)
        code = int(found.group(1)) if found else None
    if code:
        return os.strerror(code)
    lines = text.strip().strip("'\"").splitlines()
    return (lines[0][:200] if lines else "") or exc.__class__.__name__


# --- output names -------------------------------------------------------------

def check_output(path: str, force: bool = False, resume: bool = False) -> str:
    """Validate an --out path; returns the path to write (a symlink's regular target).

    Whatever --force says, only a regular file is ever replaced: a directory,
    device, FIFO or socket (or a link to one, or a dangling link) is refused.
    """
    if os.path.islink(path):
        if not os.path.exists(path):
            raise RunFileError(f"--out: {path} is a symlink to nothing ({os.readlink(path)})")
        target = os.path.realpath(path)
    else:
        target = path
    if os.path.exists(target):
        mode = os.stat(target).st_mode
        if stat.S_ISDIR(mode):
            raise RunFileError(f"--out: {path} is a directory; name a file")
        if not stat.S_ISREG(mode):
            raise RunFileError(f"--out: {path} is not a regular file (a device, FIFO or socket); "
                               "name a file")
        if not (force or resume):
            raise RunFileError(f"--out: {path} exists; use --force to overwrite it or --resume to "
                               "continue it")
    elif resume:
        raise RunFileError(f"--resume: run file {path} does not exist")
    parent = os.path.dirname(os.path.abspath(target))
    if not os.path.isdir(parent):
        raise RunFileError(f"--out: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise RunFileError(f"--out: directory {parent} is not writable")
    return target


class OutputClaim:
    """Holds `NAME.lock` while a run writes NAME, so that a second run on NAME is refused.

    The claim is an flock on the lock file: the kernel drops it when its process
    ends in any way, so the stale file of a killed run is simply claimed again.
    """

    def __init__(self, path: str):
        self.path, self.lock_path, self.fd = path, path + CLAIM_SUFFIX, None

    def __enter__(self) -> "OutputClaim":
        while True:
            try:
                fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
            except OSError as exc:
                raise RunFileError(f"--out: cannot create the claim {self.lock_path} ({reason(exc)})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                holder = os.read(fd, 200).decode(errors="replace").split()
                os.close(fd)
                if exc.errno in (errno_codes.EWOULDBLOCK, errno_codes.EAGAIN):
                    who = f"pid {holder[0]}" if holder else "another process"
                    raise RunFileError(f"--out: {self.path} is being written by another run ({who}, "
                                       f"claim {self.lock_path}); wait for it to end") from None
                raise RunFileError(f"--out: cannot lock {self.lock_path} ({reason(exc)})") from None
            # The previous holder removes the file when it ends: if that happened between
            # our open and our lock, we hold a lock on a removed file; claim again.
            try:
                ours = os.stat(self.lock_path, follow_symlinks=False)
                mine = os.fstat(fd)
                if (ours.st_ino, ours.st_dev) == (mine.st_ino, mine.st_dev):
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} {platform.node()}\n".encode())
        except OSError:
            pass  # the pid is only a courtesy for the message of a refused run
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        try:
            os.unlink(self.lock_path)  # while still locked: nobody else holds this file
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None


def claimed_by(path: str) -> str | None:
    """The pid of a live run that holds the claim on `path`, or None."""
    try:
        fd = os.open(path + CLAIM_SUFFIX, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return None
    except OSError:
        words = os.read(fd, 200).decode(errors="replace").split()
        return words[0] if words else "?"
    finally:
        os.close(fd)


def new_temp(path: str) -> str:
    """A fresh sibling `NAME.partial-PID`, created exclusively: the file of a killed run
    that had the same pid is never overwritten."""
    for k in range(1000):
        temp = f"{path}.partial-{os.getpid()}" + (f".{k}" if k else "")
        try:
            os.close(os.open(temp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
            return temp
        except FileExistsError:
            continue
        except OSError as exc:  # no space, no inodes, a read-only file system, ...
            raise RunWriteError(f"cannot create {temp} ({reason(exc)}); {path} is unchanged") from None
    raise RunWriteError(f"cannot create a temporary file beside {path}")


def library_versions() -> dict[str, str]:
    # Taichi's version from its package metadata: importing taichi here would
    # start it in every reader (render, sweep, figure scripts).
    return {"python": platform.python_version(), "taichi": importlib.metadata.version("taichi"),
            "numpy": np.__version__, "h5py": h5py.__version__, "hdf5": h5py.version.hdf5_version,
            "record_deflate": h5chunk.compressor_version()}


@dataclass
class RunData:
    """Everything in a run file, as NumPy arrays and plain dicts.

    state: heights (replicas, L, W) int32, grains (replicas,) int64, totals and
    start_totals (None before recording began) as dicts of (replicas,) int64,
    recorded, target (grains per replica), transient_done.
    """

    path: str
    model: ModelConfig
    run: dict[str, Any]
    scene: str
    status: str
    attrs: dict[str, Any]
    records: dict[str, np.ndarray] = field(default_factory=dict)
    state: dict[str, Any] = field(default_factory=dict)
    transient: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    frames: dict[str, Any] = field(default_factory=dict)


def _attrs(obj) -> dict[str, Any]:
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in obj.attrs.items()}


def state_digest(state: dict[str, Any]) -> str:
    """SHA-256 of everything a resume continues from (fixed dtypes and order)."""
    h = hashlib.sha256()
    # the array's own buffer, not a bytes copy of it (4 bytes per site at L = 8192: 256 MiB)
    h.update(np.ascontiguousarray(state["heights"], "<i4").reshape(-1).view(np.uint8).data)
    h.update(np.ascontiguousarray(state["grains"], "<i8").tobytes())
    for group in ("totals", "start_totals"):
        for name in TOTAL_FIELDS if state[group] is not None else ():
            h.update(np.ascontiguousarray(state[group][name], "<i8").tobytes())
    h.update(json.dumps([int(state["recorded"]), int(state["target"]), bool(state["transient_done"]),
                         state["start_totals"] is not None]).encode())
    return h.hexdigest()


def read_run(path: str, records: bool = True) -> RunData:
    """Read a run file (records optional: state-only reads are cheap).

    A missing, unreadable, damaged, inconsistent or foreign file raises
    RunFileError with a one-line message, whatever HDF5 made of it.
    """
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise RunFileError(f"run file {path} does not exist") from None
    except OSError as exc:
        raise RunFileError(f"run file {path} cannot be read ({reason(exc)})") from None
    if not stat.S_ISREG(mode):  # h5py would block on a FIFO
        raise RunFileError(f"run file {path} is not a regular file")
    try:
        f = h5py.File(path, "r")
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001 (h5py: OSError, and others on damage)
        raise RunFileError(f"run file {path} is not a readable HDF5 file ({reason(exc)})") from None
    try:
        with f:
            return _read(f, path, records)
    except (RunFileError, MemoryError):
        raise
    except Exception as exc:  # noqa: BLE001 (damage shows as OSError, KeyError, RuntimeError, ...)
        raise RunFileError(f"{path} is damaged or of another format ({reason(exc)})") from None


def _read(f: h5py.File, path: str, records: bool) -> RunData:
    if f.attrs.get("model") not in MODEL_NAMES.values():
        raise RunFileError(f"{path} is not a taichi_slides run file (no model={MODEL_NAME!r} attribute)")
    fmt = int(f.attrs.get("format", 0))
    if not 1 <= fmt <= FORMAT:
        raise RunFileError(f"{path} has format {fmt}; this taichi_slides ({__version__}) reads 1 .. {FORMAT}")
    config = json.loads(f.attrs["config"])
    model = ModelConfig.from_dict(config["model"])
    if f.attrs["model"] != MODEL_NAMES[model.model]:
        raise RunFileError(f"{path}: its model attribute {f.attrs['model']!r} and its config "
                           f"(model {model.model}) disagree")
    run = config["run"]
    data = RunData(path=path, model=model, run=run, scene=config.get("scene", ""),
                   status=str(f.attrs.get("status", "")), attrs=_attrs(f))
    R = int(run["replicas"])
    st = f["state"]
    state = {"heights": st["height"][()], "grains": st["grains"][()],
             "totals": {n: st["totals"][n][()] for n in TOTAL_FIELDS}, **_attrs(st)}
    state["recorded"] = int(state["recorded"])
    state["transient_done"] = bool(state["transient_done"])
    state["target"] = int(state.get("target", run["grains"]))
    summary = _attrs(f["summary"]) if "summary" in f else {}
    if "start_totals" in st:
        state["start_totals"] = {n: st["start_totals"][n][()] for n in TOTAL_FIELDS}
    elif fmt == 1 and "start_grains" in summary:  # format 1 kept them as /summary attributes
        state["start_totals"] = {n: np.asarray(summary[f"start_{n}"], np.int64) for n in TOTAL_FIELDS}
    else:
        state["start_totals"] = None
    summary = {k: v for k, v in summary.items() if not k.startswith("start_")}
    shapes = {"height": (state["heights"].shape, (R, model.L, model.W)),
              "grains": (state["grains"].shape, (R,)),
              **{f"totals/{n}": (v.shape, (R,)) for n, v in state["totals"].items()},
              **{f"start_totals/{n}": (v.shape, (R,)) for n, v in (state["start_totals"] or {}).items()}}
    for name, (got, want) in shapes.items():
        if got != want:
            raise RunFileError(f"{path} is damaged: /state/{name} is shaped {got}, not {want}")
    if fmt >= 2 and state.pop("sha256", None) != state_digest(state):
        raise RunFileError(f"{path} is damaged: its state does not match its SHA-256 checksum")
    wanted = RECORD_FIELDS if run.get("record") is None else tuple(run["record"])
    stored = tuple(f["records"]) if "records" in f else ()
    if sorted(stored) != sorted(wanted):
        raise RunFileError(f"{path} is damaged: it holds the records {', '.join(sorted(stored)) or 'none'}, "
                           f"its configuration names {', '.join(sorted(wanted)) or 'none'}")
    for name in stored:
        ds = f["records"][name]
        if ds.ndim != 2 or ds.shape[0] != R or ds.shape[1] < state["recorded"] \
                or ds.dtype != RECORD_DTYPES[name]:
            raise RunFileError(f"{path} is damaged: /records/{name} is {ds.shape} {ds.dtype}, not "
                               f"({R}, >= {state['recorded']}) {np.dtype(RECORD_DTYPES[name])}")
    data.state = state
    data.summary = summary
    if "transient" in f:
        data.transient = {**_attrs(f["transient"]), **{k: f["transient"][k][()] for k in f["transient"]}}
    if "maps" in f:
        data.maps = {k: f["maps"][k][()] for k in f["maps"]}
    if "frames" in f:
        data.frames = {**_attrs(f["frames"]), **{k: f["frames"][k][()] for k in f["frames"]}}
        data.frames["record"] = json.loads(data.frames["record"])
    if records:
        data.records = {k: f["records"][k][()] for k in stored}
    return data


def _leg(run: dict[str, Any], resume: bool, via: str) -> dict[str, Any]:
    """Provenance of one invocation (the first, or a resume): how it ran, not what it computes.
    `via` says which process wrote the file: "inline" (the run's) or "process" (recorder_process)."""
    return {"started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "resume": resume, "taichi_slides_version": __version__, "host": platform.node(),
            **{k: run[k] for k in ("grains", "threads", "arch", "engine", "batch")}, "writer": via}


def _writing(method):
    """Turns any failure of a write (disk full, size limit, I/O error) into one RunWriteError."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        _watch_h5py_deallocs()
        try:
            result = method(self, *args, **kwargs)
            if not _DEALLOC_FAILURES:
                return result
            message = _DEALLOC_FAILURES[0]
        except (RunWriteError, RunFileError, MemoryError):
            raise
        except Exception as exc:  # noqa: BLE001 (h5py raises OSError, RuntimeError, ...)
            message = reason(exc)
        self._detach()  # before the traceback's HDF5 objects are freed (each flushes)
        # raised outside the handler: no traceback keeps HDF5 objects of the failed file alive
        raise RunWriteError(f"writing {self.temp_path} failed ({message}); {self.final_path} is unchanged")
    return wrapper


class _Columns:
    """Consecutive (R, n) blocks seen as the file's columns start .. end - 1 of one dataset."""

    def __init__(self, blocks: list[np.ndarray], start: int, dtype):
        self.blocks, self.dtype = blocks, dtype
        self.edges = np.cumsum([start] + [b.shape[1] for b in blocks])
        self.end = int(self.edges[-1])

    def get(self, a: int, b: int) -> np.ndarray:
        """Columns a .. b - 1: a view where one block holds them all, else joined."""
        i, j = np.searchsorted(self.edges, a, "right") - 1, np.searchsorted(self.edges, b, "left")
        pieces = [blk[:, max(a, lo) - lo:min(b, hi) - lo] for blk, lo, hi in
                  zip(self.blocks[i:j], self.edges[i:j].tolist(), self.edges[i + 1:j + 1].tolist())]
        out = pieces[0] if len(pieces) == 1 else np.concatenate(pieces, axis=1)
        return out if out.dtype == self.dtype else out.astype(self.dtype)


def _dataset(group, name: str, **kwargs):
    """Every dataset carries HDF5's Fletcher-32 checksum, verified on every read."""
    return group.create_dataset(name, fletcher32=True, **kwargs)


class RunWriter:
    """Writes one run file through a private sibling, renamed into place by `commit`.

    Every method that writes raises RunWriteError on failure; the caller then
    calls `abandon`, which removes the sibling and leaves the old file alone.
    """

    def __init__(self, final_path: str, temp_path: str, h5: h5py.File | None = None):
        self.final_path, self.temp_path, self.h5 = final_path, temp_path, h5
        # /records, looked up once (h5py's lookups cost about 10 ns per recorded grain):
        # (name, dataset, grains per chunk, dtype, whole chunks written as stored?)
        self._record_sets: list[tuple] | None = None
        self._open_chunk: dict[str, np.ndarray] = {}  # name -> records of the partial chunk at the end
        # Threads that encode record chunks side by side (`h5chunk.encode_all`): the run's
        # CPU threads, which idle while the records are written (runner sets it).
        self.encode_threads = 1

    # --- opening --------------------------------------------------------------
    @classmethod
    def create(cls, path: str, model: ModelConfig, run: dict[str, Any], scene: str,
               record_fields: tuple[str, ...], maps: bool, *, temp_path: str | None = None,
               via: str = "inline") -> "RunWriter":
        """A new run file.  `temp_path`: the sibling to write, already made by `new_temp`
        (a background writer's parent makes it, so that it is named by the run's pid);
        `via` ("inline" or "process") is noted in the leg's provenance."""
        writer = cls(path, temp_path or new_temp(path))
        writer._create(model, run, scene, record_fields, maps, via)
        return writer

    @_writing
    def _create(self, model: ModelConfig, run: dict[str, Any], scene: str,
                record_fields: tuple[str, ...], maps: bool, via: str) -> None:
        self.h5 = h5 = h5py.File(self.temp_path, "w", libver=LIBVER)
        h5.attrs["model"] = MODEL_NAMES[model.model]
        h5.attrs["format"] = FORMAT
        h5.attrs["taichi_slides_version"] = __version__
        h5.attrs["config"] = json.dumps({"model": model.to_dict(), "run": run, "scene": scene})
        h5.attrs["scene"] = scene
        h5.attrs["seed"] = str(run["seed"])  # may exceed int64
        h5.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        h5.attrs["versions"] = json.dumps(library_versions())
        h5.attrs["status"] = "running"
        h5.attrs["legs"] = json.dumps([_leg(run, resume=False, via=via)])
        R = run["replicas"]
        rec = h5.create_group("records")
        for name in record_fields:
            _dataset(rec, name, shape=(R, 0), maxshape=(R, None), dtype=RECORD_DTYPES[name],
                     chunks=(R, record_chunk(R)),
                     compression="gzip", compression_opts=RECORD_GZIP_LEVEL, shuffle=True)
        st = h5.create_group("state")
        if 4 * model.sites <= STATE_CHUNK_BYTES:
            rows = max(1, min(R, STATE_CHUNK_BYTES // (4 * model.sites)))
            chunks = (rows, model.L, model.W)
        else:  # a large lattice: chunks of lattice rows, so that HDF5 stages (and checksums) a
            # chunk at a time, not a whole replica (8 bytes per site of buffers at L = 8192)
            chunks = (1, max(1, min(model.L, STATE_CHUNK_BYTES // (4 * model.W))), model.W)
        _dataset(st, "height", shape=(R, model.L, model.W), dtype=np.int32, chunks=chunks)
        _dataset(st, "grains", shape=(R,), dtype=np.int64)
        tot = st.create_group("totals")
        for name in TOTAL_FIELDS:
            _dataset(tot, name, shape=(R,), dtype=np.int64)
        h5.create_group("summary")
        if maps:
            g = h5.create_group("maps")
            _dataset(g, "count", shape=(R, model.L, model.W), dtype=np.int32,
                     chunks=(rows, model.L, model.W), compression="gzip", compression_opts=4)
            _dataset(g, "size", data=np.zeros(R, np.int64))
            _dataset(g, "grain", data=np.full(R, -1, np.int64))

    @classmethod
    def reopen(cls, path: str, run: dict[str, Any], recorded: int, *, temp_path: str | None = None,
               via: str = "inline") -> "RunWriter":
        """Continue an existing run file (for --resume), through a copy.

        Records beyond the saved state (a run killed between writing a batch's
        records and its state) are dropped, so the file continues exactly.
        Every recorded chunk is read once, so damage is found before any work.
        `temp_path` and `via` as for `create`.
        """
        writer = cls(path, temp_path or new_temp(path))
        try:
            writer._copy_and_open(run, via)
            damage = writer._verify_records(recorded)
        except BaseException:
            writer.abandon()
            raise
        if damage:
            writer.abandon()
            raise RunFileError(f"{path} is damaged (cut off while writing?): {damage}")
        try:
            writer._trim_records(recorded)
        except BaseException:
            writer.abandon()
            raise
        return writer

    @_writing
    def _copy_and_open(self, run: dict[str, Any], via: str) -> None:
        with open(self.final_path, "rb") as src, open(self.temp_path, "wb") as dst:
            shutil.copyfileobj(src, dst, 16 << 20)
        self.h5 = h5 = h5py.File(self.temp_path, "r+", libver=LIBVER)
        h5.attrs["status"] = "running"
        h5.attrs["format"] = FORMAT  # the first checkpoint writes what format 2 adds
        for k in [k for k in h5["summary"].attrs if k.startswith("start_")]:
            del h5["summary"].attrs[k]  # format 1 kept the start totals there
        legs = json.loads(h5.attrs.get("legs", "[]"))
        h5.attrs["legs"] = json.dumps(legs + [_leg(run, resume=True, via=via)])

    def _verify_records(self, recorded: int) -> str | None:
        try:
            for ds in self.h5["records"].values():
                for start in range(0, recorded, 1 << 20):  # every chunk must decompress and check out
                    ds[:, start:start + (1 << 20)]
        except Exception as exc:  # noqa: BLE001
            return reason(exc)
        return None

    @_writing
    def _trim_records(self, recorded: int) -> None:
        for ds in self.h5["records"].values():
            if ds.shape[1] > recorded:
                ds.resize(recorded, axis=1)

    # --- writing --------------------------------------------------------------
    @_writing
    def append_records(self, records: dict[str, np.ndarray] | list[dict[str, np.ndarray]]) -> None:
        """Append (R, n) blocks, or consecutive parts of them (a list, in driving order).

        Every chunk an append touches is encoded here and written as stored (`h5chunk`:
        the same bytes HDF5's filters would decode, made about 4x faster), all fields'
        chunks at once on `encode_threads` threads.  The chunk at the end, if partial,
        is stored padded with zeros (HDF5 stores an edge chunk whole, and reads only the
        part inside the extent); its records are kept, so that the next append rewrites
        it whole without reading it back.  Only a chunk that spans two parts is copied.
        Datasets of other pipelines (files of other versions) go through HDF5's filters."""
        parts = [records] if isinstance(records, dict) else list(records)
        if self._record_sets is None:
            self._record_sets = [(name, ds, ds.chunks[1] if ds.chunks else 0, ds.dtype, self._direct_ok(ds))
                                 for name, ds in self.h5["records"].items()]
        plans, chunks = [], []
        for name, ds, step, dtype, direct in self._record_sets:
            blocks = [p[name] for p in parts if p[name].shape[1]]
            if not blocks:
                continue
            start = ds.shape[1]
            if not direct:
                plans.append((ds, _Columns(blocks, start, dtype), None))
                continue
            c0 = start // step * step  # the chunk the append begins in, from its start
            if start > c0:
                held = self._open_chunk.get(name)
                if held is None or held.shape[1] != start - c0:  # e.g. after a resume: read it once
                    held = ds[:, c0:start]
                blocks.insert(0, held)
            cols = _Columns(blocks, c0, dtype)
            offsets = list(range(c0, cols.end, step))
            for c in offsets:
                piece = cols.get(c, min(c + step, cols.end))
                if piece.shape[1] < step:  # the partial chunk at the end: stored padded, its records kept
                    padded = np.zeros((piece.shape[0], step), dtype)
                    padded[:, :piece.shape[1]] = piece
                    self._open_chunk[name], piece = padded[:, :piece.shape[1]], padded
                elif c + step == cols.end:
                    self._open_chunk.pop(name, None)
                chunks.append(piece)  # views, mostly: the shuffle gathers
            plans.append((ds, cols, offsets))
        encoded = iter(h5chunk.encode_all(chunks, RECORD_GZIP_LEVEL, self.encode_threads))
        for ds, cols, offsets in plans:
            start = ds.shape[1]
            ds.resize(cols.end, axis=1)
            if offsets is None:  # through HDF5's filters
                ds[:, start:] = cols.get(start, cols.end)
                continue
            for c in offsets:
                ds.id.write_direct_chunk((0, c), next(encoded))

    @staticmethod
    def _direct_ok(ds) -> bool:
        """Whole chunks may be written as stored only under the pipeline `h5chunk`
        encodes, with all replicas in one chunk (files of other versions fall back)."""
        return (h5chunk.pipeline_of(ds) == h5chunk.PIPELINE
                and ds.chunks is not None and ds.chunks[0] == ds.shape[0])

    @_writing
    def checkpoint(self, state: dict[str, Any], summary: dict[str, Any],
                   transient: dict[str, Any] | None = None) -> None:
        """Save where the run stands, in one go, and flush: the state (heights, grains,
        totals, start_totals, recorded, target, transient_done) with its checksum, the
        summary and, when given, the transient trace.  A file cut off after this is
        consistent up to here."""
        if transient is not None:
            self._write_transient(transient)
        st = self.h5["state"]
        st["height"][...] = state["heights"]
        st["grains"][...] = state["grains"]
        for name in TOTAL_FIELDS:
            st["totals"][name][...] = state["totals"][name]
        if state["start_totals"] is not None:
            if "start_totals" not in st:
                g = st.create_group("start_totals")
                for name in TOTAL_FIELDS:
                    _dataset(g, name, data=np.asarray(state["start_totals"][name], np.int64))
        elif "start_totals" in st:
            del st["start_totals"]
        st.attrs["recorded"] = int(state["recorded"])
        st.attrs["target"] = int(state["target"])
        st.attrs["transient_done"] = bool(state["transient_done"])
        st.attrs["sha256"] = state_digest(state)
        g = self.h5["summary"]
        for k, v in summary.items():
            g.attrs[k] = v
        self.h5.flush()

    def _write_transient(self, info: dict[str, Any]) -> None:
        if "transient" in self.h5:
            del self.h5["transient"]
        g = self.h5.create_group("transient")
        for k, v in info.items():
            if isinstance(v, (list, np.ndarray)):
                _dataset(g, k, data=np.asarray(v, np.float64), maxshape=(None,))
            else:
                g.attrs[k] = v

    @_writing
    def update_maps(self, maps: np.ndarray, sizes: np.ndarray, grains: np.ndarray) -> None:
        """Keep, per replica, the larger of the stored and the new largest avalanche."""
        g = self.h5["maps"]
        better = sizes > g["size"][()]
        if better.any():
            count = g["count"][()]
            count[better] = maps[better]
            g["count"][...] = count
            g["size"][...] = np.where(better, sizes, g["size"][()])
            g["grain"][...] = np.where(better, grains, g["grain"][()])

    @_writing
    def write_frames(self, frames, record: dict[str, int], replica: int, grain: int) -> None:
        """One avalanche, step by step: counts so far and the sites toppling in each step."""
        g = self.h5.create_group("frames")
        count = np.stack([c for c, _ in frames]).astype(np.int32)
        toppling = np.stack([a for _, a in frames]).astype(np.uint8)
        _dataset(g, "count", data=count, compression="gzip", compression_opts=4)
        _dataset(g, "toppling", data=toppling, compression="gzip", compression_opts=4)
        g.attrs.update(replica=replica, grain=grain, record=json.dumps(record))

    # --- finishing ------------------------------------------------------------
    @_writing
    def commit(self, status: str) -> None:
        """Close the file with `status` and move it into place (atomic rename)."""
        self.h5.attrs["status"] = status
        self.h5.close()
        os.replace(self.temp_path, self.final_path)

    def _detach(self) -> None:
        """Point the failed file's descriptor at a scratch file in memory.

        After a failed write HDF5 still has data to flush: each later flush
        fails again (on closing, on freeing an object), and a file it cannot
        close crashes the interpreter at exit.  The copy is dropped anyway, so
        its last writes go to memory, where they succeed unless a file size
        limit (`ulimit -f`) refuses them too; then `unclosed_files` says so.
        """
        try:
            if self.h5 is not None and self.h5.id.valid:
                scratch = os.memfd_create("taichi_slides-abandoned") if hasattr(os, "memfd_create") \
                    else os.open(os.devnull, os.O_RDWR)
                os.dup2(scratch, self.h5.id.get_vfd_handle())
                os.close(scratch)
        except Exception:  # noqa: BLE001 (no descriptor to redirect: close as it is)
            pass

    def abandon(self) -> None:
        """Drop the private copy; the file at the final path is untouched."""
        self._detach()
        h5, self.h5 = self.h5, None
        try:
            if h5 is not None and h5.id.valid:
                try:
                    h5.close()
                except Exception:  # noqa: BLE001
                    _UNCLOSED.append(self.temp_path)
        finally:
            try:
                os.remove(self.temp_path)
            except OSError:
                pass


_UNCLOSED: list[str] = []


def unclosed_files() -> list[str]:
    """Files HDF5 could not close after a failed write (their data is dropped).

    HDF5 would try again when the interpreter exits, and crash; a program
    that sees any should end with `os._exit` once it has said what failed.
    """
    return list(_UNCLOSED)


_DEALLOC_FAILURES: list[str] = []


def _watch_h5py_deallocs() -> None:
    """Catch the writes that fail while h5py frees an object (a dataset's cached chunks
    are flushed then).  h5py can only print those, with a traceback through both hooks;
    here they are noted instead, and the writer's next call reports the first one in
    one line (`_writing`)."""
    if getattr(sys.unraisablehook, "taichi_slides", False):
        return

    def noted(exc_type, exc, tb) -> bool:
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        if exc_type is RuntimeError and tb is not None and "h5py" in tb.tb_frame.f_code.co_filename:
            _DEALLOC_FAILURES.append(reason(exc) if exc is not None else "HDF5 write failed")
            return True
        return False

    old_unraisable, old_except = sys.unraisablehook, sys.excepthook

    def unraisable(info):
        if not noted(info.exc_type, info.exc_value, info.exc_traceback):
            old_unraisable(info)

    def excepthook(exc_type, exc, tb):
        if not noted(exc_type, exc, tb):
            old_except(exc_type, exc, tb)
    unraisable.taichi_slides = True
    sys.unraisablehook, sys.excepthook = unraisable, excepthook
