"""Calibration error metrics (the paper's E_r, E_t) and seeded initial-extrinsic samplers."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import rotation_angle_deg, se3_from_rt, so3_exp, so3_log

#: Rotation that maps LiDAR axes (x fwd, y left, z up) onto camera axes (x right, y down, z fwd).
R_CAM_LIDAR_AXIS_ALIGNED = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class CalibrationError:
    """Errors of an estimated ``T_cam_lidar`` against the ground truth.

    Attributes
    ----------
    rotation_deg : E_r, geodesic angle of ``R_gt^T R_est``, degrees.
    translation_m : E_t, ``|t_est - t_gt|``, metres (translations of ``T_cam_lidar``).
    rotation_axes_deg : (3,) ``log(R_est R_gt^T)`` in degrees, about the camera x, y, z axes.
    translation_axes_m : (3,) ``t_est - t_gt`` along the camera x, y, z axes, metres.
    """

    rotation_deg: float
    translation_m: float
    rotation_axes_deg: tuple[float, float, float]
    translation_axes_m: tuple[float, float, float]

    def as_dict(self) -> dict:
        return {
            "E_r_deg": self.rotation_deg,
            "E_t_m": self.translation_m,
            "rotation_axes_deg": list(self.rotation_axes_deg),
            "translation_axes_m": list(self.translation_axes_m),
        }


def calibration_error(T_cam_lidar_est: np.ndarray, T_cam_lidar_gt: np.ndarray) -> CalibrationError:
    """E_r (degrees) and E_t (metres) as defined in the paper, plus per-axis errors."""
    T_est = np.asarray(T_cam_lidar_est, dtype=float)
    T_gt = np.asarray(T_cam_lidar_gt, dtype=float)
    R_est, R_gt = T_est[:3, :3], T_gt[:3, :3]
    e_r = float(rotation_angle_deg(R_gt.T @ R_est))
    dt = T_est[:3, 3] - T_gt[:3, 3]
    axes = np.degrees(so3_log(R_est @ R_gt.T))
    return CalibrationError(e_r, float(np.linalg.norm(dt)), (float(axes[0]), float(axes[1]), float(axes[2])),
                            (float(dt[0]), float(dt[1]), float(dt[2])))


def random_unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) directions uniform on the sphere."""
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def perturb_extrinsic(
    T_cam_lidar: np.ndarray, rotation_deg: float, translation_m: float, rng: np.random.Generator
) -> np.ndarray:
    """An initial extrinsic at an exact error from ``T_cam_lidar``.

    The rotation is turned by exactly ``rotation_deg`` about a random axis
    (``R_init = Exp(angle * axis) @ R``) and the translation moved by exactly ``translation_m``
    in a random direction, so that ``calibration_error`` returns these two numbers.
    """
    T = np.asarray(T_cam_lidar, dtype=float)
    axis, direction = random_unit_vectors(rng, 2)
    R_init = so3_exp(np.radians(rotation_deg) * axis) @ T[:3, :3]
    t_init = T[:3, 3] + translation_m * direction
    return se3_from_rt(R_init, t_init)


def sample_initial_extrinsics(
    T_cam_lidar: np.ndarray, rotation_deg: float, translation_m: float, n: int, seed: int
) -> list[np.ndarray]:
    """``n`` seeded starts at exact errors (see :func:`perturb_extrinsic`); same seed -> same starts."""
    rng = np.random.default_rng(seed)
    return [perturb_extrinsic(T_cam_lidar, rotation_deg, translation_m, rng) for _ in range(n)]


def axis_aligned_extrinsic() -> np.ndarray:
    """The paper's uninformed start: camera axes aligned with the LiDAR's, zero translation."""
    return se3_from_rt(R_CAM_LIDAR_AXIS_ALIGNED, np.zeros(3))
