"""Throughput benchmark of the engines (speed targets live here, not in tests).

    python scripts/bench.py            # L=128, mu0=0.4, hc=2, sigma_c=8, open, random start

Prints, for the fast engine with 1 thread x 1 replica and 2 threads x 2
replicas, and for the dense reference stepper: driven grains per second,
topplings (mass) per second and the compile time of the first batch.  Each
figure is the best of --repeats timed runs after a warm-up (the machine is
shared and noisy; the best run is the least disturbed one).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from taichi_slides import ModelConfig, runtime
from taichi_slides.dense import DenseEngine
from taichi_slides.engine import FastEngine


def measure(engine_cls, cfg, threads, replicas, grains, repeats, seed=1):
    runtime.init("cpu", threads=threads)
    eng = engine_cls(cfg, replicas=replicas, seed=seed, batch=min(grains, 8192))
    compile_s = eng.compile_seconds
    eng.initialize("random")
    eng.run(max(grains // 4, 1))  # warm-up from the random start
    best = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        recs = eng.run(grains)
        dt = time.perf_counter() - t0
        rate = (replicas * grains / dt, float(recs["mass"].sum()) / dt)
        best = rate if best is None or rate[1] > best[1] else best
    eng.close()
    return {"engine": engine_cls.name, "threads": threads, "replicas": replicas,
            "grains_per_s": best[0], "topplings_per_s": best[1], "compile_s": compile_s}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--L", type=int, default=128)
    p.add_argument("--mu0", type=float, default=0.4)
    p.add_argument("--boundary", default="open")
    p.add_argument("--grains", type=int, default=40_000, help="grains per replica per timed run")
    p.add_argument("--dense-grains", type=int, default=300)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", help="also write the results here")
    a = p.parse_args()
    cfg = ModelConfig(L=a.L, mu0=a.mu0, hc=2, sigma_c=8, boundary=a.boundary)
    print(f"config: L={cfg.L} W={cfg.W} mu0={cfg.mu0} hc={cfg.hc} sigma_c={cfg.sigma_c} "
          f"{cfg.boundary} sides, random start")
    rows = [measure(FastEngine, cfg, 1, 1, a.grains, a.repeats),
            measure(FastEngine, cfg, 2, 2, a.grains, a.repeats),
            measure(DenseEngine, cfg, 2, 1, a.dense_grains, 1)]
    print(f"{'engine':8s} {'threads':>7s} {'replicas':>8s} {'grains/s':>12s} {'topplings/s':>12s} {'compile s':>9s}")
    for r in rows:
        print(f"{r['engine']:8s} {r['threads']:7d} {r['replicas']:8d} {r['grains_per_s']:12.4g} "
              f"{r['topplings_per_s']:12.4g} {r['compile_s']:9.2f}")
    one, two, dense = rows
    scaling = two["topplings_per_s"] / one["topplings_per_s"]
    print(f"2-thread scaling: {scaling:.2f}x   fast/dense (1 replica): "
          f"{one['topplings_per_s'] / dense['topplings_per_s']:.0f}x")
    print(f"targets: 1 thread >= 1e7 topplings/s: {'met' if one['topplings_per_s'] >= 1e7 else 'NOT met'};"
          f" 2 threads >= 1.8x: {'met' if scaling >= 1.8 else 'NOT met'}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"config": cfg.to_dict(), "rows": rows, "scaling": scaling}, fh, indent=2)


if __name__ == "__main__":
    main()
