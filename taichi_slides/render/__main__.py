"""`python -m taichi_slides.render`: see `cli`."""
from .cli import main

raise SystemExit(main())
