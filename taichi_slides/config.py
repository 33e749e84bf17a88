"""Validated, frozen model configuration (docs/MODEL.md, "State and parameters").

Every value is checked here, before any Taichi field is allocated, and a bad
value raises :class:`ConfigError` with a one-line message that names the
parameter and its valid range.
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any, Mapping

from .schema import RECORD_FIELDS

BOUNDARIES = ("open", "periodic")
DISORDERS = ("site", "global")
INF = "inf"

# Heights are stored as i32.  A stable pile has h(i, j) < sigma_c * (L - i), so
# bounding sigma_c * (L + 2) keeps every height (transients included) far from
# overflow.
HEIGHT_LIMIT = 2**30
MAX_SITES = 2**26  # site indices are packed into 32 bits of the RNG counter
MAX_SIDE = 65536   # L and W, each
# The one source of the run limits and defaults (engines, command line and
# README read them from here).  What fits in memory is estimated separately,
# per run (`taichi_slides.memory`), so these bound only what the code handles.
MAX_REPLICAS = 1 << 20
MAX_BATCH = 1 << 20
DEFAULT_BATCH = 8192          # an engine made from Python (its record buffers: 48 bytes x batch x replicas)
# A run's batch (`--batch`): larger, because each kernel call costs about 0.3 ms to
# launch and about as much again while the first grains of the call run cold
# (measured: 7 to 16 % more grains/s at L = 32 with 65536 than with 8192).  A run
# caps it for many replicas (memory.engine_batch) and sizes each call to about
# 0.5 s (runner.TARGET_CALL_SECONDS), so it only bounds the calls of small lattices.
DEFAULT_RUN_BATCH = 65536
MAX_THREADS = 1024


class ConfigError(ValueError):
    """A parameter is out of range; the message is one line and names it."""


def _integer(name: str, value: Any, text: bool = False) -> int:
    """An integer, strictly: one rule for flags, config files and Python alike.

    Floats (1e3, 1000.0) and booleans are refused, as the command line refuses
    `--grains 1e3`.  `text=True` also takes an integer literal in a string, for
    the values that share a flag with a word (`--memory 5|inf`, `--transient N|auto`).
    """
    if text and isinstance(value, str):
        try:
            value = int(value.strip())
        except ValueError:
            raise ConfigError(f"{name} must be an integer, got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    return int(value)


def _in_range(name: str, value: int, low: int, high: int | None = None) -> int:
    if value < low or (high is not None and value > high):
        valid = f">= {low}" if high is None else f"in {low} .. {high}"
        raise ConfigError(f"{name} must be {valid}, got {value}")
    return value


def _choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def parse_memory(value: Any) -> int | str:
    """`inf` (the default) or an integer correlation time >= 1."""
    if value is None or (isinstance(value, str) and value.strip().lower() in ("inf", "infinity")):
        return INF
    if isinstance(value, float) and math.isinf(value) and value > 0:
        return INF
    try:
        return _in_range("memory", _integer("memory", value, text=True), 1)
    except ConfigError:
        raise ConfigError(f"memory must be an integer >= 1 or inf, got {value!r}") from None


@dataclass(frozen=True)
class ModelConfig:
    """The parameters of MODEL.md.  `W = None` means `W = L`."""

    L: int
    mu0: float
    W: int | None = None
    hc: int = 2
    sigma_c: int = 8
    boundary: str = "open"
    memory: int | str = INF
    disorder: str = "site"

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        set_("L", _in_range("L", _integer("L", self.L), 1, MAX_SIDE))
        width = self.L if self.W is None else self.W
        set_("W", _in_range("W", _integer("W", width), 1, MAX_SIDE))
        if self.L * self.W > MAX_SITES:
            raise ConfigError(f"L*W must be <= {MAX_SITES}, got {self.L * self.W}")
        # a number, strictly: `mu0 = true` or `mu0 = "0.5"` in a config file is refused
        if isinstance(self.mu0, bool) or not isinstance(self.mu0, (int, float)):
            raise ConfigError(f"mu0 must be a number in [0, 1], got {self.mu0!r}")
        mu0 = float(self.mu0)
        if not (0.0 <= mu0 <= 1.0):  # also refuses NaN
            raise ConfigError(f"mu0 must be in [0, 1], got {self.mu0!r}")
        set_("mu0", mu0)
        set_("hc", _in_range("hc", _integer("hc", self.hc), 2, HEIGHT_LIMIT))
        sigma_c = _in_range("sigma_c", _integer("sigma_c", self.sigma_c), 1)
        if sigma_c * (self.L + 2) >= HEIGHT_LIMIT:
            raise ConfigError(
                f"sigma_c must be < {HEIGHT_LIMIT // (self.L + 2)} for L={self.L} "
                f"(heights are 32-bit), got {sigma_c}")
        set_("sigma_c", sigma_c)
        set_("boundary", _choice("boundary", self.boundary, BOUNDARIES))
        set_("memory", parse_memory(self.memory))
        set_("disorder", _choice("disorder", self.disorder, DISORDERS))

    # --- derived values used by the kernels --------------------------------
    @property
    def sites(self) -> int:
        return self.L * self.W

    @property
    def memory_steps(self) -> int:
        """The correlation time as an integer; `inf` becomes a value no avalanche reaches."""
        return 2**62 if self.memory == INF else int(self.memory)

    @property
    def mu0_threshold(self) -> int:
        """Rule (i) fires iff a 32-bit uniform integer k satisfies k < threshold.

        With u = k / 2**32 this is `u < mu0`, which has probability exactly
        `threshold / 2**32`, so `mu0 = 0` never fires and `mu0 = 1` always fires.
        """
        return min(2**32, int(math.floor(self.mu0 * 2**32)))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ModelConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown model parameter {unknown[0]!r}; known: {', '.join(sorted(known))}")
        return cls(**dict(data))

    def replace(self, **changes: Any) -> "ModelConfig":
        return dataclasses.replace(self, **changes)


# --- run parameters -----------------------------------------------------------

ARCH_CHOICES = ("cpu", "gpu")
ENGINE_CHOICES = ("fast", "dense")
INIT_CHOICES = ("empty", "random")
# Where the file is written: auto (a background process when the run leaves a core
# free, see runner.writer_mode), a process, or inline in the run's own process.
WRITER_CHOICES = ("auto", "process", "inline")


def parse_transient(value: Any) -> int | str:
    """`auto` or a number of grains >= 0 driven before recording starts."""
    if isinstance(value, str) and value.strip().lower() == "auto":
        return "auto"
    try:
        return _in_range("transient", _integer("transient", value, text=True), 0)
    except ConfigError:
        raise ConfigError(f"transient must be 'auto' or an integer >= 0, got {value!r}") from None


def _parse_record(value: Any) -> tuple[str, ...] | None:
    """None (all), 'none' or [] (no tables), a comma-separated string or a list of names."""
    if value is None or value == "all":
        return None
    if value == "none":
        return ()
    if isinstance(value, str):
        value = [r.strip() for r in value.split(",") if r.strip()]
    if not isinstance(value, (list, tuple)) or not all(isinstance(r, str) for r in value):
        raise ConfigError(f"record must be all, none, or a list of {', '.join(RECORD_FIELDS)}; got {value!r}")
    for name in value:
        _choice("record", name, RECORD_FIELDS)
    return tuple(dict.fromkeys(value))


@dataclass(frozen=True)
class RunConfig:
    """How a run is carried out.  Results depend only on (model, replicas, seed, init,
    transient, grains): threads, arch, engine, batch and writer never change a record."""

    grains: int = 200_000
    transient: int | str = "auto"
    init: str = "random"          # empty | random | PATH.h5 (final state of an earlier run)
    replicas: int = 2
    seed: int = 0
    threads: int | None = None    # None: all cores
    arch: str = "cpu"
    engine: str = "fast"
    batch: int = DEFAULT_RUN_BATCH  # grains per replica per kernel call, at most
    record: tuple[str, ...] | None = None  # observables to store; None = all, () = none
    maps: bool = False            # keep the toppling map of each replica's largest avalanche
    movie: bool = False           # replay the largest of `grains` grains step by step (frames)
    writer: str = "auto"          # auto | process | inline: which process writes the file

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        set_("grains", _in_range("grains", _integer("grains", self.grains), 0))
        set_("transient", parse_transient(self.transient))
        if not isinstance(self.init, str) or not self.init:
            raise ConfigError(f"init must be empty, random or a path to an .h5 file, got {self.init!r}")
        for name in ("arch", "engine", "writer"):
            if not isinstance(getattr(self, name), str):
                raise ConfigError(f"{name} must be a string, got {getattr(self, name)!r}")
        set_("replicas", _in_range("replicas", _integer("replicas", self.replicas), 1, MAX_REPLICAS))
        set_("seed", _in_range("seed", _integer("seed", self.seed), 0, 2**64 - 1))
        if self.threads is not None:
            set_("threads", _in_range("threads", _integer("threads", self.threads), 1, MAX_THREADS))
        set_("arch", _choice("arch", self.arch, ARCH_CHOICES))
        set_("engine", _choice("engine", self.engine, ENGINE_CHOICES))
        set_("writer", _choice("writer", self.writer, WRITER_CHOICES))
        set_("batch", _in_range("batch", _integer("batch", self.batch), 1, MAX_BATCH))
        set_("record", _parse_record(self.record))
        for name in ("maps", "movie"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.movie:  # a movie stores frames: no tables, no maps
            if self.record is None:
                set_("record", ())
            elif self.record:
                raise ConfigError("record must be none for a movie run (it stores frames, not tables)")
            if self.maps:
                raise ConfigError("maps must be false for a movie run (it stores frames)")

    @property
    def recorded_fields(self) -> tuple[str, ...]:
        return RECORD_FIELDS if self.record is None else self.record

    @property
    def runs_ahead(self) -> bool:
        """Do the replicas run ahead of each other inside a kernel call (README, "Using
        the engine from Python"; docs/PERFORMANCE.md, "Two threads")?  Where each replica
        has a CPU thread of its own (2 <= replicas <= threads), with the fast engine,
        without maps (their per-grain captures would have to be held back too) and not
        for a movie."""
        threads = self.threads or os.cpu_count() or 1
        return (self.engine == "fast" and self.arch == "cpu" and not self.maps and not self.movie
                and 2 <= self.replicas <= threads)

    @property
    def init_is_file(self) -> bool:
        return self.init not in INIT_CHOICES

    def to_dict(self) -> dict[str, Any]:
        """The stored run configuration.  Without `writer`: it is kept out of the file's
        `config` (its leg notes which writer ran), so that a file's configuration, and a
        sweep point's identity, are the same whichever process wrote it."""
        d = dataclasses.asdict(self)
        d["record"] = None if self.record is None else list(self.record)
        del d["writer"]
        return d

    def replace(self, **changes: Any) -> "RunConfig":
        return dataclasses.replace(self, **changes)
