"""Whole-process benchmark against a plain C implementation (speed targets live here).

    python scripts/bench.py              # the six workloads of issue 10, 3 repeats
    python scripts/bench.py --quick      # a smoke run: small runs, one repeat
    python scripts/bench.py --only 1,3   # some of the workloads (numbers of the table)
    python scripts/bench.py --floor      # only the floor table (kernel and C, part by part)

The same as python -m taichi_slides.bench; what it measures and prints: --help,
or `taichi_slides.bench`.
"""
import sys

from taichi_slides.bench.cli import main

if __name__ == "__main__":
    sys.exit(main())
