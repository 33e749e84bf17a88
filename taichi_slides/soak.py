"""The soak test: one run killed at random moments (SIGKILL, SIGTERM, SIGINT mixed) and resumed
each time must equal, record for record, the same run done in one go (docs/reliability.md).

    python scripts/soak.py --faults 100 --dir DIR -- --L 64 --mu0 0.7 --replicas 2 --grains 100000000 ...

`soak` drives `python -m taichi_slides.simulate` in subprocesses and reads the files only
through `recorder.reader.read_run`; it writes nothing itself but its two run files in DIR.
"""
from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import time
from typing import Any, Callable, Sequence

import numpy as np

from .recorder.errors import RunFileError
from .recorder.journal import is_journal, open_checkpoint
from .recorder.reader import iter_records, read_run

SIGNALS = (signal.SIGKILL, signal.SIGTERM, signal.SIGINT)
GRACE_S = 30.0   # a run told to stop (SIGINT, SIGTERM) saves and exits within a batch or two
COUNTS = ("grains_recorded", "grains_per_replica", "target_per_replica", "replicas", "avalanches",
          "mean_outflow", "mean_mass", "mean_height", "transient_grains", "transient_settled")


def _default_signals() -> None:
    """In the child before it execs: SIGINT and SIGTERM at their defaults, as a terminal's
    Ctrl-C and a scheduler meet a run, whatever the soak itself was started with (a job
    started with SIGINT ignored, e.g. from a script without job control, passes that on)."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_DFL)


def _simulate(args: Sequence[str], env: dict | None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "taichi_slides.simulate", *args, "--quiet"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_signals)


def _partials(path: str) -> list[str]:
    folder, base = os.path.split(os.path.abspath(path))
    return [os.path.join(folder, n) for n in os.listdir(folder) if n.startswith(base + ".partial-")]


def _signal_masks(pid: int) -> dict[str, str]:
    """The kernel's view of `pid`'s signal dispositions (SigBlk, SigIgn, SigCgt), for the report
    of a signal that did not stop the run: which of them hid it."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return {k: v.strip() for k, v in (ln.split(":", 1) for ln in f) if k in ("SigBlk", "SigIgn", "SigCgt")}
    except OSError:
        return {}


def _since_last_write(path: str) -> float:
    """Seconds since the run's partial was last written: what a kill now loses (0 without one,
    or when it was renamed meanwhile: the run was saving after all)."""
    try:
        parts = _partials(path)
        return time.time() - max(os.path.getmtime(q) for q in parts) if parts else 0.0
    except OSError:
        return 0.0


def _done(path: str) -> bool:
    try:
        return os.path.exists(path) and read_run(path, records=False).status == "complete"
    except Exception:  # noqa: BLE001 (a damaged file is not done; the next resume says why)
        return False


def compare(a: str, b: str) -> dict[str, bool]:
    """Records, final state and summary counts of two run files: equal byte for byte?

    The records are compared in stretches (`iter_records`), so files of any length fit:
    loaded whole, the two files of the full soak (2 x 2 x 10^8 records) took 22 GB and
    the soak was killed for memory after both runs had finished."""
    x, y = read_run(a, records=False), read_run(b, records=False)
    names_x, names_y = sorted(x.fields), sorted(y.fields)
    same = names_x == names_y and int(x.state["recorded"]) == int(y.state["recorded"])
    if same:
        for (rx, px), (ry, py) in zip(iter_records(a, names_x), iter_records(b, names_y)):
            if rx != ry or any(px[k].tobytes() != py[k].tobytes() for k in names_x):
                same = False
                break
    out = {"records": same}
    out["state"] = (x.state["heights"].tobytes() == y.state["heights"].tobytes()
                    and x.state["grains"].tobytes() == y.state["grains"].tobytes()
                    and np.array_equal(x.state.get("thresholds"), y.state.get("thresholds"))  # held thresholds
                    and all(x.state["totals"][k].tobytes() == y.state["totals"][k].tobytes()
                            for k in y.state["totals"]))
    out["summary"] = all(np.array_equal(x.summary.get(k), y.summary.get(k)) for k in COUNTS)
    return out


