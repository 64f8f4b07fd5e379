"""``check``: the verdict rule, the Mahalanobis distance, the short schedule, the command line on
the tiny scene (seconds), and the three cases of issue 21 on the synthetic scenes (slow)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import TINY_CONFIG, tiny_calibration_config

from lsq_calib.cli import main
from lsq_calib.config import CalibrationConfig
from lsq_calib.errors import ConfigError
from lsq_calib.fleet import (
    CANNOT_TELL,
    CONSISTENT,
    DRIFTED,
    CheckConfig,
    change_between,
    check,
    judge_change,
    mahalanobis,
)
from lsq_calib.fleet.drift import EXIT_CODES, check_calibration_config, check_frames
from lsq_calib.geometry import se3_exp, se3_inverse, se3_log
from lsq_calib.metrics import perturb_extrinsic

SIGMA = np.r_[0.01, 0.01, 0.02, np.radians([0.05, 0.05, 0.1])]
COV = np.diag(SIGMA**2)
T_REF = se3_exp(np.array([0.1, -0.2, 0.3, 0.2, -0.1, 1.4]))


def moved(xi: np.ndarray) -> np.ndarray:
    return se3_exp(np.asarray(xi, float)) @ T_REF


# ------------------------------------------------------------------------------ the rule
def test_mahalanobis_and_change() -> None:
    rng = np.random.default_rng(0)
    A = rng.standard_normal((6, 6))
    C = A @ A.T + 0.1 * np.eye(6)
    xi = rng.standard_normal(6)
    assert mahalanobis(xi, C) == pytest.approx(math.sqrt(xi @ np.linalg.solve(C, xi)))
    assert mahalanobis(xi, np.full((6, 6), np.nan)) == math.inf
    assert mahalanobis(xi, -np.eye(6)) == math.inf
    xi = np.r_[0.03, -0.01, 0.02, np.radians([0.3, 0.0, -0.2])]
    c = change_between(moved(xi), T_REF, COV)
    np.testing.assert_allclose(c.xi, xi, atol=1e-12)
    np.testing.assert_allclose(c.sigmas, np.linalg.norm(xi / SIGMA))
    assert c.rotation_deg == pytest.approx(math.degrees(np.linalg.norm(xi[3:])))


def test_threshold_is_the_chi_quantile() -> None:
    assert CheckConfig().threshold_sigmas == pytest.approx(4.7395, abs=1e-3)  # sqrt(chi2_6(0.999))
    assert CheckConfig(significance=0.05).threshold_sigmas == pytest.approx(math.sqrt(12.5916), abs=1e-3)
    with pytest.raises(ConfigError):
        CheckConfig(frames=1)


@pytest.mark.parametrize("xi, cov_scale, status, verdict, words", [
    (np.r_[0.005, 0, 0, 0, np.radians(0.05), 0], 1.0, "calibrated", CONSISTENT, "within the noise"),
    (np.r_[0.05, 0, 0, 0, np.radians(0.5), 0], 1.0, "calibrated", DRIFTED, "beyond the tolerance"),
    # 3 cm is beyond the tolerance, but only 3 sigma: not a drift the data can show
    (np.r_[0.03, 0, 0, 0, 0, 0], 1.0, "calibrated", CONSISTENT, "within the noise"),
    # 0.15 deg at sigma 0.005 deg is 30 sigma, but below the 0.2 deg / 2 cm tolerance
    (np.r_[0, 0, 0, 0, np.radians(0.15), 0], 0.01, "calibrated", CONSISTENT, "significant"),
    (np.r_[0.05, 0, 0, 0, np.radians(0.5), 0], 1.0, "poorly_constrained", CANNOT_TELL, "poorly constrained"),
    (np.zeros(6), 1.0, "failed", CANNOT_TELL, "failed"),
])
def test_verdict_rule(xi, cov_scale, status, verdict, words) -> None:
    cov = COV * cov_scale
    change = change_between(moved(xi), T_REF, cov)
    got, reasons = judge_change(change, cov, status, ("a reason",), CheckConfig())
    assert got == verdict and any(words in r for r in reasons), reasons
    if status != "calibrated":
        assert any("a reason" in r for r in reasons)


def test_a_failed_fit_also_names_the_unobserved_directions() -> None:
    change = change_between(T_REF, T_REF, COV)
    verdict, reasons = judge_change(change, COV, "failed", ("walked off",), CheckConfig(), ("rho_x unobserved",))
    assert verdict == CANNOT_TELL and reasons == ("the short fit failed: walked off",
                                                  "the drive leaves a direction poorly constrained: rho_x unobserved")


def test_no_covariance_cannot_tell() -> None:
    change = change_between(moved(np.r_[0.05, 0, 0, 0, 0.01, 0]), T_REF, np.full((6, 6), np.nan))
    verdict, reasons = judge_change(change, np.full((6, 6), np.nan), "calibrated", (), CheckConfig())
    assert verdict == CANNOT_TELL and "covariance" in reasons[0]


def test_short_schedule_and_frames(tiny_scene) -> None:
    short = check_calibration_config(CalibrationConfig(), CheckConfig(frames=6, max_rounds=2), 5)
    s = short.schedule
    assert (s.pyramid_scales, s.max_rounds, s.max_frames, s.coarse_search_step_deg, s.far_move_starts) == (
        (1.0,), 2, 5, 0.0, 1)
    assert short.image == CalibrationConfig().image  # only the schedule is cut
    seq, _ = tiny_scene
    assert list(check_frames(seq, CheckConfig(frames=6)).frame_ids) == [0, 1, 2]
    assert list(check_frames(seq, CheckConfig(frames=2)).frame_ids) == [0, 2]


# ------------------------------------------------------------------------------ library and command line
def test_check_without_poses_or_with_a_bad_matrix_is_an_error(tiny_scene) -> None:
    from dataclasses import replace

    seq, _ = tiny_scene
    with pytest.raises(ConfigError, match="no LiDAR poses"):
        check(replace(seq, T_world_lidar=None), seq.T_cam_lidar_gt)
    with pytest.raises(ConfigError, match="4x4"):
        check(seq, np.eye(3))


def test_a_fit_that_cannot_run_cannot_tell(tiny_scene) -> None:
    seq, _ = tiny_scene
    behind = se3_exp(np.r_[0, 0, -1000.0, 0, 0, 0]) @ seq.T_cam_lidar_gt  # every point lies behind the camera
    result = check(seq, behind, calibration=tiny_calibration_config())
    assert result.verdict == CANNOT_TELL and result.change is None and "could not run" in result.reasons[0]
    assert "DegenerateError" in result.error and result.exit_code == EXIT_CODES[CANNOT_TELL]


@pytest.fixture
def synthetic_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LSQ_CALIB_CACHE", str(tmp_path_factory.getbasetemp() / "check_cache"))


def test_command_line_on_the_tiny_scene(synthetic_cache, tiny_scene, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    seq, _ = tiny_scene
    T_service = perturb_extrinsic(seq.T_cam_lidar_gt, 0.3, 0.03, np.random.default_rng(4))
    (tmp_path / "in_service.json").write_text(json.dumps({"T_cam_lidar": T_service.tolist()}))
    out = tmp_path / "out"
    code = main(["check", "--extrinsic", str(tmp_path / "in_service.json"), "--config", str(TINY_CONFIG),
                 "--out", str(out), "--check-frames", "3"])
    printed = capsys.readouterr().out
    data = json.loads((out / "check.json").read_text())
    assert code == EXIT_CODES[data["verdict"]] and printed.split(None, 1)[1].startswith(data["verdict"])
    assert data["frame_ids"] == [0, 1, 2] and data["reasons"]
    fit = data["fit"]
    assert fit["decisions"]["pyramid_scales"] == [1.0] and {s["level"] for s in fit["stages"]} == {1.0}
    np.testing.assert_allclose(data["T_cam_lidar_in_service"], T_service, atol=1e-12)
    # the change and its statistic, recomputed from the fit's own extrinsic and covariance
    T_fit = np.array(data["T_cam_lidar_fit"])
    np.testing.assert_allclose(data["change"]["xi"], se3_log(T_fit @ se3_inverse(T_service)), atol=1e-9)
    cov = np.array(fit["covariance"]["matrix"], dtype=float)  # null (undetermined) reads as NaN
    expected = change_between(T_fit, T_service, cov).sigmas
    assert (data["mahalanobis_sigmas"] is None and expected == math.inf) or \
        data["mahalanobis_sigmas"] == pytest.approx(expected)


def test_command_line_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "--extrinsic", str(tmp_path / "missing.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.json: extrinsic file not found" in err[0]
    (tmp_path / "T.txt").write_text(" ".join(str(v) for v in np.eye(4).ravel()))
    assert main(["check", "--extrinsic", str(tmp_path / "T.txt"), "--tolerance", "x"]) == 3
    assert main(["check"]) == 3  # --extrinsic is required


# ------------------------------------------------------------------------------ issue 21 (slow)
@pytest.fixture(scope="module")
def default_scene():
    from lsq_calib.datasets.synthetic import load_synthetic

    return load_synthetic()


@pytest.mark.slow
def test_true_extrinsic_is_consistent(default_scene) -> None:
    result = check(default_scene, default_scene.T_cam_lidar_gt)
    assert result.verdict == CONSISTENT, result.reasons
    assert result.mahalanobis < result.threshold_sigmas


@pytest.mark.slow
def test_moved_extrinsic_drifted_and_the_change_recovered(default_scene) -> None:
    T_gt = default_scene.T_cam_lidar_gt
    T_service = perturb_extrinsic(T_gt, 0.5, 0.05, np.random.default_rng(1))  # exactly 0.5 deg / 5 cm off
    result = check(default_scene, T_service)
    assert result.verdict == DRIFTED, result.reasons
    assert result.change is not None
    true_change = se3_log(T_gt @ se3_inverse(T_service))
    sigma = np.sqrt(np.diag(result.covariance))
    assert np.all(np.abs(result.change.xi - true_change) <= 2 * sigma), (result.change.xi - true_change) / sigma


@pytest.mark.slow
def test_degenerate_straight_drive_cannot_tell() -> None:
    from lsq_calib.datasets.synthetic import PRESETS, load_synthetic

    seq = load_synthetic(PRESETS["degenerate_straight"])
    result = check(seq, seq.T_cam_lidar_gt)
    assert result.verdict == CANNOT_TELL and result.reasons
    assert any("poorly constrained" in r for r in result.reasons), result.reasons  # the road leaves it unobserved
