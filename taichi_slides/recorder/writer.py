"""The one writer of run files: `RunWriter` writes a run's journal (`journal`: records never
rewritten, checkpoints in two alternating slots) and folds it into the run file when the run
ends (`fold`: a new file, renamed into place); a failed write raises RunWriteError and leaves
the old file as it was."""
from __future__ import annotations

import datetime
import json
import os
import platform
import shutil  # noqa: F401 (tests replace its copyfileobj)
from typing import Any, Callable

import h5py
import numpy as np

from .. import __version__
from . import h5chunk
from ..config import ModelConfig
from ..schema import RECORD_DTYPES, TOTAL_FIELDS
from .claim import new_temp
from .errors import RunFileError, reason
from .failures import UNCLOSED, writing
from .fold import copy_file, fold, fold_bytes  # noqa: F401 (copy_file: its old home)
from .journal import META_RESERVE, JournalWriter
from .layout import FORMAT, MODEL_NAMES, RECORD_GZIP_LEVEL, library_versions, record_chunk, state_digest

# A stop (SIGINT, SIGTERM) folds the journal into the run file only when that writes at most
# this many bytes (about 0.3 s at 760 MB/s): a larger fold would not end within the 2 s a
# stop is given, so the journal stays, and the next --resume (or sweep) folds it in.
FOLD_ON_STOP_BYTES = 256 << 20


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



def _json_safe(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in d.items()}


