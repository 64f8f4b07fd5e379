"""The same inputs, config and seed give the same numbers, bit for bit, whatever the number of
threads the parallel render kernels run on (issue 17): every kernel writes rows that one pixel or
one Gaussian owns, and each stage draws its samples from a generator seeded by its place in the
schedule, so neither thread order nor load can move a result."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numba
import numpy as np
import pytest

from conftest import tiny_calibration_config

from lsq_calib.calibrate import CalibrationConfig, calibrate
from lsq_calib.config import ScheduleConfig
from lsq_calib.metrics import perturb_extrinsic


def _numbers(result) -> dict[str, np.ndarray]:
    return {
        "T_cam_lidar": result.T_cam_lidar,
        "covariance": result.covariance,
        "stage_costs": np.array([[s.initial_cost, s.final_cost] for s in result.stages]),
    }


def _run_twice(sequence, config: CalibrationConfig, T_init: np.ndarray) -> tuple[dict, dict]:
    """One run on every thread numba has, one on a single thread."""
    threads = numba.get_num_threads()
    first = _numbers(calibrate(sequence, config, T_init))
    numba.set_num_threads(1)
    try:
        second = _numbers(calibrate(sequence, config, T_init))
    finally:
        numba.set_num_threads(threads)
    return first, second


def _assert_identical(first: dict, second: dict) -> None:
    for name in first:
        np.testing.assert_array_equal(first[name], second[name], err_msg=name)


def test_tiny_scene_gives_the_same_numbers_bit_for_bit(tiny_scene) -> None:
    seq, _ = tiny_scene
    T_init = perturb_extrinsic(seq.T_cam_lidar_gt, 1.0, 0.05, np.random.default_rng(5))
    _assert_identical(*_run_twice(seq, replace(tiny_calibration_config(), seed=3), T_init))


@pytest.mark.slow
def test_real_kitti_frames_give_the_same_numbers_bit_for_bit(kitti_sample: Path, tmp_path: Path) -> None:
    """Eight real frames with their LiDAR odometry, half resolution, one round (about a minute a
    run here): the real map, its Gaussians and the real images go through every kernel."""
    from lsq_calib.app import with_odometry_poses
    from lsq_calib.datasets.kitti import load_kitti_odometry
    from lsq_calib.odometry import OdometryConfig

    seq = load_kitti_odometry(kitti_sample, "00", frames="0:8")
    seq, _ = with_odometry_poses(seq, tmp_path / "odometry", OdometryConfig())
    config = CalibrationConfig(schedule=ScheduleConfig(pyramid_scales=(0.5,), max_rounds=1, max_frames=8), seed=1)
    T_init = perturb_extrinsic(seq.T_cam_lidar_gt, 1.0, 0.1, np.random.default_rng(0))
    _assert_identical(*_run_twice(seq, config, T_init))
