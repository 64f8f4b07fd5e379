"""Motion compensation of spinning-LiDAR scans ("de-skew").

A spinning LiDAR measures its points over one revolution (0.1 s at 10 Hz), while the car moves
on. A scan stored as one frame therefore mixes sensor poses up to half a revolution before and
after the frame's pose: at 10 m/s the points at the edges of a 100 deg wide camera view were
taken 14 ms off the frame's time, 14 cm along the road. Photo-consistency and edge alignment then
compare the image with a map sheared against it, and the extrinsic absorbs the shear.

:func:`deskewed_sequence` moves every point to where it lies in the LiDAR frame at the frame's
time, assuming a constant velocity over the revolution (from the neighbouring poses). The time
of a point follows from its azimuth and the :class:`SweepModel` of the sensor. Scans that carry
no sweep model (simulated, already compensated, or of unknown timing) are left as they are. :class:`~lsq_calib.datasets.base.SweepModel` and the
KITTI model live with the datasets, which declare them.
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from .datasets.base import Sequence, SweepModel
from .geometry import se3_exp, se3_inverse, se3_log


def sweep_fraction(points_lidar: np.ndarray, model: SweepModel) -> np.ndarray:
    """(M,) time of each point relative to the frame's, in revolutions, in [-0.5, 0.5)."""
    p = np.asarray(points_lidar, dtype=float)
    azimuth = np.arctan2(p[:, 1], p[:, 0]) - math.radians(model.reference_azimuth_deg)
    turned = np.mod(azimuth + np.pi, 2 * np.pi) - np.pi  # (-pi, pi], from the reference
    return (-turned if model.clockwise else turned) / (2 * np.pi)


def sweep_motion(T_world_lidar: np.ndarray, i: int) -> np.ndarray:
    """(6,) motion ``[rho (m), phi (rad)]`` of the LiDAR over one frame interval at frame ``i``,
    in its own frame: the central difference of the neighbouring poses (one-sided at the ends)."""
    n = len(T_world_lidar)
    if n < 2:
        return np.zeros(6)
    a, b = max(i - 1, 0), min(i + 1, n - 1)
    return se3_log(se3_inverse(T_world_lidar[a]) @ T_world_lidar[b]) / (b - a)


def deskew_scan(points_lidar: np.ndarray, motion: np.ndarray, model: SweepModel,
                revolutions_per_frame: float = 1.0) -> np.ndarray:
    """The scan (M, >=3) with each point moved into the LiDAR frame at the frame's time.

    Parameters
    ----------
    points_lidar : (M, >=3) points, m, LiDAR frame; extra columns (intensity) are kept.
    motion : (6,) LiDAR motion over one frame interval (:func:`sweep_motion`).
    model : the sensor's :class:`SweepModel`.
    revolutions_per_frame : revolutions per frame interval (1 when the LiDAR drives the frame rate).
    """
    out = np.array(points_lidar, copy=True)
    p = out[:, :3].astype(float)
    tau = sweep_fraction(p, model) / revolutions_per_frame  # frame intervals from the frame's time
    T_frame_sensor = se3_exp(tau[:, None] * np.asarray(motion, dtype=float)[None, :])  # (M, 4, 4)
    moved = np.einsum("mij,mj->mi", T_frame_sensor[:, :3, :3], p) + T_frame_sensor[:, :3, 3]
    out[:, :3] = moved.astype(out.dtype)
    return out


def deskewed_sequence(sequence: Sequence, T_world_lidar: np.ndarray, model: SweepModel) -> Sequence:
    """``sequence`` whose scans are read de-skewed (:func:`deskew_scan`) with the motion of
    ``T_world_lidar`` (N, 4, 4), one pose per frame."""
    T_world_lidar = np.asarray(T_world_lidar, dtype=float)
    index = {Path(p): i for i, p in enumerate(sequence.scan_paths)}
    motions = np.stack([sweep_motion(T_world_lidar, i) for i in range(len(sequence))])
    read = sequence.scan_reader

    def read_deskewed(path: Path) -> np.ndarray:
        return deskew_scan(read(path), motions[index[Path(path)]], model)

    return replace(sequence, scan_reader=read_deskewed)
