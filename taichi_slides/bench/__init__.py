"""Whole-process benchmark against a plain C implementation (speed targets live here).

    python scripts/bench.py              # the six workloads of issue 10, 3 repeats
                                         # (or python -m taichi_slides.bench)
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
process started as `python -m taichi_slides.bench --child`, which only adds
timers around the engine's and the writer's calls (a few per batch) to give
the split.

Modules: `workloads` (the workloads, targets and the child's command),
`child` (the timed child processes), `whole` (whole-process runs and their
marginal costs), `floor` (the floor table and the large lattices), `report`
(the tables and the --json file), `cli` (the command line; scripts/bench.py
and `python -m taichi_slides.bench` call it).
"""
