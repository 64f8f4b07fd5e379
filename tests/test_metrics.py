"""E_r / E_t as in the paper, exact perturbations and the axis-aligned start."""
from __future__ import annotations

import numpy as np
import pytest

from lsq_calib.geometry import is_rigid, se3_exp
from lsq_calib.metrics import (
    axis_aligned_extrinsic,
    calibration_error,
    perturb_extrinsic,
    sample_initial_extrinsics,
)


def test_error_of_identity_is_zero(rng):
    T = se3_exp(rng.normal(size=6))
    err = calibration_error(T, T)
    assert err.rotation_deg == pytest.approx(0.0, abs=1e-5) and err.translation_m == 0.0


def test_error_matches_paper_definition(rng):
    T_gt, T_est = se3_exp(rng.normal(size=(2, 6)))
    R_gt, R_est = T_gt[:3, :3], T_est[:3, :3]
    expected_r = np.degrees(np.arccos(np.clip((np.trace(R_gt.T @ R_est) - 1) / 2, -1, 1)))
    err = calibration_error(T_est, T_gt)
    assert err.rotation_deg == pytest.approx(expected_r, abs=1e-9)
    assert err.translation_m == pytest.approx(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))
    assert np.linalg.norm(err.rotation_axes_deg) == pytest.approx(expected_r, abs=1e-6)


@pytest.mark.parametrize("deg,m", [(2.0, 0.2), (0.5, 0.05), (10.0, 1.0)])
def test_perturbation_has_exact_errors(rng, deg, m):
    T_gt = se3_exp(rng.normal(size=6))
    for _ in range(10):
        T0 = perturb_extrinsic(T_gt, deg, m, rng)
        assert is_rigid(T0)
        err = calibration_error(T0, T_gt)
        assert err.rotation_deg == pytest.approx(deg, abs=1e-6)
        assert err.translation_m == pytest.approx(m, abs=1e-12)


def test_sampler_is_seeded(rng):
    T_gt = se3_exp(rng.normal(size=6))
    a = sample_initial_extrinsics(T_gt, 2.0, 0.2, 5, seed=7)
    b = sample_initial_extrinsics(T_gt, 2.0, 0.2, 5, seed=7)
    c = sample_initial_extrinsics(T_gt, 2.0, 0.2, 5, seed=8)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.allclose(a[0], c[0])


def test_axis_aligned_start_maps_lidar_forward_to_camera_forward():
    T = axis_aligned_extrinsic()
    assert is_rigid(T)
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 0, 1])  # LiDAR x (forward) -> camera z
    np.testing.assert_allclose(T[:3, :3] @ [0, 1, 0], [-1, 0, 0])  # LiDAR y (left) -> camera -x
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, -1, 0])  # LiDAR z (up) -> camera -y
    np.testing.assert_allclose(T[:3, 3], 0)
