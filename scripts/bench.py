"""Whole-process benchmark against a plain C implementation (speed targets live here).

    python scripts/bench.py              # the six workloads of issue 10, 3 repeats
    python scripts/bench.py --quick      # a smoke run: small runs, one repeat
    python scripts/bench.py --only 1,3   # some of the workloads (numbers of the table)
    python scripts/bench.py --floor      # only the floor table (kernel and C, part by part)

For each workload (hc = 2, sigma_c = 8, random start, a fixed transient of
G/2 grains) it runs whole processes: the project's command line with
recording (an HDF5 file of all eight observables, as a user runs it) and
`scripts/c_reference/slides_ref.c` (the same rules, compiled with `cc -O2`,
recording the eight observables into memory and writing them out), each for G
and 2G recorded grains.  The marginal cost per grain, (cost(2G) - cost(G)) / G,
cancels start-up, imports and compilation.  It prints:

- the recording phase alone (the project's, timed inside the child from the first to
  the last recorded grain, wall and CPU, plus the writer process's CPU beyond its
  start-up) against C's own timer of its recorded loop: the targets are read here,
  since the marginal costs below are differences of two noisy runs;
- the floor, part by part: the engine alone against C's loop, as a fixed cost per
  grain (a null model in which nothing topples) and a cost per toppling;
- per grain, project and C, and their ratio (target: <= 0.6 on one thread);
- grains/s and topplings/s of both;
- the speed-up of 2 threads with 2 replicas over 1 thread with 1 replica
  (target: >= 1.8 at L = 64, mu0 = 0.7 and L = 128, mu0 = 0.4), beside the
  machine's two-process ceiling: two 1-thread C processes at once against one
  alone, measured in the same invocation, so a busy host can be told apart
  from a regression, and the speed-up of the engine alone (no file), the ceiling of
  the recording phase's, with what the recording adds per replica-grain; the
  target is read on the median of --rounds per-round ratios (a 1 x 1 and a 2 x 2
  run back to back), the steadiest figure on a host whose speed swings for minutes;
- the project's marginal cost split into kernel, host-side record handling,
  HDF5 writing and compression, and Python overhead (the rest);
- whether the project's records equal C's bit for bit (they must: same hash).

Costs are CPU seconds (user + system, of the whole process and all its
threads) unless marked wall: on a shared host a process's wall time is
inflated by other processes while its CPU time is not.  The thread speed-ups
are necessarily wall-clock.  Each figure is the minimum over --repeats
interleaved runs (project and C alternate, so both meet the same noise).

The project's runs go through `taichi_slides.simulate.main` in a child
process started as `bench.py --child`, which only adds timers around the
engine's and the writer's calls (a few per batch) to give the split.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "scripts"))
sys.path.insert(0, ROOT)

TARGET_RATIO = 0.6
TARGET_SPEEDUP = 1.8
SPEEDUP_WORKLOADS = (2, 3)  # the target's two workloads (numbers in WORKLOADS, from 1)


@dataclass(frozen=True)
class Workload:
    label: str
    model: dict
    grains: int  # G: recorded grains per replica of the shorter run; the marginal G grains
    # cost the project about 2 s of CPU, so the noise of start-up (about 0.1 s) stays small


WORKLOADS = (
    Workload("L=32 mu0=0.7 open", dict(L=32, mu0=0.7), 500_000),
    Workload("L=64 mu0=0.7 open", dict(L=64, mu0=0.7), 300_000),
    Workload("L=128 mu0=0.4 open", dict(L=128, mu0=0.4), 150_000),
    Workload("L=128 mu0=1 periodic", dict(L=128, mu0=1.0, boundary="periodic"), 150_000),
    Workload("L=48 mu0=0.2 periodic", dict(L=48, mu0=0.2, boundary="periodic"), 300_000),
    Workload("L=512 mu0=0.7 open", dict(L=512, mu0=0.7), 30_000),
)
SEED = 1
# A private Taichi offline cache: the shared one's lock, contended by other
# processes, sometimes fails and the kernel is then compiled from scratch.
CHILD_ENV = {**os.environ, "TI_OFFLINE_CACHE_FILE_PATH": os.path.join(
    tempfile.gettempdir(), f"taichi_slides_bench_ticache-{os.getuid()}")}
PARTS = ("kernel", "records", "hdf5", "writer", "python")
PART_NAMES = {"kernel": "kernel", "records": "record handling", "hdf5": "HDF5 / hand-off",
              "writer": "writer process", "python": "Python overhead"}


# --- the child: the project's command line with timers -------------------------

class _Timers:
    """CPU and wall seconds spent inside wrapped methods, by part.

    A call inside a call of the same part is not counted twice; everything
    inside `compile` (which runs the kernels once) counts as compile only."""

    def __init__(self):
        self.cpu = {}
        self.wall = {}
        self.active = set()

    def wrap(self, cls, name: str, part: str) -> None:
        inner = getattr(cls, name)
        timers = self

        def timed(*args, **kwargs):
            # the old engine compiled with a kernel call of 0 grains
            key = "compile" if part == "kernel" and isinstance(args[1], int) and args[1] == 0 else part
            if key in timers.active or "compile" in timers.active:
                return inner(*args, **kwargs)
            timers.active.add(key)
            c0, w0 = time.process_time(), time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                timers.active.discard(key)
                timers.cpu[key] = timers.cpu.get(key, 0.0) + time.process_time() - c0
                timers.wall[key] = timers.wall.get(key, 0.0) + time.perf_counter() - w0

        setattr(cls, name, timed)


def child(profile_path: str, argv: list[str]) -> int:
    """Run the command line as `python -m taichi_slides.simulate` would, timing its parts."""
    from taichi_slides import engine, simulate
    from taichi_slides.recorder.writer import RunWriter
    timers = _Timers()
    cls = engine.FastEngine
    if hasattr(cls, "compile"):
        timers.wrap(cls, "compile", "compile")
    timers.wrap(cls, "_run_batch" if hasattr(cls, "_run_batch") else "_run_chunk", "kernel")
    timers.wrap(cls, "run", "engine_run")      # kernel + record handling
    if hasattr(cls, "run_ahead"):              # replicas that run ahead (2 x 2)
        timers.wrap(cls, "_run_ahead_batch", "kernel")
        timers.wrap(cls, "run_ahead", "engine_run")
    from taichi_slides import runner
    timers.wrap(runner._Run, "record", "recording")  # the recording phase, whole
    writers = [RunWriter]
    try:  # the background writer: in this process only the hand-off is timed
        from taichi_slides import recorder_process
        writers.append(recorder_process.BackgroundWriter)
    except ImportError:
        pass
    for cls in writers:
        for name in ("append_records", "write_state", "write_summary", "write_transient", "update_maps",
                     "checkpoint", "flush", "commit"):
            if hasattr(cls, name):
                timers.wrap(cls, name, "hdf5")
    code = simulate.main(argv)
    # the writer process (if any) has been reaped: its CPU time is this process's children's
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    timers.cpu["writer"] = kids.ru_utime + kids.ru_stime
    with open(profile_path, "w") as fh:
        json.dump({"cpu": timers.cpu, "wall": timers.wall}, fh)
    return code


def engine_child(spec: str) -> int:
    """Print the wall seconds per replica-grain of the fast engine alone (no file), with
    THREADS threads and as many replicas, after a transient; spec = JSON of
    {"threads", "model", "grains"}.  A process of its own: the thread count is fixed
    when Taichi starts.  Calls as the recording phase makes them: the run's batch, and
    with more than one replica, replicas that run ahead (by up to a batch)."""
    from taichi_slides import ModelConfig, runtime
    from taichi_slides.config import DEFAULT_RUN_BATCH
    a = json.loads(spec)
    runtime.init("cpu", threads=a["threads"])
    ahead = a["threads"] > 1
    eng = floor_engine(ModelConfig(hc=2, sigma_c=8, **a["model"]), a["grains"], null=False,
                       replicas=a["threads"], batch=DEFAULT_RUN_BATCH, ahead=ahead)
    t0 = time.perf_counter()
    if ahead:
        done, most = 0, DEFAULT_RUN_BATCH
        while done < a["grains"]:
            n = min(most, a["grains"] - done)
            done += eng.run_ahead(n, most, until=a["grains"] - done)["size"].shape[1]
    else:
        eng.run(a["grains"])
    print(json.dumps({"wall": (time.perf_counter() - t0) / (a["grains"] * a["threads"])}))
    eng.close()
    return 0


# --- running whole processes ----------------------------------------------------

def timed_process(cmd: list[str]) -> dict:
    """Run one process; its wall seconds and CPU seconds (user + system, all threads).

    The CPU time is the growth of RUSAGE_CHILDREN, so processes run one at a time here."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, env=CHILD_ENV)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])} ... failed ({proc.returncode}): {proc.stderr.decode()[-800:]}")
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    return {"wall": wall, "cpu": cpu, "stdout": proc.stdout.decode()}


