"""Command line: `python -m taichi_slides.simulate [--scene NAME] [flags]`.

Settings are layered: built-in defaults < scene < --config FILE.toml < flags.
Every check happens before any work starts; bad input prints one line and
exits with status 2.  A run that cannot write its file prints one line and
exits with status 1, its earlier file untouched.  See `--help` and docs/cli.md.
"""
from __future__ import annotations

import argparse
import os
import stat
import sys
try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib
from typing import Any

from . import memory
from .config import (ARCH_CHOICES, BOUNDARIES, DEFAULT_HC, DEFAULT_P, DEFAULT_REDRAW, DEFAULT_RUN_BATCH,
                     DEFAULT_SIGMA_1, DEFAULT_SIGMA_2, DEFAULT_SIGMA_C, DISORDERS, ENGINE_CHOICES, MODEL_PARAMETERS,
                     MODELS, REDRAWS, WRITER_CHOICES, ConfigError, ModelConfig, RunConfig, ramp_slope)
from .recorder.recovery import recover_partial
from .recorder.claim import check_output, claimed_by
from .recorder.errors import RunFileError, RunWriteError, reason
from .recorder.failures import unclosed_files
from .recorder.reader import read_run
from .replay import NothingToReplay, SearchInterrupted
from .runner import Plan, RunStopped, execute, initial_state
from .runtime import RuntimeSetupError
from .scenes import DEFAULTS, SCENES, get_scene
from .state import check_ramp_slope

MODEL_KEYS = ("L", "width", "mu0", "hc", "sigma_c", "boundary", "memory", "disorder", "model", "sigma_1",
              "sigma_2", "p", "redraw")
RUN_KEYS = ("grains", "transient", "init", "replicas", "seed", "threads", "arch", "engine",
            "batch", "record", "maps", "movie", "writer", "checkpoint")
OTHER_KEYS = ("out",)
# What --resume may change: how the run is carried out, never what it computes.
RESUME_FREE_KEYS = ("grains", "threads", "arch", "engine", "batch", "writer", "checkpoint")
EXIT_BAD_INPUT = 2
EXIT_WRITE_FAILED = 1  # the run started and could not write its file (disk full, ...)


