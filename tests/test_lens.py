"""Lens models, their undistortion to a pinhole at load time, and the intrinsics file."""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from lsq_calib.camera import Camera
from lsq_calib.errors import InputError
from lsq_calib.lens import Lens, distort_image, read_lens, undistort_image

#: KITTI raw 2011_09_26 camera 2 (calib_cam_to_cam.txt K_02, D_02, S_02)
KITTI_K02 = np.array([[959.7910, 0.0, 696.0217], [0.0, 956.9251, 224.1806], [0.0, 0.0, 1.0]])
KITTI_D02 = (-0.3691481, 0.1968681, 0.001353473, 0.0005677587, -0.06770705)

LENSES = {
    "plumb_bob": Lens.from_K(KITTI_K02, 1392, 512, "plumb_bob", KITTI_D02),
    "rational_polynomial": Lens.from_K(np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), 640, 480,
                                       "rational_polynomial", (0.8, -0.2, 1e-3, -5e-4, 0.01, 1.1, 0.05, 0.0)),
    "equidistant": Lens.from_K(np.array([[200.0, 0, 320.0], [0, 200.0, 160.0], [0, 0, 1]]), 640, 320,
                               "equidistant", (0.02, -0.004, 0.0005, 0.0)),
}


@pytest.fixture(params=sorted(LENSES))
def lens(request) -> Lens:
    return LENSES[request.param]


def _horizontal_fov_deg(cam: Camera) -> float:
    """Twice the wider half of the horizontal field of view (to the outer pixel edges), degrees."""
    return 2 * math.degrees(math.atan(max(cam.cx + 0.5, cam.width - 0.5 - cam.cx) / cam.fx))


# ------------------------------------------------------------------------------ projection
def test_rays_invert_projection(lens: Lens) -> None:
    """Pixel -> ray -> pixel is the identity over the whole recorded image (a fisheye's corners
    lie more than 90 deg off axis)."""
    u, v = np.meshgrid(np.linspace(0, lens.width - 1, 31), np.linspace(0, lens.height - 1, 17))
    uv = np.column_stack([u.ravel(), v.ravel()])
    if not lens.is_fisheye:  # keep to where the radial polynomial is monotone
        uv = uv[np.hypot((uv[:, 0] - lens.cx) / lens.fx, (uv[:, 1] - lens.cy) / lens.fy) < 0.75]
    rays = lens.rays(uv)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(lens.project(rays * 7.0), uv, atol=1e-6)
    if lens.is_fisheye:
        assert np.degrees(np.arccos(rays[:, 2])).max() > 95.0


def test_a_lens_without_distortion_is_its_own_pinhole() -> None:
    lens = Lens.from_K(KITTI_K02, 1392, 512)
    assert not lens.has_distortion and lens.undistorted_camera() == Camera.from_K(KITTI_K02, 1392, 512)
    p = np.array([[1.0, -0.5, 10.0], [-3.0, 0.4, 20.0]])
    np.testing.assert_allclose(lens.project(p), lens.undistorted_camera().project(p)[0], atol=1e-9)


# ------------------------------------------------------------------------------ the pinhole
def test_undistorted_pinhole_is_fully_covered_and_within_the_fov_cap(lens: Lens) -> None:
    """Every pixel of the undistorted image comes from inside the recorded one, and the field of
    view is the widest that allows it (a fisheye: the 120 deg cap)."""
    cam = lens.undistorted_camera()
    assert (cam.width, cam.height, cam.cx, cam.cy) == (lens.width, lens.height, lens.cx, lens.cy)
    assert math.isclose(cam.fx / lens.fx, cam.fy / lens.fy)
    uv = lens.project(cam.unproject(cam.pixel_grid(), np.ones(cam.width * cam.height)))
    assert uv[:, 0].min() >= 0 and uv[:, 0].max() <= lens.width - 1
    assert uv[:, 1].min() >= 0 and uv[:, 1].max() <= lens.height - 1
    fov = _horizontal_fov_deg(cam)
    if lens.is_fisheye:
        assert fov == pytest.approx(120.0, abs=1e-6)
    else:  # 1 % wider and a border pixel would fall outside the recorded image
        wider = Camera(cam.fx / 1.01, cam.fy / 1.01, cam.cx, cam.cy, cam.width, cam.height)
        uv = lens.project(wider.unproject(wider.pixel_grid(), np.ones(cam.width * cam.height)))
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= lens.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= lens.height - 1)
        assert not inside.all()


