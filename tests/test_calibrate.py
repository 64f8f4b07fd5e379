"""calibrate() end to end: the result contract and the ablation switches on the tiny synthetic
scene (seconds), and the regression on the synthetic default scene (minutes, marked slow)."""
from __future__ import annotations

from dataclasses import FrozenInstanceError, replace

import numpy as np
import pytest

from conftest import tiny_calibration_config

from lsq_calib import calibrate as C
from lsq_calib.datasets.synthetic import load_synthetic
from lsq_calib.features import edge_support, lidar_edge_points
from lsq_calib.findings import FindingKind
from lsq_calib.geometry import se3_inverse
from lsq_calib.metrics import calibration_error, perturb_extrinsic
from lsq_calib.proxy import build_proxy
from lsq_calib.schedule import edges_only
from lsq_calib.verdict import StartUncertainty


def with_schedule(config: C.CalibrationConfig, **fields) -> C.CalibrationConfig:
    return replace(config, schedule=replace(config.schedule, **fields))


@pytest.fixture(scope="module")
def tiny(tiny_scene):
    seq, _ = tiny_scene
    T_init = perturb_extrinsic(seq.T_cam_lidar_gt, 1.0, 0.05, np.random.default_rng(3))
    return seq, tiny_calibration_config(), T_init


def test_result_contract(tiny) -> None:
    seq, config, T_init = tiny
    seen: list[str] = []
    res = C.calibrate(seq, config, T_init, progress=seen.append)
    np.testing.assert_allclose(res.T_lidar_cam, se3_inverse(res.T_cam_lidar), atol=1e-12)
    np.testing.assert_array_equal(res.T_cam_lidar_init, T_init)
    assert res.covariance.shape == (6, 6) and res.std_translation_m.shape == (3,) and res.std_rotation_deg.shape == (3,)
    if np.all(np.isfinite(res.covariance)):
        np.testing.assert_allclose(res.covariance, res.covariance.T, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(res.covariance) > 0)
        np.testing.assert_allclose(res.std_translation_m, np.sqrt(np.diag(res.covariance)[:3]))
        np.testing.assert_allclose(res.std_rotation_deg, np.degrees(np.sqrt(np.diag(res.covariance)[3:])))
    else:
        assert any(f.kind == FindingKind.NO_COVARIANCE for f in res.findings)
    assert res.error == calibration_error(res.T_cam_lidar, seq.T_cam_lidar_gt)
    assert res.error_init.rotation_deg == pytest.approx(1.0) and res.error_init.translation_m == pytest.approx(0.05)
    assert [s.stage for s in res.stages] == ["geometry", "appearance+extrinsic"]
    # the start's cost, then one per accepted step: LM never accepts a worse one
    for s in res.stages:
        assert 1 <= len(s.cost_history) <= s.n_iterations + 1
        assert s.cost_history[0] == s.initial_cost and s.cost_history[-1] == s.final_cost
        assert np.all(np.diff(s.cost_history) < 0)
    assert res.config is config  # what was asked for; the run's own decisions are apart
    assert res.decisions["pyramid_scales"] == [1.0] and res.decisions["edge_term"] is True
    assert res.decisions["contour_window_px"] in (3, 5)
    assert res.warnings == tuple(f.message for f in res.findings)
    assert {"proxy", "optimisation", "covariance", "total"} <= set(res.timings_s)
    assert seen and any("appearance" in text for text in seen)
    assert res.active_terms == ("sparse_depth", "dense_depth", "photo_consistency", "edge_alignment")
    with pytest.raises(FrozenInstanceError):
        res.converged = True  # type: ignore[misc]


def test_gradient_decoupling_keeps_the_geometry_out_of_the_image_terms(tiny) -> None:
    seq, config, T_init = tiny
    proxy0 = build_proxy(seq, seq.T_world_lidar, T_init, config.proxy_config())
    # no geometry iterations: with decoupling only the depth stage could move the means
    on = C.calibrate(seq, with_schedule(config, geometry_iterations=0), T_init)
    np.testing.assert_array_equal(on.proxy.means, proxy0.means)
    assert calibration_error(on.T_cam_lidar, T_init).rotation_deg > 1e-3  # while the extrinsic did move
    off = C.calibrate(seq, with_schedule(config, decoupled=False, joint_iterations=3), T_init)
    assert [s.stage for s in off.stages] == ["joint"]
    moved = np.linalg.norm(off.proxy.means - proxy0.means, axis=1)
    assert moved.max() > 1e-4  # photometric (and depth) residuals now bend the geometry


