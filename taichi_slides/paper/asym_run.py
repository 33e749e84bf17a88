"""Running the finite-size campaign (`scripts/reproduce.py --asymptotics`, issue 19):
the sweep points of `taichi_slides.paper.asymptotics`, the steady-state check of every
point with its one extension, and the density profiles (cached .npz).

Steady state, per point (`analysis.steady_state_check` on the mean height after every
grain, exact from the outflow and the final state):
* "pass": used;
* "fail" (the halves differ by more than 3 errors: a drift): the point is run once more
  as a new point with a transient EXTEND_SCALE times longer (`asymptotics_points(...,
  extended=...)`, its own label and file; a fresh random start, so the two runs are
  independent and the second is judged on its own record); if that fails too, the
  point is refused and reported, not used;
* a record shorter than its correlation time cannot show it (blocking measures tau up to
  about n / 64): tau reads low, the error is too small and the check stricter, so such a
  point fails rather than passes, and is extended, then refused.

The check's verdicts are cached in RUNS/analysis/steady.json, keyed by file name (a
hash of the configuration), size and mtime.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from taichi_slides.paper import asymptotics as plan

EXTEND_SCALE = 4.0
PROFILE = {   # the density profile: L, mu0 grid, sampler arguments (paper/profile.py)
    "full": dict(L=512, mu0=(1.0, 0.7, 0.4, 0.3), replicas=4, transient_l2=1.0, every_l2=0.5, samples=32,
                 batches=2),
    "smoke": dict(L=16, mu0=(1.0, 0.4), replicas=2, transient_l2=1.0, every_l2=0.5, samples=32, batches=2),
}


@dataclass
class Checked:
    """One sweep point with its file, wall time and steady-state check."""
    group: str
    mu0: float
    L: int
    label: str
    file: str
    grains: int                 # per replica
    replicas: int
    transient_l2: float
    wall_seconds: float | None
    check: dict
    extension_of: str | None = None
    used: bool = False
    refused: str | None = None

    def to_dict(self) -> dict:
        return {"group": self.group, "mu0": self.mu0, "L": self.L, "label": self.label,
                "file": os.path.basename(self.file), "grains": self.grains * self.replicas,
                "grains_per_replica": self.grains, "replicas": self.replicas,
                "transient": {"L2": self.transient_l2, "grains": int(round(self.transient_l2 * self.L ** 2))},
                "wall_seconds": self.wall_seconds, "steady_state": self.check, "extension_of": self.extension_of,
                "used": self.used, "refused": self.refused}


@dataclass
class Campaign:
    mode: str
    runs_dir: Path
    points: list = field(default_factory=list)       # Checked, originals then extensions
    profiles: dict = field(default_factory=dict)     # mu0 -> Profile-like dict (npz contents)

    def used(self, group: str) -> list:
        return [p for p in self.points if p.group == group and p.used]


def _size(group: str, mu0: float, L: int, mode: str) -> plan.Size:
    return plan.PLANS[mode][group][(mu0, L)]


# --- the steady-state check (cached) -------------------------------------------------

def check_file(path: str) -> dict:
    from taichi_slides import analysis as A
    from taichi_slides.recorder import read_run
    run = read_run(path)
    pool = A.pool_runs([run])
    result = A.steady_state_check(A.height_series(pool.current(), pool.heights))
    result["tau_int_L2"] = result["tau_int"] / pool.L ** 2
    result["half_L2"] = result["half"] / pool.L ** 2
    return result


class CheckCache:
    def __init__(self, runs_dir: Path):
        self.path = runs_dir / "analysis" / "steady.json"
        try:
            self.data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            self.data = {}

    def get(self, path: str) -> dict:
        st = os.stat(path)
        key = os.path.basename(path)
        stamp = [st.st_size, int(st.st_mtime)]
        hit = self.data.get(key)
        if hit is not None and hit.get("stamp") == stamp:
            return hit["check"]
        check = check_file(path)
        self.data[key] = {"stamp": stamp, "check": check}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(self.data, indent=1) + "\n")
        os.replace(tmp, self.path)
        return check


def judge(checked: list) -> dict:
    """Which points to extend ({(group, mu0, L): EXTEND_SCALE}); marks used / refused on the
    list (originals and any extensions already checked)."""
    extend = {}
    by_key: dict = {}
    for c in checked:
        by_key.setdefault((c.group, c.mu0, c.L), []).append(c)
    for key, cs in by_key.items():
        orig = next(c for c in cs if c.extension_of is None)
        ext = next((c for c in cs if c.extension_of is not None), None)
        for c in cs:
            c.used, c.refused = False, None
        status = orig.check["status"]
        if status == "pass":
            orig.used = True
        elif ext is None:
            extend[key] = EXTEND_SCALE
            orig.refused = "drift: extended (transient x{:g})".format(EXTEND_SCALE)
        else:
            orig.refused = "drift: replaced by its extension"
            if ext.check["status"] == "pass":
                ext.used = True
            else:
                ext.refused = f"extension {ext.check['status']} too ({ext.check['reason']}): refused, not used"
    return extend


def check_points(points, mode: str, cache: CheckCache, extended: dict, progress=None) -> list:
    out = []
    for p in points:
        if p.status != "done":
            continue
        g = p.grid
        size = _size(g["group"], g["mu0"], g["L"], mode)
        scale = extended.get((g["group"], g["mu0"], g["L"]), 1.0) if "transient-x" in p.label else 1.0
        if progress is not None:
            progress.note(f"steady state {p.label}")
        out.append(Checked(g["group"], g["mu0"], g["L"], p.label, p.file, size.grains, size.replicas,
                           size.transient_l2 * scale, p.wall_seconds, cache.get(p.file),
                           extension_of=plan.label(g["group"], g["mu0"], g["L"]) if scale != 1.0 else None))
    return out


# --- the sweep -------------------------------------------------------------------------

def sweep(points, directory: Path, mode: str, progress, workers: int, scheduler: str | None):
    """The points as one sweep (one index) with the one progress display; returns them."""
    from taichi_slides.paper.campaign import sweep_with_progress
    return sweep_with_progress(points, str(directory), {"by": "taichi_slides.paper.asymptotics", "mode": mode},
                               progress, workers, scheduler)


def run(mode: str, runs_dir: Path, progress, workers: int = 0, scheduler: str | None = None) -> Campaign:
    """Sweep, check, extend the drifting points once, check again; then the profiles."""
    from taichi_slides import sweep as sw
    runs_dir.mkdir(parents=True, exist_ok=True)
    points = sweep(plan.asymptotics_points(mode), runs_dir, mode, progress, workers, scheduler)
    failed = [p for p in points if p.status != "done"]
    if failed:
        raise SystemExit(sw.summary_line(points, str(runs_dir)))
    cache = CheckCache(runs_dir)
    checked = check_points(points, mode, cache, {}, progress)
    extend = judge(checked)
    if extend:
        labels = {p.label for p in points}
        more = [p for p in plan.asymptotics_points(mode, extended=extend) if p.label not in labels]
        progress.bar.total += len(more)
        allp = sweep(plan.asymptotics_points(mode) + more, runs_dir, mode, progress, workers, scheduler)
        bad = [p for p in allp if p.status != "done"]
        if bad:
            raise SystemExit(sw.summary_line(allp, str(runs_dir)))
        checked += check_points([p for p in allp if p.label not in labels], mode, cache, extend, progress)
        judge(checked)
    camp = Campaign(mode, runs_dir, checked)
    camp.profiles = profiles(mode, runs_dir, progress)
    return camp


def from_files(mode: str, runs_dir: Path, progress=None, profile_dir: Path | None = None) -> Campaign:
    """The campaign from the points whose files are done in RUNS, read only (no run started):
    for outputs from a folder a sweep is still filling.  Every point of the plan is found by
    its configuration's hash and probed (RUNS/index.json says only what the last sweep run);
    an extension counts where its file exists.  Drifting points whose extension has not run
    stay refused ("extension pending")."""
    from taichi_slides import sweep as sw
    base = plan.asymptotics_points(mode)
    every = {(p.grid["group"], p.grid["mu0"], p.grid["L"]): EXTEND_SCALE for p in base}
    labels = {p.label for p in base}
    pts = []
    for p in base + [p for p in plan.asymptotics_points(mode, extended=every) if p.label not in labels]:
        sw.resolve(p, str(runs_dir))
        sw.probe(p)
        if p.label in labels or os.path.lexists(p.file):
            pts.append(p)
    cache = _ReadOnlyCache(runs_dir)
    extended = {(p.grid["group"], p.grid["mu0"], p.grid["L"]): EXTEND_SCALE for p in pts if "transient-x" in p.label}
    checked = check_points(pts, mode, cache, extended, progress)
    judge(checked)
    for c in checked:
        if c.refused and c.refused.startswith("drift: extended"):
            c.refused = "drift: extension pending (not yet run)"
    camp = Campaign(mode, runs_dir, checked)
    camp.profiles = profiles(mode, profile_dir or runs_dir, progress, compute=False)
    return camp


class _ReadOnlyCache(CheckCache):
    """The check cache of a folder another process writes: read it, never write it."""

    def get(self, path: str) -> dict:
        st = os.stat(path)
        hit = self.data.get(os.path.basename(path))
        if hit is not None and hit.get("stamp") == [st.st_size, int(st.st_mtime)]:
            return hit["check"]
        return check_file(path)


# --- the density profile ---------------------------------------------------------------

def profile_args(mode: str, mu0: float) -> dict:
    s = PROFILE[mode]
    L = s["L"]
    return dict(L=L, mu0=mu0, replicas=s["replicas"], seed=int(plan.seed("profile", mu0, L)),
                transient=int(s["transient_l2"] * L * L), samples=s["samples"], every=int(s["every_l2"] * L * L),
                batches=s["batches"], hc=2, sigma_c=8, boundary="open")


def profile_path(runs_dir: Path, args: dict) -> Path:
    key = hashlib.sha256(json.dumps(args, sort_keys=True).encode()).hexdigest()[:10]
    return runs_dir / "profile" / f"profile_mu0-{args['mu0']}_L-{args['L']}_{key}.npz"


def profiles(mode: str, runs_dir: Path, progress=None, compute: bool = True) -> dict:
    """{mu0: dict of the profile} from RUNS/profile/*.npz (keyed by a hash of the sampler's
    arguments), sampled where missing (compute; CPU minutes per mu0 at L = 512)."""
    out = {}
    started = False
    for mu0 in PROFILE[mode]["mu0"]:
        args = profile_args(mode, mu0)
        path = profile_path(runs_dir, args)
        if not path.exists():
            if not compute:
                continue
            from taichi_slides import runtime
            from taichi_slides.paper.profile import sample_profile
            if not started:
                runtime.init("cpu")
                started = True
            if progress is not None:
                progress.note(f"profile mu0 = {mu0}")
            prof = sample_profile(**args)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".partial.npz")
            np.savez_compressed(tmp, rows=prof.rows, h=prof.h, h_err=prof.h_err, wall_seconds=prof.wall_seconds,
                                args=json.dumps(args))
            os.replace(tmp, path)
        with np.load(path) as z:
            out[mu0] = {"L": args["L"], "rows": z["rows"], "h": z["h"], "h_err": z["h_err"],
                        "wall_seconds": float(z["wall_seconds"]), "args": json.loads(str(z["args"]))}
        if progress is not None:
            progress.step(f"profile mu0 = {mu0}")
    return out


# --- the mode ----------------------------------------------------------------------------

def main(a, Progress, load) -> int:
    """`reproduce.py --asymptotics`: run (or, with --no-run, read) the campaign, analyse, draw, write."""
    from taichi_slides.paper import asym_draw, asym_numbers, asym_report
    from taichi_slides.paper.experiments import machine
    t0 = time.perf_counter()
    n = len(plan.asymptotics_points(a.mode)) + len(PROFILE[a.mode]["mu0"]) + len(plan.FSS_MU0) + \
        len(asym_draw.OUTPUTS) + 1
    progress = Progress(n, a.quiet)
    a.media_dir.mkdir(parents=True, exist_ok=True)
    try:
        if a.no_run:
            camp = from_files(a.mode, a.runs_dir, progress)
        else:
            camp = run(a.mode, a.runs_dir, progress, a.workers, a.scheduler)
        data = asym_numbers.analyse(camp, progress, getattr(a, "paper_runs", None))
        partial = partial_note(camp, data) if a.no_run else ""
        asym_draw.draw_all(data, a.media_dir, " (partial)" if partial else "")
        progress.step("figures")
        asym_report.write(data, a.media_dir, machine(), partial)
        progress.step("wrote fss.md, fss.json")
    finally:
        progress.close()
    print(f"reproduce: asymptotics ({a.mode}): outputs in {a.media_dir} ({time.perf_counter() - t0:.0f} s wall, "
          f"load average {load()})")
    return 0


def partial_note(camp: Campaign, data: dict) -> str:
    """Which sizes are in, for outputs made from a folder whose sweep has not finished."""
    want = plan.asymptotics_points(camp.mode)
    have = {p.label for p in camp.points}
    missing = [p.label for p in want if p.label not in have]
    if not missing:
        return ""
    Ls = {mu: s["L"] for mu, s in data["stats"].items()}
    star = data["mu0_star"]["L"] if data["mu0_star"] else []
    return (f"made from the finished points only ({len(want) - len(missing)} of {len(want)}, and "
            f"{len(have - {p.label for p in want})} extensions; not yet run: "
            f"{', '.join(missing)}). L used per mu0: " + "; ".join(f"mu0 = {m}: {l}" for m, l in Ls.items())
            + f"; mu0* grid at L = {star}.")
