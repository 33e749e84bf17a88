"""GPU check: one configuration on the CPU and on the GPU, compared bit for bit, and throughput.

    python scripts/gpu_check.py [--arch gpu] [--L 64] [--mu0 0.7] [--replicas 64] [--grains 2000]

1. Runs the configuration (random start, --grains grains per replica) with the
   reference (CPU, --ref-threads threads, --ref-batch) and on --arch (--threads,
   --batch), and compares every record and the final heights, grain counters and
   totals bit for bit.
2. Prints topplings/s on --arch for R = 1, 256, 4096 and 65536 replicas
   (--bench-replicas) at --bench-L: each R drives the same --bench-warmup grains
   per replica first (compiles, and leaves the random start: default L^2, about
   one transient), then is timed over the same --bench-grains grains per
   replica, so every R is measured in the same state over the same stretch of
   its history; only the number of replicas differs.

Exit status 0 when everything is identical, 1 when something differs, 2 when
the arch cannot be started (no GPU: one line, nothing else is run).
With --arch cpu it checks the same things between two CPU settings (the test
suite does this; the GPU path itself has not been run, see docs/gpu.md).
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from taichi_slides import ModelConfig, runtime
from taichi_slides.engine import FastEngine
from taichi_slides.runtime import RuntimeSetupError

BENCH_REPLICAS = (1, 256, 4096, 65536)


_started: list = [None]


def start(arch: str, threads: int | None) -> None:
    """runtime.init, skipped when Taichi already runs as asked (a restart recompiles)."""
    if _started[0] != (arch, threads):
        runtime.init(arch, threads)
        _started[0] = (arch, threads)


def run_once(arch: str, threads: int | None, batch: int, cfg: ModelConfig, replicas: int, grains: int,
             seed: int) -> dict:
    """Records and final state of one run from the random start."""
    start(arch, threads)
    with FastEngine(cfg, replicas=replicas, seed=seed, batch=batch) as eng:
        eng.initialize("random")
        records = eng.run(grains)
        return {"records": records, "heights": eng.heights(), "grains": eng.grains(), "totals": eng.totals()}


def differences(a: dict, b: dict) -> list[str]:
    """Names of everything that is not bit-identical between two `run_once` results."""
    bad = [f"records/{k}" for k in a["records"] if not np.array_equal(a["records"][k], b["records"][k])]
    bad += [k for k in ("heights", "grains") if not np.array_equal(a[k], b[k])]
    bad += [f"totals/{k}" for k in a["totals"] if not np.array_equal(a["totals"][k], b["totals"][k])]
    return bad


def throughput(arch: str, threads: int | None, cfg: ModelConfig, replicas: int, grains: int,
               warmup: int, seed: int = 1) -> tuple[float, float]:
    """(topplings/s, grains/s) of `grains` grains per replica, timed after `warmup` grains
    per replica (the same for every R: the kernels compile and the pile leaves its random
    start, so that every R is timed in the same state)."""
    start(arch, threads)
    with FastEngine(cfg, replicas=replicas, seed=seed, batch=grains) as eng:
        eng.initialize("random")
        eng.run(warmup)
        before = int(eng.totals()["topplings"].sum())
        t0 = time.perf_counter()
        eng.run(grains)
        secs = time.perf_counter() - t0
        topplings = int(eng.totals()["topplings"].sum()) - before
    return topplings / secs, replicas * grains / secs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", default="gpu", choices=["cpu", "gpu"], help="the backend checked (default gpu)")
    p.add_argument("--threads", type=int, default=None, help="CPU threads of --arch cpu")
    p.add_argument("--batch", type=int, default=512, help="grains per kernel call on --arch")
    p.add_argument("--ref-threads", type=int, default=None, help="CPU threads of the reference")
    p.add_argument("--ref-batch", type=int, default=4096, help="grains per kernel call of the reference")
    p.add_argument("--L", type=int, default=64)
    p.add_argument("--mu0", type=float, default=0.7)
    p.add_argument("--boundary", default="open", choices=["open", "periodic"])
    p.add_argument("--replicas", type=int, default=64)
    p.add_argument("--grains", type=int, default=2000)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--bench-L", type=int, default=32)
    p.add_argument("--bench-mu0", type=float, default=0.7)
    p.add_argument("--bench-replicas", default=",".join(map(str, BENCH_REPLICAS)))
    p.add_argument("--bench-grains", type=int, default=256, help="timed grains per replica (every R)")
    # From the random start at L = 32, mu0 = 0.7 (64 replicas) the mean outflow per grain is
    # 0.88 over the first 256 grains and 1.00 +- 0.02 from 512 on, the mean height flat
    # throughout: L^2 grains cover the transient there.
    p.add_argument("--bench-warmup", type=int, default=None,
                   help="grains per replica before timing, every R (default: bench-L^2, about one transient)")
    a = p.parse_args(argv)
    if a.bench_grains < 1 or (a.bench_warmup is not None and a.bench_warmup < 1):
        p.error("--bench-grains and --bench-warmup must be >= 1")
    warmup = a.bench_warmup if a.bench_warmup is not None else a.bench_L ** 2
    cfg = ModelConfig(L=a.L, mu0=a.mu0, boundary=a.boundary)
    _started[0] = None
    try:
        start(a.arch, a.threads)  # refuse an absent GPU before any work
    except RuntimeSetupError as exc:
        print(f"gpu_check: {a.arch} unavailable: {exc}", file=sys.stderr)
        return 2
    import taichi as ti
    device = ti.lang.impl.current_cfg().arch.name
    # the checked arch first, its benchmark while it runs, the reference last: one restart
    got = run_once(a.arch, a.threads, a.batch, cfg, a.replicas, a.grains, a.seed)
    bcfg = ModelConfig(L=a.bench_L, mu0=a.bench_mu0)
    rates = []
    for R in (int(v) for v in a.bench_replicas.split(",")):
        rates.append((R, a.bench_grains, *throughput(a.arch, a.threads, bcfg, R, a.bench_grains, warmup)))
    ref = run_once("cpu", a.ref_threads, a.ref_batch, cfg, a.replicas, a.grains, a.seed)
    bad = differences(ref, got)
    events = int(ref["totals"]["topplings"].sum())
    print(f"L={a.L} mu0={a.mu0} {a.boundary}, {a.replicas} replicas x {a.grains} grains, seed {a.seed}: "
          f"{events:,} topplings; {a.arch} ({device}) vs cpu reference: "
          + ("records and final state bit-identical" if not bad else "DIFFER in " + ", ".join(bad)))
    for R, g, tps, gps in rates:
        print(f"{a.arch} ({device}) L={a.bench_L} mu0={a.bench_mu0} R={R:6d} x {g} grains after {warmup} "
              f"warm-up grains: "
              f"{tps:.3g} topplings/s, {gps:.3g} grains/s")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
