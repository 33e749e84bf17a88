"""Whole record chunks encoded here and handed to HDF5 as they are stored.

The /records datasets use HDF5's standard pipeline: shuffle, then deflate, then
a Fletcher-32 checksum.  `encode` produces exactly what that pipeline stores for
one chunk, so `RunWriter` can write whole chunks with `write_direct_chunk`
instead of letting HDF5 run its filters.  Why: HDF5's deflate is zlib at level
1 (about 170 ns per recorded grain), while ISA-L's deflate (the `isal` package)
makes the same format, smaller, in about 40 ns; without `isal`, zlib is used
here.  Any HDF5 reader decodes the chunks with its ordinary filters: deflate is
one format whatever compressor made it.  Decoded data are identical either way
(tests/test_h5chunk.py).
"""
from __future__ import annotations

import zlib
from concurrent.futures import ThreadPoolExecutor

import numpy as np

try:  # ISA-L: the same zlib stream, several times faster (optional: zlib otherwise)
    from isal import isal_zlib as _fast_zlib
except ImportError:  # pragma: no cover - depends on the installation
    _fast_zlib = None

PIPELINE = (2, 1, 3)  # H5Z_FILTER_SHUFFLE, H5Z_FILTER_DEFLATE, H5Z_FILTER_FLETCHER32, in this order
_FLETCHER_BLOCK = 360  # 16-bit words summed between reductions (HDF5's H5_checksum_fletcher32)
_WEIGHTS = np.arange(_FLETCHER_BLOCK, 0, -1, dtype=np.uint64)
_POOLS: dict[int, ThreadPoolExecutor] = {}  # encoding threads, by count (made on first use)


def compressor_version() -> str:
    """Which deflate makes the record chunks, with its version (run files' provenance)."""
    if _fast_zlib is not None:
        import importlib.metadata
        return f"isal {importlib.metadata.version('isal')}"
    return f"zlib {zlib.ZLIB_VERSION}"


def pipeline_of(dataset) -> tuple[int, ...]:
    """The filter codes of a dataset's pipeline, in order."""
    plist = dataset.id.get_create_plist()
    return tuple(plist.get_filter(i)[0] for i in range(plist.get_nfilters()))


def fletcher32(data: bytes) -> int:
    """HDF5's Fletcher-32 of `data`, bit for bit (H5_checksum_fletcher32).

    Big-endian 16-bit words, summed in blocks of 360 words with a one's-complement
    fold after each block; an odd last byte counts as the high byte of a word.
    The sums are those of the C code in 32-bit unsigned arithmetic; within a block
    only additions happen, so summing the block at once and wrapping once is exact.
    """
    n_words = len(data) // 2
    words = np.frombuffer(data, dtype=">u2", count=n_words).astype(np.uint64)
    n_blocks = -(-n_words // _FLETCHER_BLOCK)
    padded = np.zeros(n_blocks * _FLETCHER_BLOCK, np.uint64)
    padded[:n_words] = words
    blocks = padded.reshape(n_blocks, _FLETCHER_BLOCK)
    plain = blocks.sum(axis=1)          # what each block adds to sum1
    weighted = blocks @ _WEIGHTS        # ... and to sum2, beyond n * sum1 (word i counts n - i times)
    lengths = np.full(n_blocks, _FLETCHER_BLOCK, np.int64)
    if n_blocks and n_words % _FLETCHER_BLOCK:  # the short last block: weights n .. 1, not 360 .. 361 - n
        lengths[-1] = n_words % _FLETCHER_BLOCK
        weighted[-1] -= np.uint64(_FLETCHER_BLOCK - lengths[-1]) * plain[-1]
    sum1 = sum2 = 0
    for n, a, b in zip(lengths.tolist(), plain.tolist(), weighted.tolist()):
        sum2 = (sum2 + n * sum1 + b) & 0xFFFFFFFF
        sum1 = (sum1 + a) & 0xFFFFFFFF
        sum1 = (sum1 & 0xFFFF) + (sum1 >> 16)
        sum2 = (sum2 & 0xFFFF) + (sum2 >> 16)
    if len(data) % 2:
        sum1 = (sum1 + (data[-1] << 8)) & 0xFFFFFFFF
        sum2 = (sum2 + sum1) & 0xFFFFFFFF
        sum1 = (sum1 & 0xFFFF) + (sum1 >> 16)
        sum2 = (sum2 & 0xFFFF) + (sum2 >> 16)
    sum1 = (sum1 & 0xFFFF) + (sum1 >> 16)
    sum2 = (sum2 & 0xFFFF) + (sum2 >> 16)
    return (sum2 << 16) | sum1


def shuffle(chunk: np.ndarray) -> np.ndarray:
    """HDF5's shuffle filter: byte k of every element (in C order), for k = 0 .. itemsize - 1,
    as bytes in a contiguous array, which the compressors read without a copy.  A view whose
    rows are contiguous (a block's columns, as `RunWriter` passes) is gathered in one copy."""
    if chunk.ndim == 0 or chunk.strides[-1] != chunk.dtype.itemsize:
        chunk = np.ascontiguousarray(chunk)
    planes = chunk.view(np.uint8).reshape(chunk.shape + (chunk.dtype.itemsize,))
    return np.ascontiguousarray(np.moveaxis(planes, -1, 0)).reshape(-1)


def deflate(data, level: int) -> bytes:
    """A zlib stream of `data` (the format of HDF5's deflate filter)."""
    if _fast_zlib is not None:
        return _fast_zlib.compress(data, min(level, 3))  # ISA-L has levels 0 .. 3
    return zlib.compress(data, level)


def _pack(chunk: np.ndarray, level: int) -> bytes:
    """The chunk shuffled and deflated (the filters before the checksum)."""
    return deflate(shuffle(chunk), level)


def _sealed(packed: bytes) -> bytes:
    """Packed bytes followed by their Fletcher-32 (4 bytes, little-endian)."""
    return packed + fletcher32(packed).to_bytes(4, "little")


def encode(chunk: np.ndarray, level: int) -> bytes:
    """The stored bytes of one whole chunk under PIPELINE: shuffled, deflated, and
    followed by the Fletcher-32 of the deflated bytes (4 bytes, little-endian)."""
    return _sealed(_pack(chunk, level))


def encode_all(chunks: list[np.ndarray], level: int, threads: int = 1) -> list[bytes]:
    """`encode` of every chunk, in order; with threads > 1, that many chunks at once.

    Threads pay here because the shuffle's copy (NumPy) and the deflate (ISA-L or
    zlib) release the GIL for buffers of a chunk's size; the checksums, whose loop
    holds it, are summed by the calling thread meanwhile (docs/performance.md)."""
    if threads <= 1 or len(chunks) <= 1:
        return [encode(c, level) for c in chunks]
    pool = _POOLS.get(threads)
    if pool is None:
        pool = _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="h5chunk")
    futures = [pool.submit(_pack, c, level) for c in chunks]
    return [_sealed(f.result()) for f in futures]


