"""The benchmark's command line (scripts/bench.py, python -m taichi_slides.bench)."""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import taichi_slides.bench as _package
from taichi_slides.bench.child import child, engine_child
from taichi_slides.bench.floor import bench_floor, bench_large
from taichi_slides.bench.report import print_floor, print_large, print_tables, write_json
from taichi_slides.bench.whole import Runner, bench_workload
from taichi_slides.bench.workloads import (SEED, SPEEDUP_WORKLOADS, TARGET_RATIO, TARGET_SPEEDUP, WORKLOADS,
                                           Workload)


def main() -> int:
    p = argparse.ArgumentParser(prog="bench.py", description=_package.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="smoke run: G/10 grains, one repeat")
    p.add_argument("--repeats", type=int, default=3, help="interleaved runs per figure (--large: rounds of the whole process)")
    p.add_argument("--rounds", type=int, default=8,
                   help="rounds of 1 x 1 against 2 x 2 for the 2-thread speed-up's median (default 8; "
                        "the repeats' own pairs count; --quick takes only those)")
    p.add_argument("--only", help="comma-separated workload numbers (1 .. 6)")
    p.add_argument("--threads", choices=["target", "all", "none"], default="target",
                   help="which workloads get the 2-thread runs (default: the target's two)")
    p.add_argument("--large", action="store_true",
                   help="only the large lattices: cost per toppling (kernel and whole process, C beside) and memory, "
                        "L = 256 .. 4096")
    p.add_argument("--large-grains", type=int, help="--large: G grains at every L (default: floor.LARGE's)")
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
    from taichi_slides import c_reference as ref
    try:
        exe = ref.build()
    except ref.NoCompiler as exc:
        print(f"bench: {exc}")
        exe = None
    if a.large:
        rows = bench_large(exe, a.quick, repeats=a.repeats, grains=a.large_grains)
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
