"""The errors of the run-file reader and writer, and the one line that says why an OS call failed."""
from __future__ import annotations

import os
import re

from ..config import ConfigError


class RunFileError(ConfigError):
    """A run file is missing, unreadable, damaged or incompatible (a one-line message)."""


class RunWriteError(Exception):
    """Writing a run file failed (disk full, file size limit, I/O error); the old file is unchanged."""


def reason(exc: BaseException) -> str:
    """One line saying why an OS or HDF5 call failed ("No space left on device", ...)."""
    code = getattr(exc, "errno", None)
    text = str(exc)
    if code is None:
        found = re.search(r"errno = (\d+)", text)
        code = int(found.group(1)) if found else None
    if code:
        return os.strerror(code)
    lines = text.strip().strip("'\"").splitlines()
    return (lines[0][:200] if lines else "") or exc.__class__.__name__