MODES = ("mixed", "sigkill", "walltime", "fold")
TAKEN_S = 2.0       # a SIGINT or SIGTERM is honoured when the run has exited this long after it
KILL_WAIT_S = 30.0  # SLURM's KillWait: the walltime pairs' SIGKILL comes at most this long after the SIGTERM
POLL_S = 0.1        # how often a leg's newest checkpoint is looked at


def _journal_partials(path: str, pid: int | None = None) -> list[str]:
    """The journals beside `path` (`pid`: only that process's, NAME.partial-HOST-PID)."""
    return [q for q in _partials(path) if is_journal(q) and (pid is None or q.endswith(f"-{pid}"))]


def _newest_checkpoint(path: str, pid: int | None = None) -> tuple[int, int] | None:
    """(seq, recorded) of the newest complete checkpoint of the run's journal (`pid`: of that
    process's journal, not a dead leg's that the run is about to adopt), or None."""
    best = None
    for q in _journal_partials(path, pid):
        try:
            with open_checkpoint(q, scan=False) as cp:
                seen = (int(cp.meta["seq"]), cp.recorded)
        except (RunFileError, OSError, KeyError):
            continue   # no checkpoint yet, or gone meanwhile (the run folded and renamed it)
        best = seen if best is None or seen > best else best
    return best


class _Watch:
    """A leg's checkpoints as they appear: (seq, recorded, time first seen)."""

    def __init__(self, path: str):
        self.path, self.seen, self.pid = path, [], None

    def look(self) -> None:
        now = _newest_checkpoint(self.path, self.pid)
        if now is not None and (not self.seen or now[0] > self.seen[-1][0]):
            self.seen.append((now[0], now[1], time.perf_counter()))

    def wait(self, p: subprocess.Popen, seconds: float) -> bool:
        """Watch for `seconds` or until `p` exits; True if it exited."""
        end = time.perf_counter() + seconds
        while True:
            self.look()
            left = end - time.perf_counter()
            if left <= 0:
                return p.poll() is not None
            try:
                p.wait(timeout=min(POLL_S, left))
                return True
            except subprocess.TimeoutExpired:
                pass

    def rate(self) -> float | None:
        """Grains per replica per second between the first and last checkpoint seen."""
        if len(self.seen) < 2 or self.seen[-1][2] <= self.seen[0][2]:
            return None
        return (self.seen[-1][1] - self.seen[0][1]) / (self.seen[-1][2] - self.seen[0][2])

    def intervals(self) -> list[float]:
        return [b[2] - a[2] for a, b in zip(self.seen, self.seen[1:])]


def _stop(p: subprocess.Popen, sig: int, watch: _Watch, kill_after: float) -> dict[str, Any]:
    """Send `sig` (then SIGKILL after `kill_after` s if the run is still there); what happened."""
    out: dict[str, Any] = {"signal": signal.Signals(sig).name}
    t = time.perf_counter()
    if sig != signal.SIGKILL:
        p.send_signal(sig)
        exited = watch.wait(p, kill_after)
        out["exit_s"] = time.perf_counter() - t if exited else None
        if exited:
            return out
        out["masks"] = _signal_masks(p.pid) or {"masks": "unreadable"}
        out["killed_after_s"] = kill_after
    watch.look()
    before = watch.seen[-1] if watch.seen else None
    t_kill = time.perf_counter()
    p.kill()
    p.wait()
    out["sigkill"] = True
    # what the kill cost: the time since the newest checkpoint seen (a checkpoint completed
    # within the last POLL_S may be missed, so this errs long), and whether that checkpoint survived
    out["lost_s"] = t_kill - before[2] if before else None
    out["seq_before"] = before[0] if before else None
    after = _newest_checkpoint(watch.path, watch.pid)
    out["seq_after"] = after[0] if after else None
    out["checkpoint_kept"] = before is None or after is None or after[0] >= before[0]
    return out


