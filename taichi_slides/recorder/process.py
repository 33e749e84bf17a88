"""A `recorder.writer.RunWriter` in a child process: HDF5 writing and gzip off the run's critical path.

Taichi holds the GIL while a kernel runs, so a writer thread barely runs; a
child process compresses and writes on a free core while the kernels go on.
`BackgroundWriter` is the parent's proxy, with RunWriter's writing interface; `serve`
is the child, which owns a real RunWriter and carries out its calls.

Protocol: the parent writes requests `(method, args)` to the child's stdin,
the child answers on its stdout; both ways a frame is a length-prefixed
pickle (protocol 5, arrays out of band: see `_send_frame`).  `append_records`,
`update_maps` and `checkpoint` are sent and not waited for; a checkpoint is answered, and the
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
import traceback
from typing import Any

import numpy as np

from .claim import new_temp
from .errors import RunWriteError, reason
from .writer import RunWriter

_HEADER = struct.Struct("<QI")  # pickle bytes, out-of-band buffers
_LENGTH = struct.Struct("<Q")
_UNANSWERED = ("append_records", "update_maps")           # answered only when they fail
_PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# The child ignores Ctrl-C and SIGTERM before anything else (its imports take a while),
# and imports taichi_slides from where the parent did, whatever its PYTHONPATH.
_CHILD_CODE = ("import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
               "signal.signal(signal.SIGTERM, signal.SIG_IGN); "
               f"import sys; sys.path.insert(0, {_PACKAGE_ROOT!r}); "
               "from taichi_slides.recorder.process import serve; serve()")
PIPE_BYTES = 1 << 21  # a request pipe this large takes a whole append (runner.FLUSH_BYTES) at once
REAP_SECONDS = 60.0   # a child that has not exited this long after its input ended is killed
WAIT_POLL = 0.1       # seconds between looks at the stop while the child checks or folds


def _send_frame(fd: int, obj: Any) -> None:
    """One frame: a header (pickle length, buffer count, buffer lengths), the pickle, then
    the arrays' bytes as they lie in memory (protocol 5 out of band: pickling 1 MiB of
    record slices in band cost the run about 3 ms)."""
    buffers: list[pickle.PickleBuffer] = []
    data = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
    views = [b.raw() for b in buffers]
    header = _HEADER.pack(len(data), len(views)) + b"".join(_LENGTH.pack(v.nbytes) for v in views)
    for part in (header + data, *views):
        _write_all(fd, part)


def _write_all(fd: int, data) -> None:
    view = memoryview(data).cast("B")
    while view:
        view = view[os.write(fd, view):]


def _read_into(fd: int, buf) -> None:
    """Fill `buf` from `fd`; EOFError if it ends first (the other side is gone)."""
    view = memoryview(buf)
    while view:
        n = os.readv(fd, [view])
        if not n:
            raise EOFError
        view = view[n:]


def _read_frame(fd: int) -> Any:
    head = bytearray(_HEADER.size)
    _read_into(fd, head)
    size, count = _HEADER.unpack(head)
    lengths = bytearray(_LENGTH.size * count)
    _read_into(fd, lengths)
    data = bytearray(size)
    _read_into(fd, data)
    buffers = [bytearray(n) for (n,) in _LENGTH.iter_unpack(lengths)]
    for buf in buffers:
        _read_into(fd, buf)
    return pickle.loads(data, buffers=buffers)


# --- the child ----------------------------------------------------------------

def serve() -> None:
    """The child's main loop: requests on stdin, answers on stdout (see the module doc)."""
    for s in (signal.SIGINT, signal.SIGTERM):  # (again, for a child started otherwise)
        signal.signal(s, signal.SIG_IGN)
    answers = os.dup(1)
    os.dup2(2, 1)  # anything printed by mistake goes to stderr, not into the answers
    child = _Child(answers)
    try:
        while True:
            child.handle(*_read_frame(0))
    except (EOFError, BrokenPipeError):  # the parent ended, or died (even within a request)
        pass
    except BaseException:  # noqa: BLE001 (a bug here: say so; the parent reports the lost child)
        traceback.print_exc()
    finally:
        child.close_as_is()
        sys.stderr.flush()
        # Always without the interpreter's teardown: the file is closed (or, after a failed
        # write, HDF5 could not close it and would crash at exit retrying: unclosed_files),
        # and the run waits for this exit, which with teardown takes about 0.1 s more.
        os._exit(0)


class _Child:
    """The child's RunWriter and what it has told the parent."""

    def __init__(self, answers: int):
        self.answers, self.writer, self.failed = answers, None, False

    def handle(self, method: str, args: tuple, kwargs: dict) -> None:
        if method == "abandon":
            if self.writer is not None:
                self.writer.abandon()
            else:  # the file was never opened (or its opening failed): remove the parent's sibling
                _remove(args[0])
            self.writer = None
            self._answer("ok", method, None)
            return
        if self.failed:
            return  # the parent has been told, and will abandon
        try:
            if method in ("create", "reopen"):
                self.writer, result = getattr(RunWriter, method)(*args, **kwargs), None
            else:
                result = getattr(self.writer, method)(*args, **kwargs)
                if method == "commit":
                    self.writer = None  # closed and renamed
        except BaseException as exc:  # noqa: BLE001 (every failure goes to the parent)
            self.failed = True
            self._answer("error", method, _portable(exc))
            return
        if method not in _UNANSWERED:
            self._answer("ok", method, result)

    def _answer(self, kind: str, method: str, value: Any) -> None:
        _send_frame(self.answers, (kind, method, value))

    def close_as_is(self) -> None:
        """The parent is gone without commit or abandon: close the file where it stands and
        leave it under its temporary name, as a killed run does."""
        if self.writer is not None:
            self.writer.close_as_is()


