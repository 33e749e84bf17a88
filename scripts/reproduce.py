"""Does taichi_slides reproduce Tadić's paper?  Every figure, a results table beside
the paper's numbers, the study of the disagreements and the error against run time,
in one command (the same as python -m taichi_slides.paper).

    python scripts/reproduce.py [--quick | --full | --smoke] [--only fig2,fig6,...]
                                [--runs DIR] [--media DIR] [--workers N] [--scheduler ADDRESS]

The modes, paths and outputs: --help, or `taichi_slides.paper.campaign`.
"""
import sys

from taichi_slides.paper.cli import main

if __name__ == "__main__":
    sys.exit(main())