def soak(run_args: Sequence[str], folder: str, faults: int, seed: int = 0, min_s: float = 2.0,
         max_s: float = 12.0, env: dict | None = None, log: Callable[[str], None] = print,
         mode: str = "mixed", base_grains: int | None = None, kill_wait: float | None = None) -> dict[str, Any]:
    """Stop the run `faults` times at random moments (uniform in [min_s, max_s] after each
    start), resuming each time, then let it finish; run it once more in one go; compare.

    mode: mixed (SIGKILL, SIGTERM, SIGINT drawn), sigkill (SIGKILL only), walltime (SIGTERM,
    then SIGKILL after a delay uniform in [0, 30] s if the run is still there, as SLURM ends a
    job), fold (first an uncut run of `base_grains` grains makes the file, then every leg is a
    resume of it for 1/faults of the grains left, stopped by SIGKILL or SIGTERM: the stops land in
    the resumes' checks and folds of that file into a new one).  `kill_wait`: the walltime pairs' delay, fixed (SLURM's KillWait of 30 s:
    does a large state's graceful exit fit in it?)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}")
    rng = random.Random(seed)
    ref, path = os.path.join(folder, "once.h5"), os.path.join(folder, "soak.h5")
    # fold: a base file left by an earlier soak of the same run (complete, base_grains) is reused
    reuse = mode == "fold" and _done(path) and _furthest(path) == base_grains
    for p in (ref, *_partials(ref), *(() if reuse else (path, *_partials(path)))):
        if os.path.exists(p):
            raise FileExistsError(f"{p} exists: give the soak an empty --dir")
    legs: list[dict[str, Any]] = []
    t_base = 0.0
    if mode == "fold":
        if not base_grains:
            raise ValueError("fold mode needs base_grains")
        total = int(_flag(run_args, "--grains"))
    if mode == "fold" and reuse:
        log(f"base file: {os.path.getsize(path) / 1e9:.2f} GB, {base_grains} grains, reused")
    elif mode == "fold":
        t_base = _uncut([*_with_flag(run_args, "--grains", str(base_grains)), "--out", path], env, "the base run")
        log(f"base file: {os.path.getsize(path) / 1e9:.2f} GB, {base_grains} grains, {t_base:.0f} s")
    t0 = time.perf_counter()
    started = False
    while True:
        if mode == "fold":   # every leg continues the base file to the run's grains: how many are left?
            left = total - _furthest(path)
            if left <= 0 and _done(path):
                break
            # a leg continues by at most 1/faults of the grains beyond the base, so that every
            # leg ends in a fold of the large file (the stops land in it, its check or its run)
            step = min(left, max(1, (total - base_grains) // max(1, faults)))
            args = ["--resume", "--out", path, *(["--grains", str(step)] if left > 0 else [])]
            resume = True
        else:
            if started and _done(path):   # complete (perhaps killed after its last rename, before it exited)
                break
            resume = started and (os.path.exists(path) or bool(_partials(path)))
            args = ["--resume", "--out", path] if resume else [*run_args, "--out", path]
        size = os.path.getsize(path) if os.path.exists(path) else 0
        start = time.perf_counter()
        watch = _Watch(path)
        p = _simulate(args, env)
        watch.pid = p.pid
        started = True
        leg: dict[str, Any] = {"resume": resume, "file_bytes": size, "signal": None}
        if len([g for g in legs if g["signal"]]) < faults and not watch.wait(p, rng.uniform(min_s, max_s)):
            if mode == "mixed":
                sig, after = rng.choice(SIGNALS), GRACE_S
            elif mode == "sigkill":
                sig, after = signal.SIGKILL, 0.0
            elif mode == "walltime":
                sig, after = signal.SIGTERM, rng.uniform(0.0, KILL_WAIT_S) if kill_wait is None else kill_wait
            else:
                sig, after = rng.choice((signal.SIGKILL, signal.SIGTERM)), GRACE_S
            leg.update(_stop(p, sig, watch, after))
        _, err = p.communicate()
        leg.update(rc=p.returncode, seconds=time.perf_counter() - start, rate=watch.rate(),
                   intervals=watch.intervals(),
                   notes=[ln for ln in err.splitlines() if any(w in ln for w in ("adopted", "set aside", "removed"))])
        legs.append(leg)
        if leg["signal"] is None and p.returncode not in (0,):
            if "does not exist" in err and not os.path.exists(path):
                continue   # killed before its first checkpoint: nothing to resume, start afresh
            raise RuntimeError(f"leg {len(legs)} failed (exit {p.returncode}): {err.strip()[-500:]}")
        if "masks" in leg and leg["signal"] != "SIGKILL" and mode != "walltime":
            log(f"leg {len(legs)}: the {leg['signal']} was not taken within {GRACE_S:g} s; killed instead "
                f"(signal masks {leg['masks']})")
        what = leg["signal"] or "finished"
        if leg.get("exit_s") is not None:
            what += f" (exited {leg['exit_s']:.2f} s after it)"
            if leg["exit_s"] > TAKEN_S:   # what the run said it was doing when it stopped
                leg["said"] = next((ln for ln in reversed(err.splitlines()) if ln.strip()), "")
                what += f" [it said: {leg['said'][-200:]}]"
        elif leg.get("sigkill") and leg["signal"] != "SIGKILL":
            what += f", SIGKILL {leg['killed_after_s']:.1f} s later"
        if leg.get("lost_s") is not None:
            what += f"; {leg['lost_s']:.2f} s since the last checkpoint"
        log(f"leg {len(legs)}: {what} after {leg['seconds']:.1f} s "
            f"(file {size / 1e6:.1f} MB{', resumed' if resume else ''})" + "".join(f"; {n}" for n in leg["notes"]))
    faulted = time.perf_counter() - t0
    once = _uncut([*run_args, "--out", ref], env, "the run in one go")
    d = read_run(path, records=False)
    return _report(mode, legs, d, compare(path, ref), faulted, once, t_base, os.path.getsize(path))


def _uncut(args: list[str], env: dict | None, what: str) -> float:
    """Run simulate to its end, unstopped; its wall seconds."""
    t = time.perf_counter()
    q = _simulate(args, env)
    _, err = q.communicate()
    if q.returncode != 0:
        raise RuntimeError(f"{what} failed: {err.strip()[-500:]}")
    return time.perf_counter() - t


def _furthest(path: str) -> int:
    """Grains per replica recorded by the run file or a dead leg's journal beside it, whichever is
    further (what the next resume continues from, once the recovery has adopted the journal)."""
    best = 0
    try:
        best = int(read_run(path, records=False).state["recorded"])
    except Exception:  # noqa: BLE001 (no file yet, or one the recovery sets aside: the journal counts)
        pass
    seen = _newest_checkpoint(path)
    return max(best, seen[1]) if seen else best


def _flag(args: Sequence[str], name: str) -> str:
    return list(args)[list(args).index(name) + 1]


def _with_flag(args: Sequence[str], name: str, value: str) -> list[str]:
    out = list(args)
    out[out.index(name) + 1] = value
    return out


def _spread(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    v = np.sort(np.asarray(values, float))
    return {"n": int(v.size), "min": float(v[0]), "median": float(np.median(v)),
            "p90": float(np.quantile(v, 0.9)), "max": float(v[-1])}


def _not_taken(g: dict[str, Any]) -> bool:
    """A SIGTERM or SIGINT after which the run was still there TAKEN_S later (a walltime pair's
    SIGKILL that came sooner than that leaves it untested, not failed)."""
    if g.get("exit_s") is not None:
        return g["exit_s"] > TAKEN_S
    return g.get("killed_after_s", 0.0) > TAKEN_S


def passed(r: dict[str, Any]) -> bool:
    """The soak's verdict: identical results, no partial set aside, no completed checkpoint lost,
    every SIGINT and SIGTERM taken within TAKEN_S."""
    return (all(r["equal"].values()) and r["set_aside"] == 0 and r["checkpoints_lost"] == 0
            and r["not_taken_within_2s"] == 0)


def _report(mode, legs, d, equal, faulted, once, t_base, size) -> dict[str, Any]:
    stopped = [g for g in legs if g["signal"]]
    kills = [g for g in stopped if g.get("sigkill")]
    rates = [g["rate"] for g in legs if g.get("rate")]
    rate = float(np.median(rates)) if rates else 0.0
    lost_s = [g["lost_s"] for g in kills if g.get("lost_s") is not None]
    exits = [g["exit_s"] for g in stopped if g.get("exit_s") is not None]
    soft = [g for g in stopped if g["signal"] != "SIGKILL"]
    return {"mode": mode, "faults": len(stopped),
            "by_signal": {s.name: sum(g["signal"] == s.name for g in legs) for s in SIGNALS},
            "sigkills": len(kills),
            "graceful": sum(g.get("exit_s") is not None for g in soft),
            "not_taken_within_2s": sum(_not_taken(g) for g in soft),
            "exit_s": _spread(exits),
            "legs": len(legs), "grains_per_replica": int(d.state["recorded"]),
            "replicas": int(d.state["grains"].shape[0]), "file_bytes": size,
            "equal": equal, "wall_faulted_s": faulted, "wall_once_s": once, "wall_base_s": t_base,
            "fault_cost_s": faulted - once,
            "checkpoint_interval_s": _spread([x for g in legs for x in g["intervals"]]),
            "lost_s": _spread(lost_s),
            "lost_grains": _spread([s * rate for s in lost_s]),
            "checkpoints_lost": sum(not g.get("checkpoint_kept", True) for g in kills),
            "adopted": sum(any("adopted" in n for n in g["notes"]) for g in legs),
            "set_aside": sum(any("set aside" in n for n in g["notes"]) for g in legs),
            "resume_legs": [(g["file_bytes"], g["seconds"]) for g in legs if g["resume"]]}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/soak.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--faults", type=int, default=100)
    p.add_argument("--dir", required=True, help="an empty folder for the two run files")
    p.add_argument("--seed", type=int, default=0, help="seed of the kill times and signals")
    p.add_argument("--min", type=float, default=2.0, help="earliest kill, seconds after a start")
    p.add_argument("--max", type=float, default=12.0, help="latest kill, seconds after a start")
    p.add_argument("--mode", choices=MODES, default="mixed",
                   help="mixed: SIGKILL, SIGTERM and SIGINT drawn; sigkill: SIGKILL only; walltime: SIGTERM "
                        "then SIGKILL 0 to 30 s later (SLURM); fold: kills during the resumes of a large file")
    p.add_argument("--kill-wait", type=float, help="walltime mode: SIGKILL this many seconds after the SIGTERM "
                   "(default: drawn in 0 .. 30)")
    p.add_argument("--base-grains", type=int, help="fold mode: grains of the uncut run that makes the large file")
    p.add_argument("run", nargs=argparse.REMAINDER, help="-- then the simulate flags of the run (no --out)")
    a = p.parse_args(argv)
    run = a.run[1:] if a.run[:1] == ["--"] else a.run
    if a.faults < 0 or not 0 < a.min <= a.max:
        print("soak: error: need --faults >= 0 and 0 < --min <= --max", file=sys.stderr)
        return 2
    if (a.mode == "fold") != (a.base_grains is not None) or (a.base_grains is not None and a.base_grains < 1):
        print("soak: error: --base-grains (>= 1, fewer than the run's --grains) goes with --mode fold, and only there",
              file=sys.stderr)
        return 2
    os.makedirs(a.dir, exist_ok=True)
    r = soak(run, a.dir, a.faults, a.seed, a.min, a.max, log=lambda s: print(s, flush=True),
             mode=a.mode, base_grains=a.base_grains, kill_wait=a.kill_wait)
    for k, v in r.items():
        if k != "resume_legs":
            print(f"{k}: {v}")
    print("resume legs (file MB, seconds):", ", ".join(f"{b / 1e6:.1f}:{s:.1f}" for b, s in r["resume_legs"]))
    print("passed" if passed(r) else "FAILED")
    return 0 if passed(r) else 1
