"""The command line called in-process on a tiny synthetic scene: exit codes, files, no overwrite."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lsq_calib.cli import build_parser, main

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def tiny_config() -> Path:
    """The shipped 3-frame quarter-resolution synthetic scene."""
    return DATA / "tiny_synthetic.yaml"


@pytest.fixture(autouse=True)
def cache_dir(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LSQ_CALIB_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def test_help_explains_options_with_units(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for word in ("--dataset", "--frames", "--init", "degrees", "metres", "exit codes"):
        assert word in text


def test_run_on_tiny_synthetic_scene_writes_result_folder(tiny_config: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    code = main(["--config", str(tiny_config), "--init", "perturb:2,0.2", "--seed", "1", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    names = {p.name for p in out.iterdir()}
    assert {"config.json", "run.json", "poses_T_world_lidar.txt", "proxy_render_frame0.png"} <= names
    assert sum(n.startswith("overlay_init_") for n in names) == 3  # three frames spread over the sequence
    run = json.loads((out / "run.json").read_text())
    assert run["error_init"]["E_r_deg"] == pytest.approx(2.0, abs=1e-6)
    assert run["error_init"]["E_t_m"] == pytest.approx(0.2, abs=1e-9)
    assert run["proxy"]["n_gaussians"] > 1000
    assert np.loadtxt(out / "poses_T_world_lidar.txt").shape == (3, 12)
    config = json.loads((out / "config.json").read_text())
    assert config["synthetic"]["n_frames"] == 3 and config["proxy"]["voxel_size"] == 0.3
    captured = capsys.readouterr()
    assert "initial error" in captured.out and "calibration solver" in captured.out
    assert "no --dataset given: running on the built-in synthetic street scene" in captured.err


def test_existing_result_folder_is_not_overwritten(tiny_config: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    out.mkdir()
    keep = out / "mine.txt"
    keep.write_text("precious")
    code = main(["--config", str(tiny_config), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert "result folder exists and is not empty" in err and "--force" in err
    assert [p.name for p in out.iterdir()] == ["mine.txt"] and keep.read_text() == "precious"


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
def test_bad_options_give_message_and_exit_code(argv, code, words, tiny_config: Path, tmp_path: Path, capsys) -> None:
    dataset = [] if "--dataset" in argv else ["--config", str(tiny_config)]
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
    bad.write_text("nonsense_section: {}\n")
    assert main(["--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "bad.yaml" in capsys.readouterr().err
