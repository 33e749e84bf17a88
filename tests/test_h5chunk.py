"""Whole record chunks written as stored (taichi_slides.h5chunk) are what HDF5 would store.

The checksum must equal HDF5's own, bit for bit (HDF5 verifies it on every read),
and files written through the direct path must decode to exactly the records
appended, whatever the alignment of the appends, with either compressor.
"""
from __future__ import annotations

import h5py
import numpy as np
import pytest

from taichi_slides import ModelConfig, RunConfig, h5chunk, schema
from taichi_slides.recorder.layout import record_chunk, state_digest
from taichi_slides.recorder.reader import read_run
from taichi_slides.recorder.writer import RunWriter
from taichi_slides.schema import RECORD_DTYPES, RECORD_FIELDS, TOTAL_FIELDS


def stored_chunk(f, name, data, chunks, **filters):
    """The bytes HDF5 stores for the first chunk of `data` (checksum included)."""
    ds = f.create_dataset(name, data=data, chunks=chunks, fletcher32=True, **filters)
    return ds.id.read_direct_chunk((0,) * data.ndim)[1]


def test_fletcher32_equals_hdf5s_on_raw_bytes(tmp_path):
    """Lengths around the 360-word block and odd lengths; all-0xff bytes are the largest
    sums (the 32-bit wrap of the C code); random bytes."""
    rng = np.random.default_rng(3)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        lengths = [1, 2, 3, 718, 719, 720, 721, 722, 1439, 1440, 1441, 4321, 100_001]
        for k, n in enumerate(lengths):
            for fill in ("ff", "random", "zeros"):
                data = {"ff": np.full(n, 255, np.uint8), "zeros": np.zeros(n, np.uint8),
                        "random": rng.integers(0, 256, n).astype(np.uint8)}[fill]
                stored = stored_chunk(f, f"{fill}{k}", data, (n,))
                assert stored[:-4] == data.tobytes()
                assert h5chunk.fletcher32(data.tobytes()) == int.from_bytes(stored[-4:], "little"), (n, fill)


def test_fletcher32_equals_hdf5s_on_deflated_chunks(tmp_path):
    """HDF5's checksum of its own shuffled, deflated chunks (any length, odd included)."""
    rng = np.random.default_rng(4)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        for k in range(40):
            dtype = (np.int32, np.int64)[k % 2]
            n = int(rng.integers(1, 20_000))
            data = rng.integers(0, [3, 100, 2**31 - 1][k % 3], (2, n)).astype(dtype)
            stored = stored_chunk(f, f"x{k}", data, (2, n), compression="gzip", compression_opts=1,
                                  shuffle=True)
            assert h5chunk.fletcher32(stored[:-4]) == int.from_bytes(stored[-4:], "little")


@pytest.fixture(params=["isal", "zlib"])
def compressor(request, monkeypatch):
    """Both compressors: ISA-L (when installed) and zlib."""
    if request.param == "zlib":
        monkeypatch.setattr(h5chunk, "_fast_zlib", None)
    elif h5chunk._fast_zlib is None:
        pytest.skip("isal is not installed")
    return request.param


@pytest.mark.parametrize("dtype", [np.int32, np.int64])
@pytest.mark.parametrize("replicas", [1, 3])
def test_encoded_chunks_decode_to_the_data(tmp_path, compressor, dtype, replicas):
    rng = np.random.default_rng(5)
    step = 1000
    data = rng.integers(-5, 60, (replicas, 4 * step)).astype(dtype)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        ds = f.create_dataset("x", shape=(replicas, 4 * step), dtype=dtype, chunks=(replicas, step),
                              compression="gzip", compression_opts=1, shuffle=True, fletcher32=True)
        assert h5chunk.pipeline_of(ds) == h5chunk.PIPELINE
        for c0 in range(0, 4 * step, step):
            ds.id.write_direct_chunk((0, c0), h5chunk.encode(data[:, c0:c0 + step], 1))
    with h5py.File(tmp_path / "f.h5", "r") as f:  # a fresh open: HDF5 decodes and checks each chunk
        assert np.array_equal(f["x"][()], data)


def new_writer(path, replicas=2, L=8):
    model = ModelConfig(L=L, mu0=0.7)
    run = RunConfig(grains=1, replicas=replicas, seed=1).to_dict()
    return RunWriter.create(str(path), model, run, "test", RECORD_FIELDS, maps=False)


def finish(w, replicas, recorded, L=8):
    totals = {k: np.zeros(replicas, np.int64) for k in TOTAL_FIELDS}
    w.checkpoint({"heights": np.zeros((replicas, L, L), np.int32), "grains": np.full(replicas, recorded, np.int64),
                  "totals": totals, "start_totals": None, "recorded": recorded, "target": recorded,
                  "transient_done": True}, summary={})
    w.commit("complete")


