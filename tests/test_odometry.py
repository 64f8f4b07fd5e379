"""LiDAR odometry: synthetic recovery, real KITTI sanity, cache behaviour and failure modes."""
from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lsq_calib import odometry
from lsq_calib.camera import Camera
from lsq_calib.datasets.base import Sequence
from lsq_calib.datasets.io import read_velodyne_bin
from lsq_calib.errors import ConfigError, DegenerateError, InputError
from lsq_calib.geometry import is_rigid, rotation_angle_deg, se3_exp, se3_inverse, transform_points
from lsq_calib.odometry import OdometryConfig, OdometryResult, cached_lidar_poses, estimate_lidar_poses


# --------------------------------------------------------------------------- synthetic world
def _sample_rectangle(rng: np.random.Generator, origin, u, v, density: float) -> np.ndarray:
    """Uniform points on the parallelogram ``origin + a u + b v``, a, b in [0, 1]; ``density`` per m^2."""
    origin, u, v = (np.asarray(x, dtype=float) for x in (origin, u, v))
    area = np.linalg.norm(np.cross(u, v))
    ab = rng.random((int(area * density), 2))
    return origin + ab[:, :1] * u + ab[:, 1:] * v


def _box(rng: np.random.Generator, centre, size, yaw: float, density: float) -> np.ndarray:
    """Points on the four sides and the top of a box standing on the ground (z = 0)."""
    sx, sy, sz = size
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey, ez = np.array([c, s, 0.0]) * sx, np.array([-s, c, 0.0]) * sy, np.array([0.0, 0.0, sz])
    corner = np.array([centre[0], centre[1], 0.0]) - ex / 2 - ey / 2
    faces = [
        (corner, ex, ez), (corner, ey, ez), (corner + ex, ey, ez), (corner + ey, ex, ez), (corner + ez, ex, ey),
    ]
    return np.concatenate([_sample_rectangle(rng, o, u, v, density) for o, u, v in faces])


def synthetic_world(rng: np.random.Generator, density: float = 40.0, layout_seed: int = 3) -> np.ndarray:
    """(K, 3) random points on a street-like scene: ground, walls at several angles, boxes (m).

    The scene (box placement) depends on ``layout_seed`` only; ``rng`` draws the surface
    samples, so every call gives new points on the same surfaces.
    """
    layout = np.random.default_rng(layout_seed)
    parts = [
        _sample_rectangle(rng, [-30, -30, 0], [70, 0, 0], [0, 60, 0], density / 4),  # ground, sparser
        _sample_rectangle(rng, [-30, 12, 0], [70, 0, 0], [0, 0, 6], density),  # left wall
        _sample_rectangle(rng, [-30, -14, 0], [70, 0, 0], [0, 0, 4], density),  # right wall
        _sample_rectangle(rng, [35, -14, 0], [0, 26, 0], [0, 0, 8], density),  # end wall
        _sample_rectangle(rng, [5, -12, 0], [8, 6, 0], [0, 0, 3], density),  # slanted wall
    ]
    for _ in range(10):
        centre = layout.uniform([-20, -10], [30, 10])
        size, yaw = layout.uniform([0.8, 0.8, 0.8], [3, 3, 2.5]), layout.uniform(0, np.pi)
        parts.append(_box(rng, centre, size, yaw, density))
    return np.concatenate(parts)


def synthetic_trajectory(n: int = 8) -> np.ndarray:
    """(n, 4, 4) T_world_lidar: forward ~0.5 m/frame at 1.7 m height, turning and rocking slightly."""
    T = np.empty((n, 4, 4))
    for i in range(n):
        xi = np.array([0.5 * i, 0.05 * i**1.5 - 1.0, 1.7 + 0.01 * i, 0.002 * i, -0.003 * i, np.radians(5 + 1.2 * i)])
        T[i] = se3_exp(xi)
    return T


