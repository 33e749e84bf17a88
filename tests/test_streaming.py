"""analyze streams records in chunks (analysis.TallyBuilder): its numbers equal, bit for bit,
those of the records held in memory (analysis.Pool), however the records are cut."""
import contextlib
import itertools
import io
import json

import numpy as np
import pytest

from taichi_slides import analysis as A
from taichi_slides import analyze
from taichi_slides.config import ModelConfig
from taichi_slides.recorder.reader import iter_records, read_run

from .test_analyze import synthetic_records, write_run


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("stream")
    return {"a": write_run(d / "a.h5", seed=1), "b": write_run(d / "b.h5", seed=2),
            "L16": write_run(d / "L16.h5", L=16, seed=3), "L64": write_run(d / "L64.h5", L=64, seed=4),
            "mu05": write_run(d / "mu05.h5", mu0=0.5, seed=5), "mu03": write_run(d / "mu03.h5", mu0=0.3, seed=6),
            "size_only": write_run(d / "size_only.h5", seed=7, fields=("size",)),
            "no_outflow": write_run(d / "no_outflow.h5", seed=8,
                                    fields=("duration", "size", "mass", "length", "width"))}


def output(argv, pools):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = analyze.main(argv, pools=pools)
    return rc, buf.getvalue()


CASES = {"one file": ["a"], "two seeds pooled": ["a", "b"], "three L": ["L16", "a", "L64"],
         "fss": ["--fss", "L16", "a", "L64"], "mu0-star": ["--mu0-star", "a", "mu05", "mu03"],
         "size only": ["size_only"], "no outflow": ["no_outflow"],
         "windows": ["a", "--window", "size=3:200", "--small-window", "size=1:3", "--window", "D_par=2:20"]}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("chunk", [3000, 1 << 22])
def test_streamed_json_and_table_equal_the_in_memory_ones_byte_for_byte(files, case, chunk):
    argv = [files.get(a, a) for a in CASES[case]]
    for extra in (["--json"], []):
        rc_mem, mem = output(argv + extra, analyze._Pools(in_memory=True))
        rc_str, streamed = output(argv + extra, analyze._Pools(chunk_values=chunk))
        assert rc_mem == rc_str == 0
        assert streamed == mem
        if extra:
            assert json.loads(streamed)   # the JSON parses and is not empty


def random_chunks(pool, rng):
    """(chain, records) of every chain cut at random places (stretches of 1 grain and more)."""
    per_chain = []
    for k, c in enumerate(pool.chains):
        n = next(iter(c.values())).size
        cuts = np.unique(np.concatenate([[0, n, 1, 2, 999, 1000, 1001], rng.integers(0, n, 40)]))
        cuts = cuts[(cuts >= 0) & (cuts <= n)]
        per_chain.append([(k, {f: v[a:b] for f, v in c.items()}) for a, b in zip(cuts[:-1], cuts[1:])])
    # chains interleaved, each chain's stretches in order
    return [x for row in itertools.zip_longest(*per_chain) for x in row if x is not None]


def pool_of(records, L=32):
    model = ModelConfig(L=L, mu0=0.7)
    R = next(iter(records.values())).shape[0]
    chains = tuple({f: v[k] for f, v in records.items()} for k in range(R))
    return A.Pool(model, chains, np.zeros((R, L, L), np.int32), ("x",) * R, tuple(records))


def test_tallies_from_any_cut_of_the_records_equal_those_of_the_whole_records():
    rng = np.random.default_rng(0)
    recs = synthetic_records(32, 30_017, rng, replicas=3)
    pool = pool_of(recs)
    chunks = random_chunks(pool, rng)
    t = A.tally_pool(pool.model, pool.fields, [30_017] * 3, pool.heights, pool.sources, lambda: iter(chunks))
    for name in ("duration", "size", "mass", "length", "width", "outflow"):
        a, b = pool.tally(name), t.tally(name)
        assert a.B == b.B and a.n == b.n
        for f in ("block", "value", "count"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), (name, f)
    for y in ("size", "width"):
        a, b = pool.joint(y), t.joint(y)
        assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("block", "x", "y", "count"))
    ga, gb = pool.intervals(), t.intervals()
    assert all(np.array_equal(getattr(ga, f), getattr(gb, f)) for f in ("block", "value", "count"))
    assert all(np.array_equal(x, y) for x, y in zip(pool.windows().sums, t.windows().sums))
    assert t.n_avalanches == pool.n_avalanches and t.grains == pool.grains
    assert json.dumps(A.analyze_pool(t).to_dict()) == json.dumps(A.analyze_pool(pool).to_dict())


def test_the_tallies_count_what_the_records_hold():
    rng = np.random.default_rng(1)
    recs = synthetic_records(16, 5_000, rng, replicas=2)
    pool = pool_of(recs, L=16)
    size = pool.tally("size")
    aval = recs["size"] > 0
    assert size.n == aval.sum()
    for v in (1, 2, 7):
        assert size.count[size.value == v].sum() == (recs["size"][aval] == v).sum()
    J = recs["outflow_bottom"] + recs["outflow_side"]
    gaps = pool.intervals()
    assert (gaps.value * gaps.count).sum() == sum(np.flatnonzero(j)[-1] - np.flatnonzero(j)[0] for j in J)
    assert A.spanning_fraction(pool.tally("length"), 16) == (recs["length"][aval] >= 16).mean()


def test_iter_records_streams_every_grain_once_in_order_within_bounded_stretches(files):
    d = read_run(files["a"])
    got = {0: [], 1: []}
    for r, chunk in iter_records(files["a"], ["size", "width"], chunk_values=5000):
        assert chunk["size"].size <= 16384   # one HDF5 chunk (16384 grains) per stretch at most here
        got[r].append(chunk["size"])
    for r in (0, 1):
        assert np.array_equal(np.concatenate(got[r]), d.records["size"][r])
