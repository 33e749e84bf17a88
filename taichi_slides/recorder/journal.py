"""The journal a run writes while it runs (`NAME.partial-HOST-PID`): append-only records and two
alternating checkpoint slots, so that a kill at any moment leaves the last complete checkpoint whole.

HDF5 is not crash-safe: every flush rewrites object headers, extents and the chunk index in
place, and a run's last record chunk used to be rewritten by each append, so a SIGKILL in the
middle of a flush could damage data that an earlier checkpoint covered (docs/reliability.md,
"Soak").  A run therefore writes no HDF5 until it ends.  Its journal holds

    [0, 48)        magic (8 bytes), header length (u64), SHA-256 of the header
    [48, ...)      the header: JSON, written once (the run file's root attributes, the
                   base file a resume continues, the record fields, the chunk width)
    two slots      at `slot_offset` and `slot_offset + slot_capacity`: checkpoint n goes to
                   slot n % 2, so it never overwrites checkpoint n - 1
    the log        from `log_offset` on, frames appended and never rewritten: whole record
                   chunks (the bytes HDF5 stores: shuffled, deflated, Fletcher-32), the
                   transient trace when it changed, a movie's frames

A frame is b"TSJF", the payload length (u64), the payload's SHA-256, then the payload: a
JSON meta (u32 length first) and the arrays it lists, back to back.  A checkpoint is a frame
in its slot: the state (heights, thresholds where held, grains, totals, start totals), the
last partial chunk of each record field (encoded as HDF5 stores an edge chunk), the maps,
the summary and where the log ended when it was written (`log_end`).  Before the slot is
written the log is flushed to disk (`fdatasync`), so the chunks a checkpoint names exist
whenever the checkpoint does, after a power loss too.

A reader (a live `analyze`, a recovery) takes the valid slot of the highest number, the log
up to its `log_end`, and, for a resume, the records of the base file before the journal's
first chunk (`c0`).  Nothing a complete checkpoint covers is ever written again, so the
only torn thing a reader can meet is the slot being written, which fails its SHA-256 and
is not the newest valid one once it fails.  `fold` turns a journal into a run file: a new
file (a copy of the base, for a resume) written under its own name and renamed into place.
"""
from __future__ import annotations

import hashlib
import json
import os
import struct
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np

from . import h5chunk
from .errors import RunFileError, reason

MAGIC = b"\x89TSJRN\n\x01"      # 8 bytes; the last is the journal's version
FRAME = b"TSJF"
_PRE = struct.Struct("<8sQ32s")  # magic, header length, header SHA-256
_FRAME = struct.Struct("<4sQ32s")  # b"TSJF", payload length, payload SHA-256
_META = struct.Struct("<I")
ALIGN = 4096
META_RESERVE = 1 << 20          # a slot's room for its JSON (summary, attributes: a few KiB)
SYNC = True                     # fdatasync the log before each slot (power loss; a kill needs none)


class NoCheckpoint(RunFileError):
    """A journal whose run has not completed its first checkpoint: nothing to read yet."""