def observe(rng: np.random.Generator, T_world_lidar: np.ndarray, noise: float = 0.003,
            n_points: int = 40000, max_range: float = 40.0) -> np.ndarray:
    """A scan: fresh surface samples in range, with Gaussian noise (m), in the LiDAR frame (M, 4).

    No two scans share a point, as with a real sensor.
    """
    p_lidar = transform_points(se3_inverse(T_world_lidar), synthetic_world(rng))
    in_range = np.flatnonzero(np.linalg.norm(p_lidar, axis=1) < max_range)
    pick = rng.choice(in_range, size=min(n_points, len(in_range)), replace=False)
    p_lidar = p_lidar[pick] + rng.normal(scale=noise, size=(len(pick), 3))
    return np.hstack([p_lidar, np.zeros((len(pick), 1))]).astype(np.float32)


@pytest.fixture(scope="module")
def synthetic_scans() -> tuple[list[np.ndarray], np.ndarray]:
    rng = np.random.default_rng(7)
    T_world_lidar = synthetic_trajectory(8)
    return [observe(rng, T) for T in T_world_lidar], T_world_lidar


def _relative_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (deg) errors of every pose relative to frame 0."""
    err_t, err_r = [], []
    for i in range(1, len(T_true)):
        rel_true = se3_inverse(T_true[0]) @ T_true[i]
        rel_est = se3_inverse(T_est[0]) @ T_est[i]
        E = se3_inverse(rel_true) @ rel_est
        err_t.append(np.linalg.norm(E[:3, 3]))
        err_r.append(rotation_angle_deg(E[:3, :3]))
    return np.array(err_t), np.array(err_r)


# --------------------------------------------------------------------------- (a) synthetic recovery
def test_synthetic_trajectory_recovered(synthetic_scans):
    scans, T_true = synthetic_scans
    calls = []
    result = estimate_lidar_poses(scans, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(i + 1, len(scans)) for i in range(len(scans))]
    assert np.allclose(result.T_world_lidar[0], np.eye(4))
    assert all(is_rigid(T) for T in result.T_world_lidar)
    err_t, err_r = _relative_errors(result.T_world_lidar, T_true)
    assert err_t.max() < 0.01, f"translation errors {err_t} m"
    assert err_r.max() < 0.05, f"rotation errors {err_r} deg"
    # frame-to-frame motion too (not only accumulated)
    for i in range(1, len(T_true)):
        step_true = se3_inverse(T_true[i - 1]) @ T_true[i]
        step_est = se3_inverse(result.T_world_lidar[i - 1]) @ result.T_world_lidar[i]
        E = se3_inverse(step_true) @ step_est
        assert np.linalg.norm(E[:3, 3]) < 0.01 and rotation_angle_deg(E[:3, :3]) < 0.05
    assert np.isnan(result.fitness[0]) and np.all(result.fitness[1:] > 0.9)
    assert np.all(result.inlier_rmse[1:] < 0.3)  # point-to-point distances to a 0.2 m voxel map: measured 0.10-0.21
    assert result.path_length == pytest.approx(
        np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1).sum(), abs=0.02
    )


def test_huber_kernel_also_recovers(synthetic_scans):
    scans, T_true = synthetic_scans
    result = estimate_lidar_poses(scans[:4], OdometryConfig(kernel="huber"))
    err_t, err_r = _relative_errors(result.T_world_lidar, T_true[:4])
    assert err_t.max() < 0.01 and err_r.max() < 0.05


def test_moving_truck_rejected_by_robust_kernel():
    """A truck overtaking the sensor must not drag the pose; a near-quadratic loss lets it."""
    rng = np.random.default_rng(11)
    T_true = synthetic_trajectory(6)
    scans = []
    for i, T in enumerate(T_true):
        truck = _box(rng, (4.0 + 1.2 * i, -4.5 + 0.05 * i), (10.0, 2.5, 3.2), 0.05, 40.0)  # 12 m/s
        p_lidar = transform_points(se3_inverse(T), np.vstack([synthetic_world(rng), truck]))
        p_lidar = p_lidar[np.linalg.norm(p_lidar, axis=1) < 40.0]
        p_lidar = p_lidar[rng.choice(len(p_lidar), 40000, replace=False)] + rng.normal(scale=0.003, size=(40000, 3))
        scans.append(np.hstack([p_lidar, np.zeros((40000, 1))]))
    robust = estimate_lidar_poses(scans)
    quadratic = estimate_lidar_poses(scans, OdometryConfig(kernel="huber", kernel_scales=(100.0, 100.0)))
    err_robust, _ = _relative_errors(robust.T_world_lidar, T_true)
    err_quadratic, _ = _relative_errors(quadratic.T_world_lidar, T_true)
    # Measured: Tukey 2.2 mm, quadratic 6.2 mm at frame 5.
    assert err_robust.max() < 0.005, err_robust
    assert err_quadratic.max() > 1.8 * err_robust.max(), (err_quadratic, err_robust)


# --------------------------------------------------------------------------- (b) real KITTI sample
@pytest.mark.kitti
def test_kitti_sample_first_frames(kitti_sample: Path):
    paths = sorted((kitti_sample / "sequences" / "00" / "velodyne").glob("*.bin"))[:10]
    assert len(paths) == 10
    result = estimate_lidar_poses(read_velodyne_bin(p) for p in paths)
    assert len(result) == 10
    assert all(is_rigid(T, atol=1e-6) for T in result.T_world_lidar)
    # Measured with the default config: median inlier RMSE 0.13 m (max 0.17 m), fitness >= 0.94.
    assert np.nanmedian(result.inlier_rmse) < 0.18
    assert np.nanmin(result.fitness) > 0.85
    steps = np.stack([se3_inverse(result.T_world_lidar[i - 1]) @ result.T_world_lidar[i] for i in range(1, 10)])
    # The car drives straight ahead (LiDAR x) at about 0.24 m per frame (2.4 m/s).
    assert np.all(steps[:, 0, 3] > 0.15) and np.all(steps[:, 0, 3] < 0.35), steps[:, 0, 3]
    assert np.all(np.abs(steps[:, 1:3, 3]) < 0.03), steps[:, 1:3, 3]
    assert np.all(rotation_angle_deg(steps[:, :3, :3]) < 0.5)
    x = result.T_world_lidar[:, 0, 3]
    assert np.all(np.diff(x) > 0), "forward motion must be monotone"
    assert 1.5 < result.path_length < 2.8


# --------------------------------------------------------------------------- (c) cache
def _write_sequence(tmp_path: Path, scans: list[np.ndarray]) -> Sequence:
    folder = tmp_path / "velodyne"
    folder.mkdir(parents=True)
    scan_paths = []
    for i, scan in enumerate(scans):
        path = folder / f"{i:06d}.bin"
        scan.astype(np.float32).tofile(path)
        scan_paths.append(path)
    return Sequence(
        name="synthetic",
        camera=Camera(100.0, 100.0, 50.0, 40.0, 100, 80),
        image_paths=tuple(tmp_path / f"{i:06d}.png" for i in range(len(scans))),  # never read here
        scan_paths=tuple(scan_paths),
        timestamps=np.arange(len(scans)) * 0.1,
        scan_reader=read_velodyne_bin,
    )


@pytest.fixture
def odometry_calls(monkeypatch) -> list[int]:
    """One entry per call of the odometry itself (the cache's misses)."""
    calls: list[int] = []
    real = odometry.estimate_lidar_poses

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(odometry, "estimate_lidar_poses", counting)
    return calls


def test_cache_reused_and_invalidated(tmp_path, synthetic_scans, odometry_calls):
    scans, _ = synthetic_scans
    seq = _write_sequence(tmp_path, scans[:3])
    calls = odometry_calls
    cache = tmp_path / "cache" / "poses.npz"
    first = cached_lidar_poses(seq, cache)
    assert len(calls) == 1 and cache.is_file()
    assert not list(cache.parent.glob("*.tmp")), "temporary file left behind"

    second = cached_lidar_poses(seq, cache)
    assert len(calls) == 1, "a matching cache must be loaded, not recomputed"
    np.testing.assert_array_equal(second.T_world_lidar, first.T_world_lidar)
    np.testing.assert_array_equal(second.fitness, first.fitness)

    changed = replace(OdometryConfig(), window_size=2)
    third = cached_lidar_poses(seq, cache, changed)
    assert len(calls) == 2, "a changed config must invalidate the cache"
    cached_lidar_poses(seq, cache, changed)
    assert len(calls) == 2, "the rewritten cache carries the new key"
    assert np.allclose(third.T_world_lidar, first.T_world_lidar, atol=0.01)

    # A changed scan (different size) invalidates it too.
    scans[2][:-10].astype(np.float32).tofile(seq.scan_paths[2])
    cached_lidar_poses(seq, cache, changed)
    assert len(calls) == 3


def test_cache_is_keyed_by_scan_content_not_names_and_sizes(tmp_path, synthetic_scans, odometry_calls):
    """Another dataset whose scans have the same names and sizes, or a scan edited in place (same
    size, modification time put back), must not reuse the cached poses."""
    scans, _ = synthetic_scans
    calls = odometry_calls
    cache = tmp_path / "out" / "lidar_odometry.npz"
    first = _write_sequence(tmp_path / "a", scans[:3])
    cached_lidar_poses(first, cache)
    other_scans = [scan.copy() for scan in scans[:3]]
    other_scans[1][:, :3] += np.float32(0.5)  # same names and sizes, other content
    other = _write_sequence(tmp_path / "b", other_scans)
    cached_lidar_poses(other, cache)
    assert len(calls) == 2, "a dataset with scans of the same names and sizes reused another's poses"

    path = other.scan_paths[2]
    stat = path.stat()
    data = bytearray(path.read_bytes())
    data[:4] = np.float32(123.0).tobytes()  # edited in place: same size, mtime put back
    path.write_bytes(bytes(data))
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert path.stat().st_size == stat.st_size and path.stat().st_mtime_ns == stat.st_mtime_ns
    cached_lidar_poses(other, cache)
    assert len(calls) == 3, "a scan edited in place reused the poses of its old content"
    cached_lidar_poses(other, cache)
    assert len(calls) == 3, "an unchanged dataset must reuse its cache"


def test_scan_fingerprint_samples_large_files(tmp_path):
    """A large scan is hashed at its ends and at strides; the modification time catches an edit
    between the sampled blocks."""
    path = tmp_path / "big.bin"
    block = odometry.FINGERPRINT_BLOCK
    data = bytearray(np.random.default_rng(0).bytes(block * 40))
    path.write_bytes(bytes(data))
    stat = path.stat()
    base = odometry.scan_fingerprint(path)
    assert base == odometry.scan_fingerprint(path)
    for offset in (0, len(data) - 1):  # in a sampled block, mtime put back
        edited = bytearray(data)
        edited[offset] ^= 0xFF
        path.write_bytes(bytes(edited))
        os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
        assert odometry.scan_fingerprint(path) != base
    path.write_bytes(bytes(data))
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))  # touched: another mtime
    assert odometry.scan_fingerprint(path) != base


