"""Synthetic traffic: the ``traffic`` and ``straight_fast`` presets, speed profiles, moving vehicles
and the per-point ground truth of moving objects (``load_dynamic_labels``).

Scenes are cast at reduced sizes (coarse azimuth step, quarter images, few frames); trajectories
and vehicle poses are checked at the presets' full length (they cost no ray casting).
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lsq_calib.datasets.synthetic import (
    CRAWL_TRUCK_SIZE,
    EGO_LANE_D,
    PRESETS,
    SyntheticConfig,
    build_drive,
    cross_streets,
    default_synthetic_dataset,
    dynamic_label_path,
    ego_trajectory,
    load_dynamic_labels,
    load_synthetic,
    make_rig,
    read_ground_truth,
    traffic_vehicles,
)
from lsq_calib.datasets.synthetic_scene import CROSS_STREET_HALF_WIDTH, Material, profile_integral
from lsq_calib.errors import ConfigError, InputError
from lsq_calib.geometry import se3_inverse, transform_points

#: ``hash()`` of the existing presets, computed before the traffic fields existed: their cache
#: folders (and so every dataset already built) must keep these names.
PRESET_HASHES = {
    "default": "b512c73fcaabac15",
    "realistic": "c56b8ac944a94ece",
    "dynamic": "d8bc1a8e034e01aa",
    "degenerate_straight": "7ac45889d1d27385",
    "sparse16": "30c1f6c420681402",
}

COARSE = dict(image_scale=0.25, supersample=1, lidar_azimuth_step_deg=1.0)


def test_existing_cache_keys_are_unchanged() -> None:
    for name, key in PRESET_HASHES.items():
        assert PRESETS[name].hash() == key, name
    # the tiny scene of data/tiny_synthetic.yaml and a config with a noise seed, from the same code
    tiny = replace(PRESETS["default"], n_frames=3, image_scale=0.25, supersample=1, lidar_azimuth_step_deg=0.6)
    assert tiny.hash() == "56c7e31a53c4e9dd"
    assert SyntheticConfig(seed=11, n_frames=2, n_moving_cars=1, noise_seed=5).hash() == "c63807415dbfc840"
    # the new fields enter the key once set; the new presets have keys of their own
    assert replace(PRESETS["default"], traffic="crawl").hash() != PRESET_HASHES["default"]
    assert replace(PRESETS["default"], speed_profile=((0.0, 1.0),)).hash() != PRESET_HASHES["default"]
    keys = {cfg.hash() for cfg in PRESETS.values()}
    assert len(keys) == len(PRESETS)


def test_speed_profile_integral_and_validation() -> None:
    knots = ((0.6, 1.0), (0.8, 0.0), (1.1, 0.0), (1.3, 1.0))
    t = np.linspace(0.0, 3.0, 3001)
    fine = np.linspace(0.0, 3.0, 300001)
    numeric = np.interp(t, fine, np.concatenate([[0.0], np.cumsum(np.diff(fine) * 0.5 * (
        np.interp(fine[1:], [k[0] for k in knots], [k[1] for k in knots])
        + np.interp(fine[:-1], [k[0] for k in knots], [k[1] for k in knots])))]))
    assert np.max(np.abs(profile_integral(knots, t) - numeric)) < 1e-9
    assert profile_integral(knots, 0.6) == pytest.approx(0.6)  # factor held before the first knot
    assert profile_integral(knots, 3.0) == pytest.approx(0.6 + 0.1 + 0.1 + 1.7)  # and after the last
    for bad in (((1.0, 1.0), (0.5, 1.0)), ((0.0, -0.1),), ((0.0, float("nan")),), ((0.0, 1.0, 2.0),)):
        with pytest.raises(ConfigError):
            SyntheticConfig(speed_profile=bad)
    with pytest.raises(ConfigError):
        SyntheticConfig(traffic="rush_hour")
    # lists (YAML, ground_truth.json) become tuples; the config survives its JSON round trip
    cfg = SyntheticConfig(speed_profile=[[0.0, 1.0], [1.0, 0.5]], traffic="crawl")
    assert cfg.speed_profile == ((0.0, 1.0), (1.0, 0.5))
    back = SyntheticConfig.from_dict(json.loads(json.dumps(cfg.as_dict())))
    assert back == cfg and back.hash() == cfg.hash()


def test_traffic_ego_crawls_and_stops() -> None:
    cfg = PRESETS["traffic"]
    assert cfg.n_frames == 20 and cfg.speed_mps == pytest.approx(0.8) and cfg.frame_rate_hz == 10.0
    times, T = ego_trajectory(cfg)
    steps = np.linalg.norm(np.diff(T[:, :2, 3], axis=0), axis=1)
    assert np.allclose(steps[:6], 0.08, atol=1e-12) and np.allclose(steps[13:], 0.08, atol=1e-12)
    assert np.sum(steps) == pytest.approx(0.8 * (0.6 + 0.1 + 0.1 + 0.6), abs=1e-9)  # 1.12 m in 1.9 s
    # standing still at frames 8..11: identical poses (the body sway pauses with the car)
    same = [i for i in range(cfg.n_frames - 1) if np.array_equal(T[i], T[i + 1])]
    assert same == [8, 9, 10]
    assert np.all(steps[[7, 11]] > 0)  # braking into the stop and moving off, not a jump


def test_traffic_vehicles_truck_alongside_and_crossing_car() -> None:
    cfg = PRESETS["traffic"]
    drive = build_drive(replace(cfg, **COARSE))
    world, times = drive.world, drive.timestamps
    specs = traffic_vehicles(cfg)
    assert len(world.moving) == len(specs) == 3 and cfg.n_moving_cars == 0
    truck = world.moving[0]
    assert truck.kind == "truck"
    assert np.allclose(truck.bounds_local[1] - truck.bounds_local[0], [10.02, 2.52, 3.49], atol=0.02)
    assert CRAWL_TRUCK_SIZE == (10.0, 2.5, 3.5)
    ego_xy = drive.T_world_lidar[:, :2, 3]
    for k, body in enumerate(world.moving[:2]):  # alongside: the adjacent lane, 3.5 m to the left
        poses = np.array([body.T_world_body(world.path, t) for t in times])
        assert np.allclose(poses[:, 1, 3] - ego_xy[:, 1], -2 * EGO_LANE_D)
        speed = np.diff(poses[:, 0, 3]) * cfg.frame_rate_hz
        assert np.all(speed >= -1e-9) and speed.max() >= cfg.speed_mps, k
    # the truck starts beside the ego (it spans the LiDAR's position), is a bit faster, stops and starts
    truck_x = np.array([truck.T_world_body(world.path, t)[0, 3] for t in times])
    assert truck.bounds_local[0, 0] < ego_xy[0, 0] - truck_x[0] < truck.bounds_local[1, 0]
    assert np.all(np.diff(truck_x)[9:13] == 0.0) and np.all(np.diff(truck_x)[:7] > 0.09)
    assert 0.8 * cfg.speed_mps < np.diff(truck_x)[0] * cfg.frame_rate_hz < 1.5 * cfg.speed_mps
    car_x = np.array([world.moving[1].T_world_body(world.path, t)[0, 3] for t in times])
    assert np.diff(car_x).min() * cfg.frame_rate_hz > 2.0 * cfg.speed_mps  # faster
    # the crossing car drives at right angles to the road (the road runs along world x), facing its way
    cross = world.moving[2]
    poses = np.array([cross.T_world_body(world.path, t) for t in times])
    motion = poses[-1, :3, 3] - poses[0, :3, 3]
    assert np.linalg.norm(motion) > 8.0
    assert abs(motion[0]) < 1e-9 and abs(motion[2]) < 1e-12
    assert np.allclose(poses[:, :3, 0], [0.0, 1.0, 0.0], atol=1e-12)  # body x (its heading) = +y: across
    assert abs(np.degrees(np.arctan2(poses[0, 1, 0], poses[0, 0, 0])) - 90.0) < 1e-9
    assert poses[0, 0, 3] == pytest.approx(cross_streets(cfg)[0])
    # ... and across the camera's view: from right of the image centre to left of it, in view throughout
    rig = make_rig(cfg)
    cam = rig.camera
    u = []
    for i in (0, len(times) - 1):
        T_cam_world = rig.T_cam_lidar @ se3_inverse(drive.T_world_lidar[i])
        (uv,), (z,) = cam.project(transform_points(T_cam_world, poses[i, :3, 3][None] + [0, 0, 0.8]))
        assert z > 10.0 and cam.in_image(uv[None])[0]
        u.append(uv[0])
    assert u[0] > cam.cx + 50 * cfg.image_scale and u[1] < cam.cx


def _inside(points_world: np.ndarray, T_world_body: np.ndarray, bounds: np.ndarray, tol: float) -> np.ndarray:
    p = transform_points(se3_inverse(T_world_body), points_world)
    return np.all((p >= bounds[0] - tol) & (p <= bounds[1] + tol), axis=1)


def test_scan_labels_are_the_points_on_moving_bodies() -> None:
    """Every labelled point lies in the box of the body it is labelled with, at that frame's time,
    and (almost) no unlabelled point lies inside a moving body's box."""
    drive = build_drive(replace(PRESETS["traffic"], **COARSE))
    world = drive.world
    seen = np.zeros(len(world.moving), dtype=int)
    for i in (0, 9, 19):
        scan, body = drive.render_scan_with_labels(i)
        np.testing.assert_array_equal(scan, drive.render_scan(i))
        assert body.shape == (len(scan),) and body.dtype == np.int16
        p_world = transform_points(drive.T_world_lidar[i], scan[:, :3].astype(float))
        poses = world.moving_poses(drive.timestamps[i])
        assert poses.shape == (len(world.moving), 4, 4)
        static_inside = np.zeros(len(scan), dtype=bool)
        for k, b in enumerate(world.moving):
            on = body == k
            seen[k] += on.sum()
            assert np.all(_inside(p_world[on], poses[k], b.bounds_local, 1e-3)), (i, k)
            static_inside |= (body < 0) & _inside(p_world, poses[k], b.bounds_local, -0.02)
        assert static_inside.sum() == 0, i
        assert 0.05 < np.mean(body >= 0) < 0.6  # the truck beside the ego fills much of the scan
    assert np.all(seen > 10), seen  # truck, car and crossing car all hit