def test_fov_cap_is_a_setting() -> None:
    fisheye = LENSES["equidistant"]
    narrow = Lens.from_K(fisheye.K, fisheye.width, fisheye.height, "equidistant", fisheye.coefficients, max_fov_deg=90.0)
    assert _horizontal_fov_deg(narrow.undistorted_camera()) == pytest.approx(90.0, abs=1e-6)


def _test_pattern(cam: Camera) -> np.ndarray:
    """Pinhole image (H, W, 3) uint8 of a bright square and a smooth shading."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(float)
    img = 60 + 40 * np.sin(u / 23.0) * np.cos(v / 17.0)
    square = (np.abs(u - cam.cx) < cam.width / 6) & (np.abs(v - cam.cy) < cam.height / 5)
    img = np.where(square, 210.0, img)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return np.repeat(np.clip(np.rint(img), 0, 255).astype(np.uint8)[:, :, None], 3, axis=2)


def _edge_columns(img: np.ndarray, row: int) -> np.ndarray:
    """Sub-pixel columns of the two strongest gradient peaks along one row (parabola fit)."""
    g = np.abs(np.diff(img[row, :, 0].astype(float)))
    peaks = []
    for k in np.argsort(g)[::-1]:
        if all(abs(k - p) > 5 for p in peaks):
            peaks.append(int(k))
        if len(peaks) == 2:
            break
    out = []
    for k in sorted(peaks):
        a, b, c = g[k - 1], g[k], g[k + 1]
        out.append(k + 0.5 + 0.5 * (a - c) / (a - 2 * b + c))
    return np.array(out)


def test_undistortion_restores_the_pinhole_image(lens: Lens) -> None:
    """A pinhole image distorted through the lens and undistorted again: the edges come back to
    within 0.1 px and the grey levels to a few levels (two bilinear resamplings)."""
    cam = lens.undistorted_camera()
    truth = _test_pattern(cam)
    back = undistort_image(lens, distort_image(lens, truth, cam))
    inner = (slice(cam.height // 8, -cam.height // 8), slice(cam.width // 8, -cam.width // 8))
    assert np.median(np.abs(back[inner].astype(float) - truth[inner])) <= 2.0
    row = int(round(cam.cy))
    np.testing.assert_allclose(_edge_columns(back, row), _edge_columns(truth, row), atol=0.1)


def test_undistort_image_refuses_another_size() -> None:
    with pytest.raises(ValueError, match="shape"):
        undistort_image(LENSES["plumb_bob"], np.zeros((10, 10, 3), np.uint8))


# ------------------------------------------------------------------------------ the file
def test_read_lens_json_and_yaml(tmp_path: Path) -> None:
    j = tmp_path / "intr.json"
    j.write_text(json.dumps({"fx": 400, "fy": 410, "cx": 320, "cy": 240, "width": 640, "height": 480,
                             "distortion": [0, 0, 0, 0, 0]}))
    lens = read_lens(j)
    assert lens.fy == 410 and not lens.has_distortion
    y = tmp_path / "intr.yaml"
    y.write_text("K: [[400, 0, 320], [0, 400, 240], [0, 0, 1]]\nwidth: 640\nheight: 480\n")
    assert read_lens(y).cx == 320


def test_shipped_example_intrinsics_read() -> None:
    lens = read_lens(Path(__file__).resolve().parents[1] / "data" / "example_intrinsics.yaml")
    assert (lens.width, lens.height, lens.fx, lens.cx) == (1242, 375, 721.5377, 609.5593)
    assert not lens.has_distortion


@pytest.mark.parametrize(("text", "model", "n"), [
    ("distortion: [-0.37, 0.2, 0.001, 0.0006, -0.07]", "plumb_bob", 5),
    ("distortion: [-0.37, 0.2, 0.001, 0.0006]", "plumb_bob", 4),
    ("distortion: [0.8, -0.2, 0.001, 0, 0.01, 1.1, 0.05, 0]", "rational_polynomial", 8),
    ("distortion_model: fisheye\ndistortion: [0.02, -0.004, 0.0005, 0]", "equidistant", 4),
    ("distortion_model: rational_polynomial\ndistortion: [0.1, 0, 0, 0, 0, 0, 0, 0]", "rational_polynomial", 8),
])
def test_read_lens_distortion_models(tmp_path: Path, text: str, model: str, n: int) -> None:
    path = tmp_path / "intr.yaml"
    path.write_text(f"fx: 400\nfy: 400\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n{text}\n")
    lens = read_lens(path)
    assert lens.model == model and len(lens.coefficients) == n and lens.has_distortion


@pytest.mark.parametrize(("text", "problem"), [
    ("distortion: [0.1, 0.01]", "takes 4 or 5 coefficients, got 2"),
    ("distortion: [0, 0, 0, 0, 0, 0.2]", "takes 4 or 5 coefficients, got 6"),
    ("distortion_model: equidistant\ndistortion: [0.1, 0, 0, 0, 0]", "takes 4 coefficients, got 5"),
    ("distortion_model: kannala_brandt_8\ndistortion: [0.1, 0, 0, 0]", "unknown distortion model 'kannala_brandt_8'"),
    ("distortion: [.nan, 0, 0, 0, 0]", "NaN"),
    ("undistorted_fov_deg: 180\ndistortion_model: fisheye\ndistortion: [0, 0, 0, 0]", "undistorted_fov_deg"),
])
def test_read_lens_refuses_bad_distortion_naming_the_file(tmp_path: Path, text: str, problem: str) -> None:
    path = tmp_path / "intr.yaml"
    path.write_text(f"fx: 400\nfy: 400\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n{text}\n")
    with pytest.raises(InputError, match=r"intr\.yaml") as err:
        read_lens(path)
    assert problem in str(err.value)


def test_read_lens_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "intr.json"
    bad.write_text(json.dumps({"fx": 400, "width": 640}))
    with pytest.raises(InputError, match=r"intr\.json: intrinsics file lacks height, fy, cx, cy"):
        read_lens(bad)
    with pytest.raises(InputError, match="not found"):
        read_lens(tmp_path / "missing.yaml")
    bad.write_text("{not json")
    with pytest.raises(InputError, match="cannot parse"):
        read_lens(bad)


@pytest.mark.parametrize(("K", "problem"), [
    ([[400, 3.5, 320], [0, 400, 240], [0, 0, 1]], "skew"),
    ([[400, 0, 320], [0, 400, 240], [0, 0, 2]], "last row"),
    ([[400, 0, 320], [0, 400, 240], [0.1, 0, 1]], "last row"),
    ([[400, 0, 320], [5, 400, 240], [0, 0, 1]], "K[1, 0]"),
])
def test_read_lens_refuses_a_K_that_is_not_a_plain_pinhole(tmp_path: Path, K, problem: str) -> None:
    path = tmp_path / "intr.yaml"
    path.write_text(f"K: {K}\nwidth: 640\nheight: 480\n")
    with pytest.raises(InputError, match="intr\\.yaml") as err:
        read_lens(path)
    assert problem in str(err.value)


# ------------------------------------------------------------------------------ a folder dataset
def _folder_with_lens(tmp_path: Path, lens: Lens, image_size: tuple[int, int]) -> Path:
    import yaml

    from lsq_calib.lens import lens_to_dict

    folder = tmp_path / "rig"
    (folder / "images").mkdir(parents=True)
    (folder / "scans").mkdir()
    (folder / "intrinsics.yaml").write_text(yaml.safe_dump(lens_to_dict(lens)))
    rng = np.random.default_rng(0)
    for i in range(2):
        img = rng.integers(0, 255, (image_size[1], image_size[0], 3), dtype=np.uint8)
        cv2.imwrite(str(folder / "images" / f"{i:06d}.png"), img)
        (rng.normal(size=(50, 4)) + [10, 0, 0, 0]).astype(np.float32).tofile(folder / "scans" / f"{i:06d}.bin")
    return folder


def test_a_folder_dataset_with_a_lens_is_read_undistorted(tmp_path: Path) -> None:
    from lsq_calib.app import check_input_files
    from lsq_calib.datasets.folder import load_folder
    from lsq_calib.datasets.io import read_image

    lens = LENSES["equidistant"]
    seq = load_folder(_folder_with_lens(tmp_path, lens, (lens.width, lens.height)))
    assert seq.lens == lens and seq.camera == lens.undistorted_camera()
    check_input_files(seq)  # the files have the lens's size
    raw = read_image(seq.image_paths[0], lens.shape)
    np.testing.assert_array_equal(seq.image(0), undistort_image(lens, raw))


def test_a_folder_image_of_the_wrong_size_names_the_file(tmp_path: Path) -> None:
    from lsq_calib.app import check_input_files
    from lsq_calib.datasets.folder import load_folder

    lens = LENSES["equidistant"]
    seq = load_folder(_folder_with_lens(tmp_path, lens, (lens.width // 2, lens.height // 2)))
    with pytest.raises(InputError, match=r"000000\.png: image is 320x160 but the camera expects 640x320"):
        check_input_files(seq)