def test_dense_depth_and_soft_mask_switches_change_the_geometry_stage(tiny) -> None:
    seq, config, T_init = tiny
    # two geometry fits per run (warm-up, then sparse + dense): force the refit every round
    two = with_schedule(config, max_rounds=2, geometry_refit_deg=-1.0, tol_rotation_deg=0.0, tol_translation_m=0.0)
    full = C.calibrate(seq, two, T_init)
    no_dense = C.calibrate(seq, replace(two, depth=replace(two.depth, dense=False)), T_init)
    no_mask = C.calibrate(seq, replace(two, depth=replace(two.depth, soft_mask=False)), T_init)
    geo = [[s for s in r.stages if s.stage == "geometry"] for r in (full, no_dense, no_mask)]
    assert all(len(g) == 2 for g in geo)
    # the warm-up is identical (sparse depth only); the second fit sees the dense term or not
    assert geo[0][0].initial_cost == geo[1][0].initial_cost == geo[2][0].initial_cost
    assert set(geo[0][0].term_costs) == set(geo[1][0].term_costs) == {"sparse_depth"}
    assert set(geo[0][1].term_costs) == set(geo[2][1].term_costs) == {"sparse_depth", "dense_depth"}
    assert set(geo[1][1].term_costs) == {"sparse_depth"}
    assert no_dense.active_terms == ("sparse_depth", "photo_consistency", "edge_alignment")
    assert no_mask.active_terms == ("sparse_depth", "dense_depth (no soft mask)", "photo_consistency", "edge_alignment")


def test_rendered_photometric_term_runs_end_to_end(tiny) -> None:
    """The experimental group: the paper's rendered photometric term in place of photo-consistency."""
    seq, config, T_init = tiny
    res = C.calibrate(seq, replace(config, experimental=replace(config.experimental, rendered_photometric=True)),
                      T_init)
    assert res.active_terms == ("sparse_depth", "dense_depth", "photometric (rendered)", "edge_alignment")
    image_stage = [s for s in res.stages if s.stage == "appearance+extrinsic"][-1]
    assert set(image_stage.term_costs) == {"photometric", "edge_alignment"}  # no exposure gauge, no consistency
    assert image_stage.final_cost < image_stage.initial_cost
    assert np.all(np.isfinite(res.T_cam_lidar))


def test_edge_switch_adds_or_removes_its_term(tiny) -> None:
    seq, config, T_init = tiny
    with_edges = C.calibrate(seq, config, T_init)
    without = C.calibrate(seq, replace(config, image=replace(config.image, edges=False)), T_init)
    image_stage = [s for s in with_edges.stages if s.stage == "appearance+extrinsic"][-1]
    assert "edge_alignment" in image_stage.term_costs and image_stage.term_costs["edge_alignment"] > 0
    assert all("edge_alignment" not in s.term_costs for s in without.stages)
    assert "edge_alignment" not in without.active_terms


@pytest.mark.slow
def test_synthetic_default_converges_from_2_deg_20_cm() -> None:
    """Issue 5: from 5 seeded starts at exactly 2 deg / 0.2 m on the synthetic default, every run
    ends within 0.1 deg and 2 cm (about 100 s each here; README "Calibration results")."""
    seq = load_synthetic()
    errors, statuses = [], []
    for seed in range(5):  # 10 measured before (docs/results.md); 5 keep CI within its time
        T_init = perturb_extrinsic(seq.T_cam_lidar_gt, 2.0, 0.2, np.random.default_rng(seed))
        res = C.calibrate(seq, C.CalibrationConfig(), T_init, start_uncertainty=StartUncertainty(2.0, 0.2))
        statuses.append((res.status, res.verdict.reasons))
        print(f"seed {seed}: {res.status}, E_r {res.error.rotation_deg:.3f} deg, E_t {res.error.translation_m:.4f} m, "
              f"sigma {np.round(res.std_translation_m, 4)} m {np.round(res.std_rotation_deg, 3)} deg, "
              f"{res.timings_s['total']:.0f} s")
        errors.append((res.error.rotation_deg, res.error.translation_m))
    e = np.array(errors)
    assert np.all(e[:, 0] < 0.1) and np.all(e[:, 1] < 0.02), e
    assert all(status == "calibrated" for status, _ in statuses), statuses  # good data is not flagged