class RunWriter:
    """Writes one run's journal, `temp_path` (`NAME.partial-HOST-PID`), folded into the run
    file at `final_path` by `commit`.

    Every method that writes raises RunWriteError on failure; the caller then
    calls `abandon`, which removes the journal and leaves the old file alone.
    """

    def __init__(self, final_path: str, temp_path: str):
        self.final_path, self.temp_path = final_path, temp_path
        self.journal: JournalWriter | None = None
        self.h5: h5py.File | None = None   # only while a fold writes the run file
        self.fields: list[tuple[str, np.dtype]] = []
        self.replicas, self.step, self.end = 0, 1, 0
        self._open_chunk: dict[str, np.ndarray] = {}  # name -> records of the partial chunk at the end
        # name -> ((first column, columns) of the partial chunk, its encoded bytes): a chunk is
        # known by where it starts as well as by its length, since calls of regular sizes leave
        # tails of one length in chunk after chunk
        self._tail_cache: dict[str, tuple[tuple[int, int], bytes]] = {}
        self.maps: dict[str, np.ndarray] | None = None
        self.trace_at: int | None = None      # the log's newest transient trace frame
        self.frames_at: int | None = None     # a movie's frames
        # Threads that encode record chunks side by side (`h5chunk.encode_all`): the run's
        # CPU threads, which idle while the records are written (runner sets it).
        self.encode_threads = 1

    # --- opening --------------------------------------------------------------
    @classmethod
    def create(cls, path: str, model: ModelConfig, run: dict[str, Any], scene: str,
               record_fields: tuple[str, ...], maps: bool, *, temp_path: str | None = None,
               via: str = "inline") -> "RunWriter":
        """A new run.  `temp_path`: its journal, already made by `new_temp` (a background
        writer's parent makes it, so that it is named by the run's pid); `via` ("inline" or
        "process") is noted in the leg's provenance."""
        writer = cls(path, temp_path or new_temp(path))
        try:
            writer._create(model, run, scene, record_fields, maps, via)
        except BaseException:
            writer.abandon()
            raise
        return writer

    @writing
    def _create(self, model: ModelConfig, run: dict[str, Any], scene: str,
                record_fields: tuple[str, ...], maps: bool, via: str) -> None:
        attrs = {"model": MODEL_NAMES[model.model], "format": FORMAT, "taichi_slides_version": __version__,
                 "config": json.dumps({"model": model.to_dict(), "run": run, "scene": scene}),
                 "scene": scene, "seed": str(run["seed"]),  # may exceed int64
                 "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                 "versions": json.dumps(library_versions()), "status": "running",
                 "legs": json.dumps([_leg(run, resume=False, via=via)])}
        R = int(run["replicas"])
        if maps:
            self.maps = {"count": np.zeros((R, model.L, model.W), np.int32), "size": np.zeros(R, np.int64),
                         "grain": np.full(R, -1, np.int64)}
        self._start(attrs, model, R, record_fields, record_chunk(R), None, 0, {})

    def _start(self, attrs: dict[str, Any], model: ModelConfig, R: int, record_fields, step: int,
               base: dict[str, Any] | None, recorded: int, held: dict[str, np.ndarray]) -> None:
        self.replicas, self.step, self.end = R, step, recorded
        self.fields = [(n, np.dtype(RECORD_DTYPES[n])) for n in record_fields]
        c0 = recorded // step * step
        self._open_chunk = {n: held.get(n, np.zeros((R, 0), dt)) for n, dt in self.fields}
        sites = model.L * model.W
        capacity = (R * sites * 4 * (2 if model.held_thresholds else 1) + R * 8 * (1 + 2 * len(TOTAL_FIELDS))
                    + (R * sites * 4 + R * 16 if self.maps is not None else 0)
                    + sum(R * step * dt.itemsize * 1.01 + 4096 for _, dt in self.fields) + META_RESERVE)
        header = {"journal": 1, "attrs": _json_safe(attrs), "base": base, "c0": c0, "step": step, "R": R,
                  "fields": [n for n, _ in self.fields], "maps": self.maps is not None}
        self.journal = JournalWriter(self.temp_path, header, int(capacity))

    @classmethod
    def reopen(cls, path: str, run: dict[str, Any], recorded: int, *, temp_path: str | None = None,
               via: str = "inline", should_stop: Callable[[], bool] | None = None) -> "RunWriter":
        """Continue an existing run file (for --resume) in a journal beside it: the file itself
        is only read, and replaced when the journal is folded (`commit`).

        Records beyond the saved state (a run killed between writing a batch's records and
        its state, in the formats before 3) are left out, so the file continues exactly.
        Every recorded chunk is checked once, so damage is found before any work; the check
        asks `should_stop` between chunks (KeyboardInterrupt)."""
        writer = cls(path, temp_path or new_temp(path))
        try:
            damage = writer._open_base(run, recorded, via, should_stop)
        except BaseException:
            writer.abandon()
            raise
        if damage:
            writer.abandon()
            raise RunFileError(f"{path} is damaged (cut off while writing?): {damage}")
        return writer

    def _open_base(self, run: dict[str, Any], recorded: int, via: str, should_stop) -> str | None:
        from .reader import read_run
        try:
            d = read_run(self.final_path, records=False)
            with h5py.File(self.final_path, "r") as f:
                for ds in f["records"].values():   # every chunk must check out (h5chunk.verify_stored)
                    h5chunk.verify_stored(ds, recorded, should_stop)
                first = next(iter(f["records"].values()), None)
                step = first.chunks[1] if first is not None and first.chunks else record_chunk(d.run["replicas"])
                c0 = recorded // step * step
                held = {n: f["records"][n][:, c0:recorded] for n in f["records"]}
        except KeyboardInterrupt:
            raise
        except RunFileError as exc:
            return str(exc)
        except Exception as exc:  # noqa: BLE001
            return reason(exc)
        return self._open_journal(d, run, recorded, via, step, held)

    @writing
    def _open_journal(self, d, run, recorded, via, step, held) -> None:
        attrs = {k: v for k, v in d.attrs.items() if isinstance(v, (str, int, float, bool))}
        attrs.update(status="running", format=FORMAT,
                     legs=json.dumps(json.loads(d.attrs.get("legs", "[]")) + [_leg(run, resume=True, via=via)]))
        if d.maps:
            self.maps = {k: np.array(v) for k, v in d.maps.items()}
        base = {"name": os.path.basename(self.final_path), "recorded": int(recorded),
                "sha256": state_digest(d.state)}
        self._start(attrs, d.model, int(d.run["replicas"]), d.fields, step, base, recorded, held)

    # --- writing --------------------------------------------------------------
    @writing
    def append_records(self, records: dict[str, np.ndarray] | list[dict[str, np.ndarray]]) -> None:
        """Append (R, n) blocks, or consecutive parts of them (a list, in driving order).

        Every chunk an append completes is encoded here (`h5chunk`: the bytes HDF5's filters
        would store, made about 4x faster), all fields' chunks at once on `encode_threads`
        threads, and appended to the journal's log, never to be written again.  The records
        of the partial chunk at the end are kept, and saved (encoded, padded) by each
        checkpoint in its slot.  Only a chunk that spans two parts is copied."""
        parts = [records] if isinstance(records, dict) else list(records)
        step = self.step
        plans, chunks = [], []
        end = self.end
        for name, dtype in self.fields:
            blocks = [p[name] for p in parts if p[name].shape[1]]
            if not blocks:
                continue
            c0 = self.end // step * step  # the chunk the append begins in, from its start
            held = self._open_chunk[name]
            if held.shape[1]:
                blocks.insert(0, held)
            cols = _Columns(blocks, c0, dtype)
            end = cols.end
            full = list(range(c0, cols.end - step + 1, step))
            for c in full:
                chunks.append(cols.get(c, c + step))  # views, mostly: the shuffle gathers
            tail = cols.end // step * step
            self._open_chunk[name] = np.ascontiguousarray(cols.get(tail, cols.end)) if cols.end > tail \
                else np.zeros((self.replicas, 0), dtype)
            plans.append((name, full))
        encoded = iter(h5chunk.encode_all(chunks, RECORD_GZIP_LEVEL, self.encode_threads))
        for name, full in plans:
            for c in full:
                self.journal.append({"k": "chunk", "f": name, "c": c}, {"data": next(encoded)})
        self.end = end

    def _tail(self, name: str, dtype) -> bytes | None:
        held = self._open_chunk[name]
        n = held.shape[1]
        if n == 0:
            return None
        key = (self.end // self.step * self.step, n)
        cached = self._tail_cache.get(name)
        if cached is not None and cached[0] == key:
            return cached[1]
        padded = np.zeros((self.replicas, self.step), dtype)
        padded[:, :n] = held
        data = h5chunk.encode(padded, RECORD_GZIP_LEVEL)
        self._tail_cache[name] = (key, data)
        return data

    @writing
    def checkpoint(self, state: dict[str, Any], summary: dict[str, Any],
                   transient: dict[str, Any] | None = None) -> None:
        """Save where the run stands, in one go, into the slot not holding the last checkpoint:
        the state (heights, thresholds where held, grains, totals, start_totals, recorded,
        target, transient_done) with its checksum, the records of the partial chunk at the
        end, the maps, the summary and, when given, the transient trace (appended to the
        log).  A journal cut off after this reads back to here, whatever came after."""
        if transient is not None:
            arrays = {k: np.asarray(v, np.float64) for k, v in transient.items() if isinstance(v, (list, np.ndarray))}
            attrs = _json_safe({k: v for k, v in transient.items() if k not in arrays})
            self.trace_at, _ = self.journal.append({"k": "trace", "attrs": attrs}, arrays)
        arrays: dict[str, Any] = {"state/height": np.asarray(state["heights"], np.int32)}
        if state.get("thresholds") is not None:
            arrays["state/threshold"] = np.asarray(state["thresholds"], np.int32)
        arrays["state/grains"] = np.asarray(state["grains"], np.int64)
        for name in TOTAL_FIELDS:
            arrays[f"state/totals/{name}"] = np.asarray(state["totals"][name], np.int64)
        if state["start_totals"] is not None:
            for name in TOTAL_FIELDS:
                arrays[f"state/start_totals/{name}"] = np.asarray(state["start_totals"][name], np.int64)
        tail = {}
        for name, dtype in self.fields:
            data = self._tail(name, dtype)
            if data is not None:
                arrays[f"tail/{name}"], tail[name] = data, self._open_chunk[name].shape[1]
        if self.maps is not None:
            arrays.update({f"maps/{k}": v for k, v in self.maps.items()})
        meta = {"state": {"recorded": int(state["recorded"]), "target": int(state["target"]),
                          "transient_done": bool(state["transient_done"]), "sha256": state_digest(state)},
                "summary": _json_safe(summary), "tail": tail, "tail_column": self.end // self.step * self.step,
                "trace": self.trace_at, "frames": self.frames_at}
        self.journal.checkpoint(meta, arrays)

    @writing
    def update_maps(self, maps: np.ndarray, sizes: np.ndarray, grains: np.ndarray) -> None:
        """Keep, per replica, the larger of the kept and the new largest avalanche."""
        better = sizes > self.maps["size"]
        if better.any():
            self.maps["count"][better] = maps[better]
            self.maps["size"] = np.where(better, sizes, self.maps["size"])
            self.maps["grain"] = np.where(better, grains, self.maps["grain"])

    @writing
    def write_frames(self, frames, record: dict[str, int], replica: int, grain: int) -> None:
        """One avalanche, step by step: counts so far and the sites toppling in each step."""
        count = np.stack([c for c, _ in frames]).astype(np.int32)
        toppling = np.stack([a for _, a in frames]).astype(np.uint8)
        self.frames_at, _ = self.journal.append(
            {"k": "frames", "attrs": {"replica": int(replica), "grain": int(grain), "record": json.dumps(record)}},
            {"count": count, "toppling": toppling})

    # --- finishing ------------------------------------------------------------
    def commit(self, status: str, should_stop: Callable[[], bool] | None = None) -> str | None:
        """Fold the journal's last checkpoint into the run file (`fold`: a new file renamed into
        place) with `status`, and remove the journal; None.  After a stop (status
        "interrupted") a fold of more than FOLD_ON_STOP_BYTES is not made: the journal is
        closed as it is, for the next --resume to fold, and a line saying so is returned.
        A stop during the fold (`should_stop`) abandons the fold the same way."""
        self.journal.close()
        if status == "interrupted" and fold_bytes(self.temp_path) > FOLD_ON_STOP_BYTES:
            return self._left()
        try:
            self._fold(status, should_stop)
        except KeyboardInterrupt:
            return self._left()
        try:
            os.remove(self.temp_path)
        except OSError:
            pass
        return None

    def _left(self) -> str:
        return (f"its last checkpoint is in {os.path.basename(self.temp_path)}, which the next --resume "
                f"folds into {os.path.basename(self.final_path)}")

    @writing
    def _fold(self, status: str, should_stop) -> None:
        def opened(h5):
            self.h5 = h5
        try:
            fold(self.temp_path, self.final_path, status, should_stop, on_open=opened)
        finally:
            self.h5 = None

    def _detach(self) -> None:
        """Point a failed fold's descriptor at a scratch file in memory.

        After a failed write HDF5 still has data to flush: each later flush
        fails again (on closing, on freeing an object), and a file it cannot
        close crashes the interpreter at exit.  The fold is dropped anyway, so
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

    def close_as_is(self) -> None:
        """The run is gone without commit or abandon: leave the journal as it stands."""
        if self.journal is not None:
            self.journal.close()

    def abandon(self) -> None:
        """Drop the journal; the file at the final path is untouched."""
        self._detach()
        h5, self.h5 = self.h5, None
        try:
            if h5 is not None and h5.id.valid:
                try:
                    h5.close()
                except Exception:  # noqa: BLE001
                    UNCLOSED.append(self.temp_path)
            if self.journal is not None:
                self.journal.close()
        finally:
            try:
                os.remove(self.temp_path)
            except OSError:
                pass
