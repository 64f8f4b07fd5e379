"""Camera projection, distortion Jacobians, unprojection and construction."""
from __future__ import annotations

import json

import numpy as np
import pytest

from lsq_calib.camera import Camera
from lsq_calib.errors import InputError

KITTI_P2 = np.array(
    [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]]
)


@pytest.fixture(params=["pinhole", "distorted"])
def camera(request) -> Camera:
    dist = (0.0,) * 5 if request.param == "pinhole" else (-0.37, 0.2, 2.2e-3, 1.4e-3, -0.07)
    return Camera(700.0, 690.0, 320.0, 240.0, 640, 480, dist)


def test_from_kitti_P():
    cam = Camera.from_kitti_P(KITTI_P2, 1242, 375)
    assert (cam.fx, cam.cx, cam.cy, cam.width, cam.height) == (721.5377, 609.5593, 172.854, 1242, 375)
    assert not cam.has_distortion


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


def test_from_file_json_and_yaml(tmp_path):
    j = tmp_path / "intr.json"
    j.write_text(json.dumps({"fx": 400, "fy": 410, "cx": 320, "cy": 240, "width": 640, "height": 480,
                             "distortion": [0, 0, 0, 0, 0]}))
    cam = Camera.from_file(j)
    assert cam.fy == 410 and not cam.has_distortion
    y = tmp_path / "intr.yaml"
    y.write_text("K: [[400, 0, 320], [0, 400, 240], [0, 0, 1]]\nwidth: 640\nheight: 480\n")
    assert Camera.from_file(y).cx == 320


def test_from_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "intr.json"
    bad.write_text(json.dumps({"fx": 400, "width": 640}))
    with pytest.raises(InputError, match=r"intr\.json: intrinsics file lacks height, fy, cx, cy"):
        Camera.from_file(bad)
    with pytest.raises(InputError, match="not found"):
        Camera.from_file(tmp_path / "missing.yaml")
    bad.write_text("{not json")
    with pytest.raises(InputError, match="cannot parse"):
        Camera.from_file(bad)


def test_shipped_example_intrinsics_read():
    path = __import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "example_intrinsics.yaml"
    cam = Camera.from_file(path)
    assert (cam.width, cam.height, cam.fx, cam.cx) == (1242, 375, 721.5377, 609.5593)
    assert not cam.has_distortion


@pytest.mark.parametrize("distortion", [[0.1, 0.01], [0, 0, 0, 0, 0, 0.2], [0, 0, 0, 0, 0, 0, 0, 1e-6]])
def test_from_file_refuses_distortion_saying_what_to_do(tmp_path, distortion):
    """Lens distortion is refused when the file is read (the calibration needs undistorted images),
    and coefficients past the fifth are never dropped silently."""
    path = tmp_path / "intr.yaml"
    path.write_text(f"fx: 400\nfy: 400\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\ndistortion: {distortion}\n")
    with pytest.raises(InputError, match=r"intr\.yaml: distortion .* is not supported.*undistort"):
        Camera.from_file(path)


@pytest.mark.parametrize(("K", "problem"), [
    ([[400, 3.5, 320], [0, 400, 240], [0, 0, 1]], "skew"),
    ([[400, 0, 320], [0, 400, 240], [0, 0, 2]], "last row"),
    ([[400, 0, 320], [0, 400, 240], [0.1, 0, 1]], "last row"),
    ([[400, 0, 320], [5, 400, 240], [0, 0, 1]], "K[1, 0]"),
])
def test_from_file_refuses_a_K_that_is_not_a_plain_pinhole(tmp_path, K, problem):
    path = tmp_path / "intr.yaml"
    path.write_text(f"K: {K}\nwidth: 640\nheight: 480\n")
    with pytest.raises(InputError, match="intr\\.yaml") as err:
        Camera.from_file(path)
    assert problem in str(err.value)


def test_from_K_refuses_coefficients_past_the_fifth():
    with pytest.raises(ValueError, match="coefficients"):
        Camera.from_K(np.eye(3), 10, 10, [0, 0, 0, 0, 0, 0.1])