def test_cross_street_is_clear_asphalt() -> None:
    drive = build_drive(replace(PRESETS["traffic"], **COARSE))
    c = cross_streets(PRESETS["traffic"])[0]
    s, d = np.meshgrid(np.linspace(c - CROSS_STREET_HALF_WIDTH + 0.3, c + CROSS_STREET_HALF_WIDTH - 0.3, 30),
                       np.concatenate([np.linspace(-40.0, -5.5, 60), np.linspace(5.5, 40.0, 60)]))
    top = drive.world.path.to_world(s.ravel(), d.ravel(), np.full(s.size, 30.0))
    hits = drive.world.cast(top, np.tile([0.0, 0.0, -1.0], (len(top), 1)), 0.0)
    static = hits.hit & (hits.body < 0)
    assert static.mean() > 0.97
    assert np.all(np.abs(hits.point[static, 2]) < 1e-4)  # nothing standing in it, no kerb across it
    mat = np.array([o.material for o in drive.world.objects])[hits.obj[static]]
    assert np.all(mat == Material.ASPHALT)


def test_straight_fast_is_straight_at_one_metre_per_frame() -> None:
    cfg = PRESETS["straight_fast"]
    assert (cfg.speed_mps, cfg.frame_rate_hz, cfg.trajectory, cfg.scene) == (10.0, 10.0, "straight", "street")
    assert cfg.body_motion_deg == SyntheticConfig().body_motion_deg and not cfg.has_moving_objects
    _, T = ego_trajectory(cfg)
    steps = np.diff(T[:, :2, 3], axis=0)
    assert np.allclose(np.linalg.norm(steps, axis=1), 1.0, atol=1e-12)
    assert np.allclose(steps[:, 1], 0.0, atol=1e-12)  # along the straight road, in its lane
    assert np.allclose(T[:, 1, 3], EGO_LANE_D, atol=1e-12)
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    assert np.allclose(yaw, 0.0, atol=1e-12)
    # the street it drives down has parked cars and poles along its whole length
    world = build_drive(replace(cfg, **COARSE)).world
    mats = np.array([o.material for o in world.objects])
    assert np.sum(mats == Material.CAR_PAINT) >= 10 and np.sum(mats == Material.METAL) >= 10
    assert np.sum(mats == Material.SIGN) >= 2


