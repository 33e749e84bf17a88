"""Initial states and their validation.

Shapes and dtypes (the record and total layout is in `schema`)
-----------------
heights : ndarray (replicas, L, W) int32
grains  : ndarray (replicas,) int64, grains driven so far (the RNG counter)
thresholds : ndarray (replicas, L, W) int32, each site's critical slope, sigma_1 or sigma_2
          (scsm with redraw = toppling only: `ModelConfig.held_thresholds`)
"""
from __future__ import annotations

import math

import numpy as np

from . import rng
from .config import ConfigError, ModelConfig
from .lattice import SLAB_SITES, build_neighbours, sink_distance, slopes_stable

_RANDOM_INIT_TAG = 0x5EED1A7714A1
# Held thresholds (redraw = toppling): the start's key of replica r is
# combine(combine(finalize(seed), r), START_THRESHOLD_TAG).  Grain keys absorb a grain index
# < 2**63 in that place, so no grain's draw uses it.  Site x's first threshold is draw 0 of x
# under that key; the start's unrecorded relaxation (`relax_start`) uses the step keys
# step_key(start_key, t) with the draws of an avalanche's step (0: threshold, 1: tie coin).
START_THRESHOLD_TAG = 0xF0C0_5A1E_0000_0001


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


def check_ramp_slope(config: ModelConfig, slope: float) -> None:
    """A ramp `ramp:S` must keep every slope (at most ceil(S)) below the stable slope."""
    if math.ceil(slope) >= config.stable_slope:
        name = "sigma_c" if config.model == "tadic" else "sigma_2"
        raise ConfigError(f"init ramp:S needs S <= {config.stable_slope - 1} (every slope < {name} = "
                          f"{config.stable_slope}), got {slope:g}")


def ramp_heights(config: ModelConfig, replicas: int, slope: float | None = None) -> np.ndarray:
    """The stable pile h = (sigma - 1) d, d the fewest downward steps to a sink
    (`lattice.sink_distance`) and sigma the smallest critical slope (`loose_slope`: scsm's
    sigma_1, near the loose angle; tadic's sigma_c): every slope is <= sigma - 1.

    slope: the ramp `ramp:S` instead, h = floor(S d): its larger downward slope is about S
    (every slope <= ceil(S)), refused unless every slope stays below the stable slope
    (sigma_c, scsm's sigma_2); where it is steeper than a site's threshold, held thresholds
    relax it before the first grain (`relax_start`)."""
    d = sink_distance(config)
    if slope is None:
        h = (loose_slope(config) - 1) * d
    else:
        check_ramp_slope(config, slope)
        h = np.floor(slope * d).astype(np.int64)
    return np.broadcast_to(h.astype(np.int32), (replicas, config.L, config.W)).copy()


def per_replica(name: str, values, config: ModelConfig, replicas: int) -> np.ndarray:
    """A per-site array of every replica, (replicas, L, W); one lattice (L, W) is given to all."""
    a = np.asarray(values)
    if a.shape == (config.L, config.W):
        a = np.broadcast_to(a, (replicas, config.L, config.W))
    if a.shape != (replicas, config.L, config.W):
        raise ConfigError(f"{name} must be shaped ({replicas}, {config.L}, {config.W}) or "
                          f"({config.L}, {config.W}), got {a.shape}")
    return a


def check_heights(heights: np.ndarray, config: ModelConfig, replicas: int) -> np.ndarray:
    """Validate a given initial state; returns it shaped (replicas, L, W) int32."""
    h = per_replica("heights", heights, config, replicas)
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


# --- held thresholds (scsm, redraw = toppling; docs/MODEL.md, "When the critical slope is redrawn")

def start_key(seed: int, replica: int) -> int:
    """The key of replica r's start: its first thresholds and the start's relaxation."""
    return rng.combine_py(rng.combine_py(rng.finalize_py(seed), replica), START_THRESHOLD_TAG)


def _loose_draws(key: int, sites: np.ndarray, draw: int, threshold: int) -> np.ndarray:
    """Draw `draw` of each site under step key `key`: True where u < p (the loose slope)."""
    with np.errstate(over="ignore"):
        z = np.uint64(key) + sites.astype(np.uint64) * np.uint64(rng._GOLDEN) + \
            np.uint64((draw * rng._DRAW_MUL) & rng._MASK)
    return (rng.finalize_np(z) >> np.uint64(32)).astype(np.int64) < threshold


