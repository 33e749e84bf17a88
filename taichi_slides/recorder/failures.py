"""Failed writes as one line, and an exit that does not crash: the writer's failure plumbing.

HDF5 reports some failed writes only while h5py frees an object, where nothing can be
raised, and retries a file it could not close when the interpreter exits, crashing it.
`writing` turns every failure of a writer method into one RunWriteError; `unclosed_files`
names the files a program must not leave to the interpreter's exit.
"""
from __future__ import annotations

import functools
import sys

from .errors import RunFileError, RunWriteError, reason


def writing(method):
    """Turns any failure of a write (disk full, size limit, I/O error) into one RunWriteError."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        _watch_h5py_deallocs()
        try:
            result = method(self, *args, **kwargs)
            if not _DEALLOC_FAILURES:
                return result
            message = _DEALLOC_FAILURES[0]
        except (RunWriteError, RunFileError, MemoryError):
            raise
        except Exception as exc:  # noqa: BLE001 (h5py raises OSError, RuntimeError, ...)
            message = reason(exc)
        self._detach()  # before the traceback's HDF5 objects are freed (each flushes)
        # raised outside the handler: no traceback keeps HDF5 objects of the failed file alive
        raise RunWriteError(f"writing {self.temp_path} failed ({message}); {self.final_path} is unchanged")
    return wrapper


UNCLOSED: list[str] = []


def unclosed_files() -> list[str]:
    """Files HDF5 could not close after a failed write (their data is dropped).

    HDF5 would try again when the interpreter exits, and crash; a program
    that sees any should end with `os._exit` once it has said what failed.
    """
    return list(UNCLOSED)


_DEALLOC_FAILURES: list[str] = []


def _watch_h5py_deallocs() -> None:
    """Catch the writes that fail while h5py frees an object (a dataset's cached chunks
    are flushed then).  h5py can only print those, with a traceback through both hooks;
    here they are noted instead, and the writer's next call reports the first one in
    one line (`writing`)."""
    if getattr(sys.unraisablehook, "taichi_slides", False):
        return

    def noted(exc_type, exc, tb) -> bool:
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        if exc_type is RuntimeError and tb is not None and "h5py" in tb.tb_frame.f_code.co_filename:
            _DEALLOC_FAILURES.append(reason(exc) if exc is not None else "HDF5 write failed")
            return True
        return False

    old_unraisable, old_except = sys.unraisablehook, sys.excepthook

    def unraisable(info):
        if not noted(info.exc_type, info.exc_value, info.exc_traceback):
            old_unraisable(info)

    def excepthook(exc_type, exc, tb):
        if not noted(exc_type, exc, tb):
            old_except(exc_type, exc, tb)
    unraisable.taichi_slides = True
    sys.unraisablehook, sys.excepthook = unraisable, excepthook