@pytest.fixture(scope="module")
def traffic_dataset(tmp_path_factory: pytest.TempPathFactory):
    """(cache dir, config) of a 2-frame traffic dataset at coarse resolution."""
    cache = tmp_path_factory.mktemp("traffic_cache")
    cfg = replace(PRESETS["traffic"], n_frames=2, **COARSE)
    default_synthetic_dataset(cache, cfg)
    return cache, cfg


def test_dataset_stores_and_loads_dynamic_labels(traffic_dataset) -> None:
    cache, cfg = traffic_dataset
    seq = load_synthetic(cfg, cache_dir=cache)
    root = cache / cfg.hash()
    drive = build_drive(cfg)
    for i in range(len(seq)):
        path = dynamic_label_path(seq.scan_paths[i])
        assert path == root / "sequences" / "00" / "dynamic" / f"{i:06d}.npy" and path.is_file()
        mask = load_dynamic_labels(seq, i)
        inst = load_dynamic_labels(seq, i, instances=True)
        assert mask.dtype == bool and mask.shape == (len(seq.scan(i)),) and mask.any()
        np.testing.assert_array_equal(inst, drive.render_scan_with_labels(i)[1])
        np.testing.assert_array_equal(mask, inst >= 0)
    # the labels follow a frame selection
    sub = load_synthetic(cfg, cache_dir=cache, frames="1:2")
    np.testing.assert_array_equal(load_dynamic_labels(sub, 0), load_dynamic_labels(seq, 1))
    truth = read_ground_truth(root)
    assert [b["kind"] for b in truth["moving_bodies"]] == ["truck", "car", "car"]
    assert truth["config"]["traffic"] == "crawl" and truth["cross_streets_s"] == list(cross_streets(cfg))