def _coins_left(key: int, sites: np.ndarray) -> np.ndarray:
    """The tie coin (draw 1) of each site under step key `key`: True for left."""
    with np.errstate(over="ignore"):
        z = np.uint64(key) + sites.astype(np.uint64) * np.uint64(rng._GOLDEN) + np.uint64(rng._DRAW_MUL)
    return (rng.finalize_np(z) >> np.uint64(63)) == 0


def start_thresholds(config: ModelConfig, replicas: int, seed: int) -> np.ndarray:
    """Every site's first threshold: sigma_1 with probability p, else sigma_2 (draw 0 of the
    site under `start_key`); (replicas, L, W) int32."""
    sites = np.arange(config.sites, dtype=np.int64)
    out = np.empty((replicas, config.sites), np.int32)
    for r in range(replicas):
        loose = _loose_draws(start_key(seed, r), sites, 0, config.p_threshold)
        out[r] = np.where(loose, config.sigma_1, config.sigma_2)
    return out.reshape(replicas, config.L, config.W)


def check_thresholds(thresholds, config: ModelConfig, replicas: int) -> np.ndarray:
    """Validate given thresholds; returns them shaped (replicas, L, W) int32."""
    t = per_replica("thresholds", thresholds, config, replicas)
    if not np.issubdtype(t.dtype, np.integer) or not np.isin(t, (config.sigma_1, config.sigma_2)).all():
        raise ConfigError(f"thresholds must each be sigma_1 = {config.sigma_1} or sigma_2 = {config.sigma_2}")
    return np.ascontiguousarray(t, dtype=np.int32)


# A start that is still unstable after this many synchronous steps is refused (a slope-stable
# start under sigma_2 relaxes in far fewer: each step moves grains down by one row).
MAX_RELAX_STEPS = 1 << 24


def relax_start(heights: np.ndarray, thresholds: np.ndarray, config: ModelConfig,
                seed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Relax a start that is unstable under its held thresholds (some slope >= theta(x)) by
    the rule itself (`rules.topple_held`), unrecorded, as docs/MODEL.md asks: every site
    is a candidate; in each synchronous step every site whose larger downward slope (a sink
    reads 0) is >= its threshold moves one grain down the steeper slope (a tie: its coin)
    and draws its next threshold.  Keys: `start_key`, step t: step_key(start_key, t).
    Returns (heights, thresholds, steps), new arrays; a stable start comes back unchanged.
    Both engines start from what this returns, so they agree from the first grain."""
    nb = build_neighbours(config)
    n = config.sites
    h_all = np.array(heights, np.int64).reshape(-1, n)
    t_all = np.array(thresholds, np.int64).reshape(-1, n)
    most = 0
    for r in range(h_all.shape[0]):
        h, theta = h_all[r], t_all[r]
        key = start_key(seed, r)
        for t in range(MAX_RELAX_STEPS + 1):
            padded = np.append(h, 0)  # index n: a sink, height 0
            left = padded[np.where(nb.down_left < 0, n, nb.down_left)]
            right = padded[np.where(nb.down_right < 0, n, nb.down_right)]
            top = np.flatnonzero(np.maximum(h - left, h - right) >= theta)
            if top.size == 0:
                break
            if t == MAX_RELAX_STEPS:
                raise ConfigError(f"the start is still unstable after {MAX_RELAX_STEPS} steps of relaxation")
            step_k = rng.step_key_py(key, t)
            go_left = left[top] < right[top]
            tie = left[top] == right[top]
            go_left[tie] = _coins_left(step_k, top[tie])
            target = np.where(go_left, nb.down_left[top], nb.down_right[top])
            np.subtract.at(h, top, 1)
            into = target >= 0  # grains sent into a sink leave the lattice
            np.add.at(h, target[into], 1)
            theta[top] = np.where(_loose_draws(step_k, top, 0, config.p_threshold),
                                  config.sigma_1, config.sigma_2)
            most = max(most, t + 1)
    shape = (h_all.shape[0], config.L, config.W)
    return h_all.astype(np.int32).reshape(shape), t_all.astype(np.int32).reshape(shape), most
