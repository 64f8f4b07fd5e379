"""The command line called in-process on a tiny synthetic scene: exit codes, files, no overwrite."""
from __future__ import annotations

import contextlib
import io
import json
import shlex
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import lsq_calib.calibrate as calibrate_module
from lsq_calib.ablations import ABLATIONS
from lsq_calib.cli import build_parser, main, run_config_from_args
from lsq_calib.config import CalibrationConfig
from lsq_calib.covariance import eigen_report
from lsq_calib.datasets.io import read_image, read_key_value_file
from lsq_calib.errors import DegenerateError, DivergedError
from lsq_calib.findings import FLAGGING_KINDS, Finding, FindingKind
from lsq_calib.geometry import se3_inverse
from lsq_calib.report import quaternion_xyzw_to_rotation, rpy_deg_to_rotation
from lsq_calib.verdict import FAILING_KINDS, judge

DATA = Path(__file__).resolve().parents[1] / "data"
TINY = DATA / "tiny_synthetic.yaml"
START = ["--config", str(TINY), "--init", "perturb:2,0.2", "--seed", "1"]
FILES = {"result.json", "calib_kitti.txt", "ros2_static_transform.txt", "config.json", "run.json",
         "poses_T_world_lidar.txt", "convergence.png", "proxy_render_000000.png", "cloud_coloured.ply"}


