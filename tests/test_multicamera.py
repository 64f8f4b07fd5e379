"""Several cameras around one LiDAR: names, the camera-to-camera transform and its covariance,
and a tiny two-camera run end to end."""
from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from lsq_calib.app import camera_names
from lsq_calib.cli import main as cli_main
from lsq_calib.errors import ConfigError
from lsq_calib.geometry import se3_exp, se3_inverse, se3_log
from lsq_calib.multicamera import relative_pose


def test_camera_names() -> None:
    assert camera_names("cam2, cam3") == ["cam2", "cam3"]
    with pytest.raises(ConfigError, match="twice"):
        camera_names("cam2,cam2")
    with pytest.raises(ConfigError, match="empty"):
        camera_names("cam2,")


def test_cli_refuses_an_unknown_or_repeated_camera(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["--camera", "cam2,cam9"]) == 3
    assert "unknown camera 'cam9'" in capsys.readouterr().err
    assert cli_main(["--camera", "cam3,cam3"]) == 3
    assert "names a camera twice" in capsys.readouterr().err


def test_relative_pose_and_its_covariance_match_monte_carlo(rng: np.random.Generator) -> None:
    """T_b_a = T_b @ inv(T_a); its covariance, for independent left perturbations of the two
    extrinsics, agrees with the scatter of sampled relative poses."""
    T_a = se3_exp(np.array([0.27, 0.06, -0.07, 1.2, -1.2, 1.2]))
    T_b = se3_exp(np.array([0.54, 0.0, 0.0, 0.0, 0.0, 0.0])) @ T_a
    cov_a = np.diag([4e-4, 1e-4, 9e-4, 1e-6, 4e-6, 2e-6])
    cov_b = np.diag([1e-4, 4e-4, 1e-4, 3e-6, 1e-6, 1e-6])
    ra = SimpleNamespace(T_cam_lidar=T_a, covariance=cov_a)
    rb = SimpleNamespace(T_cam_lidar=T_b, covariance=cov_b)
    out = relative_pose(ra, rb, gt_a=T_a, gt_b=T_b)
    T_b_a = np.asarray(out["T_b_a"]["matrix"])
    np.testing.assert_allclose(T_b_a, T_b @ se3_inverse(T_a), atol=1e-12)
    assert out["baseline_m"] == pytest.approx(0.54) and out["known"]["translation_m"] == pytest.approx(0.0, abs=1e-12)
    xs = []
    for _ in range(4000):
        Ta = se3_exp(rng.multivariate_normal(np.zeros(6), cov_a)) @ T_a
        Tb = se3_exp(rng.multivariate_normal(np.zeros(6), cov_b)) @ T_b
        xs.append(se3_log(Tb @ se3_inverse(Ta) @ se3_inverse(T_b_a)))
    sampled = np.cov(np.array(xs).T)
    np.testing.assert_allclose(np.sqrt(np.diag(out["covariance"])), np.sqrt(np.diag(sampled)), rtol=0.06)


def test_a_two_camera_rig_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The tiny scene seen by KITTI's cam2 and cam3: one result folder per camera, rig.json with
    the cam3-from-cam2 transform next to the known one (0.53 m to the right), the exit code of
    the worse camera (seconds)."""
    monkeypatch.setenv("LSQ_CALIB_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "rig"
    code = cli_main(["--config", "data/tiny_synthetic.yaml", "--camera", "cam2,cam3", "--init", "perturb:1,0.1",
                     "--out", str(out)])
    rig = json.loads((out / "rig.json").read_text())
    assert list(rig["cameras"]) == ["cam2", "cam3"]
    statuses = []
    for camera in ("cam2", "cam3"):
        result = json.loads((out / camera / "result.json").read_text())
        statuses.append(result["status"])
        assert rig["cameras"][camera]["status"] == result["status"]
        np.testing.assert_allclose(rig["cameras"][camera]["T_cam_lidar"]["matrix"], result["T_cam_lidar"]["matrix"])
    (pair,) = rig["pairs"]
    assert (pair["a"], pair["b"]) == ("cam2", "cam3")
    known = np.asarray(pair["known"]["T_b_a"]["matrix"])
    assert pair["known"]["baseline_m"] == pytest.approx(0.5327, abs=1e-3) and known[0, 3] < -0.5  # cam3 sees from the right
    worst = max(statuses, key=["calibrated", "poorly_constrained", "failed"].index)
    assert code == {"calibrated": 0, "poorly_constrained": 4, "failed": 6}[worst]
