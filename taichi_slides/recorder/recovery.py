"""After a run was killed with no chance to clean up (SIGKILL, power loss): its
`NAME.partial-PID` holds the newest consistent data, up to its last checkpoint.

`recover_partial` (what `simulate --resume` calls first) adopts the newest such file
of a dead process when it reads back whole and is further on than NAME, and sets
aside (renames, never deletes) one that is damaged or behind.  Only for runs on this
host: a PID says nothing about another machine's processes.
"""
from __future__ import annotations

import json
import os
import re

import h5py

from .errors import RunFileError, reason
from .live import pid_alive
from .reader import read_run


_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_OPEN_FOR_WRITE = 0x01   # superblock v2/v3 "file consistency flags": set while a writer has the file open


def lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 hashlittle, the checksum of HDF5's metadata (H5_checksum_lookup3)."""
    M = 0xFFFFFFFF

    def rot(x, k):
        return ((x << k) | (x >> (32 - k))) & M

    a = b = c = (0xDEADBEEF + len(data) + initval) & M
    n, off = len(data), 0
    while n > 12:
        a = (a + int.from_bytes(data[off:off + 4], "little")) & M
        b = (b + int.from_bytes(data[off + 4:off + 8], "little")) & M
        c = (c + int.from_bytes(data[off + 8:off + 12], "little")) & M
        a = (a - c) & M; a ^= rot(c, 4); c = (c + b) & M      # noqa: E702 (mix, as in lookup3.c)
        b = (b - a) & M; b ^= rot(a, 6); a = (a + c) & M      # noqa: E702
        c = (c - b) & M; c ^= rot(b, 8); b = (b + a) & M      # noqa: E702
        a = (a - c) & M; a ^= rot(c, 16); c = (c + b) & M     # noqa: E702
        b = (b - a) & M; b ^= rot(a, 19); a = (a + c) & M     # noqa: E702
        c = (c - b) & M; c ^= rot(b, 4); b = (b + a) & M      # noqa: E702
        n, off = n - 12, off + 12
    if n == 0:
        return c
    tail = data[off:] + bytes(12 - n)
    a = (a + int.from_bytes(tail[0:4], "little")) & M
    b = (b + int.from_bytes(tail[4:8], "little")) & M
    c = (c + int.from_bytes(tail[8:12], "little")) & M
    c ^= b; c = (c - rot(b, 14)) & M      # noqa: E702 (final)
    a ^= c; a = (a - rot(c, 11)) & M      # noqa: E702
    b ^= a; b = (b - rot(a, 25)) & M      # noqa: E702
    c ^= b; c = (c - rot(b, 16)) & M      # noqa: E702
    a ^= c; a = (a - rot(c, 4)) & M       # noqa: E702
    b ^= a; b = (b - rot(a, 14)) & M      # noqa: E702
    c ^= b; c = (c - rot(b, 24)) & M      # noqa: E702
    return c


def clear_open_for_write(path: str) -> bool:
    """Clear the "open for write" flag that a writer killed outright (SIGKILL, power loss) leaves
    in the superblock, as `h5clear -s` does, so that HDF5 opens the file again; True if it was set.

    Only for a dead process's partial: its data up to the last checkpoint were flushed, and
    what came after is checked (metadata checksums, Fletcher-32 on records) and trimmed by the
    resume.  The superblock is left alone unless its own checksum verifies (version 2 or 3)."""
    with open(path, "r+b") as f:
        head = f.read(12)
        if len(head) < 12 or head[:8] != _SIGNATURE or head[8] not in (2, 3) or not head[11] & _OPEN_FOR_WRITE:
            return False
        size = 12 + 4 * head[9]                         # four addresses of `size of offsets` bytes
        body = head + f.read(size - 12)
        stored = f.read(4)
        if len(body) != size or len(stored) != 4 or lookup3(body) != int.from_bytes(stored, "little"):
            return False
        body = body[:11] + bytes([head[11] & ~_OPEN_FOR_WRITE & 0xFF]) + body[12:]
        f.seek(0)
        f.write(body + lookup3(body).to_bytes(4, "little"))
        f.flush()
        os.fsync(f.fileno())
    return True


def _progress(d) -> tuple:
    st = d.state
    return (bool(st["transient_done"]), int(st["recorded"]), int(st["grains"].sum()))


def _same_run(a, b) -> bool:
    return a.model == b.model and json.dumps(a.run, sort_keys=True, default=str) == \
        json.dumps(b.run, sort_keys=True, default=str)


def verify_records(path: str, recorded: int) -> None:
    """Read every record chunk up to `recorded` (HDF5 checks each Fletcher-32); RunFileError if any fails."""
    try:
        with h5py.File(path, "r") as f:
            for ds in f["records"].values():
                for start in range(0, recorded, 1 << 20):
                    ds[:, start:start + (1 << 20)]
    except Exception as exc:  # noqa: BLE001 (damage shows as OSError and others)
        raise RunFileError(f"{path} is damaged ({reason(exc)})") from None


def _aside(path: str, why: str) -> str:
    """Rename a partial out of the way (never delete it): NAME.partial-PID -> NAME.WHY-PID."""
    target = path.replace(".partial-", f".{why}-", 1)
    k = 0
    while os.path.lexists(target + (f".{k}" if k else "")):
        k += 1
    target += f".{k}" if k else ""
    os.rename(path, target)
    return target


def recover_partial(path: str) -> str | None:
    """Adopt or set aside the partials that dead runs left beside `path`; one line saying
    what was done, or None when there were none."""
    folder, base = os.path.split(os.path.abspath(path))
    found = []
    for name in os.listdir(folder):
        m = re.fullmatch(re.escape(base) + r"\.partial-(\d+)(\.\d+)?", name)
        if m and not pid_alive(int(m.group(1))):
            found.append(os.path.join(os.path.dirname(path), name))
    if not found:
        return None
    try:
        current = read_run(path, records=False) if os.path.lexists(path) else None
    except RunFileError:
        current = None   # the resume itself will refuse it in one line
    said = []
    best = None
    for p in sorted(found, key=os.path.getmtime, reverse=True):
        try:
            clear_open_for_write(p)   # its writer died with it open (an inline writer's SIGKILL)
            d = read_run(p, records=False)
            if current is not None and not _same_run(d, current):
                said.append(f"left {os.path.basename(p)} alone (a different run than {base})")
                continue
            if best is not None or (current is not None and _progress(d) <= _progress(current)):
                said.append(f"set aside {os.path.basename(p)} as {os.path.basename(_aside(p, 'stale'))} "
                            f"(no further than {base})")
                continue
            verify_records(p, int(d.state["recorded"]))
        except RunFileError as exc:
            said.append(f"set aside the damaged {os.path.basename(p)} as "
                        f"{os.path.basename(_aside(p, 'damaged'))} ({exc})")
            continue
        best = (p, d)
    if best is not None:
        p, d = best
        os.replace(p, path)
        said.insert(0, f"adopted {os.path.basename(p)}, left by a killed run at its last checkpoint "
                       f"({int(d.state['recorded']):,} grains recorded per replica"
                       + (f"; {base} had {int(current.state['recorded']):,}" if current is not None else "")
                       + ")")
    return "; ".join(said) or None
