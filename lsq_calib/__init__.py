"""lsq_calib: targetless LiDAR-camera extrinsic calibration as nonlinear least squares."""
from __future__ import annotations

__version__ = "0.1.0"
