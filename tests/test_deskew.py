"""De-skew of spinning-LiDAR scans against an analytic sweep over a static room."""
from __future__ import annotations

import numpy as np
import pytest

from lsq_calib.datasets.base import VELODYNE_KITTI, SweepModel
from lsq_calib.deskew import deskew_scan, sweep_fraction, sweep_motion
from lsq_calib.geometry import se3_exp, se3_inverse


def test_sweep_fraction_follows_the_turning_direction() -> None:
    left, right, ahead = [0.0, 5.0, 0.0], [0.0, -5.0, 0.0], [5.0, 0.0, 0.0]
    points = np.array([left, right, ahead])
    np.testing.assert_allclose(sweep_fraction(points, VELODYNE_KITTI), [-0.25, 0.25, 0.0])  # left seen first
    np.testing.assert_allclose(sweep_fraction(points, SweepModel(clockwise=False)), [0.25, -0.25, 0.0])
    np.testing.assert_allclose(sweep_fraction(points, SweepModel(reference_azimuth_deg=90.0)), [0.0, 0.5, 0.25])


def _room_points(rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    """Points (n, 3) on the walls of a 40 m x 16 m room around the origin, m."""
    side = rng.integers(0, 4, n)
    s = rng.uniform(-1.0, 1.0, n)
    z = rng.uniform(-1.5, 2.0, n)
    x = np.where(side == 0, 20.0, np.where(side == 1, -20.0, 20.0 * s))
    y = np.where(side == 2, 8.0, np.where(side == 3, -8.0, 8.0 * s))
    return np.c_[x, y, z]


def _swept_scan(points_world: np.ndarray, motion: np.ndarray, model: SweepModel) -> np.ndarray:
    """What a sensor at the origin at the frame's time, moving by ``motion`` per revolution, measures."""
    p = points_world.copy()
    for _ in range(4):  # the time of a point depends on where the sensor saw it: fixed point
        tau = sweep_fraction(p, model)
        T_sensor = se3_exp(tau[:, None] * motion[None, :])
        T_inv = se3_inverse(T_sensor)
        p = np.einsum("mij,mj->mi", T_inv[:, :3, :3], points_world) + T_inv[:, :3, 3]
    return p


def test_deskew_undoes_a_sweep_at_highway_speed() -> None:
    """10 m/s forward while yawing 0.3 rad/s, 10 Hz: raw points sit up to ~0.5 m off; de-skewed,
    within a millimetre of where they are at the frame's time (away from the seam behind the
    sensor, where a point may belong to the start or the end of the revolution)."""
    rng = np.random.default_rng(0)
    world = _room_points(rng)
    motion = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.03])  # per 0.1 s revolution
    raw = _swept_scan(world, motion, VELODYNE_KITTI)
    assert np.max(np.linalg.norm(raw - world, axis=1)) > 0.4
    fixed = deskew_scan(np.c_[raw, rng.uniform(size=len(raw))], motion, VELODYNE_KITTI)
    assert fixed.shape == (len(raw), 4)
    off_seam = np.abs(np.arctan2(world[:, 1], world[:, 0])) < np.radians(170.0)
    assert np.max(np.linalg.norm(fixed[off_seam, :3] - world[off_seam], axis=1)) < 1e-3
    # the wrong turning direction makes it worse, not better
    wrong = deskew_scan(raw, motion, SweepModel(clockwise=False))
    assert np.median(np.linalg.norm(wrong - world, axis=1)) > np.median(np.linalg.norm(raw - world, axis=1))


def test_sweep_motion_is_the_central_difference_of_the_poses() -> None:
    step = np.array([1.0, 0.1, 0.0, 0.0, 0.0, 0.02])
    T = np.stack([se3_exp(k * step) for k in range(4)])
    for i in range(4):
        np.testing.assert_allclose(sweep_motion(T, i), step, atol=1e-12)
    np.testing.assert_array_equal(sweep_motion(T[:1], 0), np.zeros(6))


def test_kitti_adaptors_declare_the_sweep_and_synthetic_scans_do_not(tiny_scene) -> None:
    seq, _ = tiny_scene
    assert seq.sweep is None  # cast at one instant
    from conftest import tiny_calibration_config

    from lsq_calib import calibrate as C

    res = C.calibrate(seq, tiny_calibration_config(), seq.T_cam_lidar_gt)
    assert res.decisions["deskewed"] is False


@pytest.mark.parametrize("clockwise", [True, False])
def test_a_scan_without_motion_is_unchanged(clockwise: bool) -> None:
    world = _room_points(np.random.default_rng(1), 100)
    np.testing.assert_allclose(deskew_scan(world, np.zeros(6), SweepModel(clockwise=clockwise)), world)
