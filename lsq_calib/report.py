"""Result files of a calibration: ``result.json``, the KITTI ``Tr`` line, the ROS 2 static transform.

Pure functions (no file access): the pipeline writes what they return.

Conventions stated in every ``result.json``:

- ``T_a_b`` maps points in frame b into frame a (``p_a = T_a_b @ p_b``); the camera frame is the
  optical frame (x right, y down, z forward), the LiDAR frame is the sensor's own.
- quaternions are ``[x, y, z, w]`` (scalar last, as ROS and ``scipy.spatial.transform`` use),
  unit length, with ``w >= 0``.
- roll/pitch/yaw in degrees with ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (rotations about the fixed
  x, then y, then z axes). At pitch = +-90 deg (gimbal lock; the camera-from-LiDAR rotation of an
  upright rig is close to it) roll is set to 0 and yaw carries the whole remaining angle.
- the 6x6 covariance is that of the left perturbation ``xi = [rho (m), phi (rad)]`` of
  ``T_cam_lidar`` (``T_true ~= exp(xi) @ T_cam_lidar``), expressed in the camera frame.
"""
from __future__ import annotations

import dataclasses
import math
import shlex
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError

COVARIANCE_ORDER = (
    "rho_x, rho_y, rho_z [m], phi_x, phi_y, phi_z [rad], left perturbation of T_cam_lidar "
    "(T_true ~= exp(xi) T_cam_lidar), camera frame"
)
QUATERNION_CONVENTION = "[x, y, z, w], scalar last, unit, w >= 0"
RPY_CONVENTION = "degrees, R = Rz(yaw) Ry(pitch) Rx(roll) (fixed axes x, then y, then z)"
FRAME_CONVENTION = "T_a_b maps points in frame b into frame a: p_a = T_a_b p_b; camera frame x right, y down, z forward"
ROS2_COMMAND = "ros2 run tf2_ros static_transform_publisher"


def _check_transform(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ConfigError(f"expected a finite 4x4 transform, got shape {T.shape}")
    return T


def rotation_to_quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[x, y, z, w]`` (w >= 0) of a rotation matrix (3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    # branch on the largest of (w, x, y, z)^2 so the division is well conditioned
    candidates = np.array([trace, R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax(candidates))
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + trace, 0.0))
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif k == 1:
        s = 2.0 * math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(max(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 0.0))
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 0.0))
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def quaternion_xyzw_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion ``[x, y, z, w]`` (normalised first)."""
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_rpy_deg(R: np.ndarray) -> np.ndarray:
    """``[roll, pitch, yaw]`` in degrees with ``R = Rz(yaw) Ry(pitch) Rx(roll)``; pitch in [-90, 90].

    At gimbal lock (``cos(pitch) ~ 0``) roll is 0 and yaw takes the remaining angle, so that
    :func:`rpy_deg_to_rotation` still gives back ``R``.
    """
    R = np.asarray(R, dtype=float)
    cos_pitch = math.hypot(R[0, 0], R[1, 0])
    pitch = math.atan2(-R[2, 0], cos_pitch)
    if cos_pitch > 1e-9:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    return np.degrees([roll, pitch, yaw])


def rpy_deg_to_rotation(rpy_deg: np.ndarray) -> np.ndarray:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (3, 3) from ``[roll, pitch, yaw]`` in degrees."""
    r, p, y = np.radians(np.asarray(rpy_deg, dtype=float))
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def transform_dict(T_a_b: np.ndarray) -> dict[str, Any]:
    """One direction of the extrinsic: 4x4 matrix, translation (m), quaternion xyzw, roll/pitch/yaw (deg)."""
    T = _check_transform(T_a_b)
    roll, pitch, yaw = rotation_to_rpy_deg(T[:3, :3])
    return {
        "matrix": T.tolist(),
        "translation_m": T[:3, 3].tolist(),
        "quaternion_xyzw": rotation_to_quaternion_xyzw(T[:3, :3]).tolist(),
        "rpy_deg": {"roll": roll, "pitch": pitch, "yaw": yaw},
    }


