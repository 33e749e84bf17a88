"""The one HDF5 writer and the one reader of run files.

Layout (format 1; also in README.md):

    /                attrs: model="tadic-landslide", format, taichi_slides_version,
                     config (resolved configuration of the first leg, JSON), scene,
                     seed (a decimal string: seeds go up to 2**64-1), created,
                     versions (JSON: python, taichi, numpy, h5py), legs (JSON: one
                     entry per invocation, the first and each resume: when, how
                     many grains, threads, arch, engine, batch), status
                     ("running" | "interrupted" | "complete")
    /records/NAME    (replicas, grains) integer, one per recorded observable, in
                     driving order; chunked, gzip-compressed, grows along axis 1
    /state/height    (replicas, L, W) int32 after the last recorded grain
    /state/grains    (replicas,) int64 grains driven so far (the RNG counter)
    /state/totals/N  (replicas,) int64 running totals (topplings, outflow, ...)
    /state           attrs: recorded (grains recorded per replica), transient_done
    /transient       mean_height, mean_outflow per block; attrs policy, block, grains, settled
    /maps            count (replicas, L, W), size, grain: largest avalanche per replica
    /frames          count, toppling (steps, L, W); attrs replica, grain, record (movie runs)
    /summary         attrs: grains_recorded, avalanches, mean_outflow, mean_height,
                     wall_seconds, topplings_per_second, ...

A run never writes into an existing file in place: it writes a sibling
`NAME.partial-PID` (a copy of the old file, for a resume) and renames it over
NAME only when the run completes or is interrupted cleanly.  A run that fails
leaves NAME as it was.
"""
from __future__ import annotations

import datetime
import importlib.metadata
import json
import os
import platform
import shutil
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np

from . import __version__
from .config import ConfigError, ModelConfig
from .schema import RECORD_DTYPES, TOTAL_FIELDS

MODEL_NAME = "tadic-landslide"
FORMAT = 1
CHUNK_VALUES = 1 << 21  # values per chunk (16 MiB of int64): far below HDF5's 4 GiB chunk limit


class RunFileError(ConfigError):
    """A run file is missing, unreadable or incompatible (a one-line message)."""


def library_versions() -> dict[str, str]:
    # Taichi's version from its package metadata: importing taichi here would
    # start it in every reader (render, sweep, figure scripts).
    return {"python": platform.python_version(), "taichi": importlib.metadata.version("taichi"),
            "numpy": np.__version__, "h5py": h5py.__version__}


@dataclass
class RunData:
    """Everything in a run file, as NumPy arrays and plain dicts."""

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


def _attrs(obj) -> dict[str, Any]:
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in obj.attrs.items()}


def read_run(path: str, records: bool = True) -> RunData:
    """Read a run file (records optional: state-only reads are cheap)."""
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise RunFileError(f"run file {path} does not exist") from None
    except OSError as exc:
        raise RunFileError(f"run file {path} is not a readable HDF5 file ({exc.__class__.__name__})") from None
    with f:
        if f.attrs.get("model") != MODEL_NAME:
            raise RunFileError(f"{path} is not a taichi_slides run file (no model={MODEL_NAME!r} attribute)")
        try:
            config = json.loads(f.attrs["config"])
            model = ModelConfig.from_dict(config["model"])
            data = RunData(path=path, model=model, run=config["run"], scene=config.get("scene", ""),
                           status=str(f.attrs.get("status", "")), attrs=_attrs(f))
            st = f["state"]
            data.state = {"heights": st["height"][()], "grains": st["grains"][()],
                          "totals": {n: st["totals"][n][()] for n in TOTAL_FIELDS},
                          **_attrs(st)}
            if "transient" in f:
                data.transient = {**_attrs(f["transient"]),
                                  **{k: f["transient"][k][()] for k in f["transient"]}}
            if "summary" in f:
                data.summary = _attrs(f["summary"])
            if "maps" in f:
                data.maps = {k: f["maps"][k][()] for k in f["maps"]}
            if "frames" in f:
                data.frames = {**_attrs(f["frames"]), **{k: f["frames"][k][()] for k in f["frames"]}}
                data.frames["record"] = json.loads(data.frames["record"])
            if records and "records" in f:
                data.records = {k: f["records"][k][()] for k in f["records"]}
        except (KeyError, ValueError, TypeError, OSError) as exc:
            raise RunFileError(f"{path} is incomplete, damaged or of another format ({exc})") from None
    return data


def _leg(run: dict[str, Any], resume: bool) -> dict[str, Any]:
    """Provenance of one invocation (the first, or a resume): how it ran, not what it computes."""
    return {"started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "resume": resume, "taichi_slides_version": __version__, "host": platform.node(),
            **{k: run[k] for k in ("grains", "threads", "arch", "engine", "batch")}}


