"""Diagnostics (lsq_calib.diag) on the tiny synthetic scene: the cost profile and every subcommand."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import TINY_CONFIG, tiny_calibration_config

from lsq_calib.diag import AXES, cost_profile, main
from lsq_calib.errors import ConfigError
from lsq_calib.schedule import EDGE_ALIGNMENT, EXPOSURE_GAUGE, PHOTOMETRIC


@pytest.fixture(scope="module")
def cache_env(tmp_path_factory: pytest.TempPathFactory):
    """The subcommands open the scene themselves: build it into a temporary cache."""
    mp = pytest.MonkeyPatch()
    mp.setenv("LSQ_CALIB_CACHE", str(tmp_path_factory.mktemp("diag_cache")))
    yield
    mp.undo()


def test_cost_profile_is_lowest_at_the_truth_in_yaw(tiny_scene) -> None:
    seq, _ = tiny_scene
    profile = cost_profile(seq, tiny_calibration_config(), seq.T_cam_lidar_gt, centre="ground truth",
                           axes=("ry", "tz"), n_steps=1, step_deg=1.0, step_m=0.05, refit_iterations=1)
    assert [(p.axis, p.offset) for p in profile.points] == [
        ("ry", -1.0), ("ry", 0.0), ("ry", 1.0), ("tz", -0.05), ("tz", 0.0), ("tz", 0.05)]
    assert set(profile.terms) == {PHOTOMETRIC, EXPOSURE_GAUGE, EDGE_ALIGNMENT}
    assert profile.level_scale == 1.0 and profile.n_residuals > 0
    for p in profile.points:
        assert np.isfinite(p.cost_held) and p.cost_refit is not None and np.isfinite(p.cost_refit)
        assert set(p.terms_held) == set(profile.terms)
        # the refit starts from least-squares colours and only takes steps that lower the cost
        assert p.cost_refit <= p.cost_held + 1e-9
    # the centre is the same point on every axis
    centre = [p for p in profile.points if p.offset == 0.0]
    assert centre[0].cost_held == pytest.approx(centre[1].cost_held, rel=1e-12)
    # 1 degree of yaw is far outside the basin's floor on this scene
    assert profile.minima()["ry"] == 0.0
    text = profile.table()
    assert "lowest cost at" in text and "ry" in text
    data = profile.to_dict()
    json.dumps(data)
    assert len(data["points"]) == 6 and np.allclose(data["T_centre"], seq.T_cam_lidar_gt)


def test_cost_profile_without_refit_and_bad_arguments(tiny_scene) -> None:
    seq, _ = tiny_scene
    with pytest.raises(ConfigError, match="axes"):
        cost_profile(seq, tiny_calibration_config(), seq.T_cam_lidar_gt, axes=("yaw",))
    with pytest.raises(ConfigError, match="n_steps"):
        cost_profile(seq, tiny_calibration_config(), seq.T_cam_lidar_gt, n_steps=0)
    assert AXES == ("tx", "ty", "tz", "rx", "ry", "rz")


def test_subcommands_write_their_files(cache_env: None, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    common = ["--config", str(TINY_CONFIG)]
    out = tmp_path / "profile"
    assert main(["cost-profile", *common, "--axes", "rz", "--steps", "1", "--refit-iterations", "-1",
                 "--out", str(out)]) == 0
    data = json.loads((out / "cost_profile.json").read_text())
    assert [p["offset"] for p in data["points"]] == [-0.5, 0.0, 0.5]
    assert all(p["cost_refit"] is None for p in data["points"])
    assert "lowest cost at: rz" in capsys.readouterr().out

    assert main(["overlay", *common, "--frame", "1", "--out", str(tmp_path / "overlay")]) == 0
    assert (tmp_path / "overlay" / "overlay_frame1.png").is_file()
    assert (tmp_path / "overlay" / "image_frame1.png").is_file()

    assert main(["render", *common, "--out", str(tmp_path / "render")]) == 0
    assert (tmp_path / "render" / "render_frame0.png").is_file()

    od = tmp_path / "odometry"
    assert main(["odometry-overlay", *common, "--out", str(od)]) == 0
    for name in ("odometry_map_frame0.png", "odometry_single_scan_frame0.png", "odometry_map_no_motion_frame0.png",
                 "odometry_crops_frame0.png", "odometry_map_bev.png", "odometry_poses.npz", "odometry_config.json"):
        assert (od / name).is_file(), name
    assert "path length" in capsys.readouterr().out


def test_errors_map_to_exit_codes(cache_env: None, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["--help"]) == 0
    assert main([]) == 3  # a subcommand is required
    assert main(["no-such-command"]) == 3
    common = ["--config", str(TINY_CONFIG), "--out", str(tmp_path)]
    assert main(["overlay", *common, "--frame", "7"]) == 3
    assert "out of range" in capsys.readouterr().err
    assert main(["cost-profile", *common, "--axes", "yaw"]) == 3
    assert main(["overlay", *common, "--extrinsic", str(tmp_path / "missing.txt")]) == 3
