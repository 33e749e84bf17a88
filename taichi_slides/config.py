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
# docs read them from here).  What fits in memory is estimated separately,
# per run (`taichi_slides.memory`), so these bound only what the code handles.
MAX_REPLICAS = 1 << 20
MAX_BATCH = 1 << 20
MAX_CHECKPOINT_SECONDS = 3600.0  # --checkpoint: a kill loses at most this much work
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


MODELS = ("tadic", "scsm")
# Each model's own parameters, and their defaults (used when not given).  A parameter of
# the other model, given explicitly, is refused (docs/MODEL.md, "A second model").
MODEL_PARAMETERS = {"tadic": ("mu0", "hc", "sigma_c"), "scsm": ("sigma_1", "sigma_2", "p", "redraw")}
DEFAULT_HC, DEFAULT_SIGMA_C = 2, 8
DEFAULT_SIGMA_1, DEFAULT_SIGMA_2, DEFAULT_P = 2, 4, 0.5
# scsm: when a site's critical slope is redrawn (docs/MODEL.md, "When the critical slope is
# redrawn"): every step (`step`, the first rule), or only when the site topples (`toppling`,
# Oslo type: the threshold is part of the state).  A stored model without the key (files and
# sweep points made before it existed) reads as `step` (`ModelConfig.from_stored`); a model
# given by a user without it gets the default.
REDRAWS = ("toppling", "step")
DEFAULT_REDRAW = "toppling"
LEGACY_REDRAW = "step"


def _probability(name: str, value: Any) -> float:
    # a number, strictly: `mu0 = true` or `mu0 = "0.5"` in a config file is refused
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name} must be a number in [0, 1], got {value!r}")
    if not (0.0 <= float(value) <= 1.0):  # also refuses NaN
        raise ConfigError(f"{name} must be in [0, 1], got {value!r}")
    return float(value)


def _threshold(q: float) -> int:
    """The 32-bit draw threshold of a probability q: an event of probability q happens iff
    a uniform integer k in 0 .. 2**32 - 1 satisfies k < threshold.  With u = k / 2**32 this
    is `u < q`, of probability exactly threshold / 2**32: q = 0 never, q = 1 always."""
    return min(2**32, int(math.floor(q * 2**32)))


@dataclass(frozen=True)
class ModelConfig:
    """The parameters of MODEL.md.  `W = None` means `W = L`.

    model: "tadic" (the paper's model: mu0, hc, sigma_c) or "scsm" (the stochastic
    critical-slope model: sigma_1, sigma_2, p).  The parameters of the other model are
    None: given explicitly they are refused; unset, the chosen model's take their defaults
    (tadic's mu0 has none: it must be given)."""

    L: int
    mu0: float | None = None
    W: int | None = None
    hc: int | None = None
    sigma_c: int | None = None
    boundary: str = "open"
    memory: int | str = INF
    disorder: str = "site"
    model: str = "tadic"
    sigma_1: int | None = None
    sigma_2: int | None = None
    p: float | None = None
    redraw: str | None = None

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        set_("L", _in_range("L", _integer("L", self.L), 1, MAX_SIDE))
        width = self.L if self.W is None else self.W
        set_("W", _in_range("W", _integer("W", width), 1, MAX_SIDE))
        if self.L * self.W > MAX_SITES:
            raise ConfigError(f"L*W must be <= {MAX_SITES}, got {self.L * self.W}")
        set_("model", _choice("model", self.model, MODELS))
        other = MODEL_PARAMETERS["scsm" if self.model == "tadic" else "tadic"]
        for name in other:
            if getattr(self, name) is not None:
                raise ConfigError(f"{name} does not apply to model {self.model} (its parameters: "
                                  f"{', '.join(MODEL_PARAMETERS[self.model])})")
        if self.model == "tadic":
            if self.mu0 is None:
                raise ConfigError("mu0 must be given for model tadic (a number in [0, 1])")
            set_("mu0", _probability("mu0", self.mu0))
            set_("hc", _in_range("hc", _integer("hc", DEFAULT_HC if self.hc is None else self.hc),
                                 2, HEIGHT_LIMIT))
            set_("sigma_c", self._slope("sigma_c", DEFAULT_SIGMA_C if self.sigma_c is None else self.sigma_c, 1))
        else:
            sigma_1 = self._slope("sigma_1", DEFAULT_SIGMA_1 if self.sigma_1 is None else self.sigma_1, 1)
            sigma_2 = _integer("sigma_2", DEFAULT_SIGMA_2 if self.sigma_2 is None else self.sigma_2)
            if sigma_2 <= sigma_1:
                raise ConfigError(f"sigma_2 must be > sigma_1 = {sigma_1}, got {sigma_2}")
            set_("sigma_1", sigma_1)
            set_("sigma_2", self._slope("sigma_2", sigma_2, sigma_1 + 1))
            set_("p", _probability("p", DEFAULT_P if self.p is None else self.p))
            set_("redraw", _choice("redraw", DEFAULT_REDRAW if self.redraw is None else self.redraw, REDRAWS))
        set_("boundary", _choice("boundary", self.boundary, BOUNDARIES))
        set_("memory", parse_memory(self.memory))
        set_("disorder", _choice("disorder", self.disorder, DISORDERS))
        if self.held_thresholds:
            # a threshold changes only when its site topples, so a site that cannot topple stays
            # unable until it is affected: no memory window, and no shared draw
            if self.memory != INF:
                raise ConfigError(f"memory must be inf with redraw = toppling (a site keeps its threshold "
                                  f"until it topples), got {self.memory}")
            if self.disorder != "site":
                raise ConfigError(f"disorder must be site with redraw = toppling (each site draws its own "
                                  f"threshold), got {self.disorder}")

    def _slope(self, name: str, value: Any, low: int) -> int:
        """A critical slope: an integer >= low, and small enough for 32-bit heights.  A stable
        pile has h(i, j) < slope * (L - i), so bounding slope * (L + 2) keeps every height
        (transients included) far from overflow."""
        value = _in_range(name, _integer(name, value), low)
        if value * (self.L + 2) >= HEIGHT_LIMIT:
            raise ConfigError(f"{name} must be < {HEIGHT_LIMIT // (self.L + 2)} for L={self.L} "
                              f"(heights are 32-bit), got {value}")
        return value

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
        """Rule (i) fires iff a 32-bit uniform integer k satisfies k < threshold (`_threshold`):
        `u < mu0`, so `mu0 = 0` never fires and `mu0 = 1` always fires.  (tadic only)"""
        return _threshold(self.mu0)

    @property
    def p_threshold(self) -> int:
        """scsm: the loose slope is chosen iff a 32-bit uniform k satisfies k < threshold,
        computed as `mu0_threshold` is: `u < p`, so p = 0 never and p = 1 always."""
        return _threshold(self.p)

    @property
    def held_thresholds(self) -> bool:
        """scsm with redraw = toppling: each site holds its critical slope until it topples
        (the thresholds are part of the state)."""
        return self.model == "scsm" and self.redraw == "toppling"

    @property
    def stable_slope(self) -> int:
        """After every avalanche all slopes are below this: sigma_c (tadic), sigma_2 (scsm)."""
        return self.sigma_c if self.model == "tadic" else self.sigma_2

    @property
    def label(self) -> str:
        """The model's parameters in one short line (plot titles)."""
        if self.model == "tadic":
            return f"mu0={self.mu0}"
        return f"scsm sigma_1={self.sigma_1} sigma_2={self.sigma_2} p={self.p} redraw={self.redraw}"

    def to_dict(self) -> dict[str, Any]:
        """The stored model configuration: the model and its own parameters only (the other
        model's, None here, are left out, as a file of the other model never had them).
        `redraw = step` is left out too: a model stored without the key reads as step
        (`from_stored`), so files and sweep hashes of the first rule are what they were."""
        d = {k: v for k, v in dataclasses.asdict(self).items() if v is not None}
        if d.get("redraw") == LEGACY_REDRAW:
            del d["redraw"]
        return d

    @classmethod
    def from_stored(cls, data: Mapping[str, Any]) -> "ModelConfig":
        """A model as a run file or a sweep index stored it (`to_dict`): scsm without `redraw`
        is the first rule, `step` (made before the key existed, or stored as step)."""
        data = dict(data)
        if data.get("model") == "scsm" and "redraw" not in data:
            data["redraw"] = LEGACY_REDRAW
        return cls.from_dict(data)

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
INIT_CHOICES = ("empty", "random", "ramp")
# `ramp:S`: the ramp at slope S (a number >= 0) instead of the loose one: h = floor(S d), so that
# the larger downward slope is about S; a start near a pile's steady slope shortens its fill.
RAMP_PREFIX = "ramp:"


