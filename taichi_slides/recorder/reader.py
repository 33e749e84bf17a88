"""The one reader of run files: `read_run` returns a `RunData`, or refuses the file in one line.

Every dataset's Fletcher-32 checksum is verified by HDF5 on read, and the state
against its SHA-256 (`layout.state_digest`); format 1 and 2 files are still read, and a run's
journal (`journal`, `NAME.partial-HOST-PID`) reads as its last complete checkpoint.
"""
from __future__ import annotations

import json
import os
import stat
from dataclasses import dataclass, field
from typing import Any, Iterator, Sequence

import h5py
import numpy as np

from .. import __version__
from ..config import ModelConfig
from ..schema import RECORD_DTYPES, RECORD_FIELDS, TOTAL_FIELDS
from .errors import RunFileError, reason
from .layout import FORMAT, MODEL_NAME, MODEL_NAMES, state_digest
from .fold import iter_journal, read_journal
from .journal import is_journal
from .live import ClosedView


@dataclass
class RunData:
    """Everything in a run file, as NumPy arrays and plain dicts.

    state: heights (replicas, L, W) int32, grains (replicas,) int64, totals and
    start_totals (None before recording began) as dicts of (replicas,) int64,
    recorded, target (grains per replica), transient_done; thresholds (replicas, L, W) int32
    for scsm with redraw = toppling (its held critical slopes).
    """

    path: str
    model: ModelConfig
    run: dict[str, Any]
    scene: str
    status: str
    attrs: dict[str, Any]
    records: dict[str, np.ndarray] = field(default_factory=dict)
    state: dict[str, Any] = field(default_factory=dict)
    transient: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    frames: dict[str, Any] = field(default_factory=dict)
    fields: tuple[str, ...] = ()       # the recorded observables (also without `records`)


def _attrs(obj) -> dict[str, Any]:
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in obj.attrs.items()}


def read_run(path: str, records: bool = True, live: bool = False) -> RunData:
    """Read a run file (records optional: state-only reads are cheap).  `live` reads a file
    a live run is writing (`recorder.live.ClosedView`: no lock, never written).

    A missing, unreadable, damaged, inconsistent or foreign file raises
    RunFileError with a one-line message, whatever HDF5 made of it.
    """
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise RunFileError(f"run file {path} does not exist") from None
    except OSError as exc:
        raise RunFileError(f"run file {path} cannot be read ({reason(exc)})") from None
    if not stat.S_ISREG(mode):  # h5py would block on a FIFO
        raise RunFileError(f"run file {path} is not a regular file")
    if is_journal(path):   # a run's journal (NAME.partial-HOST-PID): its last complete checkpoint
        return _guarded(path, lambda: read_journal(path, records))
    try:
        f = _open(path, live)
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001 (h5py: OSError, and others on damage)
        raise RunFileError(f"run file {path} is not a readable HDF5 file ({reason(exc)})") from None
    try:
        with f:
            return _read(f, path, records)
    except (RunFileError, MemoryError):
        raise
    except Exception as exc:  # noqa: BLE001 (damage shows as OSError, KeyError, RuntimeError, ...)
        raise RunFileError(f"{path} is damaged or of another format ({reason(exc)})") from None


def _guarded(path: str, read):
    try:
        return read()
    except (RunFileError, MemoryError, KeyboardInterrupt, GeneratorExit):
        raise
    except Exception as exc:  # noqa: BLE001 (a journal cut short shows as OSError, KeyError, ...)
        raise RunFileError(f"{path} is damaged or of another format ({reason(exc)})") from None


