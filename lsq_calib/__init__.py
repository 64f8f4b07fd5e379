"""lsq_calib: targetless LiDAR-camera extrinsic calibration as nonlinear least squares."""
from __future__ import annotations

import os
from typing import Any

# OpenMP threads (numba's parallel kernels run on libgomp) otherwise spin for a while after each
# parallel region, and the numpy and scipy code between kernels then shares its core with a
# spinning thread: measured 1.7x slower right after a kernel. Passive threads sleep at once;
# the user's own setting wins. libgomp reads it when it loads, after this.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

__all__ = ["__version__", "calibrate_many", "check"]


def __getattr__(name: str) -> Any:
    """``calibrate_many`` and ``check`` (:mod:`lsq_calib.fleet`), imported when first asked for:
    they bring Dask and the calibration, which ``import lsq_calib`` alone does not need."""
    if name in ("calibrate_many", "check"):
        import importlib

        return getattr(importlib.import_module("lsq_calib.fleet"), name)
    raise AttributeError(f"module 'lsq_calib' has no attribute {name!r}")