def to_jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON types: arrays and tuples -> lists, dataclasses -> dicts, paths -> str,
    NaN and infinities -> ``None`` (so that ``json.dumps(..., allow_nan=False)`` succeeds)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _eigen_dict(eigen: Any) -> dict[str, Any] | None:
    if eigen is None:
        return None
    return {
        "names": list(eigen.names),
        "units": list(eigen.units),
        "std": eigen.std,
        "thresholds": eigen.thresholds,
        "eigenvalues": eigen.eigenvalues,
        "eigenvalues_note": "of the covariance in display units divided by the thresholds; sqrt(eigenvalue) > 1 "
        "flags a poorly constrained direction",
        "eigenvectors_columns": eigen.eigenvectors,
        "displacements_1sigma_columns": eigen.displacements,
        "condition_number": eigen.condition_number,
        "poorly_constrained": list(eigen.poorly_constrained),
        "warnings": list(eigen.warnings),
    }


def _support_dict(support: Any) -> dict[str, Any] | None:
    if support is None:
        return None
    return {
        "fractions": support.fractions,
        "fractions_note": "share of the extrinsic information along each direction that survives a slide of the "
        "texture along the surfaces (ascending); below min_fraction the scene geometry does not observe it",
        "directions_columns": support.directions,
        "displacements_1sigma_without_slide_columns": support.displacements,
        "unobserved": list(support.unobserved),
        "min_fraction": support.min_fraction,
    }


def result_dict(result: Any, run_info: dict[str, Any] | None = None) -> dict[str, Any]:
    """The content of ``result.json`` for a :class:`~lsq_calib.calibrate.CalibrationResult`.

    Parameters
    ----------
    result : the calibration result.
    run_info : what the pipeline adds (dataset, frames, initial-extrinsic source, timings of the
        phases outside :func:`~lsq_calib.calibrate.calibrate`, ...); stored under ``"run"``.

    Returns
    -------
    dict of plain JSON types (NaN covariances become ``None``). ``findings`` holds the typed
    findings (:meth:`lsq_calib.findings.Finding.as_dict`: kind, message, data), ``warnings``
    their messages, ``decisions`` what the run decided apart from what was asked (the contour
    window, whether the edge term ran, ...) and ``config`` exactly the settings asked for.
    """
    T_cam_lidar = _check_transform(result.T_cam_lidar)
    T_lidar_cam = _check_transform(result.T_lidar_cam)
    std_t = np.asarray(result.std_translation_m, dtype=float)
    std_r = np.asarray(result.std_rotation_deg, dtype=float)
    errors = None
    if result.error is not None or result.error_init is not None:
        errors = {
            "definition": "E_r: geodesic angle of R_gt^T R_est (deg); E_t: |t_est - t_gt| of T_cam_lidar (m); "
            "per-axis: log(R_est R_gt^T) and t_est - t_gt along the camera axes",
            "init": None if result.error_init is None else result.error_init.as_dict(),
            "final": None if result.error is None else result.error.as_dict(),
        }
    out = {
        "status": result.status,
        "verdict": result.verdict.as_dict(),
        "conventions": {
            "frames": FRAME_CONVENTION,
            "quaternion_xyzw": QUATERNION_CONVENTION,
            "rpy_deg": RPY_CONVENTION,
        },
        "T_cam_lidar": transform_dict(T_cam_lidar),
        "T_lidar_cam": transform_dict(T_lidar_cam),
        "T_cam_lidar_init": np.asarray(result.T_cam_lidar_init, dtype=float),
        "converged": bool(result.converged),
        "covariance": {
            "order": COVARIANCE_ORDER,
            "matrix": np.asarray(result.covariance, dtype=float),
            "method": result.covariance_method,
            "std_translation_m": {"x": std_t[0], "y": std_t[1], "z": std_t[2]},
            "std_rotation_deg": {"x": std_r[0], "y": std_r[1], "z": std_r[2]},
        },
        "eigen": _eigen_dict(result.eigen),
        "geometric_support": _support_dict(result.geometric_support),
        "warnings": list(result.warnings),
        "findings": [f.as_dict() for f in result.findings],
        "decisions": dict(result.decisions),
        "errors_vs_ground_truth": errors,
        "pose_source": result.pose_source,
        "active_terms": list(result.active_terms),
        "n_gaussians": int(result.n_gaussians),
        "stages": [
            {
                "stage": s.stage,
                "level": s.level,
                "round": s.round,
                "status": s.status,
                "message": s.message,
                "n_iterations": s.n_iterations,
                "initial_cost": s.initial_cost,
                "final_cost": s.final_cost,
                "cost_history": list(s.cost_history),
                "delta_rotation_deg": s.delta_rotation_deg,
                "delta_translation_m": s.delta_translation_m,
                "wall_time_s": s.wall_time_s,
            }
            for s in result.stages
        ],
        "timings_s": dict(result.timings_s),
        "config": dataclasses.asdict(result.config),
        "kitti_calib_line": kitti_calib_line(T_cam_lidar),
        "ros2_static_transform": ros2_static_transform_command(T_lidar_cam, "lidar", "camera"),
        "run": run_info or {},
    }
    return to_jsonable(out)


