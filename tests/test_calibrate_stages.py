"""Stages of the calibration schedule on the tiny synthetic scene."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lsq_calib import calibrate as C
from lsq_calib.config_file import apply_overrides
from lsq_calib.proxy import build_proxy
from lsq_calib.residuals import EXTRINSIC, GEOMETRY_BLOCKS, proxy_values
from lsq_calib.solver import ParameterBlock, SolverOptions, solve

@pytest.fixture(scope="module")
def tiny(tiny_scene):
    seq, sections = tiny_scene
    config = C.CalibrationConfig(proxy=apply_overrides(C.CalibrationConfig().proxy, sections["proxy"], "proxy"))
    proxy = build_proxy(seq, seq.T_world_lidar, seq.T_cam_lidar_gt, config.proxy)
    frames = C._select_frames(len(seq), config.max_frames)
    grays = {int(i): C._gray(seq.image(int(i))) for i in frames}
    scans = {int(i): seq.scan(int(i)) for i in frames}
    problem = C._Problem(seq, seq.T_world_lidar, frames, grays, scans, proxy.means, config, 1.0,
                         np.random.default_rng(0))
    blocks = {n: ParameterBlock(n, v) for n, v in proxy_values(proxy).items()}
    blocks[EXTRINSIC] = ParameterBlock.se3(EXTRINSIC, seq.T_cam_lidar_gt)
    return seq, config, proxy, problem, blocks


def test_geometry_stage_lowers_the_depth_cost(tiny) -> None:
    seq, config, proxy, problem, blocks = tiny
    terms = C._depth_terms(problem, proxy, seq.T_cam_lidar_gt, config, warmup=True)
    options = SolverOptions(max_iterations=4, linear_solver="cgnr", cg_rtol=1e-4, cg_maxiter=100,
                            min_diagonal=config.min_diagonal, initial_lambda=config.geometry_initial_lambda)
    res = solve(terms, blocks, list(GEOMETRY_BLOCKS), options)
    assert sum(it.accepted for it in res.iterations) >= 2
    assert res.cost < 0.8 * res.initial_cost
    # the extrinsic is held fixed by construction (gradient decoupling)
    assert res.values[EXTRINSIC] is blocks[EXTRINSIC].value


def test_needed_frames_and_frame_selection() -> None:
    assert C._select_frames(20, 8).tolist() == [0, 3, 5, 8, 11, 14, 16, 19]
    assert C.needed_image_frames(np.array([0, 5, 19]), (1,), 20, True) == [0, 1, 5, 6, 19]
    assert C.needed_image_frames(np.array([0, 5]), (1,), 20, False) == [0, 5]


def test_config_rejects_bad_values() -> None:
    from lsq_calib.errors import ConfigError

    with pytest.raises(ConfigError):
        C.CalibrationConfig(pyramid_scales=())
    with pytest.raises(ConfigError):
        C.CalibrationConfig(appearance_solver="magic")
    with pytest.raises(ConfigError):
        C.CalibrationConfig(photometric="magic")
    assert replace(C.CalibrationConfig(), dense_depth=False).active_terms == (
        "sparse_depth", "photometric", "edge_alignment")
    assert replace(C.CalibrationConfig(), reprojection=True, edge_alignment=False).active_terms == (
        "sparse_depth", "dense_depth", "photometric", "reprojection")
    with pytest.raises(ConfigError):
        C.CalibrationConfig(sigma_edge_px=0.0)
