"""Moved to `taichi_slides.recorder.h5chunk` (issue 33); this name stays for code that imported
it, as the very same module object."""
import sys

from .recorder import h5chunk as _moved

sys.modules[__name__] = _moved
