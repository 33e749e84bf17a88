"""Reading a run while it is written: the newest consistent data of RUN.h5.

A live run writes its journal `RUN.h5.partial-HOST-PID` (`journal`; HDF5 in the formats
before 3) and holds the claim `RUN.h5.lock` (its pid).  Readers never lock and never write
either file.  The journal's records are never rewritten and its checkpoint alternates
between two slots, so a reader takes the newest slot that matches its SHA-256 and the log
it names: no torn read, unless the reader is slower than two checkpoints (then a retry).
Before the first checkpoint the reader says so in one line.  The HDF5 partials of older
versions are read as before: verified, retried, and after `TRIES` failures RUN.h5 instead.
"""
from __future__ import annotations

import io
import os
import re
import time
from typing import Callable, TypeVar

from .claim import claimed_by, host_name, parse_partial
from .errors import RunFileError

TRIES = 5            # torn reads of a live partial retried before falling back to RUN.h5
RETRY_SECONDS = 0.2

T = TypeVar("T")


def partials(path: str) -> list[tuple[str, str | None, int]]:
    """(path, host or None, pid) of every `path.partial-...` beside `path`."""
    folder, base = os.path.split(os.path.abspath(path))
    out = []
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    for name in names:
        parsed = parse_partial(base, name)
        if parsed is not None:
            out.append((os.path.join(os.path.dirname(path), name), *parsed))
    return out


def partial_alive(host: str | None, pid: int, claimed: bool) -> bool:
    """Is the writer of a partial alive?  On this host (or a partial without a host, before
    format 3) its pid says; on another host only the claim can, and a claim that nobody
    holds (`claimed` False) means its writer is gone (docs/sweeps.md, "On a SLURM cluster":
    this relies on flock working across the hosts that share the folder)."""
    if host is None or host == host_name():
        return pid_alive(pid)
    return claimed


def live_partial(path: str) -> str | None:
    """The file the live run on `path` writes, or None: while the run holds its claim, the
    newest `path.partial-HOST-PID` of a live process (the PID is that of the process that
    writes it: the run's, or its background writer's)."""
    if claimed_by(path) is None:
        return None
    mine = [p for p, host, pid in partials(path) if partial_alive(host, pid, True)]
    try:
        return max(mine, key=os.path.getmtime) if mine else None
    except OSError:   # renamed into place meanwhile
        return None


def stopped_journal(path: str) -> str | None:
    """The newest journal of a run on `path` that is gone (stopped with a fold left to do, or
    killed) and has a complete checkpoint, when no run holds the claim; else None."""
    if claimed_by(path) is not None:
        return None
    from .journal import NoCheckpoint, is_journal, open_checkpoint
    found = []
    for p, host, pid in partials(path):
        if is_journal(p) and not partial_alive(host, pid, False):
            try:
                open_checkpoint(p, scan=False).close()
            except (NoCheckpoint, RunFileError):
                continue
            found.append(p)
    try:
        return max(found, key=os.path.getmtime) if found else None
    except OSError:
        return None


def pid_alive(pid: int) -> bool:
    """Is a process with this pid running on this host (a FILE.partial-PID's writer)?"""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def read_newest(path: str, read: Callable[[str, bool], T], tries: int = TRIES,
                wait: float = RETRY_SECONDS) -> tuple[T, str | None]:
    """`read(file, live)` of the newest consistent data of `path`: the live run's partial
    if one is there and reads consistently within `tries`, else `path` itself.  Returns
    (what read returned, a one-line note saying which file was read, or None when no run
    is live).  `read` raises RunFileError on a torn or damaged read (and on a partial
    with nothing recorded yet, where RUN.h5 may hold more)."""
    from .journal import NoCheckpoint
    part = live_partial(path)
    if part is None:
        stopped = stopped_journal(path)
        if stopped is not None and (not os.path.exists(path) or os.path.getmtime(stopped) > os.path.getmtime(path)):
            try:
                return read(stopped, True), (f"{path}: read the last checkpoint of the run that stopped "
                                             f"writing it, {os.path.basename(stopped)} (--resume folds it in)")
            except RunFileError:
                pass
        return read(path, False), None
    why = None
    for k in range(tries):
        try:
            out = read(part, True)
            return out, f"{path}: a run is writing it; read its last checkpoint, {os.path.basename(part)}"
        except NoCheckpoint:
            if not os.path.exists(path):
                raise RunFileError(f"{path}: a run is writing it and has not checkpointed any records "
                                   "yet; try again in a few seconds") from None
            return read(path, False), (f"{path}: a run is writing it and has not checkpointed yet; "
                                       f"read {os.path.basename(path)}")
        except RunFileError as exc:
            why = str(exc)
            if not os.path.exists(part):  # the run ended (renamed it into place): read that
                break
            time.sleep(wait * (k + 1))
    if not os.path.exists(path):
        raise RunFileError(f"{path}: a run is writing it and has no consistent checkpoint yet ({why})")
    return read(path, False), (f"{path}: a run is writing it; its partial did not read consistently "
                               f"({why}); read {os.path.basename(path)}")


