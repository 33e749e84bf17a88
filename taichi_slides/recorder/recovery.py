"""After a run was killed with no chance to clean up (SIGKILL, power loss): its
`NAME.partial-HOST-PID` (a journal; `NAME.partial-PID`, HDF5, before format 3) holds the
newest consistent data, up to its last checkpoint.

`recover_partial` (what `simulate --resume` calls first) adopts the newest such file
of a dead process when it reads back whole and is further on than NAME, removes one of
the same run that is no further on (it holds nothing NAME lacks), and sets aside
(renames, never deletes) one that is damaged.  A partial of this host is dead when its
pid is; one of another host when nobody holds the claim on NAME.
"""
from __future__ import annotations

import json
import os
import re

import h5py

from .h5chunk import verify_stored
from .claim import claimed_by, parse_partial
from .errors import RunFileError, reason
from .fold import fold, verify_journal
from .journal import NoCheckpoint, is_journal
from .live import SUPERBLOCK_FLAGS, ClosedView, closed_superblock, lookup3, partial_alive, partials
from .reader import read_run


def clear_open_for_write(path: str) -> bool:
    """Clear the "open for write" flag that a writer killed outright (SIGKILL, power loss) leaves
    in the superblock, as `h5clear -s` does, so that HDF5 opens the file again; True if it was
    set and is now cleared.

    Only for a dead process's partial that is being adopted: its data up to the last
    checkpoint were flushed, and what came after is checked (metadata checksums, Fletcher-32
    on records) and trimmed by the resume.  The superblock (`live.closed_superblock`, what a
    live reader sees in memory) is written only where its own checksum verifies."""
    try:
        with open(path, "r+b") as f:
            head = f.read(64)
            closed = closed_superblock(head)
            n = len(closed) - 4
            if not closed or not head[SUPERBLOCK_FLAGS] or \
                    lookup3(head[:n]) != int.from_bytes(head[n:n + 4], "little"):
                return False
            f.seek(0)
            f.write(closed)
            f.flush()
            os.fsync(f.fileno())
    except OSError:
        return False
    return True


def _progress(d) -> tuple:
    st = d.state
    return (bool(st["transient_done"]), int(st["recorded"]), int(st["grains"].sum()))


def _same_run(a, b) -> bool:
    return a.model == b.model and json.dumps(a.run, sort_keys=True, default=str) == \
        json.dumps(b.run, sort_keys=True, default=str)


def verify_records(path: str, recorded: int, live: bool = False) -> None:
    """Check every record chunk up to `recorded` against its Fletcher-32 (`h5chunk.verify_stored`);
    RunFileError if any fails.  live: through `live.ClosedView` (a file a killed writer left
    marked open)."""
    try:
        with h5py.File(ClosedView(path), "r") if live else h5py.File(path, "r") as f:
            for ds in f["records"].values():
                verify_stored(ds, recorded)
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
    """Adopt, remove or set aside the partials that dead runs left beside `path`; one line
    saying what was done, or None when there were none.

    A journal (format 3) with no complete checkpoint holds nothing (its run was killed in its
    first seconds) and is removed; the newest one further on than `path` is folded into it
    (`fold`, under a name of its own, renamed over `path`).  The HDF5 partials of older
    versions are read through `live.ClosedView` (a writer killed outright leaves its file marked
    open, and HDF5 refuses it), and only the one adopted is written: its flag cleared.
    A partial of another host counts as dead when no run holds the claim on `path`."""
    claimed = claimed_by(path) is not None
    said = _remove_dead_folds(path)
    found = [p for p, host, pid in partials(path) if not partial_alive(host, pid, claimed)]
    if not found:
        return "; ".join(said) or None
    try:
        current = read_run(path, records=False) if os.path.lexists(path) else None
    except RunFileError:
        current = None   # the resume itself will refuse it in one line
    base = os.path.basename(path)
    best = None
    for p in sorted(found, key=os.path.getmtime, reverse=True):
        name = os.path.basename(p)
        journal = is_journal(p)
        try:
            try:
                d = read_run(p, records=False, live=True)
            except NoCheckpoint:
                os.remove(p)
                said.append(f"removed {name} (its run was killed before its first checkpoint)")
                continue
            ref, ref_name = (best[1], os.path.basename(best[0])) if best is not None else (current, base)
            if ref is not None and not _same_run(d, ref):
                said.append(f"left {name} alone (a different run than {ref_name})")
                continue
            if ref is not None and _progress(d) <= _progress(ref):
                # the same run, no further on: it holds nothing the newer file lacks (records and
                # state are a function of the configuration and seed), so it goes; kept, every
                # fault in a resume's first seconds would leave a whole copy of a growing file
                os.remove(p)
                said.append(f"removed {name} (a killed run's copy, no further than {ref_name})")
                continue
            if best is not None:   # further on than the newer one adopted: keep it, renamed
                said.append(f"set aside {name} as {os.path.basename(_aside(p, 'stale'))} (older than "
                            f"{ref_name}, yet further on)")
                continue
            if journal:
                verify_journal(p)
            else:
                verify_records(p, int(d.state["recorded"]), live=True)
        except RunFileError as exc:
            said.append(f"set aside the damaged {name} as {os.path.basename(_aside(p, 'damaged'))} ({exc})")
            continue
        best = (p, d)
    if best is not None and not is_journal(best[0]):
        p, d = best
        clear_open_for_write(p)   # its writer died with it open (an inline writer's SIGKILL)
        try:
            read_run(p, records=False)   # it must open as it is now, before it replaces `path`
        except RunFileError as exc:
            said.append(f"set aside the damaged {os.path.basename(p)} as "
                        f"{os.path.basename(_aside(p, 'damaged'))} ({exc})")
            best = None
    if best is not None:
        p, d = best
        if is_journal(p):
            try:
                fold(p, path, "interrupted")
            except RunFileError as exc:
                said.append(f"set aside the damaged {os.path.basename(p)} as "
                            f"{os.path.basename(_aside(p, 'damaged'))} ({exc})")
                return "; ".join(said) or None
            os.remove(p)
        else:
            os.replace(p, path)
        said.insert(0, f"adopted {os.path.basename(p)}, left by a killed run at its last checkpoint "
                       f"({int(d.state['recorded']):,} grains recorded per replica"
                       + (f"; {base} had {int(current.state['recorded']):,}" if current is not None else "")
                       + ")")
    return "; ".join(said) or None


def _remove_dead_folds(path: str) -> list[str]:
    """A fold cut off (NAME.fold-HOST-PID of a dead process) left NAME and its journal whole:
    the half-made file holds nothing else, and goes."""
    folder, base = os.path.split(os.path.abspath(path))
    said = []
    for name in os.listdir(folder):
        parsed = parse_partial(base, name.replace(".fold-", ".partial-", 1)) if ".fold-" in name else None
        if parsed is not None and not partial_alive(*parsed, claimed_by(path) is not None):
            try:
                os.remove(os.path.join(folder, name))
                said.append(f"removed {name} (a fold cut off; {base} and its journal are whole)")
            except OSError:
                pass
    return said
