"""Moved to `taichi_slides.recorder.process` (issue 33); this name stays for code that imported
it, as the very same module object."""
import sys

from .recorder import process as _moved

sys.modules[__name__] = _moved