def is_journal(path: str) -> bool:
    """Does the file at `path` start as a journal?  A partial (`.partial-` in its name) cut off
    before its magic was whole (an empty file: its run was killed at once) counts as one."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(MAGIC))
    except OSError:
        return False
    return head == MAGIC or (len(head) < len(MAGIC) and MAGIC.startswith(head)
                             and ".partial-" in os.path.basename(path))


# --- frames ----------------------------------------------------------------------------------

def pack(meta: dict[str, Any], arrays: dict[str, np.ndarray | bytes]) -> list:
    """A frame's pieces (header, meta, array buffers): `meta` gains the arrays' layout."""
    layout, bufs = [], []
    for name, a in arrays.items():
        if isinstance(a, (bytes, bytearray, memoryview)):
            buf, dtype, shape = memoryview(a).cast("B"), "|u1", [len(a)]
        else:
            a = np.ascontiguousarray(a)
            buf, dtype, shape = memoryview(a.reshape(-1).view(np.uint8)), a.dtype.str, list(a.shape)
        layout.append([name, dtype, shape, buf.nbytes])
        bufs.append(buf)
    head = json.dumps({**meta, "arrays": layout}, separators=(",", ":")).encode()
    pieces = [_META.pack(len(head)), head, *bufs]
    h = hashlib.sha256()
    for p in pieces:
        h.update(p)
    return [_FRAME.pack(FRAME, sum(len(p) if isinstance(p, bytes) else p.nbytes for p in pieces),
                        h.digest()), *pieces]


def frame_size(pieces: list) -> int:
    return sum(len(p) if isinstance(p, bytes) else p.nbytes for p in pieces)


def read_frame(fd: int, at: int, limit: int | None = None) -> tuple[dict[str, Any], dict[str, np.ndarray], int]:
    """(meta, arrays, size) of the frame at `at`; RunFileError if it is not whole."""
    head = os.pread(fd, _FRAME.size, at)
    if len(head) < _FRAME.size:
        raise RunFileError(f"no frame at byte {at}")
    magic, n, digest = _FRAME.unpack(head)
    if magic != FRAME or (limit is not None and _FRAME.size + n > limit):
        raise RunFileError(f"no frame at byte {at}")
    payload = _pread_all(fd, n, at + _FRAME.size)
    if len(payload) < n or hashlib.sha256(payload).digest() != digest:
        raise RunFileError(f"the frame at byte {at} is not whole (it fails its SHA-256)")
    (m,) = _META.unpack_from(payload)
    meta = json.loads(bytes(payload[_META.size:_META.size + m]))
    arrays, pos = {}, _META.size + m
    for name, dtype, shape, nbytes in meta.pop("arrays"):
        arrays[name] = np.frombuffer(payload, np.dtype(dtype), count=int(np.prod(shape, dtype=np.int64)),
                                     offset=pos).reshape(shape)
        pos += nbytes
    return meta, arrays, _FRAME.size + n


def _pread_all(fd: int, n: int, at: int) -> bytearray:
    buf = bytearray(n)
    view, done = memoryview(buf), 0
    while done < n:
        k = os.preadv(fd, [view[done:]], at + done)
        if k == 0:
            return buf[:done]
        done += k
    return buf


# --- writing ----------------------------------------------------------------------------------

class JournalWriter:
    """Appends frames and writes checkpoints into the two slots (see the module doc)."""

    def __init__(self, path: str, header: dict[str, Any], slot_capacity: int):
        self.path = path
        self.fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
        try:
            os.ftruncate(self.fd, 0)
            head = dict(header)
            # the offsets depend on the header's length, which they are part of: 3 tries settle them
            for _ in range(3):
                raw = json.dumps(head, separators=(",", ":")).encode()
                slot_offset = _align(_PRE.size + len(raw) + 64)
                capacity = _align(slot_capacity)
                head.update(slot_offset=slot_offset, slot_capacity=capacity,
                            log_offset=slot_offset + 2 * capacity)
            raw = json.dumps(head, separators=(",", ":")).encode()
            assert _PRE.size + len(raw) <= head["slot_offset"]
            _pwrite_all(self.fd, [_PRE.pack(MAGIC, len(raw), hashlib.sha256(raw).digest()), raw], 0)
        except BaseException:
            os.close(self.fd)
            raise
        self.header, self.end, self.seq = head, head["log_offset"], 0

    def append(self, meta: dict[str, Any], arrays: dict[str, Any]) -> tuple[int, int]:
        """Append one frame to the log; (offset, size)."""
        pieces = pack(meta, arrays)
        at = self.end
        _pwrite_all(self.fd, pieces, at)
        self.end += frame_size(pieces)
        return at, self.end - at

    def checkpoint(self, meta: dict[str, Any], arrays: dict[str, Any]) -> None:
        """Checkpoint number seq + 1 into the slot that does not hold the newest one."""
        if SYNC:
            os.fdatasync(self.fd)   # the log (and the last slot) on disk before the slot names it
        seq = self.seq + 1
        pieces = pack({**meta, "k": "checkpoint", "seq": seq, "log_end": self.end}, arrays)
        size = frame_size(pieces)
        if size > self.header["slot_capacity"]:
            raise OSError(f"a checkpoint of {size} bytes does not fit its slot of "
                          f"{self.header['slot_capacity']}")
        _pwrite_all(self.fd, pieces, self.header["slot_offset"] + (seq % 2) * self.header["slot_capacity"])
        self.seq = seq

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _align(n: int) -> int:
    return -(-int(n) // ALIGN) * ALIGN


def _pwrite_all(fd: int, pieces: list, at: int) -> None:
    for p in pieces:
        view = memoryview(p).cast("B")
        while view:
            n = os.pwrite(fd, view, at)
            at += n
            view = view[n:]


# --- reading ---------------------------------------------------------------------------------

@dataclass
class Checkpoint:
    """What a journal holds up to its newest complete checkpoint."""

    path: str
    header: dict[str, Any]
    meta: dict[str, Any]                     # the checkpoint's JSON (summary, state attributes, ...)
    arrays: dict[str, np.ndarray]            # state/..., tail/FIELD, maps/...
    chunks: dict[str, list[tuple[int, int]]] = field(default_factory=dict)  # field -> [(column, offset)]
    fd: int | None = None

    @property
    def recorded(self) -> int:
        return int(self.meta["state"]["recorded"])

    def frame(self, offset: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        meta, arrays, _ = read_frame(self.fd, offset)
        return meta, arrays

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_header(fd: int, path: str) -> dict[str, Any]:
    pre = os.pread(fd, _PRE.size, 0)
    if len(pre) < _PRE.size and MAGIC.startswith(pre[:len(MAGIC)]):
        raise NoCheckpoint(f"{path}: its run was cut off before its journal's header was written")
    if pre[:len(MAGIC)] != MAGIC:
        raise RunFileError(f"{path} is not a run journal")
    _, n, digest = _PRE.unpack(pre)
    raw = os.pread(fd, n, _PRE.size)
    if len(raw) < n or hashlib.sha256(raw).digest() != digest:
        raise NoCheckpoint(f"{path}: its run was cut off before its journal's header was written")
    return json.loads(raw)


def open_checkpoint(path: str, scan: bool = True) -> Checkpoint:
    """The newest complete checkpoint of the journal at `path` (and, with `scan`, the offsets of
    the record chunks it covers); NoCheckpoint when there is none yet, RunFileError when the
    journal is damaged (a frame it names fails its SHA-256)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise RunFileError(f"run journal {path} does not exist") from None
    except OSError as exc:
        raise RunFileError(f"run journal {path} cannot be read ({reason(exc)})") from None
    try:
        header = read_header(fd, path)
        best = None
        for k in (0, 1):
            try:
                meta, arrays, _ = read_frame(fd, header["slot_offset"] + k * header["slot_capacity"],
                                             header["slot_capacity"])
            except RunFileError:
                continue   # never written, or being written now
            if meta.get("k") == "checkpoint" and (best is None or meta["seq"] > best[0]["seq"]):
                best = (meta, arrays)
        if best is None:
            raise NoCheckpoint(f"{path}: its run has not completed its first checkpoint yet")
        cp = Checkpoint(path, header, best[0], best[1], fd=fd)
        if scan:
            cp.chunks = _scan(fd, path, header["log_offset"], int(best[0]["log_end"]))
        return cp
    except BaseException:
        os.close(fd)
        raise


