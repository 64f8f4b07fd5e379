"""``python -m lsq_calib.eval``."""
from .cli import main

raise SystemExit(main())
