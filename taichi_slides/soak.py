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


def soak(run_args: Sequence[str], folder: str, faults: int, seed: int = 0, min_s: float = 2.0,
         max_s: float = 12.0, env: dict | None = None, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Kill the run `faults` times at random moments (uniform in [min_s, max_s] after each
    start), resuming each time, then let it finish; run it once more in one go; compare."""
    rng = random.Random(seed)
    ref, path = os.path.join(folder, "once.h5"), os.path.join(folder, "soak.h5")
    for p in (ref, path, *_partials(path), *_partials(ref)):
        if os.path.exists(p):
            raise FileExistsError(f"{p} exists: give the soak an empty --dir")
    legs: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    while True:
        if legs and _done(path):   # complete (perhaps killed after its last rename, before it exited)
            break
        resume = os.path.exists(path) or bool(_partials(path))
        size = os.path.getsize(path) if os.path.exists(path) else 0
        start = time.perf_counter()
        p = _simulate(["--resume", "--out", path] if resume else [*run_args, "--out", path], env)
        leg: dict[str, Any] = {"resume": resume, "file_bytes": size, "signal": None}
        if len([g for g in legs if g["signal"]]) < faults:
            try:
                p.wait(timeout=rng.uniform(min_s, max_s))
            except subprocess.TimeoutExpired:
                sig = rng.choice(SIGNALS)
                leg["lost_s"] = _since_last_write(path) if sig == signal.SIGKILL else 0.0
                p.send_signal(sig)
                leg["signal"] = signal.Signals(sig).name
                if sig != signal.SIGKILL:
                    try:
                        p.wait(timeout=GRACE_S)
                    except subprocess.TimeoutExpired:  # the run did not take it: say so, then kill
                        leg["lost"] = _signal_masks(p.pid) or {"masks": "unreadable"}
                        leg["lost_s"] = _since_last_write(path)
                        p.kill()
        _, err = p.communicate()
        leg.update(rc=p.returncode, seconds=time.perf_counter() - start,
                   notes=[ln for ln in err.splitlines() if any(w in ln for w in ("adopted", "set aside", "removed"))])
        legs.append(leg)
        if leg["signal"] is None and p.returncode not in (0,):
            if "does not exist" in err and not os.path.exists(path):
                continue   # killed before its first checkpoint: nothing to resume, start afresh
            raise RuntimeError(f"leg {len(legs)} failed (exit {p.returncode}): {err.strip()[-500:]}")
        if "lost" in leg:
            log(f"leg {len(legs)}: the {leg['signal']} was not taken within {GRACE_S:g} s; killed instead "
                f"(signal masks {leg['lost']})")
        log(f"leg {len(legs)}: {leg['signal'] or 'finished'} after {leg['seconds']:.1f} s "
            f"(file {size / 1e6:.1f} MB{', resumed' if resume else ''})" + "".join(f"; {n}" for n in leg["notes"]))
    faulted = time.perf_counter() - t0
    t1 = time.perf_counter()
    q = _simulate([*run_args, "--out", ref], env)
    _, err = q.communicate()
    if q.returncode != 0:
        raise RuntimeError(f"the run in one go failed: {err.strip()[-500:]}")
    once = time.perf_counter() - t1
    d = read_run(path, records=False)
    rate = float(d.summary.get("grains_per_second") or 0.0)   # all replicas, per second of the last leg
    killed = [g for g in legs if g["signal"]]
    return {"faults": len(killed), "by_signal": {s.name: sum(g["signal"] == s.name for g in legs) for s in SIGNALS},
            "lost_then_killed": sum("lost" in g for g in killed),
            "legs": len(legs), "grains_per_replica": int(d.state["recorded"]),
            "replicas": int(d.state["grains"].shape[0]),
            "equal": compare(path, ref), "wall_faulted_s": faulted, "wall_once_s": once,
            "fault_cost_s": faulted - once,
            "driven_twice_estimate": int(sum(g.get("lost_s", 0.0) for g in killed) * rate),
            "lost_signals": [g["lost"] for g in killed if "lost" in g],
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
    p.add_argument("run", nargs=argparse.REMAINDER, help="-- then the simulate flags of the run (no --out)")
    a = p.parse_args(argv)
    run = a.run[1:] if a.run[:1] == ["--"] else a.run
    if a.faults < 0 or not 0 < a.min <= a.max:
        print("soak: error: need --faults >= 0 and 0 < --min <= --max", file=sys.stderr)
        return 2
    os.makedirs(a.dir, exist_ok=True)
    r = soak(run, a.dir, a.faults, a.seed, a.min, a.max, log=lambda s: print(s, flush=True))
    for k, v in r.items():
        if k != "resume_legs":
            print(f"{k}: {v}")
    print("resume legs (file MB, seconds):", ", ".join(f"{b / 1e6:.1f}:{s:.1f}" for b, s in r["resume_legs"]))
    return 0 if all(r["equal"].values()) else 1
