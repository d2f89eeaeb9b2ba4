"""``python -m slopemap.drivers.sim.site`` = ``slopemap sim``."""

from .cli import main

raise SystemExit(main())
