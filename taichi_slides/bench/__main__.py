"""python -m taichi_slides.bench: the same as python scripts/bench.py."""
import sys

from taichi_slides.bench.cli import main

if __name__ == "__main__":
    sys.exit(main())