# --- opening a file a writer holds open ---------------------------------------------------
# HDF5 >= 1.10 marks the superblock (version 3, our v110 files) "open for write" while a
# writer has the file, and refuses any other opener (h5py `locking=False` included) unless
# the writer is in SWMR mode, which our checkpoints (new groups and attributes) cannot use.
# A live reader therefore reads the file through a view whose superblock says "closed":
# the status byte zeroed and the superblock checksum recomputed, in memory only; the file
# is opened read-only and never written.

SUPERBLOCK_FLAGS = 11        # offset of the file consistency flags in superblock versions 2 and 3


def _rot(x: int, k: int) -> int:
    return ((x << k) | (x >> (32 - k))) & 0xFFFFFFFF


def lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 hashlittle, HDF5's metadata checksum (H5_checksum_lookup3)."""
    M = 0xFFFFFFFF
    n = len(data)
    a = b = c = (0xDEADBEEF + n + initval) & M
    k = 0

    def word(i, m):
        return int.from_bytes(data[i:i + m].ljust(4, b"\0"), "little")
    while n > 12:
        a, b, c = (a + word(k, 4)) & M, (b + word(k + 4, 4)) & M, (c + word(k + 8, 4)) & M
        a = (a - c) & M; a ^= _rot(c, 4); c = (c + b) & M          # noqa: E702 (Jenkins' mix, line by line)
        b = (b - a) & M; b ^= _rot(a, 6); a = (a + c) & M          # noqa: E702
        c = (c - b) & M; c ^= _rot(b, 8); b = (b + a) & M          # noqa: E702
        a = (a - c) & M; a ^= _rot(c, 16); c = (c + b) & M         # noqa: E702
        b = (b - a) & M; b ^= _rot(a, 19); a = (a + c) & M         # noqa: E702
        c = (c - b) & M; c ^= _rot(b, 4); b = (b + a) & M          # noqa: E702
        n -= 12
        k += 12
    if n == 0:
        return c
    a = (a + word(k, min(n, 4))) & M
    if n > 4:
        b = (b + word(k + 4, min(n - 4, 4))) & M
    if n > 8:
        c = (c + word(k + 8, n - 8)) & M
    c ^= b; c = (c - _rot(b, 14)) & M                              # noqa: E702 (Jenkins' final)
    a ^= c; a = (a - _rot(c, 11)) & M                              # noqa: E702
    b ^= a; b = (b - _rot(a, 25)) & M                              # noqa: E702
    c ^= b; c = (c - _rot(b, 16)) & M                              # noqa: E702
    a ^= c; a = (a - _rot(c, 4)) & M                               # noqa: E702
    b ^= a; b = (b - _rot(a, 14)) & M                              # noqa: E702
    c ^= b; c = (c - _rot(b, 24)) & M                              # noqa: E702
    return c


def closed_superblock(head: bytes) -> bytes:
    """The superblock at the start of `head` (a file's first 64 bytes) as a closed file has it:
    the consistency flags zeroed, the checksum recomputed; b"" unless it is version 2 or 3."""
    if len(head) < 12 or head[:8] != b"\x89HDF\r\n\x1a\n" or head[8] not in (2, 3) or head[9] not in (4, 8):
        return b""
    end = 12 + 4 * head[9]                      # base, extension, EOF, root addresses
    if len(head) < end + 4:
        return b""
    sb = bytearray(head[:end])
    sb[SUPERBLOCK_FLAGS] = 0
    return bytes(sb) + lookup3(bytes(sb)).to_bytes(4, "little")


class ClosedView(io.FileIO):
    """A read-only file whose HDF5 superblock reads as closed (see above); h5py opens it as a
    file object (`h5py.File(ClosedView(path), "r")`)."""

    def __init__(self, path: str):
        super().__init__(path, "rb")
        self.patch = closed_superblock(os.pread(self.fileno(), 64, 0))

    def readinto(self, buf) -> int:
        at = self.tell()
        n = super().readinto(buf)
        if n and at < len(self.patch):
            m = min(n, len(self.patch) - at)
            memoryview(buf)[:m] = self.patch[at:at + m]
        return n
