"""What each form of `render` does once `cli` has checked its flags: draw a run file's
stored frames or maps, search an avalanche and draw it, or film the pile.

The engines run only here, through `replay` (one exact replay per picked avalanche)
and `FastEngine.run` (the pile); Taichi is imported only when a search starts.
Every picture is written through a sibling renamed into place, so a failed
write leaves an existing file as it was.
"""
from __future__ import annotations

import os
import sys

import numpy as np

from ..recorder.claim import folder_problem
from .maps import save_figure, toppling_map_figure, write_exact_png
from .movies import (HOLD_SECONDS, avalanche_gif, avalanche_movie, frame_ms, local_slope, pile_movie,
                     pile_palette, pile_scale, write_gif)


class RenderError(Exception):
    """Bad input or nothing to render: one line, exit status 2, nothing written."""


def check_out(path: str, ext: str, force: bool, flag: str) -> str:
    """Refuse an output picture `path` (given by `flag`) that cannot or may not be written."""
    if not path.lower().endswith(ext):
        raise RenderError(f"{flag}: {path} must end in {ext}")
    if os.path.isdir(path):
        raise RenderError(f"{flag}: {path} is a directory; name a file")
    problem = folder_problem(path)
    if problem:
        raise RenderError(f"{flag}: {problem}")
    if os.path.lexists(path):
        if not os.path.isfile(path) or os.path.islink(path):
            raise RenderError(f"{flag}: {path} exists and is not a regular file; it is never replaced")
        if not force:
            raise RenderError(f"{flag}: {path} exists; use --force to overwrite it")
    return path


def _write_atomic(path: str, writer) -> None:
    """Write through a sibling and rename it into place: a failed write leaves `path` as it was."""
    root, ext = os.path.splitext(path)
    tmp = f"{root}.partial-{os.getpid()}{ext}"
    try:
        writer(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _bar(quiet: bool, total, desc: str, unit: str):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit=unit, unit_scale=True, disable=quiet, file=sys.stderr,
                dynamic_ncols=True)


# --- a run file's stored frames or maps ------------------------------------------

def draw_stored(d, out: str, a) -> int:
    """A GIF of a movie run's frames, or a PNG of a maps run's largest avalanche (`d`: RunData)."""
    if d.frames:
        rec = d.frames["record"]
        frames = list(zip(d.frames["count"], d.frames["toppling"]))
        title = (f"L={d.model.L} {d.model.label}: grain {d.frames['grain']}, replica "
                 f"{d.frames['replica']}, size {rec['size']}, mass {rec['mass']}")
        with _bar(a.quiet, min(len(frames), a.max_frames), "frames", " frames") as bar:
            images, cut = avalanche_movie(frames, title, a.every, a.max_frames, bar.update)
        _write_atomic(out, lambda path: avalanche_gif(images, path, a.fps))
        print(f"{out}: {len(images)} frames of grain {d.frames['grain']} (replica {d.frames['replica']}), "
              f"duration {rec['duration']}, size {rec['size']}, mass {rec['mass']}"
              + ("; cut short by --max-frames" if cut else ""))
        return 0
    r = int(np.argmax(d.maps["size"]))
    count = d.maps["count"][r]
    if a.exact:
        _write_atomic(out, lambda path: write_exact_png(count, path, a.block))
    else:
        title = (f"L={d.model.L}, {d.model.label}: size {int(d.maps['size'][r])}, "
                 f"mass {int(count.sum())}, grain {int(d.maps['grain'][r])}")
        _write_atomic(out, lambda path: save_figure(toppling_map_figure(count, title=title), path))
    print(f"{out}: the largest avalanche of replica {r}")
    return 0


# --- an avalanche searched and replayed -------------------------------------------

def start(model, run, quiet: bool, init_state=None):
    """A one-replica fast engine in the run's initial state, after its transient;
    `init_state`: (heights, grains, thresholds or None) to start from instead of `run.init`'s."""
    from .. import runtime
    from ..engine import FastEngine
    from ..runner import Plan, drive_transient, start_engine
    runtime.init(run.arch, run.threads)
    fast = FastEngine(model, replicas=1, seed=run.seed, batch=min(run.batch, 4096))
    start_engine(fast, run, init_state)
    if not drive_transient(Plan(model=model, run=run, out="-", quiet=quiet), fast):
        fast.close()
        raise KeyboardInterrupt
    return fast


