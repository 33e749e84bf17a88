"""A run journal (`journal`) as run data, and folded into a run file.

`read_journal` gives a journal's last complete checkpoint as the `RunData` that `read_run`
gives of a run file (the live reader and recovery use it), `iter_journal` its records in
stretches, and `fold` writes the run file: a new HDF5 file (a copy of the base, for a resume)
under a name of its own, `NAME.fold-HOST-PID`, renamed over NAME when it is complete, so a
kill during the fold leaves NAME and the journal as they were.
"""
from __future__ import annotations

import errno
import json
import os
from typing import Any, Callable, Iterator, Sequence

import h5py
import numpy as np

from . import h5chunk
from ..config import ModelConfig
from ..schema import RECORD_DTYPES, TOTAL_FIELDS
from .errors import RunFileError, reason
from .journal import Checkpoint, check_stop, chunk_records, iter_journal_records, open_checkpoint, tail_records
from .layout import LIBVER, RECORD_GZIP_LEVEL, STATE_CHUNK_BYTES, record_chunk, state_digest

COPY_PIECE = 64 << 20   # a copy checks for a stop between pieces this large (0.1 s at 760 MB/s)


def copy_file(src_path: str, dst_path: str, should_stop: Callable[[], bool] | None = None) -> None:
    """Copy a run file: in the kernel (os.copy_file_range: no trip through user memory, and a
    reflink, O(1), on file systems that share extents, XFS and Btrfs), else through a buffer.
    Measured on ext4 here: 760 MB/s against 236 MB/s (docs/reliability.md).  `should_stop` is
    asked between pieces of COPY_PIECE bytes: KeyboardInterrupt if it says stop."""
    with open(src_path, "rb") as src, open(dst_path, "wb") as dst:
        left = os.fstat(src.fileno()).st_size
        try:
            while left > 0:
                check_stop(should_stop)
                n = os.copy_file_range(src.fileno(), dst.fileno(), min(left, COPY_PIECE))
                if n == 0:
                    break
                left -= n
            if left == 0:
                return
        except OSError as exc:   # no such call here, or not between these files: the portable way
            if exc.errno not in (errno.EXDEV, errno.ENOSYS, errno.EOPNOTSUPP, errno.EINVAL, errno.EBADF):
                raise   # a real failure (no space, I/O error): the run fails in one line
        src.seek(0)
        dst.seek(0)
        dst.truncate()
        while True:
            check_stop(should_stop)
            piece = src.read(16 << 20)
            if not piece:
                break
            dst.write(piece)


def _group_from_frame(h5, cp, key: str, name: str, write) -> None:
    """The group `name` (the transient trace, a movie's frames) replaced by the log frame the
    checkpoint names under `key`, if any: each array through `write(group, name, array)`, then
    the frame's attributes."""
    if cp.meta.get(key) is None:
        return
    meta, arrays = cp.frame(int(cp.meta[key]))
    if name in h5:
        del h5[name]
    g = h5.create_group(name)
    for k, v in arrays.items():
        write(g, k, v)
    g.attrs.update(meta["attrs"])


def _dataset(group, name: str, **kwargs):
    """Every dataset carries HDF5's Fletcher-32 checksum, verified on every read."""
    return group.create_dataset(name, fletcher32=True, **kwargs)


