"""Object-level moving-point detection (lsq_calib.dynamic) on a tiny hand-made world.

The world: the ground, a static wall and a pole, and a box (4 m x 2 m x 1.5 m) driving along x
next to the sensor; every scan samples each surface afresh (uniform random points), the sensor
creeps forward 0.05 m per frame.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from lsq_calib.camera import Camera
from lsq_calib.datasets.base import Sequence
from lsq_calib.dynamic import DynamicConfig, labels_from_segments, moving_points, segment_scan
from lsq_calib.errors import ConfigError
from lsq_calib.geometry import se3_from_rt
from lsq_calib.proxy import ProxyConfig, build_proxy

GROUND, WALL, POLE, BOX = range(4)
EGO_STEP = 0.05  # m per frame along x


def box_surface(rng: np.random.Generator, lo, hi, density: float) -> np.ndarray:
    """Uniform random points (density per m^2) on the six faces of an axis-aligned box, m."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = hi - lo
    out = []
    for axis in range(3):
        a, b = [k for k in range(3) if k != axis]
        n = int(density * size[a] * size[b])
        for face in (lo[axis], hi[axis]):
            p = np.empty((n, 3))
            p[:, axis] = face
            p[:, a] = rng.uniform(lo[a], hi[a], n)
            p[:, b] = rng.uniform(lo[b], hi[b], n)
            out.append(p)
    return np.concatenate(out)


def world(rng: np.random.Generator, box_x: float) -> tuple[np.ndarray, np.ndarray]:
    """World points and their part (GROUND, WALL, POLE, BOX); the box's rear face at x = box_x."""
    n = 20000
    parts = [
        np.column_stack([rng.uniform(-25, 25, n), rng.uniform(-25, 25, n), np.full(n, -1.7)]),
        box_surface(rng, (-6, -6.3, -1.7), (6, -6.0, 1.3), 150),  # wall, 12 m long, right
        box_surface(rng, (3, 5, -1.7), (3.3, 5.3, 1.5), 400),  # pole, left
        box_surface(rng, (box_x, 2.5, -1.4), (box_x + 4.0, 4.5, 0.1), 250),  # box, left, alongside
    ]
    return np.concatenate(parts), np.concatenate([np.full(len(p), k) for k, p in enumerate(parts)])


def drive(box_positions: list[float], seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """LiDAR-frame scans (M, 4) float32, per-point parts, and (N, 4, 4) poses."""
    rng = np.random.default_rng(seed)
    scans, parts, poses = [], [], []
    for i, box_x in enumerate(box_positions):
        p_world, part = world(rng, box_x)
        T = se3_from_rt(np.eye(3), np.array([EGO_STEP * i, 0.0, 0.0]))
        p = p_world - T[:3, 3]
        scans.append(np.column_stack([p, np.zeros(len(p))]).astype(np.float32))
        parts.append(part)
        poses.append(T)
    return scans, parts, np.stack(poses)


def share_moving(masks: list[np.ndarray], parts: list[np.ndarray], part: int) -> list[float]:
    return [float(m[p == part].mean()) for m, p in zip(masks, parts)]


def test_box_alongside_is_moving_and_the_wall_static():
    scans, parts, T = drive([2.0 + 0.1 * i for i in range(6)])  # 1 m/s at 10 Hz
    masks = moving_points(scans, T, DynamicConfig())
    assert len(masks) == 6 and all(m.shape == (len(s),) and m.dtype == bool for m, s in zip(masks, scans))
    assert min(share_moving(masks, parts, BOX)) > 0.9
    for part in (GROUND, WALL, POLE):
        assert max(share_moving(masks, parts, part)) == 0.0


def test_box_that_stops_is_still_moving_there():
    # 2 m/s, standing still at frames 3, 4 and 5; a window of 2 frames each side cannot see the
    # motion from frames 3..6 (too little, or not one velocity), the propagation from 2 and 7 does
    positions = [2.0 + x for x in (0.0, 0.2, 0.4, 0.6, 0.6, 0.6, 0.8, 1.0)]
    scans, parts, T = drive(positions)
    config = DynamicConfig(window=2, min_support=2)
    segments = [segment_scan(s, Ti, config) for s, Ti in zip(scans, T)]
    times = np.arange(len(scans)) * 0.1
    direct = labels_from_segments(segments, [len(s) for s in scans], times, replace(config, propagate_frames=0))
    assert share_moving(direct, parts, BOX)[4] == 0.0  # frame 4: in the middle of the stop
    masks = labels_from_segments(segments, [len(s) for s in scans], times, config)
    assert min(share_moving(masks, parts, BOX)) > 0.9
    assert max(share_moving(masks, parts, WALL)) == 0.0 and max(share_moving(masks, parts, POLE)) == 0.0


@pytest.mark.parametrize("field, value", [
    ("window", 0), ("window", 1.5), ("min_speed", -1.0), ("min_fitness", 0.0), ("min_fitness", 1.5),
    ("voxel_size", 0.0), ("max_range", float("nan")), ("min_range", 100.0), ("icp_method", "magic"),
    ("min_support", 20), ("propagate_overlap", 2.0), ("max_speed", 0.1), ("frame_rate_hz", True),
])
def test_bad_config_raises_a_one_line_config_error(field, value):
    with pytest.raises(ConfigError) as err:
        DynamicConfig(**{field: value})
    message = str(err.value)
    assert field in message and "\n" not in message


def test_bad_poses_or_times_raise_config_error():
    scans, _, T = drive([2.0, 2.1])
    with pytest.raises(ConfigError):
        moving_points(scans, T[:1])
    with pytest.raises(ConfigError):
        moving_points(scans, T, times=np.zeros(3))


CAM = Camera(120.0, 120.0, 79.5, 59.5, 160, 120)
T_CAM_LIDAR = se3_from_rt(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), np.zeros(3))


def test_proxy_removes_moving_clusters_only_when_asked(tmp_path: Path):
    scans, _, T = drive([2.0 + 0.1 * i for i in range(6)])
    image = np.full((CAM.height, CAM.width, 3), 128, np.uint8)
    scan_paths, image_paths = [], []
    for i, scan in enumerate(scans):
        scan_paths.append(tmp_path / f"{i:06d}.bin")
        scan.tofile(scan_paths[-1])
        image_paths.append(tmp_path / f"{i:06d}.png")
        cv2.imwrite(str(image_paths[-1]), image)
    seq = Sequence("toy", CAM, tuple(image_paths), tuple(scan_paths), np.arange(len(scans)) * 0.1)
    assert ProxyConfig().remove_moving_clusters is False

    def box_gaussians(config: ProxyConfig) -> tuple[int, int]:
        proxy, stats = build_proxy(seq, T, T_CAM_LIDAR, config, return_stats=True)
        m = proxy.means
        swept = (m[:, 0] > 1.9) & (m[:, 0] < 6.7) & (m[:, 1] > 2.4) & (m[:, 1] < 4.6) & (m[:, 2] > -1.3)
        return int(swept.sum()), stats.n_moving_points_removed

    kept, removed = box_gaussians(ProxyConfig(voxel_size=0.2))
    assert removed == 0 and kept > 100  # the free-space test alone keeps most of the box
    kept, removed = box_gaussians(ProxyConfig(voxel_size=0.2, remove_moving_clusters=True))
    assert removed > 1000 and kept == 0
