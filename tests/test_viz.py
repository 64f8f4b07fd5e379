"""Overlays: projection of scans, depth colours, drawing order, PNG output; the overlay diagnostic (lsq_calib.diag)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lsq_calib.camera import Camera
from lsq_calib.datasets.io import read_image
from lsq_calib.geometry import se3_exp
from lsq_calib.viz import (
    STAGE_COLOURS,
    colour_points_from_images,
    convergence_plot,
    depth_colours,
    depth_discontinuities,
    edge_alignment_px,
    edge_overlay,
    image_edges,
    label_image,
    overlay_points,
    project_scan,
    render_pictures,
    save_png,
    write_ply,
    zbuffer_depth_image,
)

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


def test_depth_discontinuities_mark_the_near_side_only() -> None:
    depth = np.full((40, 60), 20.0)
    depth[10:20, 15:30] = 5.0  # a near box on a far wall
    depth[:, 50:] = 0.0  # no data (outside the LiDAR's view): not an edge
    depth[30:, :20] = 21.5  # a 7.5 % step: below the 10 % threshold
    edges = depth_discontinuities(depth, rel_jump=0.1)
    box_border = np.zeros_like(edges)
    box_border[10:20, 15:30] = True
    box_border[11:19, 16:29] = False
    np.testing.assert_array_equal(edges, box_border)
    assert depth_discontinuities(depth, rel_jump=0.05)[29, :20].all()  # at 5 % the step counts, on its near side


def test_zbuffer_closing_fills_ring_gaps_without_growing_near_objects() -> None:
    # a wall at z = 10 m sampled every third image row (LiDAR rings), a near post at z = 4 m
    v, u = np.mgrid[0:60:3, 0:100]
    uv = np.c_[u.ravel(), v.ravel()].astype(float)
    wall_cam = CAM.unproject(uv, np.full(len(uv), 10.0))
    post = (uv[:, 0] >= 40) & (uv[:, 0] < 50)
    p_cam = np.where(post[:, None], CAM.unproject(uv, np.full(len(uv), 4.0)), wall_cam)
    depth = zbuffer_depth_image(CAM, np.eye(4), p_cam, fill_px=2, min_depth=1.0)
    assert np.all(depth[2:58, 2:98] > 0)  # the two-row gaps are closed
    np.testing.assert_allclose(depth[2:58, 40:50], 4.0)  # the post keeps its width ...
    np.testing.assert_allclose(depth[2:58, 36:40], 10.0)  # ... and does not spill onto the wall
    np.testing.assert_allclose(depth[2:58, 50:54], 10.0)
    edges = depth_discontinuities(depth)
    cols = np.unique(np.nonzero(edges[5:55])[1])
    np.testing.assert_array_equal(cols, [40, 49])


def test_edge_alignment_measures_the_shift() -> None:
    image = np.zeros((60, 100), bool)
    image[:, 30] = True
    lidar = np.zeros((60, 100), bool)
    lidar[10:50, 33] = True
    assert edge_alignment_px(image, lidar) == pytest.approx(3.0, abs=0.05)
    lidar[10:50, 60] = True  # far from any image edge: clipped at max_px
    assert edge_alignment_px(image, lidar, max_px=10.0) == pytest.approx(6.5, abs=0.05)
    assert np.isnan(edge_alignment_px(image, np.zeros_like(lidar)))
    rgb = np.full((60, 100, 3), 200, np.uint8)
    out = edge_overlay(rgb, image, lidar, thickness=0)
    np.testing.assert_array_equal(out[20, 30], [0, 230, 0])
    np.testing.assert_array_equal(out[20, 33], [255, 0, 255])
    assert out[0, 0, 0] == 90  # dimmed background


def test_image_edges_find_a_step() -> None:
    rgb = np.zeros((60, 100, 3), np.uint8)
    rgb[:, 50:] = 255
    cols = np.unique(np.nonzero(image_edges(rgb))[1])
    assert set(cols) <= {49, 50} and len(cols) >= 1
    assert not image_edges(np.full((60, 100, 3), 128, np.uint8)).any()


def test_colour_points_uses_the_z_buffer() -> None:
    image = np.zeros((60, 100, 3), np.uint8)
    image[:, :, 0] = np.arange(100, dtype=np.uint8)[None, :]  # red encodes the column
    image[:, :, 1] = np.arange(60, dtype=np.uint8)[:, None]  # green encodes the row
    uv = np.array([[20.0, 10.0], [20.0, 10.0], [70.0, 40.0], [70.0, 40.0]])
    p_cam = CAM.unproject(uv, np.array([5.0, 15.0, 8.0, 8.1]))  # a near and an occluded point; two at one surface
    p_cam = np.vstack([p_cam, [0.0, 0.0, -5.0]])  # behind the camera
    colours, seen = colour_points_from_images(p_cam, CAM, [np.eye(4)], [image])
    np.testing.assert_array_equal(seen, [True, False, True, True, False])
    np.testing.assert_array_equal(colours[0], [20, 10, 0])
    np.testing.assert_array_equal(colours[2], [70, 40, 0])
    _, seen_alone = colour_points_from_images(p_cam[1:2], CAM, [np.eye(4)], [image])
    assert seen_alone[0]  # without the near point, the far one is visible
    # of two views, the nearer one gives the colour: a second image, 3 m closer, all blue
    T_near_cam = np.eye(4)
    T_near_cam[2, 3] = -3.0
    blue = np.zeros_like(image)
    blue[:, :, 2] = 255
    on_axis = np.array([[0.0, 0.0, 5.0]])  # stays in view of both
    colours2, _ = colour_points_from_images(on_axis, CAM, [np.eye(4), T_near_cam], [image, blue])
    np.testing.assert_array_equal(colours2[0], [0, 0, 255])
    colours2, _ = colour_points_from_images(on_axis, CAM, [T_near_cam, np.eye(4)], [blue, image])
    np.testing.assert_array_equal(colours2[0], [0, 0, 255])  # whatever the order of the views


def test_render_pictures_normalise_by_opacity() -> None:
    color = np.array([[0.25], [0.25], [0.9]])
    alpha = np.array([0.5, 1.0, 0.01])
    depth = alpha * 10.0
    colour_rgb, depth_rgb = render_pictures(color, depth, alpha, width=3, height=1)
    np.testing.assert_array_equal(colour_rgb[0, :, 0], [128, 64, 0])  # 0.25 / 0.5, 0.25 / 1, too thin: black
    np.testing.assert_array_equal(depth_rgb[0, 0], depth_rgb[0, 1])  # both normalise to 10 m
    np.testing.assert_array_equal(depth_rgb[0, 0], depth_colours(np.array([10.0]))[0])
    np.testing.assert_array_equal(depth_rgb[0, 2], [0, 0, 0])


class _Stage:
    def __init__(self, stage: str, level: float, history: tuple[float, ...], dr: float, dt: float) -> None:
        self.stage, self.level, self.round, self.cost_history = stage, level, 0, history
        self.delta_rotation_deg, self.delta_translation_m = dr, dt


def test_convergence_plot_draws_each_stage() -> None:
    stages = [_Stage("geometry", 0.5, (1e4, 5e3, 4e3), 0.0, 0.0),
              _Stage("appearance+extrinsic", 0.5, (300.0, 200.0, float("nan"), 150.0), 1.2, 0.1),
              _Stage("geometry", 1.0, (8e3, 6e3), 0.0, 0.0),
              _Stage("appearance+extrinsic", 1.0, (2e3, 1.9e3), 0.3, 0.05)]
    img = convergence_plot(stages, width=800, height=600)
    assert img.shape == (600, 800, 3) and img.dtype == np.uint8
    for name in ("geometry", "appearance+extrinsic"):
        assert np.all(img == STAGE_COLOURS[name], axis=2).sum() > 200, name
    assert convergence_plot([], 400, 300).shape == (300, 400, 3)


def test_label_and_ply(tmp_path: Path, rng: np.random.Generator) -> None:
    img = np.full((20, 200, 3), 7, np.uint8)
    out = label_image(img, "hello", height=18)
    assert out.shape == (38, 200, 3) and np.array_equal(out[18:], img) and out[:18].max() == 255
    import open3d as o3d

    points = rng.normal(size=(50, 3))
    colours = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    path = write_ply(tmp_path / "c.ply", points, colours)
    cloud = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(cloud.points), points, atol=1e-6)
    np.testing.assert_allclose(np.asarray(cloud.colors) * 255, colours, atol=0.6)


@pytest.mark.kitti
def test_overlay_diagnostic(kitti_sample: Path, tmp_path: Path) -> None:
    from lsq_calib.diag import main

    assert main(["overlay", "--dataset", "kitti", "--root", str(kitti_sample), "--seq", "0", "--out", str(tmp_path)]) == 0
    overlay = read_image(tmp_path / "overlay_frame0.png")
    original = read_image(kitti_sample / "sequences" / "00" / "image_2" / "000000.png")
    assert overlay.shape == original.shape == (375, 1242, 3)
    changed = np.any(overlay != original, axis=2)
    assert changed[200:].mean() > 0.2  # the lower part (road, cars) is densely covered (measured 0.25)
    assert changed[:60].mean() < 0.01  # the sky above the LiDAR's field of view is not