def verify_stored(ds, end: int, should_stop=None) -> None:
    """Check every chunk of a /records dataset that holds grains [0, end) against its stored
    Fletcher-32, on the stored bytes (`read_direct_chunk`): no inflating, so a resume of a
    4 GB file checks it in seconds rather than minutes.  Chunks of another pipeline, or
    stored with a filter skipped, are read through HDF5's filters instead.  OSError (or
    ValueError) on the first chunk that fails, as HDF5's own read would raise.  `should_stop`,
    when given, is asked before each chunk: KeyboardInterrupt if it says stop (a resume's check
    of a large file is abandoned within a chunk's time of a signal)."""
    if end <= 0:
        return
    if pipeline_of(ds) != PIPELINE or ds.chunks is None or ds.chunks[0] != ds.shape[0]:
        for start in range(0, end, 1 << 20):
            _stop(should_stop)
            ds[:, start:start + (1 << 20)]
        return
    width = ds.chunks[1]
    for start in range(0, end, width):
        _stop(should_stop)
        mask, data = ds.id.read_direct_chunk((0, start))
        if mask:
            ds[:, start:start + width]   # a filter was skipped for this chunk: let HDF5 decode it
        elif len(data) < 4 or fletcher32(data[:-4]) != int.from_bytes(data[-4:], "little"):
            raise OSError(f"record chunk at grain {start} of {ds.name} fails its Fletcher-32 checksum")


def decode(stored: bytes, dtype, shape: tuple[int, ...]) -> np.ndarray:
    """The chunk that `encode` stored: its Fletcher-32 checked (OSError if it fails), inflated
    and unshuffled, as a `shape` array of `dtype` (a run journal's chunks, read live)."""
    if len(stored) < 4 or fletcher32(stored[:-4]) != int.from_bytes(stored[-4:], "little"):
        raise OSError("a record chunk fails its Fletcher-32 checksum")
    dtype = np.dtype(dtype)
    raw = np.frombuffer(zlib.decompress(stored[:-4]), np.uint8)
    count = int(np.prod(shape, dtype=np.int64))
    if raw.size != count * dtype.itemsize:
        raise OSError(f"a record chunk holds {raw.size} bytes, not {count * dtype.itemsize}")
    planes = raw.reshape(dtype.itemsize, count)
    return np.ascontiguousarray(planes.T).reshape(-1).view(dtype).reshape(shape)


def _stop(should_stop) -> None:
    if should_stop is not None and should_stop():
        raise KeyboardInterrupt