@dataclass
class Runner:
    tmp: str
    exe: str | None
    log: list = field(default_factory=list)

    def project(self, w: Workload, grains: int, threads: int, replicas: int, tag: str) -> dict:
        out = os.path.join(self.tmp, f"p-{tag}.h5")
        prof = os.path.join(self.tmp, f"p-{tag}.json")
        m = w.model
        argv = ["--L", str(m["L"]), "--mu0", str(m["mu0"]), "--boundary", m.get("boundary", "open"),
                "--hc", "2", "--sigma-c", "8", "--init", "random", "--transient", str(w.grains // 2),
                "--grains", str(grains), "--replicas", str(replicas), "--threads", str(threads),
                "--seed", str(SEED), "--quiet", "--force", "--out", out]
        r = timed_process([sys.executable, os.path.abspath(__file__), "--child", prof, "--", *argv])
        with open(prof) as fh:
            r["parts"] = json.load(fh)
        r["out"] = out
        return r

    def engine_alone(self, w: Workload, grains: int, threads: int) -> float:
        """Wall seconds per replica-grain of the engine alone, THREADS threads x THREADS replicas."""
        spec = json.dumps({"threads": threads, "model": w.model, "grains": grains})
        r = timed_process([sys.executable, os.path.abspath(__file__), "--engine-child", spec])
        return json.loads(r["stdout"].strip().splitlines()[-1])["wall"]

    def c(self, w: Workload, grains: int, tag: str, transient: int | None = None) -> dict:
        from c_reference import ref
        from taichi_slides import ModelConfig
        out = os.path.join(self.tmp, f"c-{tag}.bin")
        cfg = ModelConfig(hc=2, sigma_c=8, **w.model)
        cmd = ref.command(self.exe, cfg, 1, SEED, "random",
                          w.grains // 2 if transient is None else transient, grains, out)
        r = timed_process(cmd)
        r["out"] = out
        return r

    def c_pair(self, w: Workload, grains: int) -> float:
        """Wall seconds of two 1-thread C processes run at once."""
        from c_reference import ref
        from taichi_slides import ModelConfig
        cfg = ModelConfig(hc=2, sigma_c=8, **w.model)
        cmds = [ref.command(self.exe, cfg, 1, SEED + k, "random", 0, grains,
                            os.path.join(self.tmp, f"pair{k}.bin")) for k in (0, 1)]
        t0 = time.perf_counter()
        procs = [subprocess.Popen(c, stdout=subprocess.DEVNULL) for c in cmds]
        for p in procs:
            p.wait()
        return time.perf_counter() - t0


def records_of_file(path: str) -> dict:
    import h5py
    with h5py.File(path, "r") as f:
        return {k: f["records"][k][()] for k in f["records"]}


def marginal(short: list[dict], long: list[dict], grains: int, key: str) -> float:
    """(min cost of the 2G runs - min cost of the G runs) / G, per grain."""
    return (min(r[key] for r in long) - min(r[key] for r in short)) / grains


def part_marginal(short: list[dict], long: list[dict], grains: int) -> dict:
    """The marginal CPU cost per grain, split into PARTS (from the fastest run of each length)."""
    def split(r):
        p = r["parts"]["cpu"]
        kernel = p.get("kernel", 0.0)          # inside engine_run
        records = p.get("engine_run", 0.0) - kernel
        hdf5 = p.get("hdf5", 0.0)
        writer = p.get("writer", 0.0)
        return {"kernel": kernel, "records": records, "hdf5": hdf5, "writer": writer,
                "python": r["cpu"] - kernel - records - hdf5 - writer - p.get("compile", 0.0)}
    a = split(min(short, key=lambda r: r["cpu"]))
    b = split(min(long, key=lambda r: r["cpu"]))
    return {k: (b[k] - a[k]) / grains for k in PARTS}


def bench_workload(run: Runner, k: int, w: Workload, repeats: int, threads_too: bool,
                   rounds: int = 0) -> dict:
    """One workload's figures.  rounds: for the 2-thread speed-up, rounds of a 1 x 1 and a
    2 x 2 run of 2G grains back to back (the repeats' own pairs count as rounds), whose
    per-round ratios give a median and a range: the host's swings last minutes, so a
    ratio of two runs made seconds apart is steadier than one of two minima."""
    import numpy as np
    G = w.grains
    res = {"workload": w.label, "grains": G}
    p1 = {G: [], 2 * G: []}
    c1 = {G: [], 2 * G: []}
    p2 = {G: [], 2 * G: []}
    pairs, alone = [], []
    engine = {1: [], 2: []}  # the engine alone, 1 x 1 and 2 x 2: the ceiling of the phase's speed-up
    # warm-ups: compile (or load from the cache) every kernel shape before timing
    warm = {}
    for threads, replicas in ((1, 1), (2, 2)) if threads_too else ((1, 1),):
        warm[threads] = run.project(Workload(w.label, w.model, 64), 64, threads, replicas, f"{k}-warm")
    for rep in range(repeats):  # interleaved, so that all meet the same noise
        for n in (G, 2 * G):
            p1[n].append(run.project(w, n, 1, 1, f"{k}-{n}"))
            if threads_too:  # straight after its 1 x 1: the pair is one of the rounds
                p2[n].append(run.project(w, n, 2, 2, f"{k}-{n}-2x2"))
            if run.exe:
                c1[n].append(run.c(w, n, f"{k}-{n}"))
        if threads_too:
            for threads in (1, 2):
                engine[threads].append(run.engine_alone(w, 2 * G, threads))
        if threads_too and run.exe:
            alone.append(run.c(w, 2 * G, f"{k}-alone", transient=0)["wall"])
            pairs.append(run.c_pair(w, 2 * G))
    def phase(r, replicas):  # a 2G-grain run's recording phase, wall per replica-grain
        return r["parts"]["wall"]["recording"] / (replicas * 2 * G)

    round_ratios = [phase(a, 1) / phase(b, 2) for a, b in zip(p1[2 * G], p2[2 * G])] if threads_too else []
    for rep in range(max(0, rounds - repeats) if threads_too else 0):
        # the order alternates, so that a host drifting within a round favours neither
        order = ((1, 1), (2, 2)) if rep % 2 else ((2, 2), (1, 1))
        got = {t: run.project(w, 2 * G, t, r_, f"{k}-round-{t}x{r_}") for t, r_ in order}
        round_ratios.append(phase(got[1], 1) / phase(got[2], 2))
    recs = records_of_file(p1[2 * G][-1]["out"])
    mass = float(recs["mass"][:, G:].mean())
    res["mass_per_grain"] = mass
    res["project_cpu"] = marginal(p1[G], p1[2 * G], G, "cpu")
    res["project_wall"] = marginal(p1[G], p1[2 * G], G, "wall")
    res["parts"] = part_marginal(p1[G], p1[2 * G], G)
    if run.exe:
        from c_reference import ref
        from taichi_slides import ModelConfig
        res["c_cpu"] = marginal(c1[G], c1[2 * G], G, "cpu")
        res["c_wall"] = marginal(c1[G], c1[2 * G], G, "wall")
        res["ratio"] = res["project_cpu"] / res["c_cpu"]
        c_recs = ref.read_output(c1[2 * G][-1]["out"], ModelConfig(hc=2, sigma_c=8, **w.model), 1, 2 * G)
        res["equal"] = all(np.array_equal(recs[n], c_recs[n]) for n in recs)
    # The recording phase alone (no start-up, compile or transient: no marginal needed),
    # against C's own timer of its recorded loop.
    res["phase_wall"] = min(r["parts"]["wall"]["recording"] for r in p1[2 * G]) / (2 * G)
    res["phase_cpu"] = min(r["parts"]["cpu"]["recording"] for r in p1[2 * G]) / (2 * G)
    # the writer process's CPU beyond its start-up (its CPU in the 64-grain warm-up run)
    res["writer_cpu"] = max(0.0, min(r["parts"]["cpu"].get("writer", 0.0) for r in p1[2 * G])
                            - warm[1]["parts"]["cpu"].get("writer", 0.0)) / (2 * G)
    if run.exe:
        res["c_loop"] = min(float(r["stdout"].split()[0]) for r in c1[2 * G]) / (2 * G)
    if threads_too:
        phase_2x2 = min(r["parts"]["wall"]["recording"] for r in p2[2 * G]) / (2 * 2 * G)
        res["phase_speedup_2x2"] = res["phase_wall"] / phase_2x2
        res["phase_speedup_rounds"] = round_ratios
        res["phase_speedup_median"] = float(np.median(round_ratios))
        res["engine_speedup_2x2"] = min(engine[1]) / min(engine[2])
        # what the 2 x 2 recording phase spends beyond the engine alone, per replica-grain:
        # recording on the critical path (the inline writer: no core is free for a process)
        res["recording_2x2"] = phase_2x2 - min(engine[2])
        # 2 replicas: 2G more replica-grains between the runs of G and 2G
        res["speedup_2x2"] = res["project_wall"] / marginal(p2[G], p2[2 * G], 2 * G, "wall")
        res["cpu_efficiency_2x2"] = res["project_cpu"] / marginal(p2[G], p2[2 * G], 2 * G, "cpu")
        if run.exe:
            res["two_process_ceiling"] = 2 * min(alone) / min(pairs)
    return res


def null_model(model: dict) -> dict:
    """The workload's lattice with thresholds so high that no grain topples: a run of it
    costs exactly the per-grain work (drive, record, totals, RNG), no per-toppling work."""
    L = model["L"]
    return {**model, "hc": 10**6, "sigma_c": 10**6 // (L + 3)}


def floor_engine(cfg, grains: int, null: bool, replicas: int = 1, batch: int = 16384, ahead: bool = False):
    """The fast engine alone (no file, one call per batch) after a transient of grains / 2:
    the kernel of the floor table (one replica) and of the engine-alone speed-up."""
    from taichi_slides.engine import FastEngine
    eng = FastEngine(cfg, replicas=replicas, seed=SEED, batch=batch, ahead=ahead)
    eng.initialize("empty" if null else "random")
    eng.run(grains // 2)
    return eng


def kernel_once(eng, grains: int, null: bool) -> tuple[float, float]:
    """(CPU seconds per grain, topplings per grain) of one run of the engine."""
    c0 = time.process_time()
    recs = eng.run(grains)
    cpu = time.process_time() - c0
    mass = float(recs["mass"].sum())
    if null and mass:
        raise RuntimeError("the null model toppled")
    return cpu / grains, mass / grains


def c_once(exe: str, cfg, grains: int, null: bool) -> float:
    """C's CPU seconds per grain for the same grains (its own timer: the recorded loop only)."""
    from c_reference import ref
    out = os.path.join(tempfile.gettempdir(), f"bench-floor-{os.getpid()}.bin")
    proc = subprocess.run(ref.command(exe, cfg, 1, SEED, "empty" if null else "random", grains // 2,
                                      grains, out), capture_output=True, text=True, check=True)
    os.remove(out)
    return float(proc.stdout.split()[0]) / grains


def interleaved_costs(exe: str | None, cfg, grains: int, null: bool, repeats: int = 3) -> dict:
    """Kernel and C, alternating run by run so that both meet the host's swings (it moves
    by tens of per cent within minutes); the minimum of each."""
    eng = floor_engine(cfg, grains, null)
    try:
        kernel, c, mass = [], [], 0.0
        for _ in range(repeats):
            cpu, mass = kernel_once(eng, grains, null)
            kernel.append(cpu)
            if exe:
                c.append(c_once(exe, cfg, grains, null))
    finally:
        eng.close()
    return {"kernel": min(kernel), "c": min(c) if c else None, "mass": mass}


def bench_floor(exe: str | None, chosen, quick: bool) -> list[dict]:
    """What sets each workload's floor, part by part: the kernel's fixed cost per grain
    (a null model: same lattice, no toppling), its cost per toppling (the rest, divided
    by the topplings), for the project's kernel and for C's loop."""
    from taichi_slides import ModelConfig, runtime
    runtime.init("cpu", threads=1)
    rows = []
    for k in chosen:
        w = WORKLOADS[k - 1]
        G = max(w.grains // (10 if quick else 2), 500)
        cfg = ModelConfig(hc=2, sigma_c=8, **w.model)
        null_cfg = ModelConfig(**null_model(w.model))
        full = interleaved_costs(exe, cfg, G, null=False)
        null = interleaved_costs(exe, null_cfg, min(G, 100_000), null=True)
        mass = full["mass"]
        row = {"workload": w.label, "mass_per_grain": mass, "kernel": full["kernel"], "fixed": null["kernel"],
               "per_toppling": (full["kernel"] - null["kernel"]) / mass}
        if exe:
            row["c"] = full["c"]
            row["c_fixed"] = null["c"]
            row["c_per_toppling"] = (row["c"] - row["c_fixed"]) / mass
        rows.append(row)
    return rows


def print_floor(rows: list[dict], whole: list[dict]) -> None:
    """The floor table; `whole` (the whole-process rows, may be empty) adds recording."""
    rec = {r["workload"]: r["parts"]["records"] + r["parts"]["hdf5"] for r in whole}
    print("\nfloor, part by part (1 thread, CPU; kernel = the engine alone, no file; fixed = a null "
          "model of the same lattice in which nothing topples; per toppling = (kernel - fixed) / topplings)")
    print(f"{'workload':24s} {'topl/grain':>10s} {'fixed ns':>8s} {'C fixed':>7s} {'ns/topl':>7s} "
          f"{'C ns/topl':>9s} {'kernel us':>9s} {'C us':>6s} {'kernel/C':>8s} {'rec us':>6s} {'(k+rec)/C':>9s}")
    print("  (rec us: recording on the critical path, i.e. in the simulating process, from the whole-process runs)")
    for r in rows:
        c = r.get("c", float("nan"))
        recording = rec.get(r["workload"], float("nan"))
        print(f"{r['workload']:24s} {r['mass_per_grain']:10.1f} {1e9 * r['fixed']:8.0f} "
              f"{1e9 * r.get('c_fixed', float('nan')):7.0f} {1e9 * r['per_toppling']:7.1f} "
              f"{1e9 * r.get('c_per_toppling', float('nan')):9.1f} {1e6 * r['kernel']:9.2f} {1e6 * c:6.2f} "
              f"{r['kernel'] / c:8.2f} {1e6 * recording:6.2f} {(r['kernel'] + recording) / c:9.2f}")


LARGE = ((256, 20_000), (512, 6_000), (1024, 2_000), (2048, 600))  # (L, grains), mu0 = 0.7, open


def field_bytes(ws) -> tuple[int, int]:
    """(bytes per replica, bytes shared by all replicas) of a workspace's Taichi fields."""
    import numpy as np
    import taichi as ti
    per, shared = 0, 0
    for v in vars(ws).values():
        if isinstance(v, ti.Field):
            n = int(np.prod(v.shape)) * np.dtype(ti.lang.util.to_numpy_type(v.dtype)).itemsize
            if v.shape and v.shape[0] == ws.R:
                per += n // ws.R
            else:
                shared += n
    return per, shared


def bench_large(exe: str | None, quick: bool) -> list[dict]:
    """Kernel CPU cost per toppling as the lattice outgrows the caches, and memory per replica."""
    from taichi_slides import ModelConfig, runtime
    from taichi_slides.engine import FastEngine
    runtime.init("cpu", threads=1)
    rows = []
    for L, grains in LARGE[:2] if quick else LARGE:
        cfg = ModelConfig(L=L, mu0=0.7)
        eng = FastEngine(cfg, replicas=2, seed=SEED, batch=min(grains, 8192))
        per, shared = field_bytes(eng._ws)
        eng.close()
        eng = FastEngine(cfg, replicas=1, seed=SEED, batch=min(grains, 8192))
        eng.initialize("random")
        eng.run(grains // 4)
        c0 = time.process_time()
        mass = float(eng.run(grains)["mass"].sum())
        row = {"L": L, "ns_per_toppling": 1e9 * (time.process_time() - c0) / mass,
               "mass_per_grain": mass / grains, "bytes_per_site_replica": per / cfg.sites,
               "bytes_per_site_shared": shared / cfg.sites, "MiB_per_replica": per / 2**20}
        eng.close()
        if exe:
            from c_reference import ref
            out = os.path.join(tempfile.gettempdir(), f"bench-large-{os.getpid()}.bin")
            proc = subprocess.run(ref.command(exe, cfg, 1, SEED, "random", grains // 4, grains, out),
                                  capture_output=True, text=True, check=True)
            os.remove(out)
            secs, topplings = proc.stdout.split()
            row["c_ns_per_toppling"] = 1e9 * float(secs) / float(topplings)
        rows.append(row)
        print(f"  L={L}: {row['ns_per_toppling']:.0f} ns/toppling", flush=True)
    return rows


def print_large(rows: list[dict]) -> None:
    print("\nlarge lattices (mu0=0.7, open, random start + G/4 grains; kernel only, 1 thread, CPU)")
    print(f"{'L':>5s} {'topplings/grain':>15s} {'ns/toppling':>11s} {'C ns/toppling':>13s} "
          f"{'bytes/site/replica':>18s} {'shared bytes/site':>17s} {'MiB/replica':>11s}")
    for r in rows:
        print(f"{r['L']:5d} {r['mass_per_grain']:15.0f} {r['ns_per_toppling']:11.0f} "
              f"{r.get('c_ns_per_toppling', float('nan')):13.0f} {r['bytes_per_site_replica']:18.1f} "
              f"{r['bytes_per_site_shared']:17.1f} {r['MiB_per_replica']:11.1f}")


def print_tables(rows: list[dict]) -> None:
    print("\nmarginal cost per grain, whole process with recording, 1 thread (CPU us/grain; "
          f"target project/C <= {TARGET_RATIO})")
    print(f"{'workload':24s} {'project':>8s} {'C':>8s} {'ratio':>6s} {'grains/s':>10s} "
          f"{'topplings/s':>11s} {'C topl/s':>9s} {'wall p/C':>8s} {'equal':>5s}")
    for r in rows:
        c = r.get("c_cpu")
        print(f"{r['workload']:24s} {1e6 * r['project_cpu']:8.2f} "
              f"{(1e6 * c if c else float('nan')):8.2f} {r.get('ratio', float('nan')):6.2f} "
              f"{1 / r['project_cpu']:10.4g} {r['mass_per_grain'] / r['project_cpu']:11.4g} "
              f"{(r['mass_per_grain'] / c if c else float('nan')):9.3g} "
              f"{(r['project_wall'] / r['c_wall'] if c else float('nan')):8.2f} "
              f"{('yes' if r.get('equal') else 'NO') if c else '-':>5s}")
    print("\nproject's marginal CPU cost per grain by part (us/grain, share)")
    print(f"{'workload':24s} " + " ".join(f"{PART_NAMES[p]:>22s}" for p in PARTS))
    for r in rows:
        tot = sum(r["parts"].values())
        print(f"{r['workload']:24s} " + " ".join(
            f"{1e6 * r['parts'][p]:13.2f} ({r['parts'][p] / tot:5.1%})" for p in PARTS))
    print("\nthe recording phase alone, per recorded grain (2G grains, min of the repeats; no start-up, "
          "compile or transient), against C's timer of its recorded loop; writer = the writer process's "
          "CPU beyond its start-up")
    print(f"{'workload':24s} {'wall us':>8s} {'CPU us':>7s} {'writer':>7s} {'C us':>6s} {'wall/C':>6s} "
          f"{'(CPU+writer)/C':>14s}")
    for r in rows:
        c = r.get("c_loop", float("nan"))
        cpu = r["phase_cpu"] + r["writer_cpu"]
        print(f"{r['workload']:24s} {1e6 * r['phase_wall']:8.2f} {1e6 * r['phase_cpu']:7.2f} "
              f"{1e6 * r['writer_cpu']:7.2f} {1e6 * c:6.2f} {r['phase_wall'] / c:6.2f} {cpu / c:14.2f}")
    threaded = [r for r in rows if "speedup_2x2" in r]
    if threaded:
        print(f"\n2 threads x 2 replicas against 1 x 1 (wall; target >= {TARGET_SPEEDUP}): whole process "
              "(marginal per grain) and the recording phase alone")
        print("  engine alone: the same, without any file (its ceiling); recording us: what the 2 x 2 phase "
              "spends beyond the engine alone, per replica-grain (wall)")
        print("  phase rounds: the median (range) of per-round ratios of the phase, over the rounds")
        print(f"{'workload':24s} {'speed-up':>8s} {'phase':>6s} {'phase rounds':>22s} {'engine alone':>12s} "
              f"{'recording us':>12s} {'CPU eff.':>8s} {'2-process ceiling':>17s}")
        for r in threaded:
            rr = r["phase_speedup_rounds"]
            rounds = f"{r['phase_speedup_median']:.2f} ({min(rr):.2f}-{max(rr):.2f}, {len(rr)})"
            print(f"{r['workload']:24s} {r['speedup_2x2']:8.2f} {r['phase_speedup_2x2']:6.2f} {rounds:>22s} "
                  f"{r['engine_speedup_2x2']:12.2f} {1e6 * r['recording_2x2']:12.3f} "
                  f"{r['cpu_efficiency_2x2']:8.2f} {r.get('two_process_ceiling', float('nan')):17.2f}")


def write_json(path: str | None, **results) -> None:
    """The --json file (if asked for): the results, dated."""
    if path:
        with open(path, "w") as fh:
            json.dump({"date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **results}, fh, indent=2)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="smoke run: G/10 grains, one repeat")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rounds", type=int, default=8,
                   help="rounds of 1 x 1 against 2 x 2 for the 2-thread speed-up's median (default 8; "
                        "the repeats' own pairs count; --quick takes only those)")
    p.add_argument("--only", help="comma-separated workload numbers (1 .. 6)")
    p.add_argument("--threads", choices=["target", "all", "none"], default="target",
                   help="which workloads get the 2-thread runs (default: the target's two)")
    p.add_argument("--large", action="store_true",
                   help="only the large lattices: cost per toppling and memory per replica, L = 256 .. 2048")
    p.add_argument("--floor", action="store_true",
                   help="only the floor table: the kernel's fixed cost per grain and cost per toppling, and C's")
    p.add_argument("--no-floor", action="store_true", help="skip the floor table")
    p.add_argument("--json", help="also write the results here")
    p.add_argument("--child", help=argparse.SUPPRESS)
    p.add_argument("--engine-child", help=argparse.SUPPRESS)
    a, rest = p.parse_known_args()
    if a.child:
        return child(a.child, rest[1:] if rest[:1] == ["--"] else rest)
    if a.engine_child:
        return engine_child(a.engine_child)
    if rest:
        p.error(f"unrecognized arguments: {' '.join(rest)}")
    if a.repeats < 1 or a.rounds < 0:
        p.error(f"--repeats must be >= 1 and --rounds >= 0, got {a.repeats} and {a.rounds}")
    from c_reference import ref
    try:
        exe = ref.build()
    except ref.NoCompiler as exc:
        print(f"bench: {exc}")
        exe = None
    if a.large:
        rows = bench_large(exe, a.quick)
        print_large(rows)
        write_json(a.json, large=rows)
        return 0
    chosen = range(1, len(WORKLOADS) + 1) if not a.only else [int(x) for x in a.only.split(",")]
    repeats = 1 if a.quick else a.repeats
    if a.floor:
        floor = bench_floor(exe, chosen, a.quick)
        print_floor(floor, [])
        write_json(a.json, floor=floor)
        return 0
    print(f"bench: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}; hc=2 sigma_c=8, random start, transient G/2, seed {SEED}; "
          f"min of {repeats} interleaved runs")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-") as tmp:
        run = Runner(tmp, exe)
        for k in chosen:
            w = WORKLOADS[k - 1]
            if a.quick:
                w = Workload(w.label, w.model, max(w.grains // 10, 500))
            threads_too = a.threads == "all" or (a.threads == "target" and k in SPEEDUP_WORKLOADS)
            t0 = time.perf_counter()
            rows.append(bench_workload(run, k, w, repeats, threads_too, 0 if a.quick else a.rounds))
            r = rows[-1]
            print(f"  {w.label}: G = {w.grains}, {time.perf_counter() - t0:.0f} s: project "
                  f"{1e6 * r['project_cpu']:.2f} us/grain, C {1e6 * r.get('c_cpu', float('nan')):.2f}"
                  + (f", 2x2 speed-up {r['speedup_2x2']:.2f}" if threads_too else ""), flush=True)
    print_tables(rows)
    floor = [] if a.no_floor else bench_floor(exe, chosen, a.quick)
    if floor:
        print_floor(floor, rows)
    if exe:
        ratios = [(r["phase_cpu"] + r["writer_cpu"]) / r["c_loop"] for r in rows]
        walls = [r["phase_wall"] / r["c_loop"] for r in rows]
        print(f"\ntarget project/C <= {TARGET_RATIO} in the recording phase, CPU (all the work, the writer process's too): "
              f"{'met' if max(ratios) <= TARGET_RATIO else 'NOT met'} (worst {max(ratios):.2f}); "
              f"wall (the critical path): {'met' if max(walls) <= TARGET_RATIO else 'NOT met'} "
              f"(worst {max(walls):.2f})")
        if not all(r["equal"] for r in rows):
            print("ERROR: the project's records differ from the C reference's")
            return 1
    sp = [r["phase_speedup_median"] for r in rows if "phase_speedup_median" in r]
    if sp:
        print(f"target 2-thread speed-up >= {TARGET_SPEEDUP}: {'met' if min(sp) >= TARGET_SPEEDUP else 'NOT met'}"
              f" (worst {min(sp):.2f}, the recording phase's median over its rounds; read it against the "
              "two-process ceiling)")
    write_json(a.json, rows=rows, floor=floor)
    return 0


if __name__ == "__main__":
    sys.exit(main())
