"""taichi_slides: B. Tadic's temporally disordered sandpile model of landslides, in Taichi."""
__version__ = "0.1.0"

from .config import ConfigError, ModelConfig  # noqa: F401
