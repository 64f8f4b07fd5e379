"""Keyframes chosen by excitation (lsq_calib.keyframes): thresholds, budget, fallback, validation."""
from __future__ import annotations

import json

import numpy as np
import pytest

from lsq_calib.errors import ConfigError
from lsq_calib.geometry import se3_from_rt, so3_exp
from lsq_calib.keyframes import (
    DEFAULT_M_PER_DEG,
    Excitation,
    even_index_frames,
    rotation_equivalent_m_per_deg,
    select_keyframes,
)


def drive(x_m: np.ndarray, yaw_deg: np.ndarray | None = None) -> np.ndarray:
    """T_world_lidar of a LiDAR at (x, 0, 0) with heading ``yaw`` about z, one pose per entry."""
    x_m = np.asarray(x_m, dtype=float)
    yaw = np.zeros_like(x_m) if yaw_deg is None else np.radians(np.asarray(yaw_deg, dtype=float))
    R = so3_exp(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], axis=1))
    t = np.stack([x_m, np.zeros_like(x_m), np.zeros_like(x_m)], axis=1)
    return se3_from_rt(R, t)


def test_constant_speed_drive_gives_evenly_spaced_frames():
    T_world_lidar = drive(np.arange(200) * 1.0)  # KITTI-like: 1 m per frame
    exc = select_keyframes(T_world_lidar, max_frames=20, min_translation_m=0.5, min_rotation_deg=5.0)
    frames = np.array(exc.frames)
    assert exc.selection == "motion" and exc.n_candidates == 200
    assert frames.size == 20 and frames[0] == 0 and frames[-1] == 199
    gaps = np.diff(frames)
    assert gaps.max() - gaps.min() <= 1  # even up to rounding
    np.testing.assert_array_equal(frames, even_index_frames(200, 20))  # same as the index spread here
    assert exc.path_length_m == pytest.approx(199.0)
    assert exc.rotation_range_deg == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(exc.spacing_m[1:], gaps * 1.0)


def test_crawl_keeps_about_one_frame_in_six():
    T_world_lidar = drive(np.arange(100) * 0.08)
    exc = select_keyframes(T_world_lidar, max_frames=100, min_translation_m=0.5, min_rotation_deg=5.0)
    frames = np.array(exc.frames)
    # 6 * 0.08 = 0.48 m < 0.5 m: every 7th frame, 0.56 m apart
    np.testing.assert_array_equal(frames, np.arange(0, 100, 7))
    assert 13 <= frames.size <= 17  # ~100 / 6
    np.testing.assert_allclose(exc.spacing_m[1:], 0.56, atol=1e-9)
    assert all(s >= 0.5 for s in exc.spacing_m[1:])


def test_stop_adds_no_keyframe_inside_it():
    # 30 frames at 1 m, 10 identical poses (the stop: frames 30..39), then 30 more at 1 m
    x_m = np.concatenate([np.arange(30) * 1.0, np.full(10, 30.0), 30.0 + np.arange(1, 31) * 1.0])
    T_world_lidar = drive(x_m)
    exc = select_keyframes(T_world_lidar, max_frames=1000, min_translation_m=0.5, min_rotation_deg=5.0)
    frames = set(exc.frames)
    assert 30 in frames  # the arrival at the stop (1 m after frame 29)
    assert not frames & set(range(31, 40))  # nothing inside the stop
    assert 40 in frames  # the first frame that moved on
    assert exc.n_candidates == len(x_m) - 9
    assert exc.path_length_m == pytest.approx(60.0)


def test_stop_with_zero_thresholds_still_adds_no_copies():
    x_m = np.concatenate([np.arange(5) * 1.0, np.full(10, 4.0), 4.0 + np.arange(1, 6) * 1.0])
    exc = select_keyframes(drive(x_m), max_frames=1000, min_translation_m=0.0, min_rotation_deg=0.0)
    assert not set(exc.frames) & set(range(5, 15))
    assert exc.frames == (0, 1, 2, 3, 4, 15, 16, 17, 18, 19)


def test_turning_on_the_spot_keeps_frames_by_the_rotation_threshold():
    T_world_lidar = drive(np.zeros(61), yaw_deg=np.arange(61) * 1.5)  # 90 deg at 1.5 deg per frame
    exc = select_keyframes(T_world_lidar, max_frames=100, min_translation_m=0.5, min_rotation_deg=5.0)
    frames = np.array(exc.frames)
    # 3 * 1.5 = 4.5 deg < 5 deg: every 4th frame, 6 deg apart
    np.testing.assert_array_equal(frames, np.arange(0, 61, 4))
    np.testing.assert_allclose(exc.spacing_deg[1:], 6.0, atol=1e-9)
    assert exc.path_length_m == pytest.approx(0.0, abs=1e-12)
    assert exc.rotation_range_deg == pytest.approx(90.0)
    assert exc.rotation_path_deg == pytest.approx(90.0)
    assert exc.selection == "motion"


