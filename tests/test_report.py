"""Result files: quaternion / roll-pitch-yaw against scipy, the KITTI line, ROS 2 arguments, result.json."""
from __future__ import annotations

import json
import shlex

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lsq_calib.calibrate import CalibrationResult, StageRecord
from lsq_calib.config import CalibrationConfig
from lsq_calib.covariance import eigen_report
from lsq_calib.errors import ConfigError
from lsq_calib.findings import Finding, FindingKind
from lsq_calib.geometry import se3_exp, se3_inverse
from lsq_calib.metrics import axis_aligned_extrinsic, calibration_error
from lsq_calib.report import (
    COVARIANCE_ORDER,
    kitti_calib_line,
    quaternion_xyzw_to_rotation,
    result_dict,
    ros2_static_transform_args,
    ros2_static_transform_command,
    rotation_to_quaternion_xyzw,
    rotation_to_rpy_deg,
    rpy_deg_to_rotation,
    to_jsonable,
)
from lsq_calib.verdict import judge


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return Rotation.random(n, random_state=int(rng.integers(1 << 31))).as_matrix()


def test_quaternion_matches_scipy_and_round_trips(rng: np.random.Generator) -> None:
    # random rotations plus the branch cases of Shepperd's method (angles near 180 deg about each axis)
    Rs = list(_random_rotations(rng, 200)) + [Rotation.from_rotvec(np.pi * 0.999 * e).as_matrix() for e in np.eye(3)]
    Rs.append(np.eye(3))
    Rs.append(axis_aligned_extrinsic()[:3, :3])
    for R in Rs:
        q = rotation_to_quaternion_xyzw(R)
        q_ref = Rotation.from_matrix(R).as_quat()  # scipy: scalar last
        q_ref = -q_ref if q_ref[3] < 0 else q_ref
        assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(q, q_ref, atol=1e-9)
        np.testing.assert_allclose(quaternion_xyzw_to_rotation(q), R, atol=1e-12)


def test_rpy_matches_scipy_and_round_trips(rng: np.random.Generator) -> None:
    for R in _random_rotations(rng, 200):
        rpy = rotation_to_rpy_deg(R)
        yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX", degrees=True)  # intrinsic z-y'-x''
        np.testing.assert_allclose(rpy, [roll, pitch, yaw], atol=1e-8)
        np.testing.assert_allclose(rpy_deg_to_rotation(rpy), R, atol=1e-12)
        # the stated convention, written out with scipy's elementary rotations
        R_conv = Rotation.from_euler("z", rpy[2], degrees=True) * Rotation.from_euler("y", rpy[1], degrees=True) \
            * Rotation.from_euler("x", rpy[0], degrees=True)
        np.testing.assert_allclose(R_conv.as_matrix(), R, atol=1e-12)


def test_rpy_at_gimbal_lock_still_round_trips() -> None:
    # the axis-aligned camera-from-LiDAR rotation has pitch exactly -90 deg
    R = axis_aligned_extrinsic()[:3, :3]
    rpy = rotation_to_rpy_deg(R)
    assert rpy[1] == pytest.approx(-90.0) and rpy[0] == 0.0
    np.testing.assert_allclose(rpy_deg_to_rotation(rpy), R, atol=1e-12)
    # and its inverse (LiDAR from camera) is the familiar roll -90, pitch 0, yaw -90
    np.testing.assert_allclose(rotation_to_rpy_deg(R.T), [-90.0, 0.0, -90.0], atol=1e-12)


def test_kitti_line_is_row_major_3x4() -> None:
    T = se3_exp(np.array([0.1, -0.2, 0.3, 0.01, 0.02, -0.03])) @ axis_aligned_extrinsic()
    line = kitti_calib_line(T)
    key, _, values = line.partition(":")
    assert key == "Tr" and line.startswith("Tr: ")
    numbers = np.array([float(v) for v in values.split()])
    assert numbers.size == 12
    np.testing.assert_allclose(numbers.reshape(3, 4), T[:3, :], atol=1e-12)


