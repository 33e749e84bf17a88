"""Pictures: Fig. 1 toppling maps (PNG), exact count maps, avalanche and pile movies (GIF).

    python -m taichi_slides.render RUN.h5 [--out PATH] [--force]
        the run's stored frames (a GIF) or the largest of its stored maps (a PNG)
    python -m taichi_slides.render RUN.h5 (--min-size N | --min-duration T | --largest-in K)
        [--replica R] [--png PATH] [--gif PATH] [--exact] [--block K] [--every k]
        [--max-frames M] [--search-limit N] [--threads T] [--arch A]
        an avalanche searched from the run's final state, with its model and seed
    python -m taichi_slides.render [model and start flags, as simulate]
        (--min-size N | --min-duration T | --largest-in K) [--png PATH] [--gif PATH] ...
    python -m taichi_slides.render --pile [model and start flags] --grains G --every N --gif PATH
        [--show height|slope]

Headless (matplotlib's Agg backend; GIFs through Pillow with a fixed palette).
docs/cli-render.md describes every form and flag.
"""
from __future__ import annotations

import argparse
import os
import shlex
import sys

from ..config import ARCH_CHOICES
from .jobs import RenderError, check_out, draw_pile, draw_searched, draw_stored
from .movies import MAX_FRAMES

SEARCH_LIMIT = 1_000_000
CRITERIA = ("min_size", "min_duration", "largest_in")  # as replay.CRITERIA (not imported: Taichi)
PROG = "python -m taichi_slides.render"
STARTS_FROM = ("complete", "interrupted")  # the statuses of a file a search may start from


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise RenderError(message)


def _check_numbers(a) -> None:
    if not (0 < a.fps <= 100):
        raise RenderError(f"--fps must be in (0, 100], got {a.fps}")
    if a.every < 1:
        raise RenderError(f"--every must be >= 1, got {a.every}")
    if not (1 <= a.max_frames <= 100_000):
        raise RenderError(f"--max-frames must be in 1 .. 100000, got {a.max_frames}")
    if not (1 <= getattr(a, "block", 1) <= 64):
        raise RenderError(f"--block must be in 1 .. 64, got {a.block}")


def _add_criteria(p: argparse.ArgumentParser, title: str, limit: int | None = SEARCH_LIMIT) -> None:
    g = p.add_argument_group(title)
    g.add_argument("--min-size", type=int, default=None, help="the first avalanche of size >= N")
    g.add_argument("--min-duration", type=int, default=None, help="the first of duration >= T")
    g.add_argument("--largest-in", type=int, default=None, help="the largest of the next K grains")
    g.add_argument("--search-limit", type=int, default=limit,
                   help=f"grains searched at most for --min-size/--min-duration (default {SEARCH_LIMIT:,})")