def new_layout(h5: h5py.File, model: ModelConfig, R: int, record_fields: Sequence[str], maps: bool) -> None:
    """The groups and datasets of a fresh run file (docs/file-format.md)."""
    rec = h5.create_group("records")
    for name in record_fields:
        _dataset(rec, name, shape=(R, 0), maxshape=(R, None), dtype=RECORD_DTYPES[name],
                 chunks=(R, record_chunk(R)), compression="gzip", compression_opts=RECORD_GZIP_LEVEL,
                 shuffle=True)
    st = h5.create_group("state")
    rows = max(1, min(R, STATE_CHUNK_BYTES // (4 * model.sites)))
    if 4 * model.sites <= STATE_CHUNK_BYTES:
        chunks = (rows, model.L, model.W)
    else:  # a large lattice: chunks of lattice rows, so that HDF5 stages (and checksums) a
        # chunk at a time, not a whole replica (8 bytes per site of buffers at L = 8192)
        chunks = (1, max(1, min(model.L, STATE_CHUNK_BYTES // (4 * model.W))), model.W)
    _dataset(st, "height", shape=(R, model.L, model.W), dtype=np.int32, chunks=chunks)
    if model.held_thresholds:  # scsm, redraw = toppling: each site's critical slope is state
        _dataset(st, "threshold", shape=(R, model.L, model.W), dtype=np.int32, chunks=chunks)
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


# --- the journal as run data -----------------------------------------------------------------

def _config(cp: Checkpoint) -> tuple[ModelConfig, dict, str]:
    config = json.loads(cp.header["attrs"]["config"])
    return ModelConfig.from_stored(config["model"]), config["run"], config.get("scene", "")


def journal_state(cp: Checkpoint) -> dict[str, Any]:
    a, st = cp.arrays, cp.meta["state"]
    state = {"heights": a["state/height"], "grains": a["state/grains"],
             "totals": {n: a[f"state/totals/{n}"] for n in TOTAL_FIELDS},
             "start_totals": ({n: a[f"state/start_totals/{n}"] for n in TOTAL_FIELDS}
                              if "state/start_totals/grains" in a else None),
             "recorded": int(st["recorded"]), "target": int(st["target"]),
             "transient_done": bool(st["transient_done"])}
    if "state/threshold" in a:
        state["thresholds"] = a["state/threshold"]
    if state_digest(state) != st["sha256"]:
        raise RunFileError(f"{cp.path} is damaged: its state does not match its SHA-256 checksum")
    return state


def base_path(cp: Checkpoint) -> str | None:
    base = cp.header.get("base")
    return None if base is None else os.path.join(os.path.dirname(cp.path), base["name"])


def check_base(cp: Checkpoint) -> str | None:
    """The base file of a resume's journal, which must still be the file it continued."""
    path = base_path(cp)
    if path is None:
        return None
    from .reader import read_run
    try:
        d = read_run(path, records=False)
    except RunFileError as exc:
        raise RunFileError(f"{cp.path}: its base file cannot be read ({exc})") from None
    if state_digest(d.state) != cp.header["base"]["sha256"]:
        raise RunFileError(f"{cp.path}: its base file {os.path.basename(path)} has changed since")
    return path


def read_journal(path: str, records: bool = True):
    """The last complete checkpoint of the journal at `path` as `RunData` (status "running");
    NoCheckpoint before the first, RunFileError when it or its base does not check out."""
    from .reader import RunData, read_run
    with open_checkpoint(path, scan=records) as cp:
        model, run, scene = _config(cp)
        state = journal_state(cp)
        fields = tuple(cp.header["fields"])
        d = RunData(path=path, model=model, run=run, scene=scene, status="running",
                    attrs={**cp.header["attrs"], "status": "running"}, state=state,
                    summary=dict(cp.meta["summary"]), fields=fields)
        base = check_base(cp) if records or cp.meta.get("trace") is None else base_path(cp)
        based = read_run(base, records=False) if base is not None else None
        if cp.meta.get("trace") is not None:
            tmeta, tarr = cp.frame(int(cp.meta["trace"]))
            d.transient = {**tmeta["attrs"], **{k: np.array(v) for k, v in tarr.items()}}
        elif based is not None:
            d.transient = based.transient
        if "maps/count" in cp.arrays:
            d.maps = {k: np.array(cp.arrays[f"maps/{k}"]) for k in ("count", "size", "grain")}
        if cp.meta.get("frames") is not None:
            fmeta, farr = cp.frame(int(cp.meta["frames"]))
            d.frames = {**fmeta["attrs"], **{k: np.array(v) for k, v in farr.items()}}
            d.frames["record"] = json.loads(d.frames["record"])
        if records:
            n = state["recorded"]
            d.records = {name: np.concatenate([r for _, r in _pieces(cp, base, name, 0, n)], axis=1)
                         if n else np.zeros((run["replicas"], 0), RECORD_DTYPES[name]) for name in fields}
        return d


def _pieces(cp: Checkpoint, base: str | None, name: str, a: int, b: int) -> Iterator[tuple[int, np.ndarray]]:
    """(first column, records) covering [a, b) of `name`: the base's before c0, then the journal's."""
    R, step, c0 = int(cp.header["R"]), int(cp.header["step"]), int(cp.header["c0"])
    dtype = RECORD_DTYPES[name]
    if base is not None and a < c0:
        with h5py.File(base, "r") as f:
            yield a, f["records"][name][:, a:min(b, c0)]
    for col, recs in iter_journal_records(cp, name, dtype, R, step, max(a, c0), b):
        lo, hi = max(a, col), min(b, col + recs.shape[1])
        if hi > lo:
            yield lo, recs[:, lo - col:hi - col]


def iter_journal(path: str, fields: Sequence[str], chunk_values: int, grains: int | None = None):
    """`reader.iter_records` of a journal: (replica, {name: values}) per stretch."""
    with open_checkpoint(path) as cp:
        base = check_base(cp)
        n = cp.recorded if grains is None else int(grains)
        R, step = int(cp.header["R"]), int(cp.header["step"])
        stride = max(step, max(1, chunk_values // max(R, 1)) // step * step)
        for a in range(0, n, stride):
            b = min(n, a + stride)
            block = {name: np.concatenate([r for _, r in _pieces(cp, base, name, a, b)], axis=1)
                     for name in fields}
            for r in range(R):
                yield r, {name: v[r] for name, v in block.items()}


def verify_journal(path: str, should_stop: Callable[[], bool] | None = None) -> None:
    """Read every frame the last checkpoint covers (SHA-256, then each chunk's Fletcher-32);
    RunFileError if one fails."""
    with open_checkpoint(path) as cp:
        journal_state(cp)
        for name, chunks in cp.chunks.items():
            for col, off in chunks:
                check_stop(should_stop)
                try:
                    chunk_records(cp, name, off, RECORD_DTYPES[name], int(cp.header["R"]), int(cp.header["step"]))
                except OSError as exc:
                    raise RunFileError(f"{path} is damaged ({reason(exc)})") from None


# --- folding ------------------------------------------------------------------------------

def fold_name(journal_path: str) -> str:
    """NAME.partial-HOST-PID -> NAME.fold-HOST-PID: the run file being made from that journal."""
    head, sep, tail = journal_path.rpartition(".partial-")
    return f"{head}.fold-{tail}" if sep else journal_path + ".fold"


def fold_bytes(journal_path: str) -> int:
    """What a fold writes, about: the journal's size plus its base's."""
    try:
        size = os.path.getsize(journal_path)
        with open_checkpoint(journal_path, scan=False) as cp:
            base = base_path(cp)
        return size + (os.path.getsize(base) if base else 0)
    except (OSError, RunFileError):
        return 0


def fold(journal_path: str, final_path: str, status: str, should_stop: Callable[[], bool] | None = None,
         on_open: Callable[[h5py.File], None] | None = None) -> dict[str, Any]:
    """Write the run file of the journal's last checkpoint under `fold_name`, then rename it
    over `final_path`; the journal itself is left for the caller to remove.  Returns the
    checkpoint's state attributes.  KeyboardInterrupt when `should_stop` says so, with the
    fold's file removed (`final_path` and the journal untouched)."""
    tmp = fold_name(journal_path)
    h5 = None
    try:
        with open_checkpoint(journal_path) as cp:
            model, run, scene = _config(cp)
            state = journal_state(cp)
            base = check_base(cp)
            R, step, c0, n = int(cp.header["R"]), int(cp.header["step"]), int(cp.header["c0"]), cp.recorded
            if base is not None:
                copy_file(base, tmp, should_stop)
                h5 = h5py.File(tmp, "r+", libver=LIBVER)
            else:
                h5 = h5py.File(tmp, "w", libver=LIBVER)
                new_layout(h5, model, R, cp.header["fields"], bool(cp.header["maps"]))
            if on_open is not None:
                on_open(h5)
            for k, v in cp.header["attrs"].items():
                h5.attrs[k] = v
            h5.attrs["status"] = status
            for name in cp.header["fields"]:
                check_stop(should_stop)
                _fold_records(cp, h5["records"][name], name, R, step, c0, n, should_stop)
            _fold_state(h5, cp, state)
            h5.flush()
            h5.close()
            h5 = None
        check_stop(should_stop)
        os.replace(tmp, final_path)
        return {k: state[k] for k in ("recorded", "target", "transient_done")}
    except BaseException:
        if h5 is not None:
            _drop(h5)
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise


def _drop(h5: h5py.File) -> None:
    """Close a fold's file that failed or was stopped: its descriptor first pointed at memory,
    so that HDF5's last flushes cannot fail (see `writer.RunWriter._detach`)."""
    try:
        scratch = os.memfd_create("taichi_slides-fold") if hasattr(os, "memfd_create") \
            else os.open(os.devnull, os.O_RDWR)
        os.dup2(scratch, h5.id.get_vfd_handle())
        os.close(scratch)
    except Exception:  # noqa: BLE001
        pass
    try:
        h5.close()
    except Exception:  # noqa: BLE001
        pass


def _fold_records(cp: Checkpoint, ds, name: str, R: int, step: int, c0: int, n: int, should_stop) -> None:
    direct = (h5chunk.pipeline_of(ds) == h5chunk.PIPELINE and ds.chunks is not None
              and ds.chunks == (R, step))
    ds.resize(n, axis=1)
    dtype = RECORD_DTYPES[name]
    for col, off in cp.chunks.get(name, []):
        if col >= n:
            continue
        check_stop(should_stop)
        if direct:
            _, arrays = cp.frame(off)
            ds.id.write_direct_chunk((0, col), bytes(arrays["data"]))
        else:
            recs = chunk_records(cp, name, off, dtype, R, step)
            ds[:, col:min(n, col + step)] = recs[:, :min(n, col + step) - col]
    k = int(cp.meta["tail"].get(name, 0))
    col = int(cp.meta["tail_column"])
    if k:
        if direct:
            ds.id.write_direct_chunk((0, col), bytes(cp.arrays[f"tail/{name}"]))
        else:
            ds[:, col:col + k] = tail_records(cp, name, dtype, R, step)


def _fold_state(h5: h5py.File, cp: Checkpoint, state: dict[str, Any]) -> None:
    st = h5["state"]
    st["height"][...] = state["heights"]
    if state.get("thresholds") is not None:
        st["threshold"][...] = state["thresholds"]
    st["grains"][...] = state["grains"]
    for name in TOTAL_FIELDS:
        st["totals"][name][...] = state["totals"][name]
    if "start_totals" in st:
        del st["start_totals"]
    if state["start_totals"] is not None:
        g = st.create_group("start_totals")
        for name in TOTAL_FIELDS:
            _dataset(g, name, data=np.asarray(state["start_totals"][name], np.int64))
    for k in ("recorded", "target"):
        st.attrs[k] = int(state[k])
    st.attrs["transient_done"] = bool(state["transient_done"])
    st.attrs["sha256"] = cp.meta["state"]["sha256"]
    _group_from_frame(h5, cp, "trace", "transient",
                      lambda g, k, v: _dataset(g, k, data=np.asarray(v, np.float64), maxshape=(None,)))
    if "maps/count" in cp.arrays and "maps" in h5:
        for k in ("count", "size", "grain"):
            h5["maps"][k][...] = cp.arrays[f"maps/{k}"]
    _group_from_frame(h5, cp, "frames", "frames",
                      lambda g, k, v: _dataset(g, k, data=np.array(v), compression="gzip", compression_opts=4))
    g = h5["summary"]
    for k in [k for k in g.attrs if k.startswith("start_")]:
        del g.attrs[k]   # format 1 kept the start totals there
    for k, v in cp.meta["summary"].items():
        g.attrs[k] = v