def _args_to_transform(args: list[str]) -> tuple[np.ndarray, str, str]:
    values = dict(zip(args[::2], args[1::2]))
    assert list(values) == ["--x", "--y", "--z", "--qx", "--qy", "--qz", "--qw", "--frame-id", "--child-frame-id"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([float(values[k]) for k in ("--qx", "--qy", "--qz", "--qw")]).as_matrix()
    T[:3, 3] = [float(values[k]) for k in ("--x", "--y", "--z")]
    return T, values["--frame-id"], values["--child-frame-id"]


def test_ros2_args_publish_the_child_pose_in_the_parent(rng: np.random.Generator) -> None:
    T_cam_lidar = se3_exp(np.r_[rng.normal(0, 0.3, 3), rng.normal(0, 0.1, 3)]) @ axis_aligned_extrinsic()
    T_lidar_cam = se3_inverse(T_cam_lidar)
    args = ros2_static_transform_args(T_lidar_cam, "lidar", "camera")
    T, parent, child = _args_to_transform(args)
    assert (parent, child) == ("lidar", "camera")
    np.testing.assert_allclose(T, T_lidar_cam, atol=1e-10)
    # tf semantics: the child's origin is the camera centre, in LiDAR coordinates
    centre_lidar = T_lidar_cam @ np.array([0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(T[:3, 3], centre_lidar[:3], atol=1e-10)
    # the camera's optical axis (z) is the LiDAR's forward axis x for a near-axis-aligned rig
    assert (T[:3, :3] @ [0.0, 0.0, 1.0])[0] > 0.9
    # the reversed direction inverts exactly
    T_rev, parent, child = _args_to_transform(ros2_static_transform_args(T_cam_lidar, "camera", "lidar"))
    np.testing.assert_allclose(T_rev @ T, np.eye(4), atol=1e-10)
    command = ros2_static_transform_command(T_lidar_cam, "lidar", "camera")
    words = shlex.split(command)
    assert words[:4] == ["ros2", "run", "tf2_ros", "static_transform_publisher"] and words[4:] == args
    with pytest.raises(ConfigError, match="distinct"):
        ros2_static_transform_args(T_lidar_cam, "lidar", "lidar")


def _fake_result(covariance: np.ndarray, with_gt: bool) -> CalibrationResult:
    T_gt = se3_exp(np.array([0.05, -0.1, 0.2, 0.01, -0.02, 0.005])) @ axis_aligned_extrinsic()
    T_init = se3_exp(np.array([0.1, 0.0, 0.0, 0.0, 0.03, 0.0])) @ T_gt
    T_est = se3_exp(np.array([0.003, 0.0, -0.002, 0.0, 0.0, 0.0])) @ T_gt  # pure translation: E_t exact
    finite = np.all(np.isfinite(covariance))
    report = eigen_report(covariance) if finite else None
    std = report.std if report is not None else np.full(6, np.nan)
    stage = StageRecord("geometry", 0.5, 0, 2, "ok", 2, 10.0, 5.0, (10.0, 7.0, 5.0), 0.0, 0.0, 0.1)
    return CalibrationResult(
        T_cam_lidar=T_est, T_lidar_cam=se3_inverse(T_est), covariance=covariance,
        std_translation_m=std[:3], std_rotation_deg=std[3:], eigen=report, geometric_support=None,
        covariance_method="sandwich" if finite else "none", stages=(stage,), converged=True,
        active_terms=("sparse_depth", "photo_consistency"), T_cam_lidar_init=T_init, pose_source="poses.txt",
        error=calibration_error(T_est, T_gt) if with_gt else None,
        error_init=calibration_error(T_init, T_gt) if with_gt else None,
        findings=() if finite else (Finding(FindingKind.NO_COVARIANCE, "no covariance: undetermined",
                                            {"reason": "undetermined", "sizes": np.array([2, 3])}),),
        verdict=judge((), {"edge_init_px": 4.0, "edge_final_px": 3.0}),
        decisions={"contour_window_px": 3, "edge_term": True, "pyramid_scales": [0.25, 0.5, 1.0]},
        timings_s={"optimisation": 1.5},
        n_gaussians=1234, config=CalibrationConfig(), proxy=None,  # type: ignore[arg-type]
    )


def test_result_dict_is_valid_json_with_both_directions() -> None:
    cov = np.diag([1e-4, 4e-4, 9e-4, 1e-6, 4e-6, 9e-6])
    result = _fake_result(cov, with_gt=True)
    data = json.loads(json.dumps(result_dict(result, {"dataset": "x", "frame_ids": np.arange(3)}), allow_nan=False))
    for key in ("T_cam_lidar", "T_lidar_cam"):
        d = data[key]
        T = np.asarray(d["matrix"])
        np.testing.assert_allclose(T[:3, 3], d["translation_m"])
        np.testing.assert_allclose(quaternion_xyzw_to_rotation(d["quaternion_xyzw"]), T[:3, :3], atol=1e-12)
        rpy = [d["rpy_deg"][k] for k in ("roll", "pitch", "yaw")]
        np.testing.assert_allclose(rpy_deg_to_rotation(rpy), T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(np.asarray(data["T_cam_lidar"]["matrix"]) @ np.asarray(data["T_lidar_cam"]["matrix"]),
                               np.eye(4), atol=1e-12)
    assert data["covariance"]["order"] == COVARIANCE_ORDER and "camera frame" in COVARIANCE_ORDER
    assert list(data)[:2] == ["status", "verdict"] and data["status"] == "calibrated"  # the status first
    assert data["verdict"]["checks"]["edge_final_px"] == 3.0 and data["verdict"]["reasons"] == []
    np.testing.assert_allclose(data["covariance"]["matrix"], cov)
    assert data["covariance"]["std_translation_m"]["z"] == pytest.approx(0.03)
    assert data["covariance"]["std_rotation_deg"]["x"] == pytest.approx(np.degrees(1e-3))
    assert data["eigen"]["condition_number"] > 1 and data["eigen"]["warnings"] == []
    errors = data["errors_vs_ground_truth"]
    assert errors["init"]["E_r_deg"] == pytest.approx(np.degrees(0.03))
    assert errors["final"]["E_t_m"] == pytest.approx(np.hypot(0.003, 0.002))
    assert data["stages"][0]["cost_history"] == [10.0, 7.0, 5.0]
    assert data["config"]["schedule"]["pyramid_scales"] == [0.25, 0.5, 1.0] and data["config"]["map"]["voxel_size_m"] == 0.1
    assert data["decisions"] == {"contour_window_px": 3, "edge_term": True, "pyramid_scales": [0.25, 0.5, 1.0]}
    assert data["findings"] == [] and data["warnings"] == []
    assert data["run"]["frame_ids"] == [0, 1, 2] and data["pose_source"] == "poses.txt"
    assert data["kitti_calib_line"].startswith("Tr: ")
    assert "--frame-id lidar --child-frame-id camera" in data["ros2_static_transform"]
    assert "scalar last" in data["conventions"]["quaternion_xyzw"] and "Rz(yaw) Ry(pitch) Rx(roll)" in data["conventions"]["rpy_deg"]


def test_nan_covariance_serialises_as_null() -> None:
    result = _fake_result(np.full((6, 6), np.nan), with_gt=False)
    text = json.dumps(result_dict(result, None), allow_nan=False)  # raises on NaN
    data = json.loads(text)
    assert data["covariance"]["matrix"][0] == [None] * 6
    assert data["covariance"]["std_translation_m"]["x"] is None
    assert data["eigen"] is None and data["errors_vs_ground_truth"] is None
    assert data["warnings"] == ["no covariance: undetermined"]
    assert data["findings"] == [{"kind": "no_covariance", "message": "no covariance: undetermined",
                                 "data": {"reason": "undetermined", "sizes": [2, 3]}}]


def test_to_jsonable_types() -> None:
    out = to_jsonable({"a": np.float32(1.5), "b": (np.int64(2), np.inf), "c": np.array([np.nan, 1.0]), "d": np.bool_(True)})
    assert out == {"a": 1.5, "b": [2, None], "c": [None, 1.0], "d": True}
    json.dumps(out, allow_nan=False)
