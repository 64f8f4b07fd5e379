"""GaussianProxy layout and build_proxy on a small synthetic scene (a wall, the ground, a mover)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from lsq_calib.camera import Camera
from lsq_calib.datasets.base import Sequence
from lsq_calib.errors import ConfigError
from lsq_calib.geometry import se3_from_rt, so3_exp
from lsq_calib.proxy import BLOCKS, GaussianProxy, ProxyConfig, build_proxy, disc_frames, dynamic_mask

# camera axes from LiDAR axes (x forward, y left, z up -> x right, y down, z forward)
R_CAM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_CAM_LIDAR = se3_from_rt(R_CAM_LIDAR, np.zeros(3))
CAM = Camera(120.0, 120.0, 79.5, 59.5, 160, 120)


def small_proxy(rng, G=7, C=3, N=4) -> GaussianProxy:
    return GaussianProxy(rng.normal(size=(G, 3)), rng.normal(size=(G, 3)), rng.normal(size=(G, 3)),
                         rng.normal(size=G), rng.uniform(size=(G, C)), rng.normal(size=(N, 2)))


def test_block_slices_tile_the_vector(rng):
    proxy = small_proxy(rng)
    sl = proxy.block_slices()
    assert tuple(sl) == BLOCKS
    covered = np.zeros(proxy.n_params, dtype=int)
    for name, s in sl.items():
        covered[s] += 1
        assert s.stop - s.start == proxy.block(name).size
    assert np.all(covered == 1) and proxy.n_params == 7 * (3 + 3 + 3 + 1 + 3) + 4 * 2
    x = proxy.to_vector()
    np.testing.assert_array_equal(x[sl["means"]], proxy.means.ravel())
    np.testing.assert_array_equal(x[sl["exposure"]], proxy.exposure.ravel())
    back = proxy.from_vector(x + 1.0)
    np.testing.assert_array_equal(back.colors, proxy.colors + 1.0)


def test_with_params_returns_a_new_proxy(rng):
    proxy = small_proxy(rng)
    new = proxy.with_params("opacities", np.zeros(7))
    assert np.all(new.opacity_logits == 0) and not np.all(proxy.opacity_logits == 0)
    np.testing.assert_array_equal(new.means, proxy.means)
    flat = proxy.with_params("means", np.arange(21.0))
    np.testing.assert_array_equal(flat.means[1], [3.0, 4.0, 5.0])
    with pytest.raises(ConfigError):
        proxy.with_params("means", np.zeros(5))
    with pytest.raises(ConfigError):
        proxy.with_params("nonsense", np.zeros(5))
    with pytest.raises(ConfigError):
        GaussianProxy(np.zeros((3, 3)), np.zeros((2, 3)), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 1)), np.zeros((1, 2)))


def test_discs_lie_in_the_plane(rng):
    """Points on a tilted plane: the smallest-scale axis is the plane normal, scales flat."""
    v = 0.1
    normal = np.array([0.3, -0.2, 0.93])
    normal /= np.linalg.norm(normal)
    e1 = np.cross(normal, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    a, b = np.meshgrid(np.arange(-20, 20) * v, np.arange(-20, 20) * v)
    pts = a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2 + rng.normal(scale=0.003, size=(a.size, 3))
    config = ProxyConfig(voxel_size=v)
    log_scales, rotations = disc_frames(pts, v, config)
    axes = so3_exp(rotations)
    cos = np.abs(axes[:, :, 2] @ normal)
    assert np.median(cos) > 0.99 and np.mean(cos > 0.95) > 0.95
    s = np.exp(log_scales)
    np.testing.assert_allclose(s[:, 2], config.normal_scale * v)
    assert np.all(s[:, :2] >= config.min_inplane_scale * v - 1e-12) and np.median(s[:, 0]) > 3 * s[0, 2]
    assert np.allclose(np.linalg.det(axes), 1.0)


def wall_and_ground(with_mover: bool) -> np.ndarray:
    """LiDAR-frame points: a wall at x = 8 m (|y| < 7 m), ground at z = -1.5 m, optionally a box at x = 5 m."""
    y, z = np.meshgrid(np.arange(-7, 7, 0.04), np.arange(-1.5, 1.5, 0.04))
    wall = np.column_stack([np.full(y.size, 8.0), y.ravel(), z.ravel()])
    x, y = np.meshgrid(np.arange(3, 8, 0.04), np.arange(-4, 4, 0.04))
    ground = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, -1.5)])
    parts = [wall, ground]
    if with_mover:
        y, z = np.meshgrid(np.arange(-0.5, 0.5, 0.04), np.arange(-0.5, 0.5, 0.04))
        parts.append(np.column_stack([np.full(y.size, 5.0), y.ravel(), z.ravel()]))
    pts = np.concatenate(parts)
    return np.column_stack([pts, np.zeros(len(pts))]).astype(np.float32)


def write_sequence(tmp_path: Path, n: int = 3) -> tuple[Sequence, np.ndarray]:
    """n frames driving forward 0.3 m per frame; a box stands in front of the wall in frame 0 only.
    Image: red left of the principal point, blue right of it."""
    img = np.zeros((CAM.height, CAM.width, 3), np.uint8)
    img[:, : int(CAM.cx)] = (255, 0, 0)
    img[:, int(CAM.cx) + 1:] = (0, 0, 255)
    T_world_lidar = np.stack([se3_from_rt(np.eye(3), np.array([0.3 * i, 0.0, 0.0])) for i in range(n)])
    image_paths, scan_paths = [], []
    for i in range(n):
        pts_world = wall_and_ground(with_mover=(i == 0))
        pts = pts_world.copy()
        pts[:, 0] -= 0.3 * i  # into this frame's LiDAR frame
        scan_paths.append(tmp_path / f"{i:06d}.bin")
        pts.tofile(scan_paths[-1])
        image_paths.append(tmp_path / f"{i:06d}.png")
        cv2.imwrite(str(image_paths[-1]), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    seq = Sequence("synthetic", CAM, tuple(image_paths), tuple(scan_paths), np.arange(n) * 0.1)
    return seq, T_world_lidar


def test_build_proxy_on_synthetic_scene(tmp_path):
    seq, T_world_lidar = write_sequence(tmp_path)
    config = ProxyConfig(voxel_size=0.1, min_range=1.0)
    proxy, stats = build_proxy(seq, T_world_lidar, T_CAM_LIDAR, config, return_stats=True)
    assert proxy.n_gaussians == stats.n_gaussians > 1000
    assert proxy.n_frames == 3 and np.all(proxy.exposure == [1.0, 0.0])
    np.testing.assert_allclose(proxy.opacities, config.opacity_init)
    # the box seen in frame 0 only, with the wall seen through its place later, is removed
    assert stats.n_dynamic_removed > 0
    box = (np.abs(proxy.means[:, 0] - 5.0) < 0.1) & (np.abs(proxy.means[:, 2]) < 0.45)
    assert box.sum() < 5
    wall = np.abs(proxy.means[:, 0] - 8.0) < 0.05
    assert wall.sum() > 500  # the static wall stays
    # discs on the wall face the wall normal (LiDAR x), on the ground the vertical
    normals = so3_exp(proxy.rotations)[:, :, 2]
    assert np.median(np.abs(normals[wall, 0])) > 0.98
    ground = np.abs(proxy.means[:, 2] + 1.5) < 0.05
    assert np.median(np.abs(normals[ground, 2])) > 0.98
    # colours from the images: left of the camera (LiDAR y > 0) red, right blue; unseen grey
    seen_wall = wall & (np.abs(proxy.means[:, 2]) < 0.9)
    left = seen_wall & (proxy.means[:, 1] > 0.3) & (proxy.means[:, 1] < 3.0)
    right = seen_wall & (proxy.means[:, 1] < -0.3) & (proxy.means[:, 1] > -3.0)
    assert left.sum() > 50 and right.sum() > 50
    np.testing.assert_allclose(np.median(proxy.colors[left], axis=0), [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.median(proxy.colors[right], axis=0), [0.0, 0.0, 1.0], atol=1e-6)
    unseen = wall & (np.abs(proxy.means[:, 1]) > 5.7)  # outside the field of view (|y| < 5.3 m)
    assert unseen.sum() > 20
    assert np.allclose(proxy.colors[unseen], config.default_color)


def test_dynamic_mask_keeps_a_static_scene():
    scans = [wall_and_ground(False) for _ in range(3)]
    T_world_lidar = np.stack([np.eye(4)] * 3)
    pts = np.concatenate([s[:, :3] for s in scans[:1]]).astype(float)
    dyn, free, occ = dynamic_mask(pts, scans, T_world_lidar, ProxyConfig(min_range=1.0))
    assert dyn.sum() == 0 and np.median(occ) == 3


def test_build_proxy_rejects_bad_inputs(tmp_path):
    seq, T_world_lidar = write_sequence(tmp_path, n=2)
    with pytest.raises(ConfigError):
        build_proxy(seq, T_world_lidar[:1], T_CAM_LIDAR)
    with pytest.raises(ConfigError):
        ProxyConfig(voxel_size=-1.0)