class UsageError(Exception):
    """Bad input: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise UsageError(message)


def add_model_flags(p: argparse.ArgumentParser):
    """The model flags (MODEL.md); simulate and render share them."""
    m = p.add_argument_group("model (MODEL.md)")
    m.add_argument("--L", type=int, help=f"rows (default {DEFAULTS['L']})")
    m.add_argument("--width", type=int, help="columns W (default L)")
    m.add_argument("--model", choices=MODELS,
                   help=f"tadic (the paper's model) or scsm (stochastic critical slope; default {ModelConfig.model})")
    m.add_argument("--mu0", type=float, help=f"tadic: toppling threshold, 0 <= mu0 <= 1 (default {DEFAULTS['mu0']})")
    m.add_argument("--hc", type=int, help=f"tadic: critical height of rule (i), >= 2 (default {DEFAULT_HC})")
    m.add_argument("--sigma-c", dest="sigma_c", type=int,
                   help=f"tadic: critical slope of rule (ii), >= 1 (default {DEFAULT_SIGMA_C})")
    m.add_argument("--sigma-1", dest="sigma_1", type=int,
                   help=f"scsm: the loose critical slope, >= 1 (default {DEFAULT_SIGMA_1})")
    m.add_argument("--sigma-2", dest="sigma_2", type=int,
                   help=f"scsm: the firm critical slope, > sigma_1 (default {DEFAULT_SIGMA_2})")
    m.add_argument("--p", type=float, help=f"scsm: probability of the loose slope, in [0, 1] (default {DEFAULT_P})")
    m.add_argument("--redraw", choices=REDRAWS,
                   help=f"scsm: redraw a site's critical slope when it topples (Oslo type, held thresholds) "
                        f"or every step (default {DEFAULT_REDRAW})")
    m.add_argument("--boundary", choices=BOUNDARIES, help=f"transverse boundary (default {ModelConfig.boundary})")
    m.add_argument("--memory", help=f"correlation time t_c: an integer >= 1 or inf (default {ModelConfig.memory})")
    m.add_argument("--disorder", choices=DISORDERS, help="random numbers per site or per step")
    return m


def add_start_flags(p: argparse.ArgumentParser):
    """The run flags that say where a run starts and how it runs; simulate and render share them."""
    r = p.add_argument_group("run")
    r.add_argument("--scene", help=f"named preset: {', '.join(SCENES)} (default: default)")
    r.add_argument("--config", help="TOML file of the same keys (flags override it)")
    r.add_argument("--transient", help="grains driven before recording, or auto")
    r.add_argument("--init", help="empty, random, ramp, ramp:S (the ramp at slope S), or PATH.h5 (the final "
                                  "state of an earlier run)")
    r.add_argument("--seed", type=int, help="seed of the counter-based random numbers")
    r.add_argument("--threads", type=int, help="CPU threads (default: all cores)")
    r.add_argument("--arch", choices=ARCH_CHOICES, help=f"Taichi backend (default {RunConfig.arch}; gpu = CUDA)")
    return r


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m taichi_slides.simulate",
                description="Simulate Tadic's temporally disordered sandpile (landslide) model.",
                argument_default=argparse.SUPPRESS)
    add_model_flags(p)
    r = add_start_flags(p)
    r.add_argument("--grains", type=int, help="recorded grains per replica")
    r.add_argument("--replicas", type=int, help="independent lattices run side by side")
    r.add_argument("--engine", choices=ENGINE_CHOICES, help="candidate-list engine or the dense reference")
    r.add_argument("--batch", type=int, help=f"grains per replica per kernel call, at most (default {DEFAULT_RUN_BATCH})")
    r.add_argument("--writer", choices=WRITER_CHOICES,
                   help="which process writes and compresses the file: a background process, or the "
                        "run's own (default auto: a process when --threads leaves a core free)")
    r.add_argument("--checkpoint", type=float, metavar="SECONDS",
                   help="least seconds between checkpoints (default 2; more for a large state, whose "
                        "checkpoints cost more): a kill loses at most the work since the last one")
    r.add_argument("--record", help="observables to store: all (default), none, or a comma-separated list")
    r.add_argument("--maps", action="store_true", help="store the toppling map of each replica's largest avalanche")
    r.add_argument("--movie", action="store_true",
                   help="replay the largest of --grains grains step by step and store its frames")
    r.add_argument("--out", help=f"output HDF5 file (default {DEFAULTS['out']})")
    r.add_argument("--resume", action="store_true",
                   help="continue the run in --out: for --grains more grains, or to its target")
    r.add_argument("--force", action="store_true", help="replace an existing --out file (a regular file only)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--list-scenes", action="store_true", help="list the scenes and exit")
    r.add_argument("--stop-after-batches", type=int, help=argparse.SUPPRESS)  # tests: simulated Ctrl-C
    return p


def resolve_start(args: dict[str, Any], replicas: int = 1, defaults: dict[str, Any] | None = None):
    """(scene name, model, run) from the flags of `add_model_flags` and `add_start_flags`
    (parsed with argparse.SUPPRESS), layered scene < --config < flags and validated as
    for a run of `replicas` replicas, an --init file included.  `defaults` lie between
    the scene and the config file.  For render: tables, maps and movie settings of the
    scene are dropped.  Raises UsageError, ConfigError."""
    args = dict(args)
    scene = get_scene(args.pop("scene", "default"))
    explicit = _read_toml(args.pop("config")) if "config" in args else {}
    explicit.update(args)
    settings = {**_layered(scene, explicit, defaults), "replicas": replicas}
    for key in ("record", "maps", "movie", "out"):
        settings.pop(key, None)
    model, run = _model_from(settings), _run_from(settings)
    if run.init_is_file:
        initial_state(run, model)  # refused here, in one line, if it does not fit
    return scene.name, model, run


def _layered(scene, explicit: dict[str, Any], defaults: dict[str, Any] | None = None) -> dict[str, Any]:
    """The settings, layered built-in defaults < scene < `defaults` < --config < flags.

    A parameter of the model not chosen (docs/MODEL.md, "A second model") is dropped when
    only a built-in default set it (the default scene's mu0 under --model scsm), and left
    for ModelConfig to refuse when a flag, a config file or a scene gave it."""
    settings = {**DEFAULTS, **scene.settings, **(defaults or {}), **explicit}
    given = set(explicit) | (set() if scene.settings is DEFAULTS else set(scene.settings))
    chosen = settings.get("model", ModelConfig.model)
    for other in MODELS:
        if other != chosen and chosen in MODELS:
            for key in MODEL_PARAMETERS[other]:
                if key in settings and key not in given:
                    del settings[key]
    return settings


def _read_toml(path: str) -> dict[str, Any]:
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):  # a FIFO or device would block or never end
            raise UsageError(f"--config: {path} is not a regular file")
        with open(path, "rb") as fh:
            text = fh.read().decode("utf-8")
        data = tomllib.loads(text)
    except FileNotFoundError:
        raise UsageError(f"--config: file {path} does not exist") from None
    except UnicodeDecodeError:
        raise UsageError(f"--config: {path} is not a text file (not UTF-8)") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"--config: {path} is not valid TOML ({exc})") from None
    except OSError as exc:
        raise UsageError(f"--config: cannot read {path} ({reason(exc)})") from None
    settings: dict[str, Any] = {}
    spelled: dict[str, str] = {}
    for key, value in data.items():
        name = key.replace("-", "_")  # sigma-c is sigma_c, as on the command line
        if name in settings:
            raise UsageError(f"--config: {path} sets {name} twice ({spelled[name]!r} and {key!r})")
        settings[name], spelled[name] = value, key
    known = set(MODEL_KEYS + RUN_KEYS + OTHER_KEYS)
    unknown = sorted(set(settings) - known)
    if unknown:
        raise UsageError(f"--config: unknown key {unknown[0]!r} in {path}; known keys: {', '.join(sorted(known))}")
    return settings


def _model_from(settings: dict[str, Any]) -> ModelConfig:
    kw = {k: settings[k] for k in MODEL_KEYS if k in settings}
    if "width" in kw:
        kw["W"] = kw.pop("width")
    return ModelConfig(**kw)


def _run_from(settings: dict[str, Any]) -> RunConfig:
    return RunConfig(**{k: settings[k] for k in RUN_KEYS if k in settings})


def plan_from_args(argv: list[str] | None = None):
    """Parse, layer and validate everything; returns a runner.Plan.  Raises UsageError."""
    args = vars(build_parser().parse_args(argv))
    if args.pop("list_scenes", False):
        return None
    resume = args.pop("resume", False)
    if resume:
        for flag in ("scene", "force"):
            if flag in args:
                raise UsageError(f"--resume takes every setting from the file; drop --{flag}")
    scene = get_scene(args.pop("scene", "default"))
    force = args.pop("force", False)
    quiet = args.pop("quiet", False)
    stop_after = args.pop("stop_after_batches", None)
    explicit = _read_toml(args.pop("config")) if "config" in args else {}
    explicit.update(args)  # flags override the config file
    if resume:
        return _resume_plan(explicit, quiet, stop_after)
    settings = _layered(scene, explicit)
    model, run = _model_from(settings), _run_from(settings)
    out = settings["out"]
    if not isinstance(out, str) or not out:
        raise UsageError(f"out must be a file path, got {out!r}")
    out = check_output(out, force=force)
    init_state = initial_state(run, model) if run.init_is_file else None
    if ramp_slope(run.init) is not None:
        check_ramp_slope(model, ramp_slope(run.init))  # refused before any work
    memory.check(model, run)
    return Plan(model=model, run=run, out=out, scene=scene.name, force=force, quiet=quiet,
                init_state=init_state, stop_after_batches=stop_after)


def _resume_plan(explicit: dict[str, Any], quiet: bool, stop_after):
    out = explicit.get("out", DEFAULTS["out"])
    if not isinstance(out, str) or not out:
        raise UsageError(f"out must be a file path, got {out!r}")
    holder = claimed_by(out)
    if holder is not None:
        raise UsageError(f"--resume: {out} is being written by another run (pid {holder}); "
                         "wait for it to end")
    note = recover_partial(out)   # a killed run's newer partial is adopted, a damaged one set aside
    if note:
        print(f"simulate: {note}", file=sys.stderr)
    if not os.path.lexists(out):
        raise UsageError(f"--resume: run file {out} does not exist")
    out = check_output(out, resume=True)
    old = read_run(out, records=False)
    if old.run.get("movie"):
        raise UsageError(f"--resume: {out} is a movie run; movies are made in one go")
    file_settings = {**{("width" if k == "W" else k): v for k, v in old.model.to_dict().items()},
                     **old.run}
    if old.model.redraw is not None:  # to_dict leaves out step, which a stored model means without the key
        file_settings["redraw"] = old.model.redraw
    for key, value in explicit.items():
        if key in RESUME_FREE_KEYS or key == "out":
            continue
        if key in MODEL_KEYS and key not in file_settings and key != "width":
            raise UsageError(f"--resume: {out} is a run of model {old.model.model}; {key} does not apply "
                             f"(its parameters: {', '.join(MODEL_PARAMETERS[old.model.model])})")
        merged = {**file_settings, key: value}
        try:
            same = (_model_from(merged) == old.model) if key in MODEL_KEYS else (
                _run_from(merged) == _run_from(file_settings))
        except ConfigError:  # e.g. --model scsm on a tadic file, whose mu0 does not apply
            same = False
        if not same:
            raise UsageError(f"--resume: {out} was made with {key}={file_settings.get(key)!r}, "
                             f"not {value!r}; only {', '.join(RESUME_FREE_KEYS)} may change")
    st = old.state
    more = explicit.get("grains")
    if more is None and st["transient_done"] and st["recorded"] >= st["target"]:
        raise UsageError(f"--resume: {out} already holds its {st['target']:,} grains per replica; "
                         "give --grains N to record N more")
    # this leg's grains: what it adds, given or what is left of the target
    leg_grains = more if more is not None else st["target"] - (st["recorded"] if st["transient_done"] else 0)
    run = _run_from({**file_settings, **{k: explicit[k] for k in RESUME_FREE_KEYS if k in explicit},
                     "grains": leg_grains})
    memory.check(old.model, run)
    return Plan(model=old.model, run=run, out=out, scene=old.scene, resume=True, quiet=quiet,
                more=None if more is None else run.grains, stop_after_batches=stop_after)


def _print_summary(s: dict[str, Any]) -> None:
    lines = [
        f"status        {s['status']}" + (f" (signal {s['signal']})" if s.get("signal") else ""),
        f"grains        {s['grains_recorded']:,} recorded ({s['replicas']} x {s['grains_per_replica']:,}),"
        f" after a transient of {s['transient_grains']:,} per replica"
        + ("" if s["transient_settled"] else " (not settled)"),
        f"avalanches    {s['avalanches']:,}",
        f"mean outflow  {s['mean_outflow']:.4f} per grain",
        f"mean height   {s['mean_height']:.4f}",
        f"mean mass     {s['mean_mass']:.2f} topplings per grain",
        f"throughput    {s['grains_per_second']:,.0f} grains/s, {s['topplings_per_second']:,.3g} topplings/s"
        f" (compile {s['compile_seconds']:.1f} s, wall {s['wall_seconds']:.1f} s)",
        f"file          {os.path.abspath(s['out'])}",
    ]
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    try:
        plan = plan_from_args(argv)
        if plan is None:
            for s in SCENES.values():
                print(f"{s.name:16s} {s.description}")
            return 0
        summary = execute(plan)
    except (UsageError, ConfigError, RunFileError, RuntimeSetupError, NothingToReplay) as exc:
        print(f"simulate: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RunWriteError as exc:
        print(f"simulate: error: {exc}", file=sys.stderr)
        return EXIT_WRITE_FAILED
    except SearchInterrupted as exc:  # movies are made in one go: nothing was written
        print(f"simulate: interrupted: the movie search {exc}; no file written", file=sys.stderr)
        return 130
    except RunStopped as exc:  # a signal before the first checkpoint: nothing to save
        print(f"simulate: interrupted ({exc}) before the run's first checkpoint; "
              f"{'its file is unchanged' if plan.resume else 'no file written'}", file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:  # Ctrl-C while planning: the run takes signals itself once it starts
        print("simulate: interrupted before the run started; no file written", file=sys.stderr)
        return 130
    try:
        _print_summary(summary)
    except BrokenPipeError:  # e.g. piped into `head`: the file is written, nothing is lost
        sys.stdout = None
    if summary["status"] != "complete":
        return 128 + int(summary["signal"] or 2)
    return 0


if __name__ == "__main__":
    code = main()
    if unclosed_files():  # HDF5 would crash at exit retrying a write that failed
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)
