"""A `recorder.RunWriter` in a child process: HDF5 writing and gzip off the run's critical path.

Taichi holds the GIL while a kernel runs, so a writer thread barely runs; a
child process compresses and writes on a free core while the kernels go on.
`BackgroundWriter` is the parent's proxy, with RunWriter's interface; `serve`
is the child, which owns a real RunWriter and carries out its calls.

Protocol: the parent writes requests `(method, args)` to the child's stdin,
the child answers on its stdout; both ways a frame is an 8-byte little-endian
length and a pickle (protocol 5).  `append_records`, `update_maps` and
`checkpoint` are sent and not waited for; a checkpoint is answered, and the
parent waits for that answer before it sends the next one, so at most one
checkpoint is in flight.  Every other call waits for its answer.  A failure
in the child is answered at once as the exception itself (same class, same
one-line message); the parent raises it at its next call, and the child does
nothing more until `abandon`.

The child ignores SIGINT and SIGTERM (Ctrl-C reaches the whole process group;
the parent alone decides when to stop).  End of its input means the parent
is gone (it died, or it is done): the child closes the file as it is, never
renaming it, and exits, so a killed run leaves `NAME.partial-PID` exactly as
it does without a child.  The child also keeps the run's claim (`NAME.lock`)
open until it exits, so no other run takes NAME while the child still writes.
The child imports no Taichi (h5py and NumPy only: it starts in a fraction of
a second, while the parent starts Taichi).
"""
from __future__ import annotations

import fcntl
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
from typing import Any

from . import recorder
from .recorder import RunWriteError, RunWriter

_HEADER = struct.Struct("<Q")
_ASYNC = ("append_records", "update_maps", "checkpoint")  # sent, not waited for
_UNANSWERED = ("append_records", "update_maps")           # answered only when they fail
_PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The child imports taichi_slides from where the parent did, whatever its PYTHONPATH.
_CHILD_CODE = (f"import sys; sys.path.insert(0, {_PACKAGE_ROOT!r}); "
               "from taichi_slides.recorder_process import serve; serve()")
PIPE_BYTES = 1 << 22  # a request pipe this large takes a whole 1 MiB append without waiting
REAP_SECONDS = 60.0   # a child that has not exited this long after its input ended is killed


def _frame(obj: Any) -> bytes:
    data = pickle.dumps(obj, protocol=5)
    return _HEADER.pack(len(data)) + data


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _read_exact(fd: int, n: int) -> bytes:
    """`n` bytes from `fd`; EOFError if it ends first (the other side is gone)."""
    parts, left = [], n
    while left:
        part = os.read(fd, min(left, 1 << 20))
        if not part:
            raise EOFError
        parts.append(part)
        left -= len(part)
    return b"".join(parts)


def _read_frame(fd: int) -> Any:
    (n,) = _HEADER.unpack(_read_exact(fd, _HEADER.size))
    return pickle.loads(_read_exact(fd, n))


# --- the child ----------------------------------------------------------------