def test_missing_labels_are_rebuilt_and_checked(traffic_dataset) -> None:
    cache, cfg = traffic_dataset
    seq = load_synthetic(cfg, cache_dir=cache)
    path = dynamic_label_path(seq.scan_paths[0])
    stored = np.load(path)
    path.unlink()  # a dataset built before the labels existed
    np.testing.assert_array_equal(load_dynamic_labels(seq, 0, instances=True), stored)
    np.testing.assert_array_equal(np.load(path), stored)
    assert sorted(p.name for p in path.parent.iterdir()) == ["000000.npy", "000001.npy"]  # no temp left
    # a scan that the scene no longer reproduces is not labelled
    scan_path = Path(seq.scan_paths[1])
    original = scan_path.read_bytes()
    try:
        dynamic_label_path(scan_path).unlink()
        scan = np.fromfile(scan_path, dtype=np.float32).reshape(-1, 4)
        scan[0, 0] += 0.5
        scan.tofile(scan_path)
        with pytest.raises(InputError, match="re-cast scan differs"):
            load_dynamic_labels(seq, 1)
    finally:
        scan_path.write_bytes(original)
    assert load_dynamic_labels(seq, 1).any()


def test_static_world_has_no_label_files(tmp_path: Path) -> None:
    cfg = SyntheticConfig(n_frames=1, scene="open_road", **COARSE)
    seq = load_synthetic(cfg, cache_dir=tmp_path)
    assert not (tmp_path / cfg.hash() / "sequences" / "00" / "dynamic").exists()
    mask = load_dynamic_labels(seq, 0)
    assert mask.shape == (len(seq.scan(0)),) and not mask.any()
    truth = json.loads((tmp_path / cfg.hash() / "ground_truth.json").read_text())
    assert "traffic" not in truth["config"] and "moving_bodies" not in truth  # as before the fields existed
