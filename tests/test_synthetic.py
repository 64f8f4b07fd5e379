"""Synthetic world: self-consistency of images, scans, extrinsic and poses; files; hard cases.

The checks re-cast rays into the same world (rebuilt from the config) and compare with what the
files say, so a wrong extrinsic, pose, timestamp or texture lookup anywhere shows up here.
"""
from __future__ import annotations

import filecmp
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lsq_calib.datasets.kitti import load_kitti_odometry
from lsq_calib.datasets.synthetic import (
    PRESETS,
    SyntheticConfig,
    build_drive,
    default_synthetic_dataset,
    generate_synthetic,
    lidar_elevations_deg,
    load_synthetic,
    luminance,
    make_rig,
    read_ground_truth,
    rotate,
    synthetic_cache_root,
)
from lsq_calib.datasets.synthetic_scene import NoiseField, RoadPath
from lsq_calib.errors import ConfigError, InputError
from lsq_calib.geometry import is_rigid, se3_exp, se3_inverse, transform_points

# small but complete: two moving cars, curved drive, 64 beams at a coarser azimuth step
SMALL = SyntheticConfig(seed=3, n_frames=5, image_scale=0.5, lidar_azimuth_step_deg=0.4, n_moving_cars=2)


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory):
    """(root, sequence read by the KITTI reader, ground truth, drive) of :data:`SMALL`."""
    root = default_synthetic_dataset(tmp_path_factory.mktemp("synthetic_cache"), SMALL)
    seq = load_kitti_odometry(root, "00", camera="cam2")
    return root, seq, read_ground_truth(root), build_drive(SMALL)


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 3) float samples of an RGB image at sub-pixel ``uv`` (N, 2) (pixel centres at integers)."""
    import cv2

    maps = uv.astype(np.float32).reshape(-1, 1, 2)
    return cv2.remap(image.astype(np.float32), maps[..., 0], maps[..., 1], cv2.INTER_LINEAR)[:, 0, :]


def _frame_geometry(seq, gt: dict, drive, i: int):
    """World points of scan ``i``, the subset visible with the true extrinsic, camera rays cast at them.

    Poses come from ``ground_truth.json`` (road frame, the world's own); the reader's re-anchored
    poses are checked against them in :func:`test_kitti_reader_recovers_truth`.
    """
    scan = seq.scan(i)
    T_world_lidar = gt["T_world_lidar"][i]
    p_world = transform_points(T_world_lidar, scan[:, :3].astype(float))
    mask, uv, depth = seq.camera.visible(transform_points(seq.T_cam_lidar_gt, scan[:, :3].astype(float)))
    c_world = (T_world_lidar @ se3_inverse(gt["T_cam_lidar"]))[:3, 3]
    to_pt = p_world[mask] - c_world
    range_cam = np.linalg.norm(to_pt, axis=1)
    hits_cam = drive.world.cast(c_world, to_pt / range_cam[:, None], drive.timestamps[i])
    return scan, p_world, mask, uv, depth, range_cam, hits_cam


# ------------------------------------------------------------------------------ (a) texture
def _steps() -> list[np.ndarray]:
    """Small extrinsic perturbations: +-2 cm along and +-0.1 deg about each axis, ``[rho, phi]``."""
    out = []
    for k in range(6):
        for sign in (1.0, -1.0):
            xi = np.zeros(6)
            xi[k] = sign * (0.02 if k < 3 else np.radians(0.1))
            out.append(xi)
    return out


def test_lidar_texture_matches_image(small) -> None:
    """The image at each LiDAR point's projection shows that point's shaded texture.

    Compared only where the camera ray towards the point hits within 3 cm of it (no occlusion);
    the true extrinsic must fit better than any 2 cm / 0.1 deg perturbation of it.
    """
    root, seq, gt, drive = small
    medians, n_used = [], 0
    err_true, err_steps = 0.0, np.zeros(len(_steps()))
    for i in range(len(seq)):
        scan, p_world, mask, uv, _, range_cam, hits_cam = _frame_geometry(seq, gt, drive, i)
        o_world = gt["T_world_lidar"][i][:3, 3]
        ray = p_world - o_world
        rng_lidar = np.linalg.norm(ray, axis=1)
        hits = drive.world.cast(o_world, ray / rng_lidar[:, None], drive.timestamps[i])
        # the scan is what the world says: ranges and intensities (albedo luma) agree on re-casting
        assert np.percentile(np.abs(hits.distance - rng_lidar), 99.9) < 1e-3
        assert np.mean(np.abs(luminance(drive.world.albedo(hits)) - scan[:, 3]) > 0.02) < 0.01
        gain, bias = gt["exposure_gain_bias"][i]
        expected = 255.0 * np.clip(gain * drive.world.radiance(hits, ray / rng_lidar[:, None]) + bias, 0, 1)[mask]
        seen = np.abs(hits_cam.distance - range_cam) < 0.03  # the camera sees this very point
        image = seq.image(i).astype(float)
        diff = np.abs(_bilinear(image, uv) - expected).mean(axis=1)[seen]
        medians.append(np.median(diff))
        n_used += int(seen.sum())
        err_true += diff.sum()
        idx = np.flatnonzero(mask)[seen]
        for k, xi in enumerate(_steps()):
            uv_k, z_k = seq.camera.project(transform_points(se3_exp(xi) @ gt["T_cam_lidar"], scan[idx, :3].astype(float)))
            uv_k = np.where(((z_k > 0.1) & seq.camera.in_image(uv_k))[:, None], uv_k, uv[seen])
            err_steps[k] += np.abs(_bilinear(image, uv_k) - expected[seen]).mean(axis=1).sum()
    err_true, err_steps = err_true / n_used, err_steps / n_used
    print(f"\n(a) LiDAR texture vs image over {n_used} points: median |diff| per frame (grey levels) "
          f"{', '.join(f'{m:.2f}' for m in medians)}; mean {err_true:.2f}, "
          f"after a 2 cm / 0.1 deg step {err_steps.min():.2f} to {err_steps.max():.2f}")
    assert n_used > 20000
    assert max(medians) < 3.0
    assert np.all(err_steps > err_true)


# ------------------------------------------------------------------------------ (b) depth order
def test_no_lidar_point_behind_a_nearer_camera_surface_except_at_edges(small) -> None:
    """Blocked points (camera sees something nearer) exist only as parallax next to depth edges.

    The LiDAR sits ~0.28 m behind and above the camera, so it sees a little behind occluding
    edges; an edge at distance z shifts by at most ``(f + r) * |b| / z`` pixels between the two
    viewpoints (``b`` the baseline, ``r`` the pixel's distance from the principal point).
    """
    import cv2

    root, seq, gt, drive = small
    cam = seq.camera
    baseline = np.linalg.norm(se3_inverse(gt["T_cam_lidar"])[:3, 3])
    d_cam = np.column_stack([cam.normalized(cam.pixel_grid()), np.ones(cam.width * cam.height)])
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    fractions, at_edges = [], []
    for i in range(len(seq)):
        _, _, mask, uv, _, range_cam, hits_cam = _frame_geometry(seq, gt, drive, i)
        blocked = hits_cam.distance < range_cam - 0.05
        fractions.append(blocked.mean())
        # camera range image at pixel centres; depth edges = > 0.3 m jump within 3x3 pixels
        T_world_cam = drive.T_world_cam[i]
        h = drive.world.cast(T_world_cam[:3, 3], rotate(T_world_cam[:3, :3], d_cam), drive.timestamps[i])
        dist = np.where(h.hit, h.distance, 500.0).reshape(cam.height, cam.width).astype(np.float32)
        k3 = np.ones((3, 3), np.uint8)
        edge = (cv2.dilate(dist, k3) - cv2.erode(dist, k3)) > 0.3
        edge[0, :] = edge[-1, :] = edge[:, 0] = edge[:, -1] = True  # an occluder's edge may lie just outside
        px_to_edge = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)
        u = np.clip(np.rint(uv[blocked, 0]).astype(int), 0, cam.width - 1)
        v = np.clip(np.rint(uv[blocked, 1]).astype(int), 0, cam.height - 1)
        r_px = np.hypot(uv[blocked, 0] - cam.cx, uv[blocked, 1] - cam.cy)
        bound = (cam.fx + r_px) * baseline / hits_cam.distance[blocked] + 2.0
        at_edges.append(np.mean(px_to_edge[v, u] <= bound) if blocked.any() else 1.0)
    print(f"\n(b) points behind a nearer camera surface per frame: {np.round(np.array(fractions) * 100, 2).tolist()} %, "
          f"of which within parallax reach of a depth edge: {np.round(np.array(at_edges) * 100, 1).tolist()} %")
    assert max(fractions) < 0.05
    assert min(at_edges) > 0.98


# ------------------------------------------------------------------------------ (c) determinism
TINY = SyntheticConfig(
    seed=11, n_frames=2, image_scale=0.25, supersample=1, lidar_azimuth_step_deg=1.0, n_moving_cars=1,
    lidar_range_noise_m=0.02, lidar_dropout=0.1, exposure_gain_sigma=0.1, exposure_bias_sigma=5.0,
    pixel_noise_sigma=2.0,
)


def test_same_seed_same_bytes_other_seed_other_world(tmp_path: Path) -> None:
    a = generate_synthetic(TINY, tmp_path / "a")
    b = generate_synthetic(TINY, tmp_path / "b")
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 3 * 2 + 4  # images, scans, dynamic labels (a moving car), calib, times, poses, truth
    for rel in files:
        assert filecmp.cmp(a / rel, b / rel, shallow=False), f"{rel} differs between two builds of one seed"
    c = generate_synthetic(replace(TINY, seed=12), tmp_path / "c")
    rel = Path("sequences/00/image_2/000000.png")
    assert not filecmp.cmp(a / rel, c / rel, shallow=False)



def test_noise_seed_redraws_sensor_noise_over_the_same_scene(tmp_path: Path) -> None:
    """``noise_seed`` changes the pixel and range noise and nothing else (Monte-Carlo covariance checks)."""
    a = build_drive(TINY)
    b = build_drive(replace(TINY, noise_seed=99))
    np.testing.assert_array_equal(a.T_world_lidar, b.T_world_lidar)
    np.testing.assert_array_equal(a.exposures, b.exposures)
    np.testing.assert_array_equal(a.render_radiance(0), b.render_radiance(0))
    np.testing.assert_array_equal(a.render_scan(0, with_noise=False), b.render_scan(0, with_noise=False))
    img_a, img_b = a.render_image(0).astype(int), b.render_image(0).astype(int)
    assert np.any(img_a != img_b) and np.abs(img_a - img_b).mean() < 3.0  # 2 grey levels of noise each
    scan_a, scan_b = a.render_scan(0), b.render_scan(0)
    assert scan_a.shape != scan_b.shape or np.any(scan_a != scan_b)
    # the default (None) is the scene seed, so existing datasets keep their noise and cache key
    np.testing.assert_array_equal(build_drive(replace(TINY, noise_seed=TINY.seed)).render_image(0), a.render_image(0))
    assert replace(TINY, noise_seed=None).hash() == TINY.hash() != replace(TINY, noise_seed=TINY.seed).hash()

def test_noise_kernel_matches_numpy_reference(rng: np.random.Generator) -> None:
    noise = NoiseField(5)
    p = rng.uniform(-300.0, 300.0, size=(20000, 3))
    fast, ref = noise.value(p, octave=3), noise.value_reference(p, octave=3)
    assert np.max(np.abs(fast - ref)) < 1e-6
    assert 0.0 <= fast.min() and fast.max() <= 1.0 and fast.std() > 0.1
    # continuous across lattice cells and the table period
    q = np.array([[63.9999, 0.3, 0.7], [64.0001, 0.3, 0.7]])
    assert abs(np.diff(noise.value(q))[0]) < 1e-3


# ------------------------------------------------------------------------------ (d) KITTI layout
def test_kitti_reader_recovers_truth(small) -> None:
    root, seq, gt, drive = small
    assert len(seq) == SMALL.n_frames
    assert np.max(np.abs(seq.T_cam_lidar_gt - gt["T_cam_lidar"])) < 1e-9
    assert np.max(np.abs(gt["T_cam_lidar"] - drive.rig.T_cam_lidar)) < 1e-12
    assert is_rigid(gt["T_cam_lidar"], atol=1e-12)
    # KITTI cam2 rig: camera centre ~ (0.27, 0.06, -0.07) m in the LiDAR frame
    centre = se3_inverse(gt["T_cam_lidar"])[:3, 3]
    assert np.allclose(centre, [0.270, 0.058, -0.072], atol=0.002)
    # poses: compare motion relative to frame 0 (the reader may re-anchor its world frame)
    rel_true = se3_inverse(gt["T_world_lidar"][0]) @ gt["T_world_lidar"]
    rel_read = se3_inverse(seq.T_world_lidar[0]) @ seq.T_world_lidar
    assert np.max(np.abs(rel_read - rel_true)) < 1e-9
    assert np.allclose(seq.timestamps, np.arange(SMALL.n_frames) / SMALL.frame_rate_hz)
    cam = drive.rig.camera
    assert (seq.camera.width, seq.camera.height) == (621, 188) == (cam.width, cam.height)
    assert np.allclose([seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy], [cam.fx, cam.fy, cam.cx, cam.cy])
    # the loader goes the same way and names its pose source
    loaded = load_synthetic(SMALL, cache_dir=root.parent, frames="1:4")
    assert len(loaded) == 3 and loaded.name.startswith("synthetic/")
    assert np.max(np.abs(loaded.T_cam_lidar_gt - gt["T_cam_lidar"])) < 1e-9
    assert "synthetic" in loaded.pose_source
    # the LiDAR sits ~1.73 m above the road: returns from the lane just around the car
    assert np.allclose(gt["T_world_lidar"][:, 2, 3], SMALL.lidar_height_m, atol=0.02)
    scan = seq.scan(0)
    lane = (np.abs(scan[:, 0]) < 8.0) & (np.abs(scan[:, 1]) < 1.2)
    assert abs(np.median(scan[lane, 2]) + SMALL.lidar_height_m) < 0.03


def test_custom_extrinsic_round_trips() -> None:
    T = se3_exp(np.array([0.1, -0.2, 0.05, 0.02, -0.03, 0.01])) @ make_rig(SyntheticConfig()).T_cam_lidar
    rig = make_rig(SyntheticConfig(T_cam_lidar=tuple(T.ravel())))
    assert np.max(np.abs(rig.T_cam_lidar - T)) < 1e-10
    t2 = np.linalg.solve(rig.projections[2][:, :3], rig.projections[2][:, 3])
    assert np.allclose(rig.Tr[:3, :3], T[:3, :3], atol=1e-12)
    assert np.allclose(rig.Tr[:3, 3], T[:3, 3] - t2, atol=1e-12)


# ------------------------------------------------------------------------------ (e) moving cars
def test_moving_cars_move_and_both_sensors_see_them_at_frame_time(small) -> None:
    import open3d as o3d

    root, seq, gt, drive = small
    world = drive.world

    def distance_to(time_s: float, moving_only: bool):
        V, F, _, obj = world.mesh_at(time_s)
        if moving_only:
            F = F[np.isin(obj, world.moving_object_ids())]
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
        return lambda p: scene.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()

    i0, i1 = 0, 2
    p1 = transform_points(gt["T_world_lidar"][i1], seq.scan(i1)[:, :3].astype(float))
    on_car = distance_to(drive.timestamps[i1], True)(p1) < 0.03
    gap_to_t0 = distance_to(drive.timestamps[i0], False)(p1)
    moved = np.mean(gap_to_t0[on_car] > 0.2)
    static_moved = np.mean(gap_to_t0[~on_car] > 0.2)
    print(f"\n(e) frame {i1}: {on_car.sum()} points on moving cars, {moved:.1%} of them > 20 cm from every "
          f"surface of frame {i0}; static points: {static_moved:.3%}")
    assert on_car.sum() > 100
    assert moved > 0.15 and static_moved < 0.001
    # the camera sees the car points at the same place (same time): no stale car in the image
    _, p_world, mask, _, _, range_cam, hits_cam = _frame_geometry(seq, gt, drive, i1)
    car_vis = on_car[mask]
    assert car_vis.sum() > 50
    assert np.mean(np.abs(hits_cam.distance[car_vis] - range_cam[car_vis]) < 0.03) > 0.9
    # ... and the image shows the car's texture there (an image rendered at another time would not)
    o_world = gt["T_world_lidar"][i1][:3, 3]
    ray = p_world[mask][car_vis] - o_world
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    expected = 255.0 * drive.world.radiance(drive.world.cast(o_world, ray, drive.timestamps[i1]), ray)
    _, uv_all, _ = seq.camera.visible(transform_points(gt["T_cam_lidar"], seq.scan(i1)[:, :3].astype(float)))
    diff = np.abs(_bilinear(seq.image(i1).astype(float), uv_all[car_vis]) - expected).mean(axis=1)
    print(f"    image vs car texture at {car_vis.sum()} car points in view: median |diff| {np.median(diff):.2f}, "
          f"mean {diff.mean():.2f} grey levels")
    assert np.median(diff) < 3.0 and diff.mean() < 6.0


# ------------------------------------------------------------------------------ hard cases
def test_sparse_lidar_has_16_rings() -> None:
    drive = build_drive(replace(PRESETS["sparse16"], n_frames=1, lidar_azimuth_step_deg=1.0))
    scan = drive.render_scan(0)
    elevation = np.degrees(np.arctan2(scan[:, 2], np.hypot(scan[:, 0], scan[:, 1])))
    rings = np.unique(np.round(elevation, 3))
    assert len(rings) == 16
    assert np.allclose(rings, np.sort(lidar_elevations_deg(16)), atol=1e-3)


def test_degenerate_case_is_straight_and_flat() -> None:
    flat = build_drive(replace(PRESETS["degenerate_straight"], n_frames=8, lidar_azimuth_step_deg=1.0))
    street = build_drive(replace(PRESETS["default"], n_frames=8, lidar_azimuth_step_deg=1.0))
    T = flat.T_world_lidar
    assert np.allclose(T[:, :3, :3], T[0, :3, :3], atol=1e-12)  # no rotation at all
    steps = np.diff(T[:, :3, 3], axis=0)
    assert np.allclose(np.cross(steps, steps[0]), 0.0, atol=1e-12)  # collinear translation

    def tall_fraction(drive) -> float:
        scan = drive.render_scan(0)
        return float(np.mean(scan[:, 2] > 0.5 - drive.config.lidar_height_m))

    flat_tall, street_tall = tall_fraction(flat), tall_fraction(street)
    assert flat_tall < 0.03 < 0.2 < street_tall


def test_mixed_trajectory_turns() -> None:
    cfg = SyntheticConfig(n_frames=20)
    drive = build_drive(cfg)
    T = drive.T_world_lidar
    yaw = np.degrees(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    assert abs(yaw[5] - yaw[0]) < 1.0  # straight first half
    assert yaw[-1] - yaw[10] > 5.0  # then a left curve
    speed = np.linalg.norm(np.diff(T[:, :2, 3], axis=0), axis=1) * cfg.frame_rate_hz
    assert np.allclose(speed[:8], cfg.speed_mps, rtol=1e-6)


def test_road_path_is_continuous() -> None:
    path = RoadPath(((10.0, 0.0), (20.0, 1 / 30.0), (50.0, 0.0)))
    s = np.linspace(-5.0, 90.0, 2000)
    xy, heading = path.pose(s)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert np.allclose(step, s[1] - s[0], rtol=1e-3)  # unit speed, no jumps at the joints
    assert np.max(np.abs(np.diff(heading))) <= 1.001 * (s[1] - s[0]) / 30.0  # heading turns at the curvature
    assert np.isclose(heading[-1], 20.0 / 30.0)


# ------------------------------------------------------------------------------ cache and config
def test_cache_is_reused_and_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LSQ_CALIB_CACHE", str(tmp_path / "user_cache"))
    assert synthetic_cache_root() == tmp_path / "user_cache" / "synthetic"
    cfg = replace(TINY, n_frames=1)
    first = default_synthetic_dataset(None, cfg)
    assert first.parent == synthetic_cache_root() and first.name == cfg.hash()
    stamp = (first / "ground_truth.json").stat().st_mtime_ns
    again = default_synthetic_dataset(None, cfg)
    assert again == first and (first / "ground_truth.json").stat().st_mtime_ns == stamp
    assert [p.name for p in first.parent.iterdir()] == [cfg.hash()]  # no temporary folder left
    truth = json.loads((first / "ground_truth.json").read_text())
    assert truth["config"]["seed"] == cfg.seed and truth["config_hash"] == cfg.hash()
    # an incomplete folder (no ground truth) is rebuilt, not trusted
    (first / "ground_truth.json").unlink()
    rebuilt = default_synthetic_dataset(None, cfg)
    assert (rebuilt / "ground_truth.json").is_file()


def test_config_validation_and_hash() -> None:
    assert SyntheticConfig().hash() == SyntheticConfig().hash() != SyntheticConfig(seed=1).hash()
    for bad in (dict(n_frames=0), dict(lidar_beams=40), dict(trajectory="zigzag"), dict(scene="moon"),
                dict(lidar_dropout=1.0), dict(T_cam_lidar=(1.0,) * 16), dict(image_scale=0.0)):
        with pytest.raises(ConfigError):
            SyntheticConfig(**bad)
    with pytest.raises(InputError):
        read_ground_truth(Path("/nonexistent/synthetic"))
