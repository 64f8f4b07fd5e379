"""Stages of the calibration schedule: the schedule as data, and one geometry stage on the tiny synthetic scene."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import tiny_calibration_config

from lsq_calib import calibrate as C
from lsq_calib import schedule as S
from lsq_calib.config import CalibrationConfig, DepthConfig, ImageConfig, ScheduleConfig
from lsq_calib.errors import ConfigError
from lsq_calib.proxy import build_proxy
from lsq_calib.residuals import EXTRINSIC, GEOMETRY_BLOCKS, proxy_values
from lsq_calib.solver import ParameterBlock, solve


@pytest.fixture(scope="module")
def tiny(tiny_scene):
    seq, _ = tiny_scene
    config = tiny_calibration_config()
    proxy = build_proxy(seq, seq.T_world_lidar, seq.T_cam_lidar_gt, config.proxy_config())
    data = C.load_frame_data(seq, seq.T_world_lidar, proxy, config)
    level = C.LevelData(data, S.build_schedule(config)[0])
    blocks = {n: ParameterBlock(n, v) for n, v in proxy_values(proxy).items()}
    blocks[EXTRINSIC] = ParameterBlock.se3(EXTRINSIC, seq.T_cam_lidar_gt)
    return seq, config, proxy, level, blocks


def test_geometry_stage_lowers_the_depth_cost(tiny) -> None:
    seq, config, proxy, level, blocks = tiny
    terms = C.depth_terms(level, proxy, seq.T_cam_lidar_gt, config, with_dense=False, rng=np.random.default_rng(0))
    geometry = S.round_stages(config, edge_term=True, scale=1.0)[0]
    assert geometry.name == "geometry" and geometry.blocks == GEOMETRY_BLOCKS
    res = solve(terms, blocks, list(geometry.blocks), replace(geometry.options, max_iterations=4))
    assert sum(it.accepted for it in res.iterations) >= 2
    assert res.cost < 0.8 * res.initial_cost
    # the extrinsic is held fixed by construction (gradient decoupling)
    assert res.values[EXTRINSIC] is blocks[EXTRINSIC].value


def test_stage_rng_depends_only_on_the_place_in_the_schedule() -> None:
    a = C.stage_rng(0, 1, 2, 1).uniform(size=4)
    np.testing.assert_array_equal(a, C.stage_rng(0, 1, 2, 1).uniform(size=4))
    for other in (C.stage_rng(1, 1, 2, 1), C.stage_rng(0, 2, 2, 1), C.stage_rng(0, 1, 1, 1), C.stage_rng(0, 1, 2, 0)):
        assert not np.array_equal(a, other.uniform(size=4))


def test_even_index_fallback_spreads_frames_evenly() -> None:
    from lsq_calib.keyframes import even_index_frames

    assert list(even_index_frames(20, 8)) == [0, 3, 5, 8, 11, 14, 16, 19]
    assert list(even_index_frames(3, 8)) == [0, 1, 2]


def test_default_schedule_is_an_edges_only_level_then_two_full_levels() -> None:
    levels = S.build_schedule(CalibrationConfig())
    assert [lv.scale for lv in levels] == [0.25, 0.5, 1.0]
    edges, half, full = levels
    assert [s.name for s in edges.stages] == ["edges"] and edges.stages[0].rotation_only
    assert edges.max_rounds == 1 and edges.tol_rotation_deg is None
    assert [s.name for s in full.stages] == ["geometry", "appearance+extrinsic"]
    geometry, image = full.stages
    assert geometry.terms == ("sparse_depth", "dense_depth") and geometry.refit_deg == 0.05
    assert image.terms == ("photometric", "exposure_gauge", "edge_alignment")
    assert image.blocks == (EXTRINSIC, "colors", "exposure") and image.options.schur_block == EXTRINSIC
    # tolerances scale with the level: coarser levels stop at proportionally larger moves
    assert half.tol_rotation_deg == pytest.approx(2 * full.tol_rotation_deg)
    assert S.max_stage_count(CalibrationConfig()) == 1 + 1 + 2 * 3 * 2


def test_schedule_follows_the_switches() -> None:
    no_edges = CalibrationConfig(image=ImageConfig(edges=False))
    # switched off by the user: every level is a full one (the paper's ablation)
    assert [len(lv.stages) for lv in S.build_schedule(no_edges)] == [2, 2, 2]
    assert all("edge_alignment" not in s.terms for lv in S.build_schedule(no_edges) for s in lv.stages)
    # switched off by the run (too few structures): the edges-only level goes too
    assert [lv.scale for lv in S.build_schedule(CalibrationConfig(), edge_term=False)] == [0.5, 1.0]
    joint = S.build_schedule(CalibrationConfig(schedule=ScheduleConfig(decoupled=False)))[-1].stages
    assert [s.name for s in joint] == ["joint"] and joint[0].warmup == "first_round"
    assert set(joint[0].blocks) == {EXTRINSIC, "colors", "exposure", *GEOMETRY_BLOCKS}
    sparse_only = S.build_schedule(CalibrationConfig(depth=DepthConfig(dense=False)))[-1].stages[0]
    assert sparse_only.terms == ("sparse_depth",)


def test_config_rejects_bad_values_naming_the_field() -> None:
    with pytest.raises(ConfigError, match="schedule.pyramid_scales"):
        ScheduleConfig(pyramid_scales=())
    with pytest.raises(ConfigError, match="schedule.max_rounds"):
        ScheduleConfig(max_rounds=2.7)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="image.sigma_intensity"):
        ImageConfig(sigma_intensity=0.0)
    with pytest.raises(ConfigError, match="depth.sigma_inv_depth"):
        DepthConfig(sigma_inv_depth=float("nan"))
    assert CalibrationConfig(depth=DepthConfig(dense=False)).active_terms == (
        "sparse_depth", "photo_consistency", "edge_alignment")


def test_configuration_is_small_and_documented() -> None:
    """Issue 15: at most about 30 user-facing fields, each named in its group's docstring."""
    from lsq_calib import config as cfg

    names = cfg.user_fields()
    # 38: schedule.coarse_search_step_deg (the grid start), 39: schedule.far_move_starts (2026-12-18)
    assert len(names) <= 39, names
    for dotted in names:
        group, _, name = dotted.rpartition(".")
        owner = getattr(CalibrationConfig(), group) if group else CalibrationConfig()
        assert name in (type(owner).__doc__ or ""), dotted


