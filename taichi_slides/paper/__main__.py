"""python -m taichi_slides.paper: the same as python scripts/reproduce.py."""
import sys

from taichi_slides.paper.cli import main

if __name__ == "__main__":
    sys.exit(main())
