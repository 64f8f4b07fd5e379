"""Overlays: projection of scans, depth colours, drawing order, PNG output; the overlay script."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lsq_calib.camera import Camera
from lsq_calib.datasets.io import read_image
from lsq_calib.geometry import se3_exp
from lsq_calib.viz import depth_colours, overlay_points, project_scan, save_png

CAM = Camera(fx=100.0, fy=100.0, cx=49.5, cy=29.5, width=100, height=60)
# LiDAR x forward, y left, z up -> camera x right, y down, z forward
T_CAM_LIDAR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def test_project_scan_matches_manual_projection(rng: np.random.Generator) -> None:
    points_lidar = np.column_stack([rng.uniform(-10, 10, (500, 3)), rng.uniform(0, 1, 500)])
    T = se3_exp(np.array([0.1, -0.2, 0.05, 0.02, -0.01, 0.03])) @ T_CAM_LIDAR
    uv, depth = project_scan(CAM, T, points_lidar)
    p_cam = points_lidar[:, :3] @ T[:3, :3].T + T[:3, 3]
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = 100.0 * p_cam[:, 0] / z + 49.5
        v = 100.0 * p_cam[:, 1] / z + 29.5
    keep = (z > 0.1) & (u >= -0.5) & (u <= 99.5) & (v >= -0.5) & (v <= 59.5)
    assert 0 < keep.sum() < 500  # some in view, some behind or outside
    np.testing.assert_allclose(uv, np.column_stack([u, v])[keep], atol=1e-9)
    np.testing.assert_allclose(depth, z[keep], atol=1e-12)


def test_depth_colours_near_red_far_blue() -> None:
    rgb = depth_colours(np.array([0.5, 25.0, 50.0, 80.0]), max_depth=50.0).astype(int)
    assert rgb.shape == (4, 3)
    assert rgb[0, 0] > 100 and rgb[0, 2] < 20  # near: red
    assert rgb[2, 2] > 100 and rgb[2, 0] < 20  # at max_depth: blue
    np.testing.assert_array_equal(rgb[2], rgb[3])  # beyond max_depth: clipped
    assert rgb[1, 1] > 100  # half way: green-ish


def test_overlay_radius_order_and_bounds() -> None:
    image = np.full((60, 100, 3), 128, np.uint8)
    out = overlay_points(image, np.array([[10.2, 20.4]]), np.array([1.0]), radius=0)
    assert np.array_equal(image, np.full((60, 100, 3), 128, np.uint8))  # input untouched
    changed = np.argwhere(np.any(out != 128, axis=2))
    np.testing.assert_array_equal(changed, [[20, 10]])  # (row v, column u), rounded
    out = overlay_points(image, np.array([[50.0, 30.0]]), np.array([1.0]), radius=2)
    assert np.any(out != 128, axis=2).sum() == 13  # disc of radius 2
    # two points at one pixel: the near one wins, whatever the order given
    near, far = depth_colours(np.array([2.0, 40.0]))
    for order in ([0, 1], [1, 0]):
        uv = np.array([[5.0, 5.0], [5.0, 5.0]])[order]
        depth = np.array([2.0, 40.0])[order]
        np.testing.assert_array_equal(overlay_points(image, uv, depth, radius=0)[5, 5], near)
    # points partly or wholly outside are clipped, not an error
    out = overlay_points(image, np.array([[-0.4, 0.0], [99.0, 59.0], [500.0, 5.0]]), np.array([1.0, 1.0, 1.0]), radius=1)
    assert np.any(out != 128, axis=2).sum() == 3 + 3
    np.testing.assert_array_equal(overlay_points(image, np.zeros((0, 2)), np.zeros(0)), image)


def test_save_png_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    rgb = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    path = save_png(tmp_path / "a" / "b" / "x.png", rgb)
    np.testing.assert_array_equal(read_image(path), rgb)  # colour order kept (RGB in, RGB out)
    with pytest.raises(ValueError):
        save_png(tmp_path / "bad.png", rgb[:, :, 0])


@pytest.mark.kitti
def test_overlay_script(kitti_sample: Path, tmp_path: Path) -> None:
    out = tmp_path / "o.png"
    script = Path(__file__).resolve().parents[1] / "scripts" / "overlay_kitti.py"
    proc = subprocess.run(
        [sys.executable, str(script), str(kitti_sample), "--out", str(out)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    overlay = read_image(out)
    original = read_image(kitti_sample / "sequences" / "00" / "image_2" / "000000.png")
    assert overlay.shape == original.shape == (375, 1242, 3)
    changed = np.any(overlay != original, axis=2)
    assert changed[200:].mean() > 0.2  # the lower part (road, cars) is densely covered (measured 0.25)
    assert changed[:60].mean() < 0.01  # the sky above the LiDAR's field of view is not
