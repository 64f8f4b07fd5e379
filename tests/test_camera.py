"""Pinhole camera: projection, its Jacobian, unprojection, scaling and construction."""
from __future__ import annotations

import numpy as np
import pytest

from lsq_calib.camera import Camera

KITTI_P2 = np.array(
    [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]]
)


@pytest.fixture
def camera() -> Camera:
    return Camera(700.0, 690.0, 320.0, 240.0, 640, 480)


def test_from_kitti_P():
    cam = Camera.from_kitti_P(KITTI_P2, 1242, 375)
    assert (cam.fx, cam.cx, cam.cy, cam.width, cam.height) == (721.5377, 609.5593, 172.854, 1242, 375)


def test_projection_of_known_point():
    cam = Camera(500.0, 500.0, 100.0, 50.0, 200, 100)
    uv, z = cam.project(np.array([[1.0, -0.5, 10.0]]))
    np.testing.assert_allclose(uv, [[150.0, 25.0]])
    np.testing.assert_allclose(z, [10.0])


def test_project_jacobian_matches_finite_differences(camera, rng):
    p = np.c_[rng.uniform(-2, 2, size=(20, 2)), rng.uniform(3, 10, size=20)]
    _, _, J = camera.project(p, with_jacobian=True)
    eps = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        num = (camera.project(p + d)[0] - camera.project(p - d)[0]) / (2 * eps)
        np.testing.assert_allclose(J[:, :, k], num, rtol=1e-5, atol=1e-4)


def test_unproject_inverts_project(camera, rng):
    p = np.c_[rng.uniform(-1.5, 1.5, size=(50, 2)), rng.uniform(2, 30, size=50)]
    uv, z = camera.project(p)
    np.testing.assert_allclose(camera.unproject(uv, z), p, atol=1e-7)


def test_visible_keeps_points_in_front_and_inside():
    cam = Camera(500.0, 500.0, 100.0, 50.0, 200, 100)
    p = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, -5.0], [100.0, 0.0, 1.0], [0.1, 0.1, 2.0]])
    mask, uv, z = cam.visible(p)
    assert mask.tolist() == [True, False, False, True]
    assert uv.shape == (2, 2) and np.all(z > 0)


def test_scaled_keeps_pixel_centres_consistent():
    cam = Camera(500.0, 500.0, 99.5, 49.5, 200, 100)  # principal point at the image centre
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (100, 50)
    assert np.isclose(half.cx, 49.5) and np.isclose(half.cy, 24.5) and np.isclose(half.fx, 250.0)