def test_rotation_range_is_geodesic_and_path_counts_a_full_loop():
    T_world_lidar = drive(np.zeros(73), yaw_deg=np.arange(73) * 5.0)  # 0..360 deg
    exc = select_keyframes(T_world_lidar, max_frames=100, min_translation_m=0.5, min_rotation_deg=5.0)
    assert exc.rotation_range_deg == pytest.approx(180.0)
    assert exc.rotation_path_deg == pytest.approx(360.0)


def test_budget_spreads_over_the_candidates_and_keeps_first_and_last():
    # a crawl (0.3 m per frame: every second frame passes 0.5 m) then a drive (3 m per frame)
    x_m = np.concatenate([np.arange(100) * 0.3, 30.0 + np.arange(1, 101) * 3.0])
    exc = select_keyframes(drive(x_m), max_frames=10, min_translation_m=0.5, min_rotation_deg=5.0)
    candidates = np.array(list(range(0, 100, 2)) + list(range(100, 200)))
    assert exc.n_candidates == candidates.size == 150
    frames = np.array(exc.frames)
    np.testing.assert_array_equal(frames, candidates[even_index_frames(150, 10)])
    assert frames[0] == 0 and frames[-1] == 199 and np.all(np.diff(frames) > 0)
    assert (x_m[frames] < 30.0).sum() == 3  # the crawl holds a third of the candidates, not half the frames
    # a steady drive, every frame a candidate: exactly the even index spread
    steady = select_keyframes(drive(np.arange(30) * 1.0), max_frames=20, min_translation_m=0.5, min_rotation_deg=5.0)
    np.testing.assert_array_equal(steady.frames, even_index_frames(30, 20))


def test_budget_of_two_keeps_first_and_last_candidate():
    x_m = np.arange(50) * 1.0
    exc = select_keyframes(drive(x_m), max_frames=2, min_translation_m=0.5, min_rotation_deg=5.0)
    assert exc.frames == (0, 49)


def test_budget_keeps_last_candidate_not_last_frame():
    x_m = np.concatenate([np.arange(20) * 1.0, np.full(5, 19.0) + 1e-4])  # ends creeping below threshold
    exc = select_keyframes(drive(x_m), max_frames=5, min_translation_m=0.5, min_rotation_deg=5.0)
    assert exc.frames[0] == 0 and exc.frames[-1] == 19 and len(exc.frames) == 5


def test_budget_converts_rotation_to_distance():
    # 20 m straight (1 m per frame), then a 90 deg turn on the spot (3 deg per frame, 30 frames)
    x_m = np.concatenate([np.arange(21) * 1.0, np.full(30, 20.0)])
    yaw = np.concatenate([np.zeros(21), np.arange(1, 31) * 3.0])
    exc = select_keyframes(drive(x_m, yaw), max_frames=5, min_translation_m=0.5, min_rotation_deg=5.0)
    assert exc.m_per_deg == pytest.approx(0.1)
    # arc length: 20 m + 90 deg * 0.1 m/deg = 29 m; targets every 7.25 m
    frames = np.array(exc.frames)
    assert frames[0] == 0 and frames[-1] == 50
    assert (frames > 20).sum() >= 1  # the turn holds 9 of the 29 m: it gets a keyframe inside it


def test_no_motion_falls_back_to_even_index_spacing():
    T_world_lidar = np.tile(np.eye(4), (50, 1, 1))
    T_world_lidar[:, :3, 3] = [3.0, -2.0, 1.0]
    exc = select_keyframes(T_world_lidar, max_frames=8, min_translation_m=0.5, min_rotation_deg=5.0)
    assert exc.selection == "index"
    assert exc.n_candidates == 1
    np.testing.assert_array_equal(exc.frames, even_index_frames(50, 8))
    assert len(exc.frames) == 8 and exc.frames[0] == 0 and exc.frames[-1] == 49
    assert exc.path_length_m == pytest.approx(0.0, abs=1e-12)
    assert exc.rotation_range_deg == pytest.approx(0.0, abs=1e-9)