def random_records(rng, replicas, n):
    return {k: rng.integers(0, 1 << (40 if np.dtype(RECORD_DTYPES[k]).itemsize == 8 else 20),
                            (replicas, n)).astype(RECORD_DTYPES[k]) for k in RECORD_FIELDS}


def test_appends_of_any_alignment_store_exactly_the_records(tmp_path, compressor, monkeypatch):
    """Appends that start and end inside chunks, span several whole chunks, or fit in one
    chunk: the file holds exactly the records, every chunk an append touched was encoded
    whole by h5chunk (a partial one padded), and none went through HDF5's filters."""
    step = record_chunk(2)
    rng = np.random.default_rng(6)
    sizes = [100, step - 100, 3 * step + 17, 5, step, 2 * step - 22, 1]
    blocks = [random_records(rng, 2, n) for n in sizes]
    encoded, filtered = [], []
    real_encode, real_setitem = h5chunk.encode, h5py.Dataset.__setitem__
    monkeypatch.setattr(h5chunk, "encode", lambda chunk, level: encoded.append(chunk.shape) or
                        real_encode(chunk, level))
    monkeypatch.setattr(h5py.Dataset, "__setitem__", lambda ds, key, value: (
        filtered.append(ds.name) if ds.name.startswith("/records") else None, real_setitem(ds, key, value))[1])
    w = new_writer(tmp_path / "run.h5")
    for b in blocks:
        w.append_records(b)
    finish(w, 2, sum(sizes))
    data = read_run(str(tmp_path / "run.h5"))
    for k in RECORD_FIELDS:
        want = np.concatenate([b[k] for b in blocks], axis=1)
        assert data.records[k].dtype == RECORD_DTYPES[k]
        assert np.array_equal(data.records[k], want), k
    # format 3: every chunk is encoded once, when it is whole (7 of them), and the partial one
    # at the end once more by the checkpoint (into the journal's slot), padded: 8 per field
    assert len(encoded) == 8 * len(RECORD_FIELDS)
    assert all(shape == (2, step) for shape in encoded)
    assert filtered == []


def test_other_pipelines_fall_back_to_hdf5s_filters(tmp_path, monkeypatch):
    """A records dataset made without shuffle (as by another version) is continued by HDF5's
    filters when the journal of a resume is folded into it."""
    step = record_chunk(1)
    path = tmp_path / "run.h5"
    first = random_records(np.random.default_rng(7), 1, step + 5)
    w = new_writer(path, replicas=1)
    w.append_records(first)
    finish(w, 1, step + 5)
    with h5py.File(path, "r+") as f:
        del f["records"]["mass"]
        f["records"].create_dataset("mass", data=first["mass"], maxshape=(1, None), chunks=(1, step),
                                    compression="gzip", fletcher32=True)
    run = RunConfig(grains=1, replicas=1, seed=1).to_dict()
    w = RunWriter.reopen(str(path), run, step + 5)
    more = random_records(np.random.default_rng(8), 1, 2 * step)
    w.append_records(more)
    finish(w, 1, 3 * step + 5)
    data = read_run(str(path))
    assert all(np.array_equal(data.records[k], np.concatenate([first[k], more[k]], axis=1)) for k in RECORD_FIELDS)
    with h5py.File(path, "r") as f:
        assert h5chunk.pipeline_of(f["records"]["mass"]) != h5chunk.PIPELINE


def test_resume_that_trims_records_then_appends_whole_chunks(tmp_path):
    """Records beyond the saved state (files before format 3) are dropped by a resume; the
    chunks of the journal replace them in the folded file."""
    step = record_chunk(2)
    rng = np.random.default_rng(8)
    first = random_records(rng, 2, 3 * step + 5)
    path = tmp_path / "run.h5"
    w = new_writer(path)
    w.append_records(first)
    finish(w, 2, 3 * step + 5)
    kept = step + 7  # the saved state says this many: the rest is dropped on resume
    d = read_run(str(path), records=False)
    with h5py.File(path, "r+") as f:   # as a format 2 file cut off between records and state
        f["state"].attrs["recorded"] = kept
        f["state"].attrs["sha256"] = state_digest({**d.state, "recorded": kept})
    run = RunConfig(grains=1, replicas=2, seed=1).to_dict()
    w = RunWriter.reopen(str(path), run, kept)
    more = random_records(rng, 2, 3 * step)
    w.append_records(more)
    want = {k: np.concatenate([first[k][:, :kept], more[k]], axis=1) for k in RECORD_FIELDS}
    finish(w, 2, kept + 3 * step)
    data = read_run(str(path))
    assert all(np.array_equal(data.records[k], want[k]) for k in RECORD_FIELDS)