def draw_searched(a, crit, model, run, init_state=None) -> int:
    """Search the first avalanche meeting `crit` (a replay.Criterion), replay it, draw it."""
    from ..replay import find_and_replay
    fast = start(model, run, a.quiet, init_state)
    try:
        total = crit.value if crit.kind == "largest_in" else a.search_limit
        with _bar(a.quiet, total, "searching", " grains") as bar:
            rep = find_and_replay(fast, crit, a.search_limit, progress=bar.update)
    finally:
        fast.close()
    rec, count = rep.record, rep.frames[-1][0]
    print(f"render: grain index {rep.grain} (seed {run.seed}), {crit}: size {rec['size']}, "
          f"duration {rec['duration']}, mass {rec['mass']}, outflow "
          f"{rec['outflow_bottom'] + rec['outflow_side']}; {rep.searched:,} grains searched after "
          f"the transient")
    title = (f"L={model.L} {model.label} seed {run.seed}: grain {rep.grain}, size {rec['size']}, "
             f"mass {rec['mass']}")
    if a.png:
        if a.exact:
            _write_atomic(a.png, lambda path: write_exact_png(count, path, a.block))
        else:
            _write_atomic(a.png, lambda path: save_figure(toppling_map_figure(count, title=title), path))
        print(f"{a.png}: the map" + (f" (exact, {a.block} x {a.block} pixels per site)" if a.exact else ""))
    if a.gif:
        with _bar(a.quiet, None, "frames", " frames") as bar:
            images, cut = avalanche_movie(rep.frames, title, a.every, a.max_frames, bar.update)
        _write_atomic(a.gif, lambda path: avalanche_gif(images, path, a.fps))
        print(f"{a.gif}: {len(images)} frames ({len(images) - 1} steps and the final map)"
              + (f"; cut short at --max-frames {a.max_frames} of {rec['duration']} steps: raise --every"
                 if cut else ""))
        if cut:
            print(f"render: warning: the movie was cut short after {a.max_frames} frames", file=sys.stderr)
    return 0


# --- the pile ---------------------------------------------------------------------

def draw_pile(a, model, run) -> int:
    """A movie of the pile: a frame every `a.every` grains, and the outflow J below."""
    fast = start(model, run, a.quiet)
    n = a.grains // a.every
    fields = np.zeros((n, model.L, model.W), np.float64)
    grains = np.zeros(n, np.int64)
    J = []
    try:
        with _bar(a.quiet, n * a.every, "driving", " grains") as bar:
            for k in range(n):
                rec = fast.run(a.every, progress=bar.update)
                J.append(rec["outflow_bottom"][0] + rec["outflow_side"][0])
                h = fast.heights()[0]
                if a.show == "threshold":  # the held critical slopes (scsm, redraw = toppling)
                    fields[k] = fast.thresholds()[0]
                else:
                    fields[k] = h if a.show == "height" else local_slope(h, model)
                grains[k] = (k + 1) * a.every
    finally:
        fast.close()
    J = np.concatenate(J)
    vmax = pile_scale(fields)
    label = {"height": "heights", "slope": "local slope max(h - h_down)",
             "threshold": "held critical slope"}[a.show]
    slope = f" sigma_c={model.sigma_c}" if model.model == "tadic" else ""  # scsm's label names its slopes
    title = f"pile: L={model.L} W={model.W} {model.label} {model.boundary}{slope} seed {run.seed}"
    with _bar(a.quiet, n, "frames", " frames") as bar:
        images = pile_movie(fields, grains, J, label, vmax, title, bar.update)
    ms = frame_ms(a.fps)
    _write_atomic(a.gif, lambda path: write_gif(images, pile_palette(), path,
                                                [ms] * (n - 1) + [int(HOLD_SECONDS * 1000)]))
    print(f"{a.gif}: {n} frames, one every {a.every} grains; colours 0 .. {vmax} (clipped above); "
          f"mean J {J.mean():.4f}, largest J {J.max()}")
    return 0
