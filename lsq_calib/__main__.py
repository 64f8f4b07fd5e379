"""``python -m lsq_calib``: the command line (see :mod:`lsq_calib.cli`)."""
from .cli import main

raise SystemExit(main())