@pytest.fixture(scope="module")
def cache_env(tmp_path_factory: pytest.TempPathFactory) -> None:
    mp = pytest.MonkeyPatch()
    mp.setenv("LSQ_CALIB_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))
    yield
    mp.undo()


@pytest.fixture(autouse=True)
def _cache(cache_env: None) -> None:
    pass


@pytest.fixture(scope="module")
def tiny_run(cache_env: None, tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path, str, str]:
    """One CLI run on the tiny scene from a 2 deg / 0.2 m start: (exit code, folder, stdout, stderr)."""
    out = tmp_path_factory.mktemp("tiny") / "run"
    # capsys is function-scoped: capture by hand
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(START + ["--out", str(out)])
    return code, out, stdout.getvalue(), stderr.getvalue()


def test_help_explains_options_with_units(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps at the terminal width
    for word in ("--dataset", "--frames", "--init", "--ablation", "no-dense-depth", "rendered-photometric",
                 "degrees", "metres", "exit codes", "poorly constrained", "unobserved", "eval"):
        assert word in text, word


def test_run_writes_every_result_file(tiny_run) -> None:
    code, out, stdout, stderr = tiny_run
    # 3 frames, one round per level: the data barely fix the extrinsic, and whether the verdict
    # flags or fails the run depends on the solver; the exit code must say which (0, or 4 / 6
    # with a one-line message after the files are written)
    run = json.loads((out / "run.json").read_text())
    result = json.loads((out / "result.json").read_text())
    flagged = run["poorly_constrained"]
    kinds = {f["kind"] for f in run["findings"]}
    assert bool(flagged) == bool(kinds & {k.value for k in FLAGGING_KINDS})
    assert run["warnings"] == [f["message"] for f in run["findings"]] and "contour_window_px" in run["decisions"]
    messages = [line for line in stderr.splitlines() if line.startswith("lsq-calib: error")]
    assert code == {"calibrated": 0, "poorly_constrained": 4, "failed": 6}[result["status"]]
    if code:
        assert len(messages) == 1 and result["verdict"]["reasons"][0][:40] in messages[0], stderr
    else:
        assert not messages, stderr
    names = {p.name for p in out.iterdir()}
    assert FILES <= names, FILES - names
    for tag in ("overlay_init_", "overlay_final_", "edges_"):
        assert sum(n.startswith(tag) for n in names) == 3, tag  # three frames spread over the sequence
    for name in names:
        if name.endswith(".json"):
            json.loads((out / name).read_text())  # strict JSON (no NaN)
        if name.endswith(".png"):
            assert read_image(out / name).ndim == 3
    overlay = read_image(out / "overlay_final_000001.png")
    assert overlay.shape == (94, 310, 3)
    assert read_image(out / "edges_000001.png").shape[0] > 2 * 94  # before above after, with labels
    assert read_image(out / "proxy_render_000000.png").shape[0] > 3 * 94  # image, colour, depth
    assert np.loadtxt(out / "poses_T_world_lidar.txt").shape == (3, 12)
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(out / "cloud_coloured.ply"))
    assert len(cloud.points) > 1000 and cloud.has_colors()
    assert np.asarray(cloud.colors).std() > 0.02  # coloured from the images, not one grey
    # the summary table
    for words in ("T_cam_lidar", "T_lidar_cam", "1-sigma", "error vs ground truth", "E_r 2.000 ->", "converged", "time"):
        assert words in stdout, words
    assert "no --dataset given: running on the built-in synthetic street scene" in stderr
    assert "Traceback" not in stderr


def test_a_run_without_a_terminal_prints_one_plain_line_per_step(tiny_run) -> None:
    """stderr is not a terminal here (as in a CI log or under nohup): no bars, but each stage of
    the calibration and of the pictures is one plain line, and nothing else of the log."""
    _, _, _, stderr = tiny_run
    steps = [line for line in stderr.splitlines() if line.startswith("INFO lsq_calib.progress: ")]
    assert any(line.startswith("INFO lsq_calib.progress: calibration: ") for line in steps), stderr
    assert any(line.startswith("INFO lsq_calib.progress: pictures: ") for line in steps), stderr
    assert "\r" not in stderr and "INFO lsq_calib.pipeline" not in stderr


def test_result_json_content(tiny_run) -> None:
    _, out, _, _ = tiny_run
    data = json.loads((out / "result.json").read_text())
    for key in ("T_cam_lidar", "T_lidar_cam", "covariance", "eigen", "warnings", "findings", "decisions",
                "pose_source", "stages", "timings_s", "config", "errors_vs_ground_truth", "converged", "run"):
        assert key in data, key
    T = np.asarray(data["T_cam_lidar"]["matrix"])
    T_inv = np.asarray(data["T_lidar_cam"]["matrix"])
    np.testing.assert_allclose(T @ T_inv, np.eye(4), atol=1e-9)
    for d in (data["T_cam_lidar"], data["T_lidar_cam"]):
        M = np.asarray(d["matrix"])
        rebuilt = np.eye(4)
        rebuilt[:3, :3] = quaternion_xyzw_to_rotation(d["quaternion_xyzw"])
        rebuilt[:3, 3] = d["translation_m"]
        np.testing.assert_allclose(rebuilt, M, atol=1e-9)
        rpy = [d["rpy_deg"][k] for k in ("roll", "pitch", "yaw")]
        np.testing.assert_allclose(rpy_deg_to_rotation(rpy), M[:3, :3], atol=1e-9)
    assert data["covariance"]["order"].startswith("rho_x, rho_y, rho_z [m], phi_x, phi_y, phi_z [rad]")
    assert np.asarray(data["covariance"]["matrix"], dtype=float).shape == (6, 6)  # null -> nan
    errors = data["errors_vs_ground_truth"]
    assert errors["init"]["E_r_deg"] == pytest.approx(2.0, abs=1e-6)
    assert errors["init"]["E_t_m"] == pytest.approx(0.2, abs=1e-9)
    assert errors["final"]["E_r_deg"] >= 0
    assert [s["stage"] for s in data["stages"]] == ["geometry", "appearance+extrinsic"]  # 1 level x 1 round
    for s in data["stages"]:
        assert s["cost_history"][0] == pytest.approx(s["initial_cost"]) and s["cost_history"][-1] == pytest.approx(s["final_cost"])
    assert "synthetic" in data["pose_source"]
    # the config asked for: the --config file's calibration section, and --seed; what the run
    # decided is apart from it
    cal = data["config"]
    assert cal["schedule"]["pyramid_scales"] == [1.0] and cal["schedule"]["max_rounds"] == 1
    assert cal["map"]["voxel_size_m"] == 0.3 and cal["image"]["min_views"] == 2 and cal["seed"] == 1
    assert data["decisions"]["pyramid_scales"] == [1.0] and "contour_window_px" in data["decisions"]
    assert data["warnings"] == [f["message"] for f in data["findings"]]
    assert all(set(f) == {"kind", "message", "data"} and f["kind"] in {k.value for k in FindingKind}
               for f in data["findings"])
    run = data["run"]
    assert run["init_source"].startswith("ground truth perturbed by 2 deg") and len(run["frame_ids"]) == 3
    assert set(run["edge_alignment_px"]) == {"init", "final"}
    config = json.loads((out / "config.json").read_text())
    assert config["synthetic"]["n_frames"] == 3 and config["calibration"]["map"]["voxel_size_m"] == 0.3


def test_kitti_line_and_ros_command_match_the_result(tiny_run) -> None:
    _, out, _, _ = tiny_run
    data = json.loads((out / "result.json").read_text())
    T_cam_lidar = np.asarray(data["T_cam_lidar"]["matrix"])
    tr = read_key_value_file(out / "calib_kitti.txt")["Tr"].reshape(3, 4)
    np.testing.assert_allclose(tr, T_cam_lidar[:3, :], atol=1e-10)
    words = shlex.split((out / "ros2_static_transform.txt").read_text())
    assert words[:4] == ["ros2", "run", "tf2_ros", "static_transform_publisher"]
    flags = dict(zip(words[4::2], words[5::2]))
    assert flags["--frame-id"] == "lidar" and flags["--child-frame-id"] == "camera"
    T_pub = np.eye(4)
    T_pub[:3, :3] = quaternion_xyzw_to_rotation([float(flags[k]) for k in ("--qx", "--qy", "--qz", "--qw")])
    T_pub[:3, 3] = [float(flags[k]) for k in ("--x", "--y", "--z")]
    # tf publishes the child (camera) pose in the parent (lidar) frame: T_lidar_cam
    np.testing.assert_allclose(T_pub, se3_inverse(T_cam_lidar), atol=1e-9)
    np.testing.assert_allclose(T_pub @ T_cam_lidar, np.eye(4), atol=1e-9)


def _config(*argv: str):
    return run_config_from_args(build_parser().parse_args(list(argv)))


def test_ablation_names_map_to_the_config() -> None:
    switches_off = [name for name in ABLATIONS if name.startswith("no-")]
    cal = _config("--ablation", ",".join(switches_off)).calibration
    assert not (cal.schedule.decoupled or cal.depth.dense or cal.depth.soft_mask or cal.image.edges
                or cal.schedule.coarse_search_step_deg)
    assert _config().calibration == CalibrationConfig() == _config("--ablation", "full").calibration
    assert _config("--ablation", "no-dense-depth").calibration.depth.soft_mask is True
    assert _config("--ablation", "rendered-photometric").calibration.experimental.rendered_photometric is True
    # on top of the --config file, and --seed wins over its calibration.seed
    cal = _config("--config", str(TINY), "--ablation", "no-edges", "--seed", "7").calibration
    assert cal.schedule.max_rounds == 1 and cal.image.edges is False and cal.image.min_views == 2 and cal.seed == 7


class _Stop(Exception):
    pass


def _stub_calibrate(monkeypatch: pytest.MonkeyPatch, exc: Exception) -> list:
    seen = []

    def fake(sequence, config, T_init, progress=None, **kwargs):
        seen.append(config)
        raise exc

    monkeypatch.setattr(calibrate_module, "calibrate", fake)
    return seen


def test_ablation_option_reaches_calibrate_and_degenerate_exits_4(tmp_path: Path, monkeypatch, capsys) -> None:
    seen = _stub_calibrate(monkeypatch, DegenerateError("only 12 Gaussians are seen in 2 frames"))
    code = main(START + ["--ablation", "no-dense-depth,no-edges", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 4
    assert seen[0].depth.dense is False and seen[0].image.edges is False and seen[0].schedule.decoupled is True
    assert seen[0].schedule.max_rounds == 1  # the --config file's calibration section still applies
    lines = [line for line in err.strip().splitlines()
             if not line.startswith(("lsq-calib: no --dataset", "INFO lsq_calib.progress"))]
    assert lines == ["lsq-calib: error: only 12 Gaussians are seen in 2 frames"]
    assert "only 12 Gaussians" in json.loads((tmp_path / "o" / "run.json").read_text())["error"]
    # -v shows the log
    code = main(START + ["-v", "--out", str(tmp_path / "o2")])
    err = capsys.readouterr().err
    assert code == 4 and "INFO lsq_calib.pipeline" in err


def test_unknown_ablation_is_a_bad_option(tmp_path: Path, capsys) -> None:
    assert main(START + ["--ablation", "no-magic", "--out", str(tmp_path / "o")]) == 3
    err = capsys.readouterr().err
    assert "no-magic" in err and "no-soft-mask" in err and not (tmp_path / "o").exists()
    assert main(START + ["--ablation", "no-reprojection", "--out", str(tmp_path / "o")]) == 3
    err = capsys.readouterr().err
    assert "'no-reprojection' was removed: the reprojection term was removed" in err and not (tmp_path / "o").exists()


def test_usage_errors_are_bad_options(capsys) -> None:
    assert main(["--seed", "many"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("lsq-calib: error: argument --seed")


def test_diverged_exits_5(tmp_path: Path, monkeypatch, capsys) -> None:
    _stub_calibrate(monkeypatch, DivergedError("the appearance stage produced non-finite values"))
    assert main(START + ["--out", str(tmp_path / "o")]) == 5
    err = capsys.readouterr().err
    assert "lsq-calib: error: the appearance stage produced non-finite values" in err and "Traceback" not in err


def test_poorly_constrained_direction_writes_files_then_exits_4(tmp_path: Path, monkeypatch, capsys) -> None:
    real = calibrate_module.calibrate

    def flagged(sequence, config, T_init, progress=None, **kwargs):
        result = real(sequence, config, T_init, progress, **kwargs)
        cov = np.diag([1e-6, 1e-6, 0.04, 1e-8, 1e-8, 1e-8])  # rho_z: 20 cm
        report = eigen_report(cov)
        flagged = tuple(Finding(FindingKind.POORLY_CONSTRAINED, text, {"directions": list(report.poorly_constrained)})
                        for text in report.warnings)
        # those of the replaced covariance go, and so do failing ones (the tiny scene's 3 frames may fail it)
        kept = tuple(f for f in result.findings if f.kind not in FLAGGING_KINDS | FAILING_KINDS)
        return replace(result, covariance=cov, eigen=report, findings=kept + flagged, verdict=judge(kept + flagged, {}),
                       std_translation_m=report.std[:3], std_rotation_deg=report.std[3:])

    monkeypatch.setattr(calibrate_module, "calibrate", flagged)
    out = tmp_path / "o"
    code = main(START + ["--out", str(out)])
    captured = capsys.readouterr()
    assert code == 4
    names = {p.name for p in out.iterdir()}
    assert FILES <= names
    message = [line for line in captured.err.splitlines() if line.startswith("lsq-calib: error")]
    assert len(message) == 1 and "rho_z" in message[0] and str(out) in message[0]
    data = json.loads((out / "result.json").read_text())
    assert data["covariance"]["std_translation_m"]["z"] == pytest.approx(0.2)
    assert data["eigen"]["poorly_constrained"] == [0]
    run = json.loads((out / "run.json").read_text())
    assert run["poorly_constrained"] is not None and "poorly_constrained" in [f["kind"] for f in run["findings"]]
    assert "T_cam_lidar" in captured.out  # the summary is printed before the message


def test_existing_result_folder_is_not_overwritten(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    out.mkdir()
    keep = out / "mine.txt"
    keep.write_text("precious")
    code = main(["--config", str(TINY), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert "result folder exists and is not empty" in err and "--force" in err
    assert [p.name for p in out.iterdir()] == ["mine.txt"] and keep.read_text() == "precious"


def test_force_writes_into_an_existing_folder_and_a_clean_result_exits_0(tmp_path: Path, monkeypatch, capsys) -> None:
    real = calibrate_module.calibrate

    def well_constrained(sequence, config, T_init, progress=None, **kwargs):
        result = real(sequence, config, T_init, progress, **kwargs)
        cov = np.diag([1e-6, 1e-6, 1e-6, 1e-8, 1e-8, 1e-8])  # 1 mm, 0.006 deg
        report = eigen_report(cov)
        clean = tuple(f for f in result.findings if f.kind not in FLAGGING_KINDS | FAILING_KINDS)
        return replace(result, covariance=cov, eigen=report, std_translation_m=report.std[:3],
                       std_rotation_deg=report.std[3:], findings=clean, verdict=judge(clean, {}))

    monkeypatch.setattr(calibrate_module, "calibrate", well_constrained)
    out = tmp_path / "run"
    out.mkdir()
    (out / "mine.txt").write_text("precious")
    (out / "result.json").write_text("old")
    assert main(START + ["--out", str(out), "--force"]) == 0, capsys.readouterr().err
    assert FILES <= {p.name for p in out.iterdir()}
    assert (out / "mine.txt").read_text() == "precious"
    assert "T_cam_lidar" in json.loads((out / "result.json").read_text())


def test_eval_subcommand_dispatches(monkeypatch, capsys) -> None:
    calls = []
    fake = type(sys)("lsq_calib.eval")
    fake.main = lambda argv: calls.append(argv) or 7
    monkeypatch.setitem(sys.modules, "lsq_calib.eval", fake)
    assert main(["eval", "--dataset", "synthetic", "-K", "2"]) == 7
    assert calls == [["--dataset", "synthetic", "-K", "2"]]
    monkeypatch.setitem(sys.modules, "lsq_calib.eval", None)  # as if the module were missing
    assert main(["eval", "--help"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "lsq_calib.eval" in err


def test_missing_kitti_root_is_one_line_error(tmp_path: Path, capsys) -> None:
    code = main(["--dataset", "kitti", "--seq", "5", "--root", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "nowhere" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "argv, code, words",
    [
        (["--init", "perturb:two,0.2"], 3, ["perturb:DEG,M"]),
        (["--init", "no/such/file.yaml"], 3, ["neither a known mode"]),
        (["--frames", "a:b"], 3, ["frame selection"]),
        (["--dataset", "folder"], 3, ["needs path"]),
    ],
)
def test_bad_options_give_message_and_exit_code(argv, code, words, tmp_path: Path, capsys) -> None:
    dataset = [] if "--dataset" in argv else ["--config", str(TINY)]
    got = main(argv + dataset + ["--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert got == code, err
    for w in words:
        assert w in err
    assert "Traceback" not in err


def test_bad_config_file_names_the_file(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("synthetic:\n  n_framez: 3\n")
    assert main(["--config", str(bad), "--out", str(tmp_path / "o")]) == 3
    assert "n_framez" in capsys.readouterr().err
    bad.write_text("calibration:\n  schedule: {max_roundz: 3}\n")
    assert main(["--config", str(bad), "--out", str(tmp_path / "o")]) == 3
    assert "max_roundz" in capsys.readouterr().err
    bad.write_text("calibration:\n  max_rounds: 3\n")  # a flat field of an earlier version
    assert main(["--config", str(bad), "--out", str(tmp_path / "o")]) == 3
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "calibration.max_rounds is now calibration.schedule.max_rounds" in err
    bad.write_text("calibration:\n  map: {voxel_size_m: .nan}\n")
    assert main(["--config", str(bad), "--out", str(tmp_path / "o")]) == 3
    assert "bad.yaml: calibration.map.voxel_size_m must be a finite number" in capsys.readouterr().err
    bad.write_text("nonsense_section: {}\n")
    assert main(["--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "bad.yaml" in capsys.readouterr().err


def test_config_file_sections_reach_the_calibration_config(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("calibration:\n  schedule: {max_frames: 4}\n  map:\n    voxel_size_m: 0.2\n"
                    "  covariance: {method: plain}\nodometry: {}\nsynthetic: {n_frames: 5}\n")
    config = _config("--config", str(path), "--synthetic", "dynamic")
    cal = config.calibration
    assert cal.schedule.max_frames == 4 and cal.map.voxel_size_m == 0.2 and cal.covariance.method == "plain"
    assert cal.proxy_config().voxel_size == 0.2 and cal.proxy_config().grayscale is True
    assert config.synthetic.n_frames == 5 and config.synthetic.n_moving_cars == 3  # the preset's own fields kept
    # the proxy and render sections of earlier versions say where their settings went
    path.write_text("proxy:\n  voxel_size: 0.2\nrender:\n  footprint_sigma: 3.0\n")
    with pytest.raises(Exception, match="proxy.voxel_size is now calibration.map.voxel_size_m.*render was removed"):
        _config("--config", str(path))


_REAL_RESULT: dict = {}


@pytest.mark.parametrize("kinds, code, status", [
    ((), 0, "calibrated"),
    ((FindingKind.EDGE_TERM_OFF, FindingKind.NOT_CONVERGED, FindingKind.STAGE_UNDONE), 0, "calibrated"),
    ((FindingKind.NO_COVARIANCE,), 4, "poorly_constrained"),
    ((FindingKind.NOT_CONVERGED, FindingKind.UNOBSERVED_DIRECTION), 4, "poorly_constrained"),
    ((FindingKind.POORLY_CONSTRAINED, FindingKind.UNOBSERVED_DIRECTION), 4, "poorly_constrained"),
    ((FindingKind.UNOBSERVED_DIRECTION, FindingKind.WALKED_OFF), 6, "failed"),
    ((FindingKind.EDGES_WORSE,), 6, "failed"),
    ((FindingKind.STARTS_DISAGREE, FindingKind.EDGES_WORSE), 6, "failed"),
])
def test_verdict_maps_to_the_exit_code(kinds, code, status, tmp_path: Path, monkeypatch, capsys) -> None:
    """Exit 0 for calibrated, 4 for poorly_constrained, 6 for failed, after the files are written;
    the first reason on stderr, the status first in result.json and in the summary."""
    real = calibrate_module.calibrate

    def with_findings(sequence, config, T_init, progress=None, **kwargs):
        if "result" not in _REAL_RESULT:  # one real run on the tiny scene serves every case
            _REAL_RESULT["result"] = real(sequence, config, T_init, progress, **kwargs)
        findings = tuple(Finding(k, f"finding {i}: {k.value}", {"i": i}) for i, k in enumerate(kinds))
        return replace(_REAL_RESULT["result"], findings=findings, verdict=judge(findings, {}))

    monkeypatch.setattr(calibrate_module, "calibrate", with_findings)
    out = tmp_path / "o"
    assert main(START + ["--out", str(out)]) == code
    captured = capsys.readouterr()
    assert FILES <= {p.name for p in out.iterdir()}  # written whatever the findings
    errors = [line for line in captured.err.splitlines() if line.startswith("lsq-calib: error")]
    flagging = [f"finding {i}: {k.value}" for i, k in enumerate(kinds) if k in FLAGGING_KINDS]
    failing = [f"finding {i}: {k.value}" for i, k in enumerate(kinds) if k in FAILING_KINDS]
    reasons = failing or flagging
    if code:
        assert len(errors) == 1 and errors[0].startswith(f"lsq-calib: error: {reasons[0]} (results written to {out}")
        assert ("1 more in result.json" in errors[0]) == (len(reasons) == 2)
    else:
        assert not errors
    assert captured.out.splitlines()[0].split()[:2] == ["status", status + (";" if reasons else "")]
    for i, k in enumerate(kinds):  # every finding is in the summary's warnings
        assert f"finding {i}: {k.value}" in captured.out
    run = json.loads((out / "run.json").read_text())
    assert [f["kind"] for f in run["findings"]] == [k.value for k in kinds]
    assert run["poorly_constrained"] == (flagging[0] if flagging else None)
    result = json.loads((out / "result.json").read_text())
    assert next(iter(result)) == "status" and result["status"] == status == run["status"]
    assert result["verdict"]["reasons"] == reasons
    assert result["findings"] == run["findings"] and result["warnings"] == [f["message"] for f in run["findings"]]