def test_image_and_edge_stages_end_by_unit_tolerances_scaled_with_the_level() -> None:
    """A fraction of the round tolerances, in deg and m, divided by the scale at coarser levels;
    ``step_tol_fraction: 0`` runs every stage to its cap; geometry stages keep their cap."""
    config = CalibrationConfig()
    s = config.schedule
    levels = S.build_schedule(config)
    for level in levels:
        for stage in level.stages:
            o = stage.options
            if stage.name == "geometry":
                assert o.step_block is None
                continue
            assert o.step_block == EXTRINSIC and o.step_relative_cost == S.STEP_RELATIVE_COST
            factor = s.step_tol_fraction * max(s.pyramid_scales) / level.scale
            assert o.step_rotation_deg == pytest.approx(factor * s.tol_rotation_deg)
            assert o.step_translation_m == pytest.approx(factor * s.tol_translation_m)
    assert levels[-1].stages[-1].options.step_rotation_deg == pytest.approx(0.001)
    off = replace(config, schedule=replace(s, step_tol_fraction=0.0))
    assert all(stage.options.step_block is None for level in S.build_schedule(off) for stage in level.stages)
    with pytest.raises(ConfigError, match="step_tol_fraction"):
        ScheduleConfig(step_tol_fraction=-1.0)