def serve() -> None:
    """The child's main loop: requests on stdin, answers on stdout (see the module doc)."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    requests, answers = 0, os.dup(1)
    os.dup2(2, 1)  # anything printed by mistake goes to stderr, not into the answers
    writer: RunWriter | None = None
    failed = False
    closed_cleanly = True
    try:
        while True:
            try:
                method, args, kwargs = _read_frame(requests)
            except EOFError:  # the parent ended (or died in the middle of a request)
                break
            if method == "abandon":
                if writer is not None:
                    writer.abandon()
                elif args:  # the file was never opened: remove the parent's empty sibling
                    _remove(args[0])
                writer = None
                _write_all(answers, _frame(("ok", method, None)))
                continue
            if failed:
                continue  # the parent has been told and will abandon
            try:
                if method == "create":
                    writer = RunWriter.create(*args, **kwargs)
                    result = None
                elif method == "reopen":
                    writer = RunWriter.reopen(*args, **kwargs)
                    result = None
                else:
                    result = getattr(writer, method)(*args, **kwargs)
                    if method == "commit":
                        writer = None  # closed and renamed
            except BaseException as exc:  # noqa: BLE001 (every failure goes to the parent)
                failed = True
                if method in ("create", "reopen"):
                    writer = None  # RunWriter removed, or leaves to abandon, its sibling
                _write_all(answers, _frame(("error", method, _portable(exc))))
                continue
            if method not in _UNANSWERED:
                _write_all(answers, _frame(("ok", method, result)))
    finally:
        closed_cleanly = _close_as_is(writer)
    if not closed_cleanly or recorder.unclosed_files():
        os._exit(0)  # HDF5 would crash at exit retrying a write that failed


def _close_as_is(writer: RunWriter | None) -> bool:
    """The parent is gone without commit or abandon: close the file where it stands and
    leave it under its temporary name, as a killed run does.  False if HDF5 could not."""
    if writer is None or writer.h5 is None or not writer.h5.id.valid:
        return True
    try:
        writer.h5.close()
        return True
    except Exception:  # noqa: BLE001 (a failed write left data HDF5 cannot flush)
        return False


def _portable(exc: BaseException) -> BaseException:
    """`exc`, if it survives pickling; else a RuntimeError with its one-line message."""
    try:
        pickle.loads(pickle.dumps(exc, protocol=5))
        return exc
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(exc).__name__}: {recorder.reason(exc)}")


def _remove(path: str) -> None:
    try:
        os.remove(path)
    except OSError:
        pass


# --- the parent -----------------------------------------------------------------

class BackgroundWriter:
    """RunWriter's interface, carried out by a child process (see the module doc).

    `hold_fd` (the run's claim on NAME) is kept open by the child until it exits.
    """

    def __init__(self, final_path: str, hold_fd: int | None = None):
        self.final_path = final_path
        self.temp_path = recorder.new_temp(final_path)  # named by this process's pid, as inline
        self._error: BaseException | None = None
        self._checkpoint_in_flight = False
        try:
            self._proc = subprocess.Popen([sys.executable, "-c", _CHILD_CODE], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, bufsize=0,
                                          pass_fds=() if hold_fd is None else (hold_fd,))
        except OSError as exc:
            _remove(self.temp_path)
            raise RunWriteError(f"cannot start the writer process ({recorder.reason(exc)}); "
                                f"{final_path} is unchanged") from None
        self._to, self._from = self._proc.stdin.fileno(), self._proc.stdout.fileno()
        try:  # room for a whole append: the run does not wait while the child compresses
            fcntl.fcntl(self._to, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except (OSError, AttributeError):
            pass  # a smaller pipe only makes the run wait for the child more often

    # --- opening (synchronous) --------------------------------------------------
    @classmethod
    def create(cls, path: str, model, run: dict[str, Any], scene: str, record_fields: tuple[str, ...],
               maps: bool, *, hold_fd: int | None = None) -> "BackgroundWriter":
        writer = cls(path, hold_fd)
        writer._open("create", path, model, run, scene, record_fields, maps)
        return writer

    @classmethod
    def reopen(cls, path: str, run: dict[str, Any], recorded: int, *,
               hold_fd: int | None = None) -> "BackgroundWriter":
        writer = cls(path, hold_fd)
        writer._open("reopen", path, run, recorded)
        return writer

    def _open(self, method: str, *args) -> None:
        try:
            self._call(method, *args, temp_path=self.temp_path, via="process")
        except BaseException:
            self.abandon()
            raise

    # --- writing ------------------------------------------------------------------
    def append_records(self, records) -> None:
        self._send("append_records", records)

    def update_maps(self, maps, sizes, grains) -> None:
        self._send("update_maps", maps, sizes, grains)

    def checkpoint(self, state, summary, transient=None) -> None:
        if self._checkpoint_in_flight:
            self._wait("checkpoint")  # at most one checkpoint unacknowledged
        self._send("checkpoint", state, summary, transient)
        self._checkpoint_in_flight = True

    def write_frames(self, frames, record, replica, grain) -> None:
        self._call("write_frames", frames, record, replica, grain)

    # --- finishing ----------------------------------------------------------------
    def commit(self, status: str) -> None:
        self._call("commit", status)
        self._reap()

    def abandon(self) -> None:
        """Drop the copy, whatever state the child is in: the file at the final path is
        untouched, the temporary file removed, the child reaped."""
        try:
            if self._proc.poll() is None:
                self._send_raw(("abandon", (self.temp_path,), {}))
                while self._next()[:2] != ("ok", "abandon"):
                    pass
        except (OSError, EOFError, RunWriteError):
            pass  # the child is gone or broken: clean up from here
        finally:
            self._reap()
            _remove(self.temp_path)

    # --- the pipe -------------------------------------------------------------------
    def _call(self, method: str, *args, **kwargs) -> Any:
        self._send(method, *args, **kwargs)
        return self._wait(method)

    def _send(self, method: str, *args, **kwargs) -> None:
        self._raise_pending()
        try:
            self._send_raw((method, args, kwargs))
        except OSError:  # the child is gone
            self._raise(self._lost())

    def _send_raw(self, request) -> None:
        _write_all(self._to, _frame(request))

    def _raise_pending(self) -> None:
        """Raise a failure the child has reported since the last call, without waiting."""
        if self._error is not None:
            self._raise(self._error)
        while select.select([self._from], [], [], 0)[0]:
            self._take(self._next())

    def _wait(self, method: str) -> Any:
        """Block until `method` is answered; raise the child's failure if it reports one."""
        if self._error is not None:
            self._raise(self._error)
        while True:
            answer = self._next()
            result = self._take(answer)
            if answer[1] == method:
                return result

    def _take(self, answer) -> Any:
        kind, method, value = answer
        if kind == "error":
            self._error = value
            self._raise(value)
        if method == "checkpoint":
            self._checkpoint_in_flight = False
        return value

    def _next(self):
        try:
            return _read_frame(self._from)
        except (EOFError, OSError):
            self._error = self._lost()
            raise self._error from None

    def _lost(self) -> RunWriteError:
        status = self._proc.poll()
        how = "ended" if status is None else f"ended with status {status}"
        return RunWriteError(f"writing {self.temp_path} failed (the writer process {how}); "
                             f"{self.final_path} is unchanged")

    @staticmethod
    def _raise(exc: BaseException):
        raise exc.with_traceback(None) from None

    def _reap(self) -> None:
        """End of input tells the child to exit; wait for it (no zombie), kill it if it hangs."""
        for pipe in (self._proc.stdin, self._proc.stdout):
            try:
                pipe.close()
            except OSError:
                pass
        try:
            self._proc.wait(timeout=REAP_SECONDS)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()

    @property
    def pid(self) -> int:
        """The child's process id (tests: that it is gone after the run)."""
        return self._proc.pid