@pytest.mark.slow
def test_synthetic_default_converges_from_6_deg_60_cm() -> None:
    """Issue 20, the widened basin: a seeded start at exactly 6 deg / 0.6 m (that of
    ``--init perturb:6,0.6 --seed 0``) on the synthetic default ends calibrated within 0.2 deg and
    3 cm (about 4 minutes here). One start: the far-move check's extra starts are off, since this
    guards the basin of a single run (the check has its own test in test_verdict.py)."""
    seq = load_synthetic()
    T_init = perturb_extrinsic(seq.T_cam_lidar_gt, 6.0, 0.6, np.random.default_rng(0))
    config = C.CalibrationConfig()
    config = replace(config, schedule=replace(config.schedule, far_move_starts=1))
    res = C.calibrate(seq, config, T_init, start_uncertainty=StartUncertainty(6.0, 0.6))
    print(f"{res.status}, E_r {res.error.rotation_deg:.3f} deg, E_t {res.error.translation_m:.4f} m, "
          f"{res.timings_s['total']:.0f} s")
    assert res.error.rotation_deg < 0.2 and res.error.translation_m < 0.03, res.error
    assert res.status == "calibrated", res.verdict.reasons


def test_edge_term_needs_edges_on_enough_structures(tiny) -> None:
    """Edge points on fewer world cells than ``edge_min_cells`` switch the edge term off, and the
    result says so; the count is that of :func:`edge_support`."""
    seq, config, T_init = tiny
    frames = [0, len(seq) - 1]
    edges = {t: lidar_edge_points(seq.scan(t)) for t in frames}
    n_points, n_cells = edge_support(seq.camera, T_init, seq.T_world_lidar, edges, config.covariance.cell_m)
    assert n_points > 0 and 1 <= n_cells <= n_points
    # cells as big as the scene: at most one per octant around the world origin
    assert edge_support(seq.camera, T_init, seq.T_world_lidar, edges, 1e4)[1] <= min(8, n_cells)
    # with a coarse edge-only level, which goes too (photo-consistency there would run free)
    coarse = with_schedule(replace(config, image=replace(config.image, edge_min_cells=10**6)),
                           pyramid_scales=(0.5, 1.0), edges_only_below_scale=0.75)
    assert edges_only(coarse, 0.5)
    res = C.calibrate(seq, coarse, T_init)
    assert "edge_alignment" not in res.active_terms and res.decisions["pyramid_scales"] == [1.0]
    assert res.config is coarse and res.decisions["edge_term"] is False
    assert all("edge_alignment" not in s.term_costs and s.level == 1.0 for s in res.stages)
    off = [f for f in res.findings if f.kind == FindingKind.EDGE_TERM_OFF]
    assert len(off) == 1 and off[0].data["min_cells"] == 10**6 and off[0].message.startswith("edge term off")


def test_coarse_level_fits_the_extrinsic_to_edges_alone(tiny) -> None:
    """A level coarser than ``edges_only_below_scale`` is one edge-only LM stage: geometry and
    colours untouched, the edge cost lowered, the extrinsic moved; the finest level is never
    edge-only (photo-consistency and the covariance need it)."""
    seq, config, T_init = tiny
    config = with_schedule(config, pyramid_scales=(0.5, 1.0), max_rounds=1, edges_only_below_scale=0.75)
    assert edges_only(config, 0.5) and not edges_only(config, 1.0)
    assert not edges_only(replace(config, image=replace(config.image, edges=False)), 0.5)
    assert not edges_only(with_schedule(config, pyramid_scales=(0.5,)), 0.5)
    res = C.calibrate(seq, config, T_init)
    first, second = res.stages[0], res.stages[1]
    assert first.stage == "edges" and first.level == 0.5 and set(first.term_costs) == {"edge_alignment"}
    assert first.final_cost < first.initial_cost and first.delta_rotation_deg > 0
    assert second.stage == "geometry" and second.level == 1.0  # the geometry warm-up waits for the next level
    assert all(s.level == 1.0 for s in res.stages[1:])
