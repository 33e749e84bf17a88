"""The floor, part by part (the engine alone against C's loop: a fixed cost per grain
and a cost per toppling), and the large lattices (cost per toppling, memory per replica)."""
from __future__ import annotations

import os
import statistics
import subprocess
import tempfile
import time

from taichi_slides.bench.workloads import SEED, WORKLOADS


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
    from taichi_slides import c_reference as ref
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


# (L, G): mu0 = 0.7, open, one thread.  G grains cost the project about 1 to 3 s at each L.
# L = 256 needs more grains: its topplings are few, and the marginal cost of the whole process
# must stand well above the start-up's swings.
LARGE = ((256, 400_000), (1024, 40_000), (2048, 40_000), (4096, 40_000))
SMALL_L = 32  # the small run whose peak resident size the large ones are measured above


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


def kernel_large(sizes, rounds: int = 3) -> dict[int, dict]:
    """The kernel alone (one replica, one thread, CPU time), for every (L, G) of `sizes`: a
    random start and G/4 grains, then `rounds` runs of G grains, the lattices taking turns
    (the host's speed swings by tens of per cent within minutes, so a ratio of two L's is
    read on runs minutes apart at most); the minimum per L.  Returns {L: row}."""
    from taichi_slides import ModelConfig
    from taichi_slides.engine import FastEngine
    engines, rows = {}, {}
    for L, G in sizes:
        cfg = ModelConfig(L=L, mu0=0.7)
        eng = FastEngine(cfg, replicas=2, seed=SEED, batch=min(G, 8192))
        per, shared = field_bytes(eng._ws)
        eng.close()
        eng = FastEngine(cfg, replicas=1, seed=SEED, batch=min(G, 8192))
        eng.initialize("random")
        eng.run(G // 4)
        engines[L] = (eng, G)
        rows[L] = {"ns_runs": [], "mass_per_grain": 0.0, "bytes_per_site_replica": per / cfg.sites,
                   "bytes_per_site_shared": shared / cfg.sites, "MiB_per_replica": per / 2**20,
                   "huge_page_MiB": eng.huge_page_bytes / 2**20}
    for _ in range(rounds):
        for L, (eng, G) in engines.items():
            c0 = time.process_time()
            mass = float(eng.run(G)["mass"].sum())
            rows[L]["ns_runs"].append(1e9 * (time.process_time() - c0) / mass)
            rows[L]["mass_per_grain"] = mass / G
    for L, (eng, _) in engines.items():
        eng.close()
        rows[L]["ns_per_toppling"] = min(rows[L]["ns_runs"])
    return rows


def bench_large(exe: str | None, quick: bool, repeats: int = 3, grains: int | None = None) -> list[dict]:
    """The large-lattice table: cost per toppling as the lattice outgrows the caches, by two
    methods, with C beside, and memory.

    - kernel: the engine alone (`kernel_large`: `repeats` rounds, the lattices taking turns),
      CPU time per toppling;
    - whole process, as a user meets it: the command line (one thread, random start,
      transient 0, the inline writer, every observable recorded) for G and 2G grains, the
      extra CPU time over the extra topplings; C the same way (its whole process).  Each L's
      kernels are compiled first (a short run), so that no timed run compiles; then
      `repeats` rounds in which the lattices take turns, and the least of each;
    - memory: the engine's Taichi fields per site and replica, and the whole process's peak
      resident size per site above a run at L = SMALL_L;
    - set-up: wall seconds from the 2G run's process start to its first grain (imports, the
      kernel cache's load, the random start and its check, the engine, the file opened).
    Project and C runs alternate (the host's speed swings); each figure is a minimum."""
    import numpy as np
    from taichi_slides import ModelConfig, runtime
    from taichi_slides.bench.whole import Runner, records_of_file
    from taichi_slides.bench.workloads import Workload
    runtime.init("cpu", threads=1)
    sizes = [(L, grains if grains else (G // 10 if quick else G)) for L, G in (LARGE[:2] if quick else LARGE)]
    repeats = 1 if quick else repeats
    inline = ("--writer", "inline")
    kernels = kernel_large(sizes, rounds=1 if quick else repeats)
    with tempfile.TemporaryDirectory(prefix="bench-large-") as tmp:
        run = Runner(tmp, exe)
        small_w = Workload("small", dict(L=SMALL_L, mu0=0.7), 64)
        run.project(small_w, 64, 1, 1, "small", 0, inline)  # warms the kernel cache: no compile in the next
        small_rss = 1024 * run.project(small_w, 64, 1, 1, "small", 0, inline)["parts"]["maxrss_kib"]
        works = {L: Workload(f"L={L}", dict(L=L, mu0=0.7), G) for L, G in sizes}
        for L, _ in sizes:  # each shape's compile, outside the timed runs
            run.project(works[L], 16, 1, 1, f"L{L}-warm", 0, inline)
        p = {L: {G: [], 2 * G: []} for L, G in sizes}
        c = {L: {G: [], 2 * G: []} for L, G in sizes}
        for rep in range(repeats):
            for L, G in sizes:
                for n in (G, 2 * G):
                    p[L][n].append(run.project(works[L], n, 1, 1, f"L{L}-{n}", 0, inline))
                    if exe:
                        c[L][n].append(run.c(works[L], n, f"L{L}-{n}", transient=0))
            print(f"  round {rep + 1} of {repeats} done", flush=True)
        rows = []
        for L, G in sizes:
            cfg = ModelConfig(L=L, mu0=0.7)
            pl, cl = p[L], c[L]
            row = {"L": L, **kernels[L]}
            long_mass = records_of_file(pl[2 * G][-1]["out"])["mass"].astype(np.int64)
            extra = float(long_mass[:, G:].sum())  # the same seed: the first G grains are the G run's
            row["whole_ns_per_toppling"] = 1e9 * (min(r["cpu"] for r in pl[2 * G]) - min(r["cpu"] for r in pl[G])) / extra
            row["whole_ns_runs"] = [1e9 * (b["cpu"] - a["cpu"]) / extra for a, b in zip(pl[G], pl[2 * G])]
            row["whole_mass_per_grain"] = extra / G
            rss = max(1024 * r["parts"]["maxrss_kib"] for r in pl[2 * G])
            row["peak_rss_MiB"] = rss / 2**20
            row["rss_bytes_per_site"] = (rss - small_rss) / cfg.sites
            # from process start (imports included) to the first grain's kernel call, warm cache
            row["setup_s"] = min(r["parts"].get("to_first_grain_s", float("nan")) for r in pl[2 * G])
            if exe:
                row["c_whole_ns_per_toppling"] = 1e9 * (min(r["cpu"] for r in cl[2 * G])
                                                        - min(r["cpu"] for r in cl[G])) / extra
                secs, topplings = cl[2 * G][0]["stdout"].split()[:2]
                row["c_ns_per_toppling"] = 1e9 * min(float(r["stdout"].split()[0]) for r in cl[2 * G]) \
                    / float(topplings)
            rows.append(row)
            print(f"  L={L}: kernel {row['ns_per_toppling']:.0f} ns/toppling, whole process "
                  f"{row['whole_ns_per_toppling']:.0f}, C {row.get('c_whole_ns_per_toppling', float('nan')):.0f}, "
                  f"peak {row['peak_rss_MiB']:.0f} MiB", flush=True)
    base = rows[0]
    for r in rows:
        r["kernel_ratio_to_256"] = r["ns_per_toppling"] / base["ns_per_toppling"]
        r["whole_ratio_to_256"] = r["whole_ns_per_toppling"] / base["whole_ns_per_toppling"]
        # each round measures every L within minutes: the median of the rounds' own ratios
        # is steadier than a ratio of minima taken at different times
        r["kernel_round_ratios"] = [a / b for a, b in zip(r["ns_runs"], base["ns_runs"])]
        r["whole_round_ratios"] = [a / b for a, b in zip(r["whole_ns_runs"], base["whole_ns_runs"])]
        r["kernel_ratio_median"] = statistics.median(r["kernel_round_ratios"])
        r["whole_ratio_median"] = statistics.median(r["whole_round_ratios"])
    return rows
