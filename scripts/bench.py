"""Throughput benchmark of the engines (speed targets live here, not in tests).

    python scripts/bench.py            # L=128, mu0=0.4, hc=2, sigma_c=8, open, random start

Prints, for the fast engine with 1 thread x 1 replica and 2 threads x 2
replicas, and for the dense reference stepper: driven grains per second,
topplings (mass) per second and the compile time of the first batch.  Each
figure is the best of --repeats timed runs after a warm-up, the two fast
configurations interleaved (the machine is shared and noisy; the best run is
the least disturbed one, and interleaving exposes both to the same noise).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time


from taichi_slides import ModelConfig, runtime
from taichi_slides.dense import DenseEngine
from taichi_slides.engine import FastEngine


def measure(engine_cls, cfg, threads, replicas, grains, seed=1):
    """One timed run of `grains` grains per replica after a warm-up from the random start."""
    runtime.init("cpu", threads=threads)
    eng = engine_cls(cfg, replicas=replicas, seed=seed, batch=min(grains, 8192))
    compile_s = eng.compile_seconds
    eng.initialize("random")
    eng.run(max(grains // 4, 1))
    t0 = time.perf_counter()
    recs = eng.run(grains)
    dt = time.perf_counter() - t0
    eng.close()
    return {"engine": engine_cls.name, "threads": threads, "replicas": replicas,
            "grains_per_s": replicas * grains / dt, "topplings_per_s": float(recs["mass"].sum()) / dt,
            "compile_s": compile_s}


def two_processes(a) -> float:
    """Topplings/s of two independent single-thread processes at once: the machine's own
    two-core ceiling, to read the 2-thread scaling against (shared hosts fall short of 2x)."""
    cmd = [sys.executable, __file__, "--L", str(a.L), "--mu0", str(a.mu0), "--boundary", a.boundary,
           "--grains", str(a.grains), "--one-process"]
    procs = [subprocess.Popen(cmd + [str(seed)], stdout=subprocess.PIPE, text=True) for seed in (1, 2)]
    return sum(float(p.communicate()[0].split()[-1]) for p in procs)


def best_of(rows):
    best = max(rows, key=lambda r: r["topplings_per_s"])
    return {**best, "compile_s": rows[0]["compile_s"], "runs": [r["topplings_per_s"] for r in rows]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--L", type=int, default=128)
    p.add_argument("--mu0", type=float, default=0.4)
    p.add_argument("--boundary", default="open")
    p.add_argument("--grains", type=int, default=40_000, help="grains per replica per timed run")
    p.add_argument("--dense-grains", type=int, default=300)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", help="also write the results here")
    p.add_argument("--one-process", type=int, metavar="SEED", help=argparse.SUPPRESS)
    a = p.parse_args()
    cfg = ModelConfig(L=a.L, mu0=a.mu0, hc=2, sigma_c=8, boundary=a.boundary)
    if a.one_process is not None:  # a child of two_processes()
        print(measure(FastEngine, cfg, 1, 1, a.grains, seed=a.one_process)["topplings_per_s"])
        return
    print(f"config: L={cfg.L} W={cfg.W} mu0={cfg.mu0} hc={cfg.hc} sigma_c={cfg.sigma_c} "
          f"{cfg.boundary} sides, random start")
    runs = {(1, 1): [], (2, 2): []}
    for _ in range(a.repeats):
        for threads, replicas in runs:
            runs[threads, replicas].append(measure(FastEngine, cfg, threads, replicas, a.grains))
    rows = [best_of(runs[1, 1]), best_of(runs[2, 2]),
            measure(DenseEngine, cfg, 2, 1, a.dense_grains)]
    print(f"{'engine':8s} {'threads':>7s} {'replicas':>8s} {'grains/s':>12s} {'topplings/s':>12s} "
          f"{'first compile s':>15s}")
    for r in rows:
        comp = f"{r['compile_s']:15.2f}" if r["engine"] == "fast" else f"{'(per step)':>15s}"
        print(f"{r['engine']:8s} {r['threads']:7d} {r['replicas']:8d} {r['grains_per_s']:12.4g} "
              f"{r['topplings_per_s']:12.4g} {comp}")
    one, two, dense = rows
    scaling = two["topplings_per_s"] / one["topplings_per_s"]
    ceiling = max(two_processes(a) for _ in range(2)) / one["topplings_per_s"]
    print(f"2-thread scaling: {scaling:.2f}x   (two independent 1-thread processes at once: "
          f"{ceiling:.2f}x)   fast/dense (1 replica): {one['topplings_per_s'] / dense['topplings_per_s']:.0f}x")
    print(f"targets: 1 thread >= 1e7 topplings/s: {'met' if one['topplings_per_s'] >= 1e7 else 'NOT met'};"
          f" 2 threads >= 1.8x: {'met' if scaling >= 1.8 else 'NOT met'}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"config": cfg.to_dict(), "rows": rows, "scaling": scaling,
                       "two_process_ceiling": ceiling}, fh, indent=2)


if __name__ == "__main__":
    main()