def _portable(exc: BaseException) -> BaseException:
    """`exc`, if it survives pickling; else a RuntimeError with its one-line message."""
    try:
        pickle.loads(pickle.dumps(exc, protocol=5))
        return exc
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(exc).__name__}: {reason(exc)}")


def _widen(fd: int) -> None:
    """Make the pipe `fd` hold PIPE_BYTES, or as much as the system allows (Linux:
    /proc/sys/fs/pipe-max-size, 1 MiB by default), so that the run hands an append over
    without waiting for the child to take it.  Elsewhere the pipe stays as it is."""
    try:
        with open("/proc/sys/fs/pipe-max-size") as fh:
            most = int(fh.read())
    except (OSError, ValueError):
        most = PIPE_BYTES
    for size in dict.fromkeys((PIPE_BYTES, min(PIPE_BYTES, most))):
        try:
            fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, size)
            return
        except (OSError, AttributeError):
            continue


def _remove(path: str) -> None:
    try:
        os.remove(path)
    except OSError:
        pass


# --- the parent -----------------------------------------------------------------

class BackgroundWriter:
    """RunWriter's writing and finishing interface, carried out by a child process (see
    the module doc).  The child starts with the object; `open_new` and `open_copy` are
    RunWriter's `create` and `reopen`, called once it runs.

    `hold_fd` (the run's claim on NAME) is kept open by the child until it exits.
    """

    def __init__(self, final_path: str, hold_fd: int | None = None):
        """Start the child; `open_new` or `open_copy` then opens the file.  (The runner starts
        it before Taichi, so that the child's imports, about 0.3 s, overlap Taichi's start.)"""
        self.final_path = final_path
        self.temp_path = new_temp(final_path)  # named by this process's pid, as inline
        self._error: BaseException | None = None
        self._checkpoint_in_flight = False
        try:
            self._proc = subprocess.Popen([sys.executable, "-c", _CHILD_CODE], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, bufsize=0,
                                          pass_fds=() if hold_fd is None else (hold_fd,))
        except OSError as exc:
            _remove(self.temp_path)
            raise RunWriteError(f"cannot start the writer process ({reason(exc)}); "
                                f"{final_path} is unchanged") from None
        self._to, self._from = self._proc.stdin.fileno(), self._proc.stdout.fileno()
        _widen(self._to)

    # --- opening (synchronous) --------------------------------------------------
    def open_new(self, model, run: dict[str, Any], scene: str, record_fields: tuple[str, ...],
                 maps: bool) -> None:
        """RunWriter.create in the child."""
        self._open("create", self.final_path, model, run, scene, record_fields, maps)

    def open_copy(self, run: dict[str, Any], recorded: int, should_stop=None) -> None:
        """RunWriter.reopen in the child; `should_stop` is asked while the child checks the file
        (KeyboardInterrupt, the child stopped and the journal removed, if it says stop)."""
        self._open("reopen", self.final_path, run, recorded, should_stop=should_stop)

    def _open(self, method: str, *args, should_stop=None) -> None:
        try:
            self._send(method, *args, temp_path=self.temp_path, via="process")
            self._wait(method, should_stop)
        except BaseException:
            self.abandon(kill=should_stop is not None and should_stop())
            raise

    # --- writing ------------------------------------------------------------------
    def append_records(self, records) -> None:
        # one contiguous array per field, so that it goes out of band in one piece (the
        # runner hands over consecutive parts, views of the kernels' buffers)
        parts = [records] if isinstance(records, dict) else records
        if not parts:
            return
        self._send("append_records", {k: np.ascontiguousarray(parts[0][k]) if len(parts) == 1
                                      else np.concatenate([p[k] for p in parts], axis=1) for k in parts[0]})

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
    def commit(self, status: str, should_stop=None) -> str | None:
        """RunWriter.commit in the child.  A stop during the fold (`should_stop`) kills the
        child: its fold's file is removed, the journal holds the last checkpoint."""
        self._send("commit", status)
        try:
            note = self._wait("commit", should_stop)
        except KeyboardInterrupt:
            self._kill()
            from .recorder.fold import fold_name
            _remove(fold_name(self.temp_path))
            self.temp_path = None   # kept: abandon must not remove it
            return (f"its last checkpoint is in the journal beside {os.path.basename(self.final_path)}, "
                    "which the next --resume folds in")
        self._reap()
        return note

    def _kill(self) -> None:
        try:
            self._proc.kill()
        except OSError:
            pass
        self._reap()

    def abandon(self, kill: bool = False) -> None:
        """Drop the journal, whatever state the child is in: the file at the final path is
        untouched, the journal removed, the child reaped (`kill`: at once, without asking it)."""
        if self.temp_path is None:
            self._reap()
            return
        if kill:
            self._kill()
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
        _send_frame(self._to, request)

    def _raise_pending(self) -> None:
        """Raise a failure the child has reported since the last call, without waiting."""
        if self._error is not None:
            self._raise(self._error)
        while select.select([self._from], [], [], 0)[0]:
            self._take(self._next())

    def _wait(self, method: str, should_stop=None) -> Any:
        """Block until `method` is answered; raise the child's failure if it reports one.
        With `should_stop`, it is asked every WAIT_POLL seconds: KeyboardInterrupt if it says stop."""
        if self._error is not None:
            self._raise(self._error)
        while True:
            if should_stop is not None:
                while not select.select([self._from], [], [], WAIT_POLL)[0]:
                    if should_stop():
                        raise KeyboardInterrupt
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
