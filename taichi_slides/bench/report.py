"""The benchmark's tables, printed, and its --json file."""
from __future__ import annotations

import json
import time

from taichi_slides.bench.workloads import PART_NAMES, PARTS, TARGET_RATIO, TARGET_SPEEDUP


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


def print_large(rows: list[dict]) -> None:
    print("\nlarge lattices (mu0=0.7, open, 1 thread, CPU ns per toppling; kernel: the engine alone after a "
          "random start + G/4 grains, the least of --repeats rounds of G (the lattices taking turns); whole: the command line's marginal cost, G and 2G grains from a random "
          "start, transient 0, inline writer, each L compiled first, the least of --repeats rounds; C the same ways; "
          "x256: over L = 256's, of the minima; med: the median of the rounds' own ratios)")
    print(f"{'L':>5s} {'topl/grain':>10s} {'kernel':>7s} {'x256':>5s} {'med':>5s} {'C loop':>7s} {'whole':>7s} "
          f"{'x256':>5s} {'med':>5s} {'C whole':>7s} {'B/site/repl':>11s} {'shared B/site':>13s} {'peak MiB':>8s} "
          f"{'RSS B/site':>10s} {'set-up s':>8s}")
    print(f"  (RSS B/site: the whole process's peak resident size per site above a run at L = 32)")
    nan = float("nan")
    for r in rows:
        print(f"{r['L']:5d} {r['whole_mass_per_grain']:10.0f} {r['ns_per_toppling']:7.0f} "
              f"{r['kernel_ratio_to_256']:5.2f} {r['kernel_ratio_median']:5.2f} {r.get('c_ns_per_toppling', nan):7.0f} "
              f"{r['whole_ns_per_toppling']:7.0f} {r['whole_ratio_to_256']:5.2f} {r['whole_ratio_median']:5.2f} "
              f"{r.get('c_whole_ns_per_toppling', nan):7.0f} {r['bytes_per_site_replica']:11.2f} "
              f"{r['bytes_per_site_shared']:13.1f} {r['peak_rss_MiB']:8.0f} {r['rss_bytes_per_site']:10.1f} "
              f"{r['setup_s']:8.2f}")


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
