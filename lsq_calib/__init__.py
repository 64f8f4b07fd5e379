"""lsq_calib: targetless LiDAR-camera extrinsic calibration as nonlinear least squares."""
from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

__all__ = ["__version__", "calibrate_many", "check"]


def __getattr__(name: str) -> Any:
    """``calibrate_many`` and ``check`` (:mod:`lsq_calib.fleet`), imported when first asked for:
    they bring Dask and the calibration, which ``import lsq_calib`` alone does not need."""
    if name in ("calibrate_many", "check"):
        import importlib

        return getattr(importlib.import_module("lsq_calib.fleet"), name)
    raise AttributeError(f"module 'lsq_calib' has no attribute {name!r}")