def kitti_calib_line(T_cam_lidar: np.ndarray) -> str:
    """``"Tr: "`` and the 12 numbers of the row-major 3x4 ``[R | t]`` of ``T_cam_lidar``, as in a
    KITTI ``calib.txt`` (there ``Tr`` maps velodyne points into the rectified cam0 frame; here it
    maps LiDAR points into the calibrated camera's frame)."""
    T = _check_transform(T_cam_lidar)
    return "Tr: " + " ".join(f"{v:.12e}" for v in T[:3, :].ravel())


def ros2_static_transform_args(T_parent_child: np.ndarray, parent: str = "lidar", child: str = "camera") -> list[str]:
    """Arguments of ``ros2 run tf2_ros static_transform_publisher`` (flag form) for one transform.

    tf2 publishes the pose of ``child`` in ``parent``: the transform mapping points in the child
    frame into the parent frame, ``T_parent_child``. For parent ``"lidar"`` and child ``"camera"``
    pass ``T_lidar_cam`` (= ``inv(T_cam_lidar)``).

    Parameters
    ----------
    T_parent_child : (4, 4) transform, metres.
    parent, child : frame ids (``--frame-id``, ``--child-frame-id``).

    Returns
    -------
    ``["--x", x, "--y", y, "--z", z, "--qx", qx, "--qy", qy, "--qz", qz, "--qw", qw,
    "--frame-id", parent, "--child-frame-id", child]`` as strings.
    """
    T = _check_transform(T_parent_child)
    if not parent or not child or parent == child:
        raise ConfigError(f"parent and child frame ids must be distinct and non-empty, got {parent!r}, {child!r}")
    x, y, z = T[:3, 3]
    qx, qy, qz, qw = rotation_to_quaternion_xyzw(T[:3, :3])
    args: list[str] = []
    for flag, value in (("--x", x), ("--y", y), ("--z", z), ("--qx", qx), ("--qy", qy), ("--qz", qz), ("--qw", qw)):
        args += [flag, f"{value:.12g}"]
    return args + ["--frame-id", parent, "--child-frame-id", child]


def ros2_static_transform_command(T_parent_child: np.ndarray, parent: str = "lidar", child: str = "camera") -> str:
    """The full shell command line of :func:`ros2_static_transform_args`."""
    return ROS2_COMMAND + " " + shlex.join(ros2_static_transform_args(T_parent_child, parent, child))