def test_cache_never_overwrites_foreign_file(tmp_path, synthetic_scans):
    scans, _ = synthetic_scans
    seq = _write_sequence(tmp_path, scans[:2])
    foreign = tmp_path / "notes.npz"
    foreign.write_text("not an odometry cache")
    with pytest.raises(InputError, match="refusing to overwrite"):
        cached_lidar_poses(seq, foreign)
    assert foreign.read_text() == "not an odometry cache"
    other_npz = tmp_path / "other.npz"
    np.savez(other_npz, data=np.arange(3))
    before = other_npz.read_bytes()
    with pytest.raises(InputError, match="refusing to overwrite"):
        cached_lidar_poses(seq, other_npz)
    assert other_npz.read_bytes() == before


def test_result_save_load_roundtrip(tmp_path, rng):
    T = np.stack([np.eye(4)] + [se3_exp(rng.normal(size=6)) for _ in range(3)])
    result = OdometryResult(
        T_world_lidar=T,
        fitness=np.array([np.nan, 0.9, 0.8, 0.95]),
        inlier_rmse=np.array([np.nan, 0.1, 0.12, 0.09]),
        conditioning=np.array([np.nan, 0.2, 0.1, 0.3]),
        seconds=np.array([0.1, 0.2, 0.3, 0.4]),
    )
    path = tmp_path / "poses"  # no suffix: the exact name must be kept
    result.save(path)
    assert path.is_file()
    loaded = OdometryResult.load(path)
    for name in ("T_world_lidar", "fitness", "inlier_rmse", "conditioning", "seconds"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(result, name))
    with pytest.raises(InputError):
        OdometryResult.load(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="fitness"):
        OdometryResult(T_world_lidar=T, fitness=np.zeros(3), inlier_rmse=np.zeros(4))


