"""The layout of a run file: its names, format version, chunking and the state's checksum.

Layout (format 3; also in README.md, "The HDF5 file"):

    /                attrs: model="tadic-landslide", format, taichi_slides_version,
                     config (resolved configuration of the first leg, JSON), scene,
                     seed (a decimal string: seeds go up to 2**64-1), created,
                     versions (JSON: python, taichi, numpy, h5py, hdf5,
                     record_deflate: the compressor of the record chunks), legs (JSON: one
                     entry per invocation, the first and each resume: when, how
                     many grains, threads, arch, engine, batch, writer), status
                     ("running" | "interrupted" | "complete")
    /records/NAME    (replicas, grains) integer, one per recorded observable, in
                     driving order; chunked, gzip-compressed, grows along axis 1
    /state/height    (replicas, L, W) int32 after the last recorded grain
    /state/grains    (replicas,) int64 grains driven so far (the RNG counter)
    /state/totals/N  (replicas,) int64 running totals (topplings, outflow, ...)
    /state/start_totals/N  (replicas,) int64 the totals when recording began
                     (absent while the transient runs)
    /state           attrs: recorded (grains recorded per replica), target (grains
                     per replica the run aims at), transient_done, sha256 (of all
                     of the above)
    /transient       mean_height, mean_outflow per block; attrs policy, block, grains, settled
    /maps            count (replicas, L, W), size, grain: largest avalanche per replica
    /frames          count, toppling (steps, L, W); attrs replica, grain, record (movie runs)
    /summary         attrs (scalars only): grains_recorded, avalanches, mean_outflow,
                     mean_height, wall_seconds, topplings_per_second, ...

Nothing per replica is kept in an attribute (HDF5 limits those to 64 KiB).
Every dataset carries HDF5's Fletcher-32 checksum and the metadata its own
(file format v110), and the state its SHA-256: the reader refuses a file whose
bytes changed.

A run never writes into an existing file in place (`claim`, `writer`).
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import json
import platform
from typing import Any

import h5py
import numpy as np

from . import h5chunk
from ..schema import TOTAL_FIELDS

MODEL_NAME = "tadic-landslide"
# The root `model` attribute names the model of the file (a file without `model` in its
# config is tadic): ModelConfig.model -> attribute.
MODEL_NAMES = {"tadic": MODEL_NAME, "scsm": "scsm-landslide"}
# 2: checksums, start totals as datasets, target; 3: the file is folded from a run's journal
# (`journal`) and never written in place, so it holds no records past its state and its
# partials are journals.  Files of formats 1 and 2 (and their HDF5 partials) are still read.
FORMAT = 3
LIBVER = ("v110", "v110")  # checksummed metadata, no 64 KiB limit on attributes; HDF5 >= 1.10 reads it
# Records: gzip level 1 with shuffle, chosen by measurement (docs/PERFORMANCE.md):
# about 40 % cheaper to write than level 4, files about 15 % larger, and any HDF5
# reader decodes it (lzf was a little faster but is an h5py-only filter).
RECORD_GZIP_LEVEL = 1
CHUNK_VALUES = 1 << 21  # values per chunk (16 MiB of int64): far below HDF5's 4 GiB chunk limit
STATE_CHUNK_BYTES = 1 << 22


def record_chunk(replicas: int) -> int:
    """Grains per chunk of the /records datasets (the runner appends whole chunks)."""
    return max(1, min(16384, CHUNK_VALUES // replicas))



def state_digest(state: dict[str, Any]) -> str:
    """SHA-256 of everything a resume continues from (fixed dtypes and order)."""
    h = hashlib.sha256()
    # the array's own buffer, not a bytes copy of it (4 bytes per site at L = 8192: 256 MiB)
    h.update(np.ascontiguousarray(state["heights"], "<i4").reshape(-1).view(np.uint8).data)
    if state.get("thresholds") is not None:  # held thresholds (files without them hash as before)
        h.update(np.ascontiguousarray(state["thresholds"], "<i4").reshape(-1).view(np.uint8).data)
    h.update(np.ascontiguousarray(state["grains"], "<i8").tobytes())
    for group in ("totals", "start_totals"):
        for name in TOTAL_FIELDS if state[group] is not None else ():
            h.update(np.ascontiguousarray(state[group][name], "<i8").tobytes())
    h.update(json.dumps([int(state["recorded"]), int(state["target"]), bool(state["transient_done"]),
                         state["start_totals"] is not None]).encode())
    return h.hexdigest()



def library_versions() -> dict[str, str]:
    # Taichi's version from its package metadata: importing taichi here would
    # start it in every reader (render, sweep, figure scripts).
    return {"python": platform.python_version(), "taichi": importlib.metadata.version("taichi"),
            "numpy": np.__version__, "h5py": h5py.__version__, "hdf5": h5py.version.hdf5_version,
            "record_deflate": h5chunk.compressor_version()}

