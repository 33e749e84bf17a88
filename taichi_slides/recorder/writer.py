"""The one writer of run files: `RunWriter` writes through a private sibling and renames it
into place; a failed write raises RunWriteError and leaves the old file as it was."""
from __future__ import annotations

import datetime
import errno
import json
import os
import platform
import shutil
from typing import Any

import h5py
import numpy as np

from .. import __version__, h5chunk
from ..config import ModelConfig
from ..schema import RECORD_DTYPES, TOTAL_FIELDS
from .claim import new_temp
from .errors import RunFileError, reason
from .failures import UNCLOSED, writing
from .layout import (FORMAT, LIBVER, MODEL_NAMES, RECORD_GZIP_LEVEL, STATE_CHUNK_BYTES, library_versions,
                     record_chunk, state_digest)


def _leg(run: dict[str, Any], resume: bool, via: str) -> dict[str, Any]:
    """Provenance of one invocation (the first, or a resume): how it ran, not what it computes.
    `via` says which process wrote the file: "inline" (the run's) or "process" (recorder_process)."""
    return {"started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "resume": resume, "taichi_slides_version": __version__, "host": platform.node(),
            **{k: run[k] for k in ("grains", "threads", "arch", "engine", "batch")}, "writer": via}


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


def copy_file(src_path: str, dst_path: str) -> None:
    """Copy a run file for a resume: in the kernel (os.copy_file_range: no trip through user
    memory, and a reflink, O(1), on file systems that share extents, XFS and Btrfs), else
    through a buffer.  Measured on ext4 here: 760 MB/s against 236 MB/s (docs/reliability.md)."""
    with open(src_path, "rb") as src, open(dst_path, "wb") as dst:
        left = os.fstat(src.fileno()).st_size
        try:
            while left > 0:
                n = os.copy_file_range(src.fileno(), dst.fileno(), min(left, 1 << 30))
                if n == 0:
                    break
                left -= n
            if left == 0:
                return
        except OSError as exc:   # no such call here, or not between these files: the portable way
            if exc.errno not in (errno.EXDEV, errno.ENOSYS, errno.EOPNOTSUPP, errno.EINVAL, errno.EBADF):
                raise   # a real failure (no space, I/O error): the resume fails in one line
        src.seek(0)
        dst.seek(0)
        dst.truncate()
        shutil.copyfileobj(src, dst, 16 << 20)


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

    @writing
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

    @writing
    def _copy_and_open(self, run: dict[str, Any], via: str) -> None:
        copy_file(self.final_path, self.temp_path)
        self.h5 = h5 = h5py.File(self.temp_path, "r+", libver=LIBVER)
        h5.attrs["status"] = "running"
        h5.attrs["format"] = FORMAT  # the first checkpoint writes what format 2 adds
        for k in [k for k in h5["summary"].attrs if k.startswith("start_")]:
            del h5["summary"].attrs[k]  # format 1 kept the start totals there
        legs = json.loads(h5.attrs.get("legs", "[]"))
        h5.attrs["legs"] = json.dumps(legs + [_leg(run, resume=True, via=via)])

    def _verify_records(self, recorded: int) -> str | None:
        try:
            for ds in self.h5["records"].values():   # every chunk must check out (h5chunk.verify_stored)
                h5chunk.verify_stored(ds, recorded)
        except Exception as exc:  # noqa: BLE001
            return reason(exc)
        return None

    @writing
    def _trim_records(self, recorded: int) -> None:
        for ds in self.h5["records"].values():
            if ds.shape[1] > recorded:
                ds.resize(recorded, axis=1)

    # --- writing --------------------------------------------------------------
    @writing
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

    @writing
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
        if state.get("thresholds") is not None:
            st["threshold"][...] = state["thresholds"]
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

    @writing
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

    @writing
    def write_frames(self, frames, record: dict[str, int], replica: int, grain: int) -> None:
        """One avalanche, step by step: counts so far and the sites toppling in each step."""
        g = self.h5.create_group("frames")
        count = np.stack([c for c, _ in frames]).astype(np.int32)
        toppling = np.stack([a for _, a in frames]).astype(np.uint8)
        _dataset(g, "count", data=count, compression="gzip", compression_opts=4)
        _dataset(g, "toppling", data=toppling, compression="gzip", compression_opts=4)
        g.attrs.update(replica=replica, grain=grain, record=json.dumps(record))

    # --- finishing ------------------------------------------------------------
    @writing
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
                    UNCLOSED.append(self.temp_path)
        finally:
            try:
                os.remove(self.temp_path)
            except OSError:
                pass