def test_single_frame_and_short_sequences():
    exc = select_keyframes(np.eye(4)[None], max_frames=20, min_translation_m=0.5, min_rotation_deg=5.0)
    assert exc.frames == (0,) and exc.selection == "index" and exc.spacing_m == (0.0,)
    exc = select_keyframes(drive([0.0, 0.1, 0.2]), max_frames=20, min_translation_m=0.5, min_rotation_deg=5.0)
    assert exc.frames == (0, 1, 2) and exc.selection == "index"
    assert exc.path_length_m == pytest.approx(0.2)


def test_infinite_threshold_switches_a_criterion_off():
    T_world_lidar = drive(np.arange(20) * 1.0, yaw_deg=np.arange(20) * 2.0)
    by_rotation = select_keyframes(T_world_lidar, max_frames=100, min_translation_m=np.inf, min_rotation_deg=5.0)
    assert by_rotation.frames == tuple(range(0, 20, 3))
    assert by_rotation.m_per_deg == DEFAULT_M_PER_DEG


def test_rotation_equivalent_factor():
    assert rotation_equivalent_m_per_deg(0.5, 5.0) == pytest.approx(0.1)
    assert rotation_equivalent_m_per_deg(1.0, 2.0) == pytest.approx(0.5)
    assert rotation_equivalent_m_per_deg(0.0, 5.0) == DEFAULT_M_PER_DEG
    assert rotation_equivalent_m_per_deg(0.5, np.inf) == DEFAULT_M_PER_DEG


def test_defaults_are_used_when_thresholds_are_omitted():
    exc = select_keyframes(drive(np.arange(100) * 0.08), max_frames=100)
    assert exc.frames == tuple(range(0, 100, 7))


def test_as_dict_is_json_serialisable():
    exc = select_keyframes(drive(np.arange(30) * 0.3, yaw_deg=np.arange(30) * 1.0), max_frames=np.int64(6),
                           min_translation_m=np.float64(0.5), min_rotation_deg=5)
    d = exc.as_dict()
    back = json.loads(json.dumps(d))
    assert back == d and json.loads(exc.to_json()) == d
    assert back["frames"] == list(exc.frames) and len(back["spacing_m"]) == len(exc.frames)
    assert set(back) == {"frames", "path_length_m", "rotation_range_deg", "rotation_path_deg", "spacing_m",
                         "spacing_deg", "n_candidates", "selection", "m_per_deg"}
    assert isinstance(exc, Excitation)
    with pytest.raises(AttributeError):
        exc.frames = (0,)  # type: ignore[misc]  # frozen


def _good() -> np.ndarray:
    return drive(np.arange(10) * 1.0)


def _nan_pose() -> np.ndarray:
    T = _good()
    T[4, 0, 3] = np.nan
    return T


def _sheared() -> np.ndarray:
    T = _good()
    T[3, 0, 1] = 0.2
    return T


def _reflected() -> np.ndarray:
    T = _good()
    T[2, :3, :3] = np.diag([1.0, 1.0, -1.0])
    return T


def _bad_last_row() -> np.ndarray:
    T = _good()
    T[5, 3] = [0.0, 0.0, 1.0, 1.0]
    return T


@pytest.mark.parametrize("poses, match", [
    (np.zeros((5, 3, 4)), "shape"),
    (np.zeros((0, 4, 4)), "shape"),
    (np.eye(4), "shape"),
    ("not poses", "numeric|shape"),
    (_nan_pose(), r"T_world_lidar\[4\] is not finite"),
    (_sheared(), r"T_world_lidar\[3\] is not a rigid"),
    (_reflected(), r"T_world_lidar\[2\] is not a rigid"),
    (_bad_last_row(), r"T_world_lidar\[5\] is not a rigid"),
])
def test_bad_poses_raise_config_error(poses, match):
    with pytest.raises(ConfigError, match=match) as info:
        select_keyframes(poses, max_frames=5, min_translation_m=0.5, min_rotation_deg=5.0)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("kwargs, match", [
    ({"max_frames": 1}, "max_frames"),
    ({"max_frames": 2.5}, "max_frames"),
    ({"max_frames": True}, "max_frames"),
    ({"max_frames": "20"}, "max_frames"),
    ({"min_translation_m": -0.1}, "min_translation_m"),
    ({"min_translation_m": float("nan")}, "min_translation_m"),
    ({"min_rotation_deg": -1.0}, "min_rotation_deg"),
    ({"min_rotation_deg": None}, "min_rotation_deg"),
])
def test_bad_parameters_raise_config_error(kwargs, match):
    args = {"max_frames": 5, "min_translation_m": 0.5, "min_rotation_deg": 5.0, **kwargs}
    with pytest.raises(ConfigError, match=match) as info:
        select_keyframes(_good(), **args)
    assert "\n" not in str(info.value)
