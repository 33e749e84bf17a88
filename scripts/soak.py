"""The soak test (taichi_slides.soak): a run killed at random moments and resumed each time
equals the run done in one go.  python scripts/soak.py --faults 100 --dir DIR -- SIMULATE FLAGS"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from taichi_slides.soak import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
