"""The layout of records and totals: names, dtypes and column indices (NumPy only).

One avalanche (the relaxation after one driven grain) gives one record and
adds to the running totals.  Everything that reads or writes them takes the
layout from here: the kernels (rows of the record buffers, compiled in with
`ti.static`), `records_from_buffers`, the HDF5 writer and reader, the analysis.  Reordering
a tuple here moves a column everywhere at once.  This module imports no
Taichi, so reading a run file does not start it.

Shapes
------
records : dict name -> ndarray (replicas, grains), dtype RECORD_DTYPES[name]
totals  : dict name -> ndarray (replicas,) int64, cumulative since the start
"""
from __future__ import annotations

import numpy as np

# --- one record per driven grain (docs/file-format.md: /records/NAME) ----
RECORD_FIELDS = ("duration",        # synchronous steps with at least one toppling
                 "size",            # distinct sites that toppled
                 "mass",            # topplings (a site toppling k times counts k)
                 "grains_moved",    # grains sent down by all topplings
                 "outflow_bottom",  # grains that left through the bottom sink
                 "outflow_side",    # ... and through the side sinks (open sides)
                 "length",          # 1 + the lowest row that toppled (0: no avalanche)
                 "width")           # most toppled sites in one row
RECORD_DTYPES = {"duration": np.int32, "size": np.int32, "mass": np.int64,
                 "grains_moved": np.int64, "outflow_bottom": np.int64,
                 "outflow_side": np.int64, "length": np.int32, "width": np.int32}

# --- what an engine measures per avalanche: the record, then two quantities
# that only feed the totals ---------------------------------------------------
AVALANCHE_FIELDS = RECORD_FIELDS + ("diffusion_topplings",  # topplings by rule (i)
                                    "slope_grains")         # grains moved by rule (ii)
AVALANCHE_INDEX = {name: k for k, name in enumerate(AVALANCHE_FIELDS)}

# --- running totals per replica (/state/totals/NAME), all int64 -------------
TOTAL_FIELDS = ("grains", "avalanches", "topplings", "diffusion_topplings", "slope_grains",
                "grains_moved", "outflow_bottom", "outflow_side", "steps")
TOTAL_INDEX = {name: k for k, name in enumerate(TOTAL_FIELDS)}
TOTAL_DTYPE = np.int64
# What each total adds per grain: an AVALANCHE_FIELDS name, or GRAIN (1 per
# grain) or AVALANCHE (1 if at least one site toppled).
GRAIN, AVALANCHE = "one per grain", "one per avalanche"
TOTAL_SOURCES = {"grains": GRAIN, "avalanches": AVALANCHE, "topplings": "mass",
                 "diffusion_topplings": "diffusion_topplings", "slope_grains": "slope_grains",
                 "grains_moved": "grains_moved", "outflow_bottom": "outflow_bottom",
                 "outflow_side": "outflow_side", "steps": "duration"}
assert tuple(TOTAL_SOURCES) == TOTAL_FIELDS
assert all(s in (GRAIN, AVALANCHE) or s in AVALANCHE_INDEX for s in TOTAL_SOURCES.values())

# --- state (/state) -----------------------------------------------------------
HEIGHT_DTYPE = np.int32   # /state/height (replicas, L, W)
GRAINS_DTYPE = np.int64   # /state/grains (replicas,): grains driven so far, the RNG counter


# The kernels write records straight into two host arrays, one per stored dtype,
# shaped (replicas, len(fields of that dtype), batch): no conversion, no copy
# through a Taichi field (docs/performance.md).
RECORD_GROUPS = {dt: tuple(n for n in RECORD_FIELDS if RECORD_DTYPES[n] is dt) for dt in (np.int32, np.int64)}
RECORD_ROW = {n: names.index(n) for names in RECORD_GROUPS.values() for n in names}


def record_buffers(replicas: int, batch: int, empty: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The (int32, int64) arrays the kernels write the records of `batch` grains into
    (zeros, or uninitialised with empty=True where every column read is written first)."""
    make = np.empty if empty else np.zeros
    return tuple(make((replicas, len(RECORD_GROUPS[dt]), batch), dt) for dt in (np.int32, np.int64))


def records_from_buffers(out32: np.ndarray, out64: np.ndarray, n: int) -> dict[str, np.ndarray]:
    """Named (replicas, n) views of the first n grains in the kernels' buffers."""
    return {name: (out32 if RECORD_DTYPES[name] is np.int32 else out64)[:, RECORD_ROW[name], :n]
            for name in RECORD_FIELDS}


def split_records(parts: list[dict[str, np.ndarray]], n: int) -> tuple[list, list]:
    """Consecutive parts cut after their first n grains: (the parts up to there, the parts
    after), as views (nothing is copied)."""
    head, tail = [], []
    for part in parts:
        k = part[RECORD_FIELDS[0]].shape[1]
        if n >= k:
            head.append(part)
        elif n <= 0:
            tail.append(part)
        else:
            head.append({name: v[:, :n] for name, v in part.items()})
            tail.append({name: v[:, n:] for name, v in part.items()})
        n -= k
    return head, tail


def totals_from_rows(rows: np.ndarray) -> dict[str, np.ndarray]:
    """Named totals from the kernels' (replicas, >= len(TOTAL_FIELDS)) int64 rows."""
    return {n: rows[:, TOTAL_INDEX[n]].astype(TOTAL_DTYPE) for n in TOTAL_FIELDS}


def totals_to_rows(totals: dict[str, np.ndarray] | None, replicas: int, stride: int) -> np.ndarray:
    """The kernels' (replicas, stride) rows from named totals (None: all zero)."""
    rows = np.zeros((replicas, stride), TOTAL_DTYPE)
    if totals is not None:
        for n in TOTAL_FIELDS:
            rows[:, TOTAL_INDEX[n]] = np.asarray(totals[n], TOTAL_DTYPE).reshape(replicas)
    return rows