def _add_outputs(p: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    o = p.add_argument_group("output")
    o.add_argument("--png", default=None, help="the map (Fig. 1 style; --exact: exact counts)")
    o.add_argument("--gif", default=None, help="the movie")
    o.add_argument("--exact", action="store_true", default=False,
                   help="--png as a lossless 16-bit picture, one site per --block pixels squared")
    o.add_argument("--block", type=int, default=4, help="pixels per site side of --exact (default 4)")
    o.add_argument("--every", type=int, default=1, help="every k-th step (pile: every N grains)")
    o.add_argument("--max-frames", type=int, default=MAX_FRAMES, help=f"frame limit (default {MAX_FRAMES})")
    o.add_argument("--fps", type=float, default=15.0, help="frames per second (default 15)")
    o.add_argument("--force", action="store_true", default=False, help="overwrite existing images")
    o.add_argument("--quiet", action="store_true", default=False, help="no progress bars")
    return o


def _chosen(a) -> list[str]:
    return [k for k in CRITERIA if getattr(a, k) is not None]


def _criterion(kind: str, value: int):
    from ..config import ConfigError
    from ..replay import Criterion
    try:
        return Criterion(kind, value)
    except ConfigError as exc:
        raise RenderError(str(exc)) from None


def _check_search_outputs(a) -> None:
    """What every searched avalanche needs: one criterion, a picture to write, sane numbers."""
    chosen = _chosen(a)
    if len(chosen) != 1:
        raise RenderError("give one of --min-size N, --min-duration T, --largest-in K "
                          "(or a run file, or --pile)")
    if getattr(a, "grains", None) is not None:
        raise RenderError("--grains is for --pile; the search limit is --search-limit")
    if a.png is None and a.gif is None:
        raise RenderError("give --png PATH and/or --gif PATH")
    if a.exact and a.png is None:
        raise RenderError("--exact makes the --png picture; give --png PATH")
    if a.search_limit < 1:
        raise RenderError(f"--search-limit must be >= 1, got {a.search_limit}")
    a.crit = _criterion(chosen[0], getattr(a, chosen[0]))


def _check_picture_paths(a) -> None:
    if a.png and a.gif and os.path.abspath(a.png) == os.path.abspath(a.gif):
        raise RenderError("--png and --gif name the same file")
    if a.png:
        check_out(a.png, ".png", a.force, "--png")
    if a.gif:
        check_out(a.gif, ".gif", a.force, "--gif")


def file_form_command(path: str, a, replica: int | None = None, extra: tuple[str, ...] = ()) -> str:
    """The command line of `render PATH` with the selection and output flags of `a`: what a
    refusal suggests instead (it names only flags that render has)."""
    words = [*PROG.split(), path]
    if replica is not None:
        words += ["--replica", str(replica)]
    for kind in _chosen(a):
        words += [f"--{kind.replace('_', '-')}", str(getattr(a, kind))]
    for flag, value, default in (("png", a.png, None), ("gif", a.gif, None), ("block", a.block, 4),
                                 ("every", a.every, 1), ("max-frames", a.max_frames, MAX_FRAMES),
                                 ("fps", a.fps, 15.0), ("search-limit", a.search_limit, SEARCH_LIMIT)):
        if value != default and not (flag == "block" and not a.exact):
            words += [f"--{flag}", str(value)]
    words += [f"--{flag}" for flag in ("exact", "force", "quiet") if getattr(a, flag)]
    return shlex.join([*words, *extra])


# --- render [model and start flags] ... -------------------------------------------

RENDER_KEYS = ("min_size", "min_duration", "largest_in", "search_limit", "png", "gif", "exact",
               "block", "every", "max_frames", "fps", "force", "quiet", "pile", "grains", "show")


def build_parser() -> argparse.ArgumentParser:
    from ..simulate import add_model_flags, add_start_flags
    p = _Parser(prog=PROG, argument_default=argparse.SUPPRESS,
                description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_model_flags(p)
    add_start_flags(p)
    _add_criteria(p, "which avalanche (one of)")
    _add_outputs(p)
    m = p.add_argument_group("pile movie")
    m.add_argument("--pile", action="store_true", default=False, help="a movie of the pile")
    m.add_argument("--grains", type=int, default=None, help="grains to drive (after the transient)")
    m.add_argument("--show", choices=["height", "slope", "threshold"], default="height",
                   help="heights, the local slope max(h - h_down) over the two downward neighbours, or (scsm "
                        "with --redraw toppling) each site's held critical slope")
    return p


def _check_pile(a) -> None:
    if _chosen(a):
        raise RenderError(f"--pile draws the pile, not one avalanche; drop --{_chosen(a)[0].replace('_', '-')}")
    if a.png or a.exact:
        raise RenderError("--pile makes a --gif only")
    if a.gif is None or a.grains is None:
        raise RenderError("--pile needs --grains G and --gif PATH")
    if a.grains < 1:
        raise RenderError(f"--grains must be >= 1, got {a.grains}")
    if a.grains // a.every > a.max_frames:
        raise RenderError(f"--grains {a.grains} --every {a.every} makes {a.grains // a.every} frames, "
                          f"more than --max-frames {a.max_frames}; raise --every")
    if a.grains // a.every < 1:
        raise RenderError(f"--every {a.every} is more than --grains {a.grains}: no frame")
    if a.grains % a.every:
        raise RenderError(f"--grains {a.grains} must be a multiple of --every {a.every} "
                          f"(one frame every {a.every} grains)")


def _plan(argv: list[str]):
    from ..config import ConfigError
    from ..runner import InitReplicasError
    from ..simulate import UsageError, resolve_start
    args = vars(build_parser().parse_args(argv))
    a = argparse.Namespace(**{k: args.pop(k) for k in RENDER_KEYS})
    _check_numbers(a)
    if a.pile:
        _check_pile(a)
    else:
        _check_search_outputs(a)
    _check_picture_paths(a)
    try:  # the pile movie starts where it is put: no transient unless asked
        scene, model, run = resolve_start(args, 1, {"transient": 0} if a.pile else None)
    except InitReplicasError as exc:  # simulate's advice (--replicas) is not render's
        raise RenderError(
            f"--init: {exc.path} holds {exc.held} replicas, and render starts from one: from a "
            f"one-replica file, or from one replica of this file with its own model and seed "
            f"(--replica 0 .. {exc.held - 1}): {file_form_command(exc.path, a, 0)}") from None
    except (UsageError, ConfigError) as exc:
        raise RenderError(str(exc)) from None
    if a.pile and a.show == "threshold" and not model.held_thresholds:
        raise RenderError(f"--show threshold: only scsm with --redraw toppling holds thresholds, not {model.label}")
    return a, scene, model, run


# --- render RUN.h5 ... --------------------------------------------------------------

def build_file_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Draw a run file's stored frames or maps, or an "
                "avalanche searched from its final state with its model and seed (docs/cli-render.md).")
    p.add_argument("file", metavar="RUN.h5", help="a run file (python -m taichi_slides.simulate)")
    p.add_argument("--out", help="stored frames or maps: the picture (default: RUN with .gif or .png)")
    _add_criteria(p, "an avalanche searched from the file's final state (one of)", None)
    p.add_argument_group("where the search starts").add_argument(
        "--replica", type=int, default=None, help="the replica whose final state it starts from (default 0)")
    o = _add_outputs(p)
    o.add_argument("--threads", type=int, default=None, help="CPU threads of the search (default: all cores)")
    o.add_argument("--arch", choices=ARCH_CHOICES, default=None, help="Taichi backend of the search (default cpu)")
    return p


def _model_and_start_flags() -> set[str]:
    """The flags the file decides when it comes first (the model, the start): refused with it."""
    free = {"--threads", "--arch", "-h", "--help"}
    flags = set()
    for action in build_parser()._actions:
        if action.dest not in RENDER_KEYS:
            flags.update(s for s in action.option_strings if s not in free)
    return flags


def _parse_file_form(argv: list[str]):
    p = build_file_parser()
    a, rest = p.parse_known_args(argv)
    if rest:
        flag = next((w.split("=")[0] for w in rest if w.startswith("-")), None)
        if flag in _model_and_start_flags():
            raise RenderError(f"{flag}: with a run file first, the file decides the model and where the "
                              f"search starts (its final state and seed); drop {flag}, or start from "
                              f"its state with flags of your own: --init {a.file}")
        raise RenderError(f"unrecognized arguments: {' '.join(rest)}")
    _check_numbers(a)
    return a


def _render_file(argv: list[str]) -> int:
    """render RUN.h5 [...]: the file's stored frames or maps, or a searched avalanche."""
    from ..recorder.errors import RunFileError
    from ..recorder.reader import read_run
    a = _parse_file_form(argv)
    searched = bool(_chosen(a))
    if searched:
        a.search_limit = SEARCH_LIMIT if a.search_limit is None else a.search_limit
        if a.out is not None:
            raise RenderError("--out names the picture of stored frames or maps; a searched avalanche "
                              "goes to --png PATH and/or --gif PATH")
        _check_search_outputs(a)
        _check_picture_paths(a)
    else:
        for flag in ("png", "gif", "replica", "search_limit", "threads", "arch"):
            if getattr(a, flag) not in (None, False):
                raise RenderError(f"--{flag.replace('_', '-')} is for an avalanche searched from the file: "
                                  "give --min-size N, --min-duration T or --largest-in K (stored frames or "
                                  "maps go to --out PATH)")
    from ..recorder.live import read_newest
    source = {}

    def read(f, live):
        out = read_run(f, records=False, live=live)
        source.update(path=f, live=live)   # the file read: RUN.h5, or a live run's journal
        return out
    try:
        d, note = read_newest(a.file, read)
    except (RunFileError, OSError) as exc:
        raise RenderError(str(exc)) from None
    if note:
        print(f"render: {note}", file=sys.stderr)
    if searched:
        return _search_file(a, d, source.get("path", a.file), source.get("live", False))
    stem = a.file[:-3] if a.file.endswith(".h5") else a.file
    if d.frames:
        return draw_stored(d, check_out(a.out or stem + ".gif", ".gif", a.force, "--out"), a)
    if d.maps:
        return draw_stored(d, check_out(a.out or stem + ".png", ".png", a.force, "--out"), a)
    picture = a.out or stem + ".gif"
    out = ["--png" if picture.lower().endswith(".png") else "--gif", picture]
    a.largest_in, a.search_limit = 10_000, SEARCH_LIMIT
    raise RenderError(f"{a.file} holds neither frames nor maps; to film an avalanche from its final state: "
                      + file_form_command(a.file, a, extra=tuple(out)))


def _search_file(a, d, source: str, live: bool) -> int:
    """Search from replica `a.replica` of the file `d` (read only): its final heights and
    grain counter, its model, its seed, no transient (as --init FILE --transient 0).  `source`:
    the file `d` was read from; with `live`, a run's journal, whose last checkpoint is a state
    to start from as a stopped file's is."""
    from ..config import ConfigError, RunConfig
    if d.status not in STARTS_FROM and not live:
        raise RenderError(f"{a.file} has status {d.status!r} (its run was killed, or is still writing it); "
                          f"a search starts only from a complete or interrupted run")
    st = d.state
    replicas = st["heights"].shape[0]
    r = 0 if a.replica is None else a.replica
    if not 0 <= r < replicas:
        raise RenderError(f"--replica must be in 0 .. {replicas - 1} ({a.file} holds {replicas} "
                          f"replica{'s' if replicas > 1 else ''}), got {r}")
    try:
        run = RunConfig(init=source if os.path.exists(source) else a.file, replicas=1, seed=int(d.run["seed"]), transient=0,
                        threads=a.threads, arch=a.arch or RunConfig.arch)
    except ConfigError as exc:
        raise RenderError(str(exc)) from None
    if not st["transient_done"]:
        print(f"render: warning: {a.file} was interrupted in its transient: its final state may not be "
              f"stationary yet", file=sys.stderr)
    print(f"render: from {a.file}, replica {r} of {replicas}: its final state after "
          f"{int(st['grains'][r]):,} grains, L={d.model.L} W={d.model.W} {d.model.label}, seed {run.seed}")
    held = st.get("thresholds")  # scsm, redraw = toppling: the replica's held thresholds
    init_state = (st["heights"][r:r + 1], st["grains"][r:r + 1], None if held is None else held[r:r + 1])
    return draw_searched(a, a.crit, d.model, run, init_state)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and not argv[0].startswith("-"):
            return _render_file(argv)
        a, _scene, model, run = _plan(argv)
        return draw_pile(a, model, run) if a.pile else draw_searched(a, a.crit, model, run)
    except RenderError as exc:
        print(f"render: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # NothingToReplay, RuntimeSetupError: one line, nothing written
        from ..replay import NothingToReplay
        from ..runtime import RuntimeSetupError
        if isinstance(exc, (NothingToReplay, RuntimeSetupError)):
            print(f"render: {'nothing found' if isinstance(exc, NothingToReplay) else 'error'}: {exc}; "
                  "no file written", file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt:
        print("render: interrupted; no file written", file=sys.stderr)
        return 130