def ramp_slope(init: str) -> float | None:
    """S of an init `ramp:S` (ConfigError if S is not a number >= 0), else None."""
    if not init.startswith(RAMP_PREFIX):
        return None
    text = init[len(RAMP_PREFIX):]
    try:
        slope = float(text)
    except ValueError:
        raise ConfigError(f"init ramp:S needs a slope S >= 0, got {text!r}") from None
    if not (math.isfinite(slope) and slope >= 0):
        raise ConfigError(f"init ramp:S needs a slope S >= 0, got {text!r}")
    return slope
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
    init: str = "random"          # empty | random | ramp | ramp:S | PATH.h5 (final state of an earlier run)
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
    checkpoint: float | None = None  # least seconds between checkpoints (None: runner.FLUSH_SECONDS)

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        set_("grains", _in_range("grains", _integer("grains", self.grains), 0))
        set_("transient", parse_transient(self.transient))
        if not isinstance(self.init, str) or not self.init:
            raise ConfigError(f"init must be empty, random, ramp, ramp:S or a path to an .h5 file, got {self.init!r}")
        ramp_slope(self.init)  # a bad S is refused here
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
        if self.checkpoint is not None:
            c = self.checkpoint
            if isinstance(c, bool) or not isinstance(c, (int, float)) or not 0.1 <= c <= MAX_CHECKPOINT_SECONDS:
                raise ConfigError(f"checkpoint must be seconds in 0.1 .. {MAX_CHECKPOINT_SECONDS:g}, got {c!r}")
            set_("checkpoint", float(c))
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
        """Do the replicas run ahead of each other inside a kernel call (docs/api.md;
        docs/performance.md, "Two threads")?  Where each replica
        has a CPU thread of its own (2 <= replicas <= threads), with the fast engine,
        without maps (their per-grain captures would have to be held back too) and not
        for a movie."""
        threads = self.threads or os.cpu_count() or 1
        return (self.engine == "fast" and self.arch == "cpu" and not self.maps and not self.movie
                and 2 <= self.replicas <= threads)

    @property
    def init_is_file(self) -> bool:
        return self.init not in INIT_CHOICES and ramp_slope(self.init) is None

    def to_dict(self) -> dict[str, Any]:
        """The stored run configuration.  Without `writer` and `checkpoint`: they are kept out of the file's
        `config` (its leg notes which writer ran), so that a file's configuration, and a
        sweep point's identity, are the same whichever process wrote it."""
        d = dataclasses.asdict(self)
        d["record"] = None if self.record is None else list(self.record)
        del d["writer"], d["checkpoint"]
        return d

    def replace(self, **changes: Any) -> "RunConfig":
        return dataclasses.replace(self, **changes)
