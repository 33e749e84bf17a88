"""Whole processes, the project's and C's, timed; their marginal costs per grain."""
from __future__ import annotations

import json
import os
import resource
import subprocess
import time
from dataclasses import dataclass, field

from taichi_slides.bench.workloads import CHILD_ENV, PARTS, SEED, Workload, child_command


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

    def project(self, w: Workload, grains: int, threads: int, replicas: int, tag: str,
                transient: int | None = None, extra: tuple = ()) -> dict:
        """One run of the command line (transient: G/2 unless given; extra: more flags)."""
        out = os.path.join(self.tmp, f"p-{tag}.h5")
        prof = os.path.join(self.tmp, f"p-{tag}.json")
        m = w.model
        argv = ["--L", str(m["L"]), "--mu0", str(m["mu0"]), "--boundary", m.get("boundary", "open"),
                "--hc", "2", "--sigma-c", "8", "--init", "random",
                "--transient", str(w.grains // 2 if transient is None else transient),
                "--grains", str(grains), "--replicas", str(replicas), "--threads", str(threads),
                "--seed", str(SEED), "--quiet", "--force", "--out", out, *extra]
        r = timed_process(child_command("--child", prof, "--", *argv))
        with open(prof) as fh:
            r["parts"] = json.load(fh)
        r["out"] = out
        return r

    def engine_alone(self, w: Workload, grains: int, threads: int) -> float:
        """Wall seconds per replica-grain of the engine alone, THREADS threads x THREADS replicas."""
        spec = json.dumps({"threads": threads, "model": w.model, "grains": grains})
        r = timed_process(child_command("--engine-child", spec))
        return json.loads(r["stdout"].strip().splitlines()[-1])["wall"]

    def c(self, w: Workload, grains: int, tag: str, transient: int | None = None) -> dict:
        from taichi_slides import c_reference as ref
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
        from taichi_slides import c_reference as ref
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
        from taichi_slides import c_reference as ref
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