# --------------------------------------------------------------------------- (d) failure modes
def test_no_scans_raises():
    with pytest.raises(DegenerateError, match="no scans"):
        estimate_lidar_poses([])


def test_empty_scan_raises(synthetic_scans):
    scans, _ = synthetic_scans
    with pytest.raises(DegenerateError, match="frame 1: only 0 points"):
        estimate_lidar_poses([scans[0], np.zeros((0, 4), np.float32)])
    ego_only = np.array([[1.0, 0.5, -0.3, 0.0]] * 500, np.float32)  # all inside the ego-vehicle radius
    with pytest.raises(DegenerateError, match="frame 0: only 0 points"):
        estimate_lidar_poses([ego_only])


def test_collinear_points_raise(rng):
    t = rng.uniform(3, 30, size=(2000, 1))
    line = np.hstack([t, 0.5 * t + 1.0, 0.1 * t, np.zeros_like(t)])
    with pytest.raises(DegenerateError, match="collinear"):
        estimate_lidar_poses([line, line])


def test_single_plane_is_ill_conditioned(rng):
    """Point-to-plane ICP on one plane cannot see in-plane motion: must not return a pose."""
    plane = np.hstack([rng.uniform(-20, 20, (20000, 2)), np.full((20000, 1), -1.7), np.zeros((20000, 1))])
    shifted = plane.copy()
    shifted[:, 2] += 0.002 * rng.normal(size=20000)
    with pytest.raises(DegenerateError, match="ill-conditioned"):
        estimate_lidar_poses([plane, shifted])


def test_no_overlap_raises_low_fitness(synthetic_scans):
    scans, _ = synthetic_scans
    far = scans[1].copy()
    far[:, 2] += 200.0  # the same shapes, far out of reach of any correspondence gate
    with pytest.raises(DegenerateError, match="fitness"):
        estimate_lidar_poses([scans[0], far], OdometryConfig(max_range=1000.0))


def test_bad_scan_shape_raises():
    with pytest.raises(DegenerateError, match="shape"):
        estimate_lidar_poses([np.zeros((100, 2))])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"voxel_sizes": (1.0,)},
        {"kernel": "cauchy"},
        {"min_range": 10.0, "max_range": 5.0},
        {"map_voxel_size": 0.0},
        {"window_size": 0},
        {"min_fitness": 1.5},
    ],
)
def test_invalid_config_raises(kwargs):
    with pytest.raises(ConfigError):
        OdometryConfig(**kwargs)