def test_shuffle_of_a_view_equals_shuffle_of_its_copy():
    """RunWriter hands the encoder column blocks of the record arrays (rows contiguous,
    not the whole): the shuffle gathers them in C order, exactly as of a copy."""
    rng = np.random.default_rng(9)
    for dtype in (np.int32, np.int64):
        block = rng.integers(-(1 << 30), 1 << 30, (3, 5000)).astype(dtype)
        view = block[:, 1234:1234 + 2000]
        copy = np.ascontiguousarray(view)
        want = copy.reshape(-1).view(np.uint8).reshape(-1, copy.dtype.itemsize).T.tobytes()
        assert bytes(h5chunk.shuffle(view)) == want
        assert bytes(h5chunk.shuffle(copy)) == want
        assert h5chunk.encode(view, 1) == h5chunk.encode(copy, 1)
        strided = block[:, ::2]  # rows not contiguous: copied first
        assert bytes(h5chunk.shuffle(strided)) == bytes(h5chunk.shuffle(np.ascontiguousarray(strided)))


def test_encoding_threads_store_the_same_bytes(tmp_path, compressor):
    """Chunks encoded side by side (encode_threads = 3) are stored byte for byte as those
    encoded one at a time, in the same places."""
    step = record_chunk(2)
    rng = np.random.default_rng(10)
    blocks = [random_records(rng, 2, n) for n in (step + 50, 4 * step - 50, 7)]
    paths = []
    for threads in (1, 3):
        paths.append(tmp_path / f"run{threads}.h5")
        w = new_writer(paths[-1])
        w.encode_threads = threads
        for b in blocks:
            w.append_records(b)
        finish(w, 2, 5 * step + 7)
    with h5py.File(paths[0], "r") as one, h5py.File(paths[1], "r") as many:
        for k in RECORD_FIELDS:
            a, b = one["records"][k], many["records"][k]
            assert a.shape == b.shape == (2, 5 * step + 7)
            for c0 in range(0, 5 * step, step):
                assert a.id.read_direct_chunk((0, c0)) == b.id.read_direct_chunk((0, c0)), (k, c0)
            assert np.array_equal(a[()], np.concatenate([x[k] for x in blocks], axis=1))


def test_appending_parts_equals_appending_their_join(tmp_path):
    """The runner hands over consecutive parts (views of the kernels' buffers): chunks that
    span parts are joined, and the file is byte for byte the file of the joined blocks."""
    step = record_chunk(2)
    rng = np.random.default_rng(11)
    parts = [random_records(rng, 2, n) for n in (30, step - 30, 5, 2 * step + 1, 1, step - 6)]
    head, tail = schema.split_records(parts, step + 10)
    assert sum(p["size"].shape[1] for p in head) == step + 10
    assert np.shares_memory(tail[0]["size"], parts[3]["size"]) and len(tail) == 3  # views, no copies
    joined = {k: np.concatenate([p[k] for p in parts], axis=1) for k in RECORD_FIELDS}
    paths = [tmp_path / "parts.h5", tmp_path / "joined.h5"]
    w = new_writer(paths[0])
    w.append_records(head)
    w.append_records(tail)
    finish(w, 2, joined["size"].shape[1])
    w = new_writer(paths[1])
    w.append_records({k: v[:, :step + 10] for k, v in joined.items()})
    w.append_records({k: v[:, step + 10:] for k, v in joined.items()})
    finish(w, 2, joined["size"].shape[1])
    with h5py.File(paths[0], "r") as a, h5py.File(paths[1], "r") as b:
        for k in RECORD_FIELDS:
            assert np.array_equal(a["records"][k][()], joined[k]), k
            for c0 in range(0, joined[k].shape[1] // step * step, step):
                assert a["records"][k].id.read_direct_chunk((0, c0)) == \
                    b["records"][k].id.read_direct_chunk((0, c0)), (k, c0)


def test_an_empty_append_changes_nothing(tmp_path):
    step = record_chunk(2)
    recs = random_records(np.random.default_rng(12), 2, step + 3)
    w = new_writer(tmp_path / "run.h5")
    w.append_records(recs)
    w.append_records([])
    w.append_records({k: v[:, :0] for k, v in recs.items()})
    finish(w, 2, step + 3)
    data = read_run(str(tmp_path / "run.h5"))
    assert all(np.array_equal(data.records[k], recs[k]) for k in RECORD_FIELDS)
