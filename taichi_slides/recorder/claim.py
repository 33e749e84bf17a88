"""The claim on an output name, and the private sibling a run writes through.

A run never writes into an existing file in place: it writes a sibling
`NAME.partial-PID` (a copy of the old file, for a resume) and renames it over
NAME only when the run completes or is interrupted cleanly.  A run that fails
leaves NAME as it was.  While it runs it holds `NAME.lock` (an flock, which
the kernel drops when the process dies), so a second run on NAME is refused.
"""
from __future__ import annotations

import errno as errno_codes
import fcntl
import os
import platform
import re
import stat

from .errors import RunFileError, RunWriteError, reason

CLAIM_SUFFIX = ".lock"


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
    problem = folder_problem(target)
    if problem:
        raise RunFileError(f"--out: {problem}")
    return target


def folder_problem(path: str) -> str | None:
    """Why the folder of an output `path` cannot take it ("directory D does not exist" or "...
    is not writable"), or None: one check for run files and pictures."""
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        return f"directory {parent} does not exist"
    if not os.access(parent, os.W_OK):
        return f"directory {parent} is not writable"
    return None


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


def host_name() -> str:
    """This host's name as partials carry it: no '/' and no whitespace."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", platform.node()) or "host"


# NAME.partial-HOST-PID[.K] (format 3: a journal), NAME.partial-PID[.K] (before: HDF5)
PARTIAL_RE = r"\.partial-(?:(?P<host>.+)-)?(?P<pid>\d+)(?:\.\d+)?"


def parse_partial(base: str, name: str) -> tuple[str | None, int] | None:
    """(host or None, pid) of `name` if it is a partial of the file named `base`, else None."""
    m = re.fullmatch(re.escape(base) + PARTIAL_RE, name)
    return None if m is None else (m.group("host"), int(m.group("pid")))


def new_temp(path: str) -> str:
    """A fresh sibling `NAME.partial-HOST-PID`, created exclusively: the file of a killed run
    that had the same pid is never overwritten, on this host or another sharing the folder."""
    for k in range(1000):
        temp = f"{path}.partial-{host_name()}-{os.getpid()}" + (f".{k}" if k else "")
        try:
            os.close(os.open(temp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
            return temp
        except FileExistsError:
            continue
        except OSError as exc:  # no space, no inodes, a read-only file system, ...
            raise RunWriteError(f"cannot create {temp} ({reason(exc)}); {path} is unchanged") from None
    raise RunWriteError(f"cannot create a temporary file beside {path}")

