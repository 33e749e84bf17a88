"""taichi_slides: B. Tadic's temporally disordered sandpile model of landslides, in Taichi."""
import os as _os

# Taichi prints a banner on import; the version goes into every run file instead.
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")

__version__ = "0.1.0"

from .config import ConfigError, ModelConfig, RunConfig  # noqa: E402,F401
