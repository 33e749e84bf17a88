"""Initial states and their validation.

Shapes and dtypes (the record and total layout is in `schema`)
-----------------
heights : ndarray (replicas, L, W) int32
grains  : ndarray (replicas,) int64, grains driven so far (the RNG counter)
"""
from __future__ import annotations

import numpy as np

from . import rng
from .config import ConfigError, ModelConfig
from .lattice import SLAB_SITES, sink_distance, slopes_stable

_RANDOM_INIT_TAG = 0x5EED1A7714A1


def loose_slope(config: ModelConfig) -> int:
    """The smallest critical slope: sigma_c (tadic), sigma_1 (scsm)."""
    return config.sigma_1 if config.model == "scsm" else config.sigma_c


def random_heights(config: ModelConfig, replicas: int, seed: int) -> np.ndarray:
    """Heights i.i.d. uniform in {0 .. m-1}, m = min(hc, sigma_c) (scsm: m = sigma_1), from
    the counter-based hash.

    m = hc is the plain random start (docs/MODEL.md).  When hc > sigma_c that start would hold
    slopes >= sigma_c that no rule relaxes until something lands nearby, so the
    range is capped at sigma_c (docs/MODEL.md, "Initial states").  scsm has no
    critical height: its random start is i.i.d. in {0 .. sigma_1 - 1} (docs/MODEL.md).
    """
    m = config.sigma_1 if config.model == "scsm" else min(config.hc, config.sigma_c)
    key = np.uint64(rng.finalize_py(seed ^ _RANDOM_INIT_TAG))
    out = np.empty(replicas * config.sites, np.int32)
    for a in range(0, out.size, SLAB_SITES):  # slabs: the uint64 temporaries stay small
        idx = np.arange(a, min(out.size, a + SLAB_SITES), dtype=np.uint64)
        bits = rng.finalize_np(rng.finalize_np(idx + key) ^ key)
        out[a:a + idx.size] = ((bits >> np.uint64(32)) * np.uint64(m)) >> np.uint64(32)
    return out.reshape(replicas, config.L, config.W)


def ramp_heights(config: ModelConfig, replicas: int) -> np.ndarray:
    """The stable pile h = (sigma - 1) d, d the fewest downward steps to a sink
    (`lattice.sink_distance`) and sigma the smallest critical slope (`loose_slope`: scsm's
    sigma_1, near the loose angle; tadic's sigma_c): every slope is <= sigma - 1."""
    h = (loose_slope(config) - 1) * sink_distance(config)
    return np.broadcast_to(h.astype(np.int32), (replicas, config.L, config.W)).copy()


def check_heights(heights: np.ndarray, config: ModelConfig, replicas: int) -> np.ndarray:
    """Validate a given initial state; returns it shaped (replicas, L, W) int32."""
    h = np.asarray(heights)
    if h.shape == (config.L, config.W):
        h = np.broadcast_to(h, (replicas, config.L, config.W))
    if h.shape != (replicas, config.L, config.W):
        raise ConfigError(f"heights must be shaped ({replicas}, {config.L}, {config.W}) or "
                          f"({config.L}, {config.W}), got {h.shape}")
    if not np.issubdtype(h.dtype, np.integer):
        raise ConfigError(f"heights must be integers, got dtype {h.dtype}")
    if h.size and h.min() < 0:
        raise ConfigError("heights must be >= 0")
    if h.size and h.max() >= 2**30:
        raise ConfigError("heights must be < 2**30")
    if not slopes_stable(h, config):
        name = "sigma_c" if config.model == "tadic" else "sigma_2"
        raise ConfigError(f"heights must have every slope < {name} = {config.stable_slope} "
                          "(docs/MODEL.md: each avalanche starts from a slope-stable pile)")
    return np.ascontiguousarray(h, dtype=np.int32)


def check_grains(grains, replicas: int) -> np.ndarray:
    g = np.zeros(replicas, np.int64) if grains is None else np.asarray(grains, dtype=np.int64).reshape(-1)
    if g.shape != (replicas,) or (g.size and g.min() < 0):
        raise ConfigError(f"grains must be {replicas} counts >= 0")
    return g
