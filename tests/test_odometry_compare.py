"""benchmarks/odometry_compare.py: its scores, its KISS-ICP adapter, and its exit without kiss-icp."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import test_odometry as scene  # the synthetic street, trajectory and scans of the odometry tests

from lsq_calib.geometry import se3_exp

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "odometry_compare.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("odometry_compare", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks its module up there
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def scans_and_truth() -> tuple[list[np.ndarray], np.ndarray]:
    rng = np.random.default_rng(5)
    T_scene = scene.synthetic_trajectory(6)
    # frame 0 = world, as the odometry returns it
    return [scene.observe(rng, T) for T in T_scene], np.linalg.inv(T_scene[0]) @ T_scene


def test_without_kiss_icp_one_line_and_exit_0(bench, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "kiss_icp", None)  # import kiss_icp raises ImportError
    assert bench.main([]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and "kiss-icp is not installed" in out


def test_scores_prefer_the_true_poses(bench, scans_and_truth):
    scans, T_true = scans_and_truth
    map_points, query_points = bench.scoring_points(scans)
    T_off = T_true.copy()
    for i in range(1, len(T_off)):  # 5 cm and 0.2 deg off, alternating
        T_off[i] = T_off[i] @ se3_exp(np.array([0.05, 0, 0, 0, 0, np.radians(0.2)]) * (-1) ** i)
    crisp_true, found = bench.crispness(map_points, T_true)
    crisp_off, _ = bench.crispness(map_points, T_off)
    # Measured: 4.7 mm (3 mm noise, 0.1 m voxels) against 26.7 mm.
    assert crisp_true < 0.007 and crisp_off > 3 * crisp_true and found > 0.9
    rmse_true, inl_true = bench.registration_rmse(map_points, query_points, T_true)
    rmse_off, _ = bench.registration_rmse(map_points, query_points, T_off)
    assert np.median(rmse_off) > np.median(rmse_true) and np.all(inl_true > 0.95)
    assert bench.pose_errors(T_true, T_true) == pytest.approx((0, 0, 0, 0), abs=1e-9)
    e_t, e_r, step_t, step_r = bench.pose_errors(T_off, T_true)
    # the first step is off by one perturbation (5 cm), the four others by two (10 cm)
    assert e_t == pytest.approx(0.05, abs=0.005) and step_t == pytest.approx(0.09, abs=0.005)
    path, rot = bench.path_and_rotation(T_true)
    assert path == pytest.approx(np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1).sum())
    assert 5 < rot < 7  # the heading turns by 6 deg over the 6 frames
    times = 0.1 * np.arange(len(T_true))
    steady = np.tile(np.eye(4), (6, 1, 1))
    steady[:, 0, 3] = 1.5 * times**2  # 3 m/s^2 along x
    assert bench.rms_acceleration(steady, times) == pytest.approx(3.0)
    assert bench.rms_acceleration(T_off, times) > 3 * bench.rms_acceleration(T_true, times)  # 19 and 3.9


def test_kiss_adapter_follows_the_true_trajectory(bench, scans_and_truth):
    pytest.importorskip("kiss_icp")
    scans, T_true = scans_and_truth
    run = bench.run_kiss(scans, None)
    assert run.method == "kiss" and run.T.shape == T_true.shape and len(run.seconds) == len(scans)
    assert np.allclose(run.T[0], np.eye(4))
    # The poses mean what ours mean (frame 0 = world, T_world_lidar). Measured: the last frame
    # 8 mm / 0.005 deg off, the frames between up to 0.15 m behind (KISS-ICP's cold start).
    e_t, e_r, _, _ = bench.pose_errors(run.T, T_true)
    assert e_t < 0.05 and e_r < 0.1, (e_t, e_r)
    lag = np.linalg.norm(run.T[:, :3, 3] - T_true[:, :3, 3], axis=1)
    assert lag.max() < 0.3, lag