def _read(f: h5py.File, path: str, records: bool) -> RunData:
    if f.attrs.get("model") not in MODEL_NAMES.values():
        raise RunFileError(f"{path} is not a taichi_slides run file (no model={MODEL_NAME!r} attribute)")
    fmt = int(f.attrs.get("format", 0))
    if not 1 <= fmt <= FORMAT:
        raise RunFileError(f"{path} has format {fmt}; this taichi_slides ({__version__}) reads 1 .. {FORMAT}")
    config = json.loads(f.attrs["config"])
    model = ModelConfig.from_stored(config["model"])
    if f.attrs["model"] != MODEL_NAMES[model.model]:
        raise RunFileError(f"{path}: its model attribute {f.attrs['model']!r} and its config "
                           f"(model {model.model}) disagree")
    run = config["run"]
    data = RunData(path=path, model=model, run=run, scene=config.get("scene", ""),
                   status=str(f.attrs.get("status", "")), attrs=_attrs(f))
    R = int(run["replicas"])
    st = f["state"]
    state = {"heights": st["height"][()], "grains": st["grains"][()],
             "totals": {n: st["totals"][n][()] for n in TOTAL_FIELDS}, **_attrs(st)}
    if "threshold" in st:  # scsm, redraw = toppling: the held thresholds
        state["thresholds"] = st["threshold"][()]
    elif model.held_thresholds:
        raise RunFileError(f"{path} is damaged: a run of redraw = toppling without /state/threshold")
    state["recorded"] = int(state["recorded"])
    state["transient_done"] = bool(state["transient_done"])
    state["target"] = int(state.get("target", run["grains"]))
    summary = _attrs(f["summary"]) if "summary" in f else {}
    if "start_totals" in st:
        state["start_totals"] = {n: st["start_totals"][n][()] for n in TOTAL_FIELDS}
    elif fmt == 1 and "start_grains" in summary:  # format 1 kept them as /summary attributes
        state["start_totals"] = {n: np.asarray(summary[f"start_{n}"], np.int64) for n in TOTAL_FIELDS}
    else:
        state["start_totals"] = None
    summary = {k: v for k, v in summary.items() if not k.startswith("start_")}
    shapes = {"height": (state["heights"].shape, (R, model.L, model.W)),
              **({"threshold": (state["thresholds"].shape, (R, model.L, model.W))} if "thresholds" in state else {}),
              "grains": (state["grains"].shape, (R,)),
              **{f"totals/{n}": (v.shape, (R,)) for n, v in state["totals"].items()},
              **{f"start_totals/{n}": (v.shape, (R,)) for n, v in (state["start_totals"] or {}).items()}}
    for name, (got, want) in shapes.items():
        if got != want:
            raise RunFileError(f"{path} is damaged: /state/{name} is shaped {got}, not {want}")
    if fmt >= 2 and state.pop("sha256", None) != state_digest(state):
        raise RunFileError(f"{path} is damaged: its state does not match its SHA-256 checksum")
    wanted = RECORD_FIELDS if run.get("record") is None else tuple(run["record"])
    stored = tuple(f["records"]) if "records" in f else ()
    if sorted(stored) != sorted(wanted):
        raise RunFileError(f"{path} is damaged: it holds the records {', '.join(sorted(stored)) or 'none'}, "
                           f"its configuration names {', '.join(sorted(wanted)) or 'none'}")
    for name in stored:
        ds = f["records"][name]
        if ds.ndim != 2 or ds.shape[0] != R or ds.shape[1] < state["recorded"] \
                or ds.dtype != RECORD_DTYPES[name]:
            raise RunFileError(f"{path} is damaged: /records/{name} is {ds.shape} {ds.dtype}, not "
                               f"({R}, >= {state['recorded']}) {np.dtype(RECORD_DTYPES[name])}")
    data.state = state
    data.summary = summary
    data.fields = stored
    if "transient" in f:
        data.transient = {**_attrs(f["transient"]), **{k: f["transient"][k][()] for k in f["transient"]}}
    if "maps" in f:
        data.maps = {k: f["maps"][k][()] for k in f["maps"]}
    if "frames" in f:
        data.frames = {**_attrs(f["frames"]), **{k: f["frames"][k][()] for k in f["frames"]}}
        data.frames["record"] = json.loads(data.frames["record"])
    if records:
        data.records = {k: f["records"][k][()] for k in stored}
    return data



CHUNK_VALUES = 1 << 22   # record values per field in one chunk of `iter_records` (32 MiB of int64)


def _open(path: str, live: bool) -> h5py.File:
    return h5py.File(ClosedView(path), "r") if live else h5py.File(path, "r")


def iter_records(path: str, fields: Sequence[str], chunk_values: int = CHUNK_VALUES,
                 grains: int | None = None, live: bool = False) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """The records of `fields` in stretches of grains: (replica, {name: values}) in driving
    order within each replica, all replicas of one stretch before the next.

    At most about `chunk_values` values per field are in memory at once, so a file of any
    length streams in bounded memory.  `grains` (default: the state's `recorded`) is where
    the records end.  Damage shows as RunFileError in one line, as in `read_run`; `live` as there.
    """
    if is_journal(path):
        try:
            yield from iter_journal(path, fields, chunk_values, grains)
        except (RunFileError, MemoryError, GeneratorExit):
            raise
        except Exception as exc:  # noqa: BLE001
            raise RunFileError(f"{path} is damaged or of another format ({reason(exc)})") from None
        return
    try:
        with _open(path, live) as f:
            recs = f["records"]
            R = int(f["state"]["grains"].shape[0])
            n = int(f["state"].attrs["recorded"]) if grains is None else int(grains)
            for name in fields:
                if recs[name].shape[1] < n:
                    raise RunFileError(f"{path} is damaged: /records/{name} holds fewer than {n} grains")
            step = max(1, chunk_values // max(R, 1))
            chunks = recs[fields[0]].chunks if fields else None
            if chunks:   # whole HDF5 chunks per stretch: each is decompressed once
                step = max(chunks[1], step // chunks[1] * chunks[1])
            for a in range(0, n, step):
                b = min(n, a + step)
                block = {name: recs[name][:, a:b] for name in fields}
                for r in range(R):
                    yield r, {name: v[r] for name, v in block.items()}
    except (RunFileError, MemoryError, GeneratorExit):
        raise
    except Exception as exc:  # noqa: BLE001 (damage shows as OSError, KeyError, RuntimeError, ...)
        raise RunFileError(f"{path} is damaged or of another format ({reason(exc)})") from None
