"""The coarse rotation search (lsq_calib.search) on the tiny synthetic scene: it turns a start a
few degrees off back near the truth, stays at the truth, keeps the start when nothing scores
lower, and runs inside calibrate() when asked for."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import tiny_calibration_config

from lsq_calib.calibrate import _gray, calibrate
from lsq_calib.config import CalibrationConfig, ScheduleConfig
from lsq_calib.errors import ConfigError
from lsq_calib.features import lidar_edge_points, structure_edges
from lsq_calib.geometry import so3_exp
from lsq_calib.metrics import calibration_error
from lsq_calib.search import MAX_CANDIDATES, REFINEMENTS, _grid, coarse_rotation_search, evidence_field
from lsq_calib.verdict import StartUncertainty


@pytest.fixture(scope="module")
def scene(tiny_scene):
    seq, _ = tiny_scene
    edges = {t: (lidar_edge_points(seq.scan(t)), structure_edges(_gray(seq.image(t)))) for t in range(len(seq))}
    return seq, edges


def turned(T: np.ndarray, axis: np.ndarray, deg: float) -> np.ndarray:
    """``T`` turned about the camera centre by ``deg`` about the camera-frame ``axis``."""
    out = np.eye(4)
    out[:3, :3] = so3_exp(np.radians(deg) * np.asarray(axis, float) / np.linalg.norm(axis))
    return out @ T


def test_a_start_turned_off_comes_back_and_the_truth_stays(scene) -> None:
    seq, edges = scene
    T_gt = seq.T_cam_lidar_gt
    start = turned(T_gt, [0.3, 1.0, -0.2], 4.0)
    res = coarse_rotation_search(seq.camera, start, edges, StartUncertainty(4.0, 0.01), 1.0)
    # 4 deg -> about 1 deg: on these 310 x 94 images 1 deg is 3 px, the score's truncation
    assert calibration_error(res.T_cam_lidar, T_gt).rotation_deg < 1.5, res
    assert res.score_best < res.score_start and 3.0 < res.turned_deg < 5.0
    assert np.allclose(res.T_cam_lidar[:3, 3], res.T_cam_lidar[:3, :3] @ start[:3, :3].T @ start[:3, 3])  # about the centre
    at_truth = coarse_rotation_search(seq.camera, T_gt, edges, StartUncertainty(2.0, 0.01), 1.0)
    assert at_truth.turned_deg <= 0.5 and at_truth.score_best <= at_truth.score_start


def test_nothing_better_keeps_the_start_and_the_grid_is_capped(scene) -> None:
    seq, edges = scene
    blank = {t: (pts, np.zeros_like(img)) for t, (pts, img) in edges.items()}  # no image edge anywhere
    res = coarse_rotation_search(seq.camera, seq.T_cam_lidar_gt, blank, StartUncertainty(2.0, 0.1), 1.0)
    assert np.array_equal(res.T_cam_lidar, seq.T_cam_lidar_gt) and res.turned_deg == 0.0
    assert res.score_start == res.score_best == 0.0  # empty image: chance everywhere
    wide = coarse_rotation_search(seq.camera, seq.T_cam_lidar_gt, blank, StartUncertainty(30.0, 1.0), 1.0)
    assert wide.n_candidates <= MAX_CANDIDATES + REFINEMENTS * 9 ** 3  # the step widened instead
    grid = _grid(2.0, 1.0)
    assert grid.shape == (125, 3, 3) and any(np.allclose(R, np.eye(3)) for R in grid)


def test_the_evidence_is_below_chance_only_on_isolated_edges() -> None:
    edges = np.zeros((120, 200), dtype=bool)
    edges[:, 40] = True  # one isolated vertical edge
    edges[::2, 120:180] = True  # dense texture: an edge every other row
    field = evidence_field(edges, 3.0)
    assert field[60, 40] < -0.6  # on the isolated edge: far below what a point nearby would score
    assert abs(field[60, 150]) < 0.1  # in the texture: edges everywhere, no evidence either way
    assert abs(field[60, 90]) < 0.05  # empty image between them: chance
    # the plain truncated score would put a point in the texture as low as one on the edge
    assert field[60, 150] > field[60, 40] + 0.5


def test_calibrate_runs_the_search_unless_turned_off(scene) -> None:
    seq, _ = scene
    config = tiny_calibration_config()
    assert config.schedule.coarse_search_step_deg == 1.0  # on by default
    start = turned(seq.T_cam_lidar_gt, [1.0, 0.2, 0.1], 3.0)
    res = calibrate(seq, config, start, start_uncertainty=StartUncertainty(3.0, 0.05))
    assert res.decisions["coarse_search_turned_deg"] > 1.0 and res.timings_s["grid_start"] > 0
    assert res.error is not None and res.error.rotation_deg < 1.0
    off = replace(config, schedule=replace(config.schedule, coarse_search_step_deg=0.0))
    assert "coarse_search_turned_deg" not in calibrate(seq, off, start).decisions
    with pytest.raises(ConfigError, match="coarse_search_step_deg"):
        CalibrationConfig(schedule=ScheduleConfig(coarse_search_step_deg=-1.0))