def _scan(fd: int, path: str, start: int, end: int) -> dict[str, list[tuple[int, int]]]:
    """The record chunks in the log before `end`: field -> [(first column, frame offset)], by
    frame headers only (their payloads are checked when read)."""
    chunks: dict[str, list[tuple[int, int]]] = {}
    at = start
    while at < end:
        head = os.pread(fd, _FRAME.size + _META.size, at)
        if len(head) < _FRAME.size + _META.size or head[:4] != FRAME:
            raise RunFileError(f"{path} is damaged: no frame at byte {at} of its log")
        _, n, _ = _FRAME.unpack_from(head)
        (m,) = _META.unpack_from(head, _FRAME.size)
        meta = json.loads(os.pread(fd, m, at + _FRAME.size + _META.size))
        if meta.get("k") == "chunk":
            chunks.setdefault(meta["f"], []).append((int(meta["c"]), at))
        at += _FRAME.size + n
    return chunks


def chunk_records(cp: Checkpoint, name: str, offset: int, dtype, replicas: int, step: int) -> np.ndarray:
    """The (replicas, step) records of one chunk frame, decoded (and its SHA-256 checked)."""
    _, arrays = cp.frame(offset)
    return h5chunk.decode(bytes(arrays["data"]), dtype, (replicas, step))


def tail_records(cp: Checkpoint, name: str, dtype, replicas: int, step: int) -> np.ndarray:
    """The records of the partial chunk at the end (replicas, n), n < step."""
    n = int(cp.meta["tail"].get(name, 0))
    if n == 0:
        return np.zeros((replicas, 0), dtype)
    return h5chunk.decode(bytes(cp.arrays[f"tail/{name}"]), dtype, (replicas, step))[:, :n]


def iter_journal_records(cp: Checkpoint, name: str, dtype, replicas: int, step: int,
                         start: int, end: int) -> Iterator[tuple[int, np.ndarray]]:
    """(first column, records) of the journal's pieces of `name` that overlap [start, end)."""
    for col, off in cp.chunks.get(name, []):
        if col + step > start and col < end:
            yield col, chunk_records(cp, name, off, dtype, replicas, step)
    n = int(cp.meta["tail"].get(name, 0))
    col = int(cp.meta["tail_column"])
    if n and col < end and col + n > start:
        yield col, tail_records(cp, name, dtype, replicas, step)


def check_stop(should_stop: Callable[[], bool] | None) -> None:
    if should_stop is not None and should_stop():
        raise KeyboardInterrupt