class RunWriter:
    """Writes one run file through a private sibling, renamed into place by `commit`."""

    def __init__(self, final_path: str, temp_path: str, h5: h5py.File):
        self.final_path, self.temp_path, self.h5 = final_path, temp_path, h5

    # --- opening --------------------------------------------------------------
    @staticmethod
    def _temp_for(path: str) -> str:
        return f"{path}.partial-{os.getpid()}"

    @classmethod
    def create(cls, path: str, model: ModelConfig, run: dict[str, Any], scene: str,
               record_fields: tuple[str, ...], maps: bool) -> "RunWriter":
        temp = cls._temp_for(path)
        h5 = h5py.File(temp, "w")
        h5.attrs["model"] = MODEL_NAME
        h5.attrs["format"] = FORMAT
        h5.attrs["taichi_slides_version"] = __version__
        h5.attrs["config"] = json.dumps({"model": model.to_dict(), "run": run, "scene": scene})
        h5.attrs["scene"] = scene
        h5.attrs["seed"] = str(run["seed"])  # may exceed int64
        h5.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        h5.attrs["versions"] = json.dumps(library_versions())
        h5.attrs["status"] = "running"
        h5.attrs["legs"] = json.dumps([_leg(run, resume=False)])
        R = run["replicas"]
        rec = h5.create_group("records")
        for name in record_fields:
            rec.create_dataset(name, shape=(R, 0), maxshape=(R, None), dtype=RECORD_DTYPES[name],
                               chunks=(R, max(1, min(16384, CHUNK_VALUES // R))),
                               compression="gzip", compression_opts=4, shuffle=True)
        st = h5.create_group("state")
        st.create_dataset("height", shape=(R, model.L, model.W), dtype=np.int32)
        st.create_dataset("grains", shape=(R,), dtype=np.int64)
        tot = st.create_group("totals")
        for name in TOTAL_FIELDS:
            tot.create_dataset(name, shape=(R,), dtype=np.int64)
        st.attrs["recorded"] = 0
        st.attrs["transient_done"] = False
        h5.create_group("summary")
        if maps:
            g = h5.create_group("maps")
            g.create_dataset("count", shape=(R, model.L, model.W), dtype=np.int32,
                             compression="gzip", compression_opts=4)
            g.create_dataset("size", data=np.zeros(R, np.int64))
            g.create_dataset("grain", data=np.full(R, -1, np.int64))
        return cls(path, temp, h5)

    @classmethod
    def reopen(cls, path: str, run: dict[str, Any]) -> "RunWriter":
        """Continue an existing run file (for --resume), through a copy.

        Records beyond the saved state (a run killed between writing a batch's
        records and its state) are dropped, so the file continues exactly.
        """
        temp = cls._temp_for(path)
        shutil.copy2(path, temp)
        h5 = h5py.File(temp, "r+")
        try:
            h5.attrs["status"] = "running"
            recorded = int(h5["state"].attrs["recorded"])
            for name, ds in h5["records"].items():
                if ds.shape[1] > recorded:
                    ds.resize(recorded, axis=1)
                for start in range(0, recorded, 1 << 20):  # every chunk must still decompress
                    ds[:, start:start + (1 << 20)]
        except (OSError, KeyError) as exc:
            h5.close()
            os.remove(temp)
            raise RunFileError(f"{path} is damaged (cut off while writing?): {exc}") from None
        legs = json.loads(h5.attrs.get("legs", "[]"))
        h5.attrs["legs"] = json.dumps(legs + [_leg(run, resume=True)])
        return cls(path, temp, h5)

    # --- writing --------------------------------------------------------------
    def append_records(self, records: dict[str, np.ndarray]) -> None:
        for name, ds in self.h5["records"].items():
            block = records[name]
            start = ds.shape[1]
            ds.resize(start + block.shape[1], axis=1)
            ds[:, start:] = block

    def write_state(self, heights: np.ndarray, grains: np.ndarray, totals: dict[str, np.ndarray],
                    recorded: int, transient_done: bool) -> None:
        st = self.h5["state"]
        st["height"][...] = heights
        st["grains"][...] = grains
        for name in TOTAL_FIELDS:
            st["totals"][name][...] = totals[name]
        st.attrs["recorded"] = int(recorded)
        st.attrs["transient_done"] = bool(transient_done)

    def write_transient(self, info: dict[str, Any]) -> None:
        if "transient" in self.h5:
            del self.h5["transient"]
        g = self.h5.create_group("transient")
        for k, v in info.items():
            if isinstance(v, (list, np.ndarray)):
                g.create_dataset(k, data=np.asarray(v))
            else:
                g.attrs[k] = v

    def update_maps(self, maps: np.ndarray, sizes: np.ndarray, grains: np.ndarray) -> None:
        """Keep, per replica, the larger of the stored and the new largest avalanche."""
        g = self.h5["maps"]
        better = sizes > g["size"][()]
        if better.any():
            count = g["count"][()]
            count[better] = maps[better]
            g["count"][...] = count
            g["size"][...] = np.where(better, sizes, g["size"][()])
            g["grain"][...] = np.where(better, grains, g["grain"][()])

    def write_frames(self, frames, record: dict[str, int], replica: int, grain: int) -> None:
        """One avalanche, step by step: counts so far and the sites toppling in each step."""
        g = self.h5.create_group("frames")
        count = np.stack([c for c, _ in frames]).astype(np.int32)
        toppling = np.stack([a for _, a in frames]).astype(np.uint8)
        g.create_dataset("count", data=count, compression="gzip", compression_opts=4)
        g.create_dataset("toppling", data=toppling, compression="gzip", compression_opts=4)
        g.attrs.update(replica=replica, grain=grain, record=json.dumps(record))

    def write_summary(self, summary: dict[str, Any]) -> None:
        for k, v in summary.items():
            self.h5["summary"].attrs[k] = v

    def flush(self) -> None:
        self.h5.flush()

    # --- finishing ------------------------------------------------------------
    def commit(self, status: str) -> None:
        """Close the file with `status` and move it into place (atomic rename)."""
        self.h5.attrs["status"] = status
        self.h5.close()
        os.replace(self.temp_path, self.final_path)

    def abandon(self) -> None:
        """Drop the private copy; the file at the final path is untouched."""
        try:
            self.h5.close()
        finally:
            if os.path.exists(self.temp_path):
                os.remove(self.temp_path)
