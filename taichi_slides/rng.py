"""Counter-based random numbers: every draw is a hash of its keys.

A draw is identified by (seed, replica, grain, step, site, draw index).  The
value is the SplitMix64 finaliser chained over those keys, so it does not
depend on thread count, engine, batch split or resume: results are a pure
function of (config, seed).  `ti.random` is never used (its state is per
thread).

The Taichi functions and their NumPy twins below must agree bit for bit;
`tests/test_rng.py` checks that.
"""

import numpy as np
import taichi as ti

_M1 = 0xBF58476D1CE4E5B9
_M2 = 0x94D049BB133111EB
_GOLDEN = 0x9E3779B97F4A7C15
DRIVE_TAG = 0xD1B54A32D192ED03     # key of the driving column draw of a grain
GLOBAL_SITE = 0xFFFFFFFF           # site key of the shared draw of `disorder = global`
_DRAW_MUL = 0xD6E8FEB86659FD93     # odd constant separating the draw index from the site
_MASK = (1 << 64) - 1


@ti.func
def finalize(z: ti.u64) -> ti.u64:
    z = (z ^ (z >> ti.u64(30))) * ti.u64(_M1)
    z = (z ^ (z >> ti.u64(27))) * ti.u64(_M2)
    return z ^ (z >> ti.u64(31))


@ti.func
def combine(h: ti.u64, key: ti.u64) -> ti.u64:
    """Absorb one 64-bit key into the running hash."""
    return finalize(h ^ finalize(key + ti.u64(_GOLDEN)))


@ti.func
def grain_key(seed: ti.u64, replica: ti.i32, grain: ti.i64) -> ti.u64:
    return combine(combine(finalize(seed), ti.u64(replica)), ti.u64(grain))


@ti.func
def step_key(grain_k: ti.u64, step: ti.i64) -> ti.u64:
    return combine(grain_k, ti.u64(step))


@ti.func
def site_draw(step_k: ti.u64, site: ti.u64, draw: ti.i32) -> ti.u64:
    """64 random bits for draw number `draw` of `site` in one step.

    One finaliser round (the hot path): step_k is already a full hash, and
    distinct (site, draw) give distinct finaliser inputs.
    """
    return finalize(step_k + site * ti.u64(_GOLDEN) + ti.u64(draw) * ti.u64(_DRAW_MUL))


@ti.func
def drive_column(grain_k: ti.u64, width: ti.i32) -> ti.i32:
    """Uniform column in 0 .. width-1 (multiply-shift; bias below width / 2**32).

    Uses the low 32 bits: with the high bits, a compile-time width of 1 let
    Taichi 1.7.4 fold `(h >> 32) * 1 >> 32` into an invalid 64-bit shift.
    """
    low = combine(grain_k, ti.u64(DRIVE_TAG)) & ti.u64(0xFFFFFFFF)
    return ti.i32((low * ti.u64(width)) >> ti.u64(32))


# --- NumPy twins (tests, and documentation of the exact stream) -------------

def finalize_py(z: int) -> int:
    z &= _MASK
    z = ((z ^ (z >> 30)) * _M1) & _MASK
    z = ((z ^ (z >> 27)) * _M2) & _MASK
    return z ^ (z >> 31)


def combine_py(h: int, key: int) -> int:
    return finalize_py(h ^ finalize_py(key + _GOLDEN))


def grain_key_py(seed: int, replica: int, grain: int) -> int:
    return combine_py(combine_py(finalize_py(seed), replica), grain)


def step_key_py(grain_k: int, step: int) -> int:
    return combine_py(grain_k, step)


def site_draw_py(step_k: int, site: int, draw: int) -> int:
    return finalize_py(step_k + site * _GOLDEN + draw * _DRAW_MUL)


def drive_column_py(grain_k: int, width: int) -> int:
    low = combine_py(grain_k, DRIVE_TAG) & 0xFFFFFFFF
    return (low * width) >> 32


def finalize_np(z: np.ndarray) -> np.ndarray:
    """Vectorised `finalize` for statistical tests of the stream."""
    z = np.asarray(z, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(_M1)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(_M2)
    return z ^ (z >> np.uint64(31))
