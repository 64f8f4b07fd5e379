"""The verdict: failing and flagging findings, the start's uncertainty, the edge check, multi-start
agreement, and the stage guard of calibrate() on the tiny synthetic scene."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import tiny_calibration_config

from lsq_calib import calibrate as C
from lsq_calib import multistart as M
from lsq_calib.errors import ConfigError
from lsq_calib.findings import Finding, FindingKind
from lsq_calib.geometry import se3_exp
from lsq_calib.initial import start_uncertainty
from lsq_calib.metrics import calibration_error, perturb_extrinsic
from lsq_calib.verdict import (
    DEFAULT_START_UNCERTAINTY,
    EDGE_WORSE_SLACK_PX,
    StartUncertainty,
    Status,
    beyond_basin,
    beyond_start,
    edges_worse,
    judge,
)


def finding(kind: FindingKind) -> Finding:
    return Finding(kind, kind.value)


def test_failing_findings_win_over_flagging_ones() -> None:
    assert judge([], {}).status == Status.CALIBRATED and judge([], {}).exit_code == 0
    info = [finding(FindingKind.NOT_CONVERGED), finding(FindingKind.EDGE_TERM_OFF), finding(FindingKind.STAGE_UNDONE)]
    assert judge(info, {}).status == Status.CALIBRATED
    flagged = judge(info + [finding(FindingKind.UNOBSERVED_DIRECTION)], {})
    assert flagged.status == Status.POORLY_CONSTRAINED and flagged.exit_code == 4
    assert flagged.reasons == ("unobserved_direction",)
    failed = judge([finding(FindingKind.POORLY_CONSTRAINED), finding(FindingKind.WALKED_OFF),
                    finding(FindingKind.EDGES_WORSE)], {"x": 1})
    assert failed.status == Status.FAILED and failed.exit_code == 6 and failed.reasons == ("walked_off", "edges_worse")
    assert failed.as_dict() == {"status": "failed", "reasons": ["walked_off", "edges_worse"], "checks": {"x": 1}}


def test_start_uncertainty_bounds_the_move() -> None:
    start = StartUncertainty(2.0, 0.2)
    assert not beyond_start(2.4, 0.24, start)  # within the statement plus the estimate's own error
    assert beyond_start(2.6, 0.0, start) and beyond_start(0.0, 0.26, start)
    # a turn-only stage also makes up for the translation: 0.2 m at 10 m is 1.15 deg more
    assert not beyond_start(3.21, 0.0, start, rotation_only=True)  # the KITTI sample's largest coarse turn
    assert beyond_start(4.47, 0.0, start, rotation_only=True)  # a KITTI-360 coarse walk-off
    with pytest.raises(ConfigError):
        StartUncertainty(float("nan"), 0.2)
    with pytest.raises(ConfigError):
        StartUncertainty(2.0, 0.0)


def test_start_uncertainty_follows_the_init() -> None:
    assert start_uncertainty("perturb:2,0.2") == StartUncertainty(2.0, 0.2)
    assert start_uncertainty("axis-aligned") == DEFAULT_START_UNCERTAINTY == start_uncertainty("auto")
    assert start_uncertainty("calib.txt") == StartUncertainty(5.0, 0.5)
    assert start_uncertainty("axis-aligned", "3,0.4") == StartUncertainty(3.0, 0.4)
    for bad in ("3", "a,b", "nan,0.1", "-1,0.2"):
        with pytest.raises(ConfigError, match="--init-uncertainty"):
            start_uncertainty("auto", bad)


def test_edges_worse_only_beyond_its_slack() -> None:
    assert edges_worse(5.0, 5.0 + 0.5 * EDGE_WORSE_SLACK_PX) is None
    assert edges_worse(5.0, 4.0) is None and edges_worse(float("nan"), 9.0) is None
    worse = edges_worse(3.84, 3.95)  # the crawl of the issue: 1.4 deg off while the edges got worse
    assert worse is not None and worse.kind == FindingKind.EDGES_WORSE and worse.data["edge_final_px"] == 3.95


class _Result:
    """What :func:`lsq_calib.multistart.spread` reads of a result."""

    def __init__(self, T: np.ndarray) -> None:
        self.T_cam_lidar = T


def test_spread_and_consensus_of_starts() -> None:
    T = np.eye(4)
    near = [_Result(se3_exp(np.r_[0.01 * k, 0, 0, 0, 0, 0.001 * k]) @ T) for k in range(3)]
    s = M.spread(near)
    assert s.agree and s.consensus == 1  # the middle one is the medoid
    assert s.max_translation_m == pytest.approx(0.02) and s.max_rotation_deg == pytest.approx(np.degrees(0.002))
    apart = near + [_Result(se3_exp(np.r_[0.5, 0, 0, 0, 0, 0]) @ T)]
    s = M.spread(apart)
    assert not s.agree and s.consensus in (1, 2)
    starts = M.start_extrinsics(T, 4, StartUncertainty(2.0, 0.2), seed=0)
    assert np.array_equal(starts[0], T) and len(starts) == 4
    for T0 in starts[1:]:  # drawn at half the stated uncertainty
        d = calibration_error(T0, T)
        assert d.rotation_deg == pytest.approx(1.0) and d.translation_m == pytest.approx(0.1)
    # the truth lies within 2 deg / 0.2 m of the start, so within 3 deg / 0.3 m of a draw
    drawn = M.draw_uncertainty(StartUncertainty(2.0, 0.2))
    assert (drawn.rotation_deg, drawn.translation_m) == pytest.approx((3.0, 0.3))


def test_a_stage_that_walks_beyond_the_start_is_undone_and_fails_the_run(tiny_scene) -> None:
    """A start stated to be within 0.05 deg / 5 mm of the truth that is really 1 deg / 5 cm off:
    the image stage must move it farther than that, so the stage is undone and the run fails."""
    seq, _ = tiny_scene
    config = tiny_calibration_config()
    config = replace(config, schedule=replace(config.schedule, coarse_search_step_deg=0.0))  # the LM stages from T_init
    T_init = perturb_extrinsic(seq.T_cam_lidar_gt, 1.0, 0.05, np.random.default_rng(3))
    tight = StartUncertainty(0.05, 0.005)
    res = C.calibrate(seq, config, T_init, start_uncertainty=tight)
    walked = [f for f in res.findings if f.kind == FindingKind.WALKED_OFF]
    assert walked and walked[0].data["stage"] == "appearance+extrinsic" and walked[0].data["moved_deg"] > 0.55
    assert res.status == "failed" and res.verdict.exit_code == 6
    np.testing.assert_array_equal(res.T_cam_lidar, T_init)  # the stage was undone
    assert res.verdict.checks["start_rotation_deg"] == 0.05
    # with a stated uncertainty that covers the start, nothing is undone
    loose = C.calibrate(seq, config, T_init, start_uncertainty=StartUncertainty(2.0, 0.2))
    assert not any(f.kind in (FindingKind.WALKED_OFF, FindingKind.STAGE_UNDONE) for f in loose.findings)
    assert loose.verdict.checks["edge_final_px"] < loose.verdict.checks["edge_init_px"]
    assert loose.decisions["excitation"]["frames"] == list(loose.decisions["frames"])


def test_keyframes_spread_along_the_motion(tiny_scene) -> None:
    seq, _ = tiny_scene
    data = C.load_frame_data(seq, seq.T_world_lidar, C.build_proxy(seq, seq.T_world_lidar, seq.T_cam_lidar_gt,
                                                                   tiny_calibration_config().proxy_config()),
                             replace(tiny_calibration_config()))
    assert data.excitation.path_length_m > 0 and list(data.frames) == list(data.excitation.frames)


def test_calibrate_starts_reports_the_spread_and_fails_when_starts_disagree(tiny_scene) -> None:
    """Two starts on the tiny scene (3 frames: the data barely fix the extrinsic) end apart:
    the consensus carries the spread and, beyond the agreement thresholds, fails."""
    seq, _ = tiny_scene
    T_init = perturb_extrinsic(seq.T_cam_lidar_gt, 1.0, 0.05, np.random.default_rng(3))
    best, runs = M.calibrate_starts(seq, tiny_calibration_config(), T_init, 2, StartUncertainty(4.0, 0.4))
    assert len(runs) == 2 and any(np.array_equal(best.T_cam_lidar, r.T_cam_lidar) for r in runs)
    figures = best.verdict.checks["multistart"]
    d = calibration_error(runs[0].T_cam_lidar, runs[1].T_cam_lidar)
    assert figures["spread_deg"] == pytest.approx(d.rotation_deg) and figures["spread_m"] == pytest.approx(d.translation_m)
    disagree = any(f.kind == FindingKind.STARTS_DISAGREE for f in best.findings)
    assert disagree == (d.rotation_deg > 0.5 or d.translation_m > 0.1)
    assert best.status == "failed" or not disagree
    with pytest.raises(ConfigError):
        M.calibrate_starts(seq, tiny_calibration_config(), T_init, 0)


def test_beyond_basin_at_the_measured_moves() -> None:
    assert not beyond_basin(0.85, 0.286)  # the quick start's answer from its start
    assert not beyond_basin(3.0, 0.3)  # the KITTI sample's 3 deg / 0.3 m starts, all converged
    assert beyond_basin(4.0, 0.49)  # a wrong minimum of the KITTI sample from 5 deg / 0.5 m
    assert beyond_basin(3.6, 0.0) and beyond_basin(0.0, 0.36)


def test_an_answer_beyond_the_basin_is_checked_by_more_starts(tiny_scene, monkeypatch) -> None:
    """Made to count every move as beyond the basin, a run on the tiny scene calibrates from two
    more starts: the answer stays its own, the verdict is their consensus (failed when they
    disagree); with the real basin its 1 deg / 5 cm move is not beyond, and explicit multi-start
    runs never start more of their own."""
    import lsq_calib.verdict as V

    seq, _ = tiny_scene
    config = tiny_calibration_config()
    T_init = perturb_extrinsic(seq.T_cam_lidar_gt, 1.0, 0.05, np.random.default_rng(3))
    stated = StartUncertainty(2.0, 0.2)
    single = C.calibrate(seq, config, T_init, start_uncertainty=stated)
    assert "far_move_starts" not in single.timings_s and "multistart" not in single.verdict.checks
    monkeypatch.setattr(V, "BASIN_DEG", -1.0)
    monkeypatch.setattr(V, "BASIN_M", -1.0)
    checked = C.calibrate(seq, config, T_init, start_uncertainty=stated)
    figures = checked.verdict.checks["multistart"]
    assert figures["starts"] == 3 and len(figures["statuses"]) == 3 and figures["consensus"] == 0
    np.testing.assert_array_equal(checked.T_cam_lidar, single.T_cam_lidar)  # the same run, deterministic
    assert figures["apart_deg"][0] == 0.0 and max(figures["apart_deg"]) <= figures["spread_deg"] + 1e-12
    assert checked.timings_s["far_move_starts"] > 0 and checked.timings_s["total"] > checked.timings_s["far_move_starts"]
    disagree = any(f.kind == FindingKind.STARTS_DISAGREE for f in checked.findings)
    assert disagree == (figures["spread_deg"] > 0.5 or figures["spread_m"] > 0.1)
    assert checked.status == "failed" or not disagree
    off = replace(config, schedule=replace(config.schedule, far_move_starts=1))
    assert "multistart" not in C.calibrate(seq, off, T_init, start_uncertainty=stated).verdict.checks
    _, runs = M.calibrate_starts(seq, config, T_init, 2, stated)
    assert all("far_move_starts" not in r.timings_s for r in runs)


def test_terms_disagree_beyond_the_agreement_thresholds() -> None:
    from lsq_calib.verdict import AGREE_DEG, AGREE_M, terms_disagree

    assert terms_disagree(0.12, 0.012) is None  # the KITTI sample's converged answers
    worse = terms_disagree(0.29, 0.20, 100.0, "max iterations")  # the KITTI-360 excerpt (sigmas of mm)
    assert terms_disagree(0.29, 0.20, 0.2) is None  # along a direction the covariance leaves open
    assert worse is not None and worse.kind == FindingKind.TERMS_DISAGREE and worse.data["moved_m"] == 0.20
    assert terms_disagree(AGREE_DEG + 0.01, 0.0) is not None and terms_disagree(0.0, AGREE_M + 0.01) is not None
    assert judge([worse], {}).status == Status.FAILED


def test_cli_exits_6_for_a_run_that_walks_off_and_still_writes_its_files(tmp_path) -> None:
    """The tiny scene from 1 deg / 5 cm, stated to be within 0.05 deg / 5 mm: every image stage
    walks beyond that and is undone; the run is failed, exit code 6, its files written."""
    import json

    from conftest import TINY_CONFIG

    from lsq_calib.cli import main

    out = tmp_path / "walked"
    code = main(["--config", str(TINY_CONFIG), "--init", "perturb:1,0.05", "--seed", "3",
                 "--init-uncertainty", "0.05,0.005", "--out", str(out)])
    result = json.loads((out / "result.json").read_text())
    assert code == 6 and result["status"] == "failed"
    assert any("beyond its stated uncertainty" in r for r in result["verdict"]["reasons"])


def test_still_moving_beyond_two_of_its_own_sigmas_after_two_rounds() -> None:
    from lsq_calib.verdict import STILL_MOVING_SIGMAS, still_moving

    assert STILL_MOVING_SIGMAS == 2.0
    moving = still_moving(0.06, 0.015, 8.0, 6)  # the KITTI-360 excerpt without edges: 1.5 cm a round, mm sigmas
    assert moving is not None and moving.kind == FindingKind.STILL_MOVING and moving.data["sigmas"] == 8.0
    assert "max_rounds" in moving.message and judge([moving], {}).status == Status.FAILED
    assert still_moving(0.01, 0.001, 1.9, 3) is None  # within its own noise
    assert still_moving(0.5, 0.05, 50.0, 1) is None  # one round: its move is the whole move from the start
    assert still_moving(0.5, 0.05, float("inf"), 3) is None  # no covariance: a finding of its own


def test_a_run_still_moving_at_its_round_cap_fails(tiny_scene, monkeypatch) -> None:
    """The tiny scene over two rounds with tolerances no round can meet: it ends by its round cap
    (NOT_CONVERGED, with the last round's move in sigmas); it fails with STILL_MOVING exactly when
    that move exceeds the limit (0 here), and never with one round."""
    import lsq_calib.verdict as V

    seq, _ = tiny_scene
    base = tiny_calibration_config()
    config = replace(base, schedule=replace(base.schedule, max_rounds=2, tol_rotation_deg=1e-9, tol_translation_m=1e-12,
                                            far_move_starts=1))
    T_init = perturb_extrinsic(seq.T_cam_lidar_gt, 1.0, 0.05, np.random.default_rng(3))
    stated = StartUncertainty(2.0, 0.2)
    res = C.calibrate(seq, config, T_init, start_uncertainty=stated)
    (unconverged,) = [f for f in res.findings if f.kind == FindingKind.NOT_CONVERGED]
    sigmas = unconverged.data["last_round_sigmas"]
    assert np.isfinite(sigmas) and sigmas > 0 and unconverged.data["last_round_deg"] > 0
    assert any(f.kind == FindingKind.STILL_MOVING for f in res.findings) == (sigmas > V.STILL_MOVING_SIGMAS)
    monkeypatch.setattr(V, "STILL_MOVING_SIGMAS", 0.0)
    strict = C.calibrate(seq, config, T_init, start_uncertainty=stated)
    assert strict.status == "failed" and any("rounds still moved" in r for r in strict.verdict.reasons)
    one_round = replace(config, schedule=replace(config.schedule, max_rounds=1))
    assert not any(f.kind == FindingKind.STILL_MOVING
                   for f in C.calibrate(seq, one_round, T_init, start_uncertainty=stated).findings)
