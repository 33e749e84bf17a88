"""The NumPy/Python twins in `rng` equal the Taichi functions bit for bit.

The twins document the exact stream and feed the oracle and the initial
states; a difference would make the oracle disagree with the engines for a
reason that is not the model.  Keys cover 0, small values, values near 2**63
and 2**64 - 1, and random 64-bit words.
"""
import numpy as np
import taichi as ti

from taichi_slides import rng

N = 512
_rng = np.random.default_rng(2026)
EDGES = [0, 1, 2, 3, 2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**63 - 1, 2**63, 2**64 - 2, 2**64 - 1]
WORDS = [int(x) for x in _rng.integers(0, 2**64, N - len(EDGES), dtype=np.uint64)] + EDGES
SMALL = [int(x) for x in _rng.integers(0, 2**31, N)]  # replicas, grains, steps, widths
DRAWS = [int(x) for x in _rng.integers(0, 64, N)]
WIDTHS = [int(x) for x in _rng.integers(1, 65537, N)]


def taichi_values():
    keys = ti.field(ti.u64, shape=N)
    small = ti.field(ti.i64, shape=N)
    draws = ti.field(ti.i32, shape=N)
    widths = ti.field(ti.i32, shape=N)
    out = ti.field(ti.u64, shape=(6, N))
    keys.from_numpy(np.array(WORDS, np.uint64))
    small.from_numpy(np.array(SMALL, np.int64))
    draws.from_numpy(np.array(DRAWS, np.int32))
    widths.from_numpy(np.array(WIDTHS, np.int32))

    @ti.kernel
    def fill():
        for k in range(N):
            z = keys[k]
            other = keys[(k + 1) % N]
            out[0, k] = rng.finalize(z)
            out[1, k] = rng.combine(z, other)
            out[2, k] = rng.grain_key(z, ti.i32(small[k] & 0xFFFF), small[(k + 7) % N])
            out[3, k] = rng.step_key(z, small[k])
            out[4, k] = rng.site_draw(z, ti.u64(small[k]), draws[k])
            out[5, k] = ti.u64(rng.drive_column(z, widths[k]))
    fill()
    return out.to_numpy()


def test_python_twins_equal_the_taichi_functions():
    got = taichi_values()
    for k, z in enumerate(WORDS):
        other = WORDS[(k + 1) % N]
        assert int(got[0, k]) == rng.finalize_py(z)
        assert int(got[1, k]) == rng.combine_py(z, other)
        assert int(got[2, k]) == rng.grain_key_py(z, SMALL[k] & 0xFFFF, SMALL[(k + 7) % N])
        assert int(got[3, k]) == rng.step_key_py(z, SMALL[k])
        assert int(got[4, k]) == rng.site_draw_py(z, SMALL[k], DRAWS[k])
        col = int(got[5, k])
        assert col == rng.drive_column_py(z, WIDTHS[k]) and 0 <= col < WIDTHS[k]


def test_vectorised_twin_equals_the_scalar_one():
    z = np.array(WORDS, np.uint64)
    assert [int(v) for v in rng.finalize_np(z)] == [rng.finalize_py(w) for w in WORDS]
