"""The evaluation harness (the lsq_calib.eval package) on the tiny synthetic scene: files, row
counts, tables equal to the statistics of the per-run CSV, shared seeded starts, failed runs, exit
codes of the command line."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import tiny_calibration_config

import lsq_calib.odometry as odometry_module
from lsq_calib import eval as E
from lsq_calib.config import CalibrationConfig
from lsq_calib.config_file import apply_overrides, merge_config_file, read_config_file
from lsq_calib.datasets.synthetic import PRESETS, load_synthetic
from lsq_calib.errors import ConfigError, DegenerateError
from lsq_calib.eval import runner
from lsq_calib.geometry import se3_exp, se3_inverse
from lsq_calib.metrics import axis_aligned_extrinsic, calibration_error, sample_initial_extrinsics

TINY = Path(__file__).resolve().parents[1] / "data" / "tiny_synthetic.yaml"
SECTIONS = read_config_file(TINY)
# one pyramid level: at scale 0.5 of the 310 x 94 tiny images too few Gaussians carry texture
FAST = tiny_calibration_config()
ABLATIONS = ("full", "no-dense-depth")


@pytest.fixture(scope="module", autouse=True)
def synthetic_cache(tmp_path_factory: pytest.TempPathFactory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("LSQ_CALIB_CACHE", str(tmp_path_factory.mktemp("cache")))
        yield


def tiny_config(out: Path, **kw) -> E.EvalConfig:
    fields = dict(datasets=("synthetic:default",), n_starts=2, axis_aligned=True, ablations=ABLATIONS,
                  calibration=FAST, synthetic_overrides=tuple(SECTIONS["synthetic"].items()), out=out)
    return E.EvalConfig(**{**fields, **kw})


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory: pytest.TempPathFactory):
    config = tiny_config(tmp_path_factory.mktemp("eval") / "out")
    lines: list[str] = []
    records = E.run_eval(config, progress=lines.append)
    return config, records, lines


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def num(text: str) -> float:
    return float(text) if text != "" else np.nan


def test_files_row_counts_and_progress(evaluated) -> None:
    config, records, lines = evaluated
    out = config.out
    assert {p.name for p in out.iterdir()} >= {"results.csv", "summary.md", "summary.csv", "eval_config.json"}
    runs = read_csv(out / "results.csv")
    assert len(records) == len(runs) == 2 * (2 + 1)  # ablations x (K perturbed + axis-aligned)
    assert [r["ablation"] for r in runs] == ["full"] * 3 + ["no-dense-depth"] * 3
    assert all(r["status"] == "ok" for r in runs), [r["error"] for r in runs]
    assert [ln.split("]")[0] for ln in lines if ln.startswith("[")] == [f"[{i}/6" for i in range(1, 7)]
    summary = read_csv(out / "summary.csv")
    assert [(r["table"], r["dataset"], r["start"], r["ablation"]) for r in summary] == [
        ("accuracy", "synthetic:default", "2 deg / 0.2 m", "full"),
        ("accuracy", "synthetic:default", "axis-aligned", "full"),
        ("accuracy", "Average", "all", "full"),
        ("components", "synthetic:default", "all", "full"),
        ("components", "synthetic:default", "all", "no-dense-depth"),
    ]
    effective = json.loads((out / "eval_config.json").read_text())
    assert effective["calibration"]["schedule"]["max_frames"] == 3 and effective["ablations"] == list(ABLATIONS)


def test_starts_are_exact_seeded_and_shared_by_the_ablations(evaluated) -> None:
    config, records, _ = evaluated
    by_ablation = {a: [r for r in records if r.ablation == a] for a in ABLATIONS}
    for a, b in zip(*by_ablation.values()):
        assert (a.start, a.E_r_init_deg, a.E_t_init_m) == (b.start, b.E_r_init_deg, b.E_t_init_m)
    perturbed = [r for r in records if r.start_group == "2 deg / 0.2 m"]
    assert np.allclose([r.E_r_init_deg for r in perturbed], 2.0) and np.allclose([r.E_t_init_m for r in perturbed], 0.2)
    seq = load_synthetic(apply_overrides(PRESETS["default"], SECTIONS["synthetic"], "synthetic"))
    expected = sample_initial_extrinsics(seq.T_cam_lidar_gt, 2.0, 0.2, 2, config.seed)
    assert np.allclose([r.T_cam_lidar_init for r in by_ablation["full"][:2]], [T.ravel() for T in expected])
    assert not np.allclose(expected[0], expected[1])
    aligned = calibration_error(axis_aligned_extrinsic(), seq.T_cam_lidar_gt)
    axis = [r for r in records if r.start == "axis-aligned"]
    assert len(axis) == 2 and np.isclose(axis[0].E_r_init_deg, aligned.rotation_deg)
    assert [r.calibration_seed for r in by_ablation["full"]] == [0, 1, 2]


def test_recorded_errors_are_those_of_the_recorded_estimates(evaluated) -> None:
    config, records, _ = evaluated
    seq = load_synthetic(apply_overrides(PRESETS["default"], SECTIONS["synthetic"], "synthetic"))
    for row in read_csv(config.out / "results.csv"):
        T = np.array([float(v) for v in row["T_cam_lidar_row_major"].split()]).reshape(4, 4)
        err = calibration_error(T, seq.T_cam_lidar_gt)
        assert np.isclose(err.rotation_deg, float(row["E_r_deg"]), atol=1e-6)
        assert np.isclose(err.translation_m, float(row["E_t_m"]), atol=1e-8)
        assert float(row["wall_time_s"]) > 0 and float(row["peak_rss_process_mib"]) > 50
    # the harness moved the extrinsic: the estimates are not the starts
    assert any(abs(r.E_r_deg - r.E_r_init_deg) > 1e-3 for r in records)


def _expected(rows: list[dict[str, str]]) -> dict[str, float]:
    ok = [r for r in rows if r["status"] == "ok"]
    within = [int(r["within_2sigma_all"]) for r in ok if r["within_2sigma_all"] != ""]
    e_r, e_t = np.array([num(r["E_r_deg"]) for r in ok]), np.array([num(r["E_t_m"]) for r in ok])
    return {
        "n_runs": len(rows), "n_ok": len(ok),
        "E_r_mean_deg": e_r.mean(), "E_r_std_deg": e_r.std(ddof=1) if len(ok) > 1 else np.nan,
        "E_r_median_deg": np.median(e_r), "E_r_p90_deg": np.percentile(e_r, 90),
        "E_t_mean_m": e_t.mean(), "E_t_std_m": e_t.std(ddof=1) if len(ok) > 1 else np.nan,
        "E_t_median_m": np.median(e_t), "E_t_p90_m": np.percentile(e_t, 90),
        "time_median_s": np.median([num(r["wall_time_s"]) for r in ok]),
        "converged_fraction": np.mean([int(r["converged"]) for r in rows]),
        "success_fraction": np.mean([int(r["success"]) for r in rows]),
        "n_with_sigma": len(within), "within_2sigma_fraction": np.mean(within) if within else np.nan,
    }


def test_tables_are_the_statistics_of_the_per_run_csv(evaluated) -> None:
    config, records, _ = evaluated
    runs = read_csv(config.out / "results.csv")
    markdown = (config.out / "summary.md").read_text()
    for row in read_csv(config.out / "summary.csv"):
        of = [r for r in runs if r["ablation"] == row["ablation"]
              and (row["dataset"] in ("Average", "all") or r["dataset"] == row["dataset"])
              and (row["start"] == "all" or r["start_group"] == row["start"])]
        for key, value in _expected(of).items():
            assert np.isclose(num(row[key]), value, equal_nan=True), (row["table"], row["dataset"], key)
        cells = f"| {E.mean_std(num(row['E_r_mean_deg']), num(row['E_r_std_deg']))} " \
                f"| {E.mean_std(num(row['E_t_mean_m']), num(row['E_t_std_m']))} |"
        assert cells in markdown
    assert "| **Average** | all | 6 |" not in markdown and "| **Average** | all | 3 |" in markdown
    assert "E_r <= 0.5 deg and E_t <= 0.1 m" in markdown
    components = [r for r in read_csv(config.out / "summary.csv") if r["table"] == "components"]
    assert [(r["dense_depth"], r["gradient_decoupling"]) for r in components] == [("1", "1"), ("0", "1")]
    assert "| synthetic:default | no-dense-depth | x |  | n/a | x | consistency |" in markdown
    assert "| Dataset | Ablation | GD | DDA | VSM | Edges | Photometric | Runs |" in markdown
    verdicts = {r.verdict for r in records}
    assert verdicts <= {"calibrated", "poorly_constrained", "failed"} and verdicts
    assert "Noise sweep" not in markdown and not (config.out / "noise_sweep.png").exists()  # one perturbation size


def test_within_two_sigma_uses_the_covariance_tangent_convention() -> None:
    rng = np.random.default_rng(3)
    T_gt = se3_exp(rng.normal(size=6))
    xi = np.array([0.01, -0.002, 0.0, 0.0, 0.0, np.radians(0.1)])
    T_est = se3_inverse(se3_exp(xi)) @ T_gt  # so that log(T_gt inv(T_est)) = xi
    flags = E.within_two_sigma(T_est, T_gt, np.array([0.006, 0.0005, np.nan]), np.array([0.1, 0.1, 0.04]))
    assert flags == (True, False, None, True, True, False)


def test_a_failing_run_is_recorded_not_fatal(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = runner.calibrate
    calls = []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise DegenerateError("fewer than 100 LiDAR points project into the images")
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "calibrate", flaky)
    config = tiny_config(tmp_path / "out", axis_aligned=False, ablations=("full",))
    records = E.run_eval(config)
    assert [r.status for r in records] == ["failed", "ok"]
    assert records[0].error.startswith("DegenerateError: fewer than 100") and np.isnan(records[0].E_r_deg)
    assert records[0].verdict == "" and records[1].verdict in ("calibrated", "poorly_constrained", "failed")
    rows = read_csv(tmp_path / "out" / "results.csv")
    assert rows[1]["verdict"] == records[1].verdict
    # the phase times: columns of the successful run (a failed one leaves them empty)
    assert rows[0]["time_total_s"] == "" and float(rows[1]["time_total_s"]) > 0
    phases = dict(records[1].phase_s)
    assert np.isclose(phases["geometry"] + phases["image_stages"], phases["optimisation"])
    average = [r for r in read_csv(tmp_path / "out" / "summary.csv") if r["dataset"] == "Average"][0]
    assert (average["n_runs"], average["n_ok"], average["n_failed"]) == ("2", "1", "1")
    assert np.isclose(float(average["E_r_mean_deg"]), records[1].E_r_deg)
    assert float(average["converged_fraction"]) == records[1].converged / 2


def test_lidar_odometry_poses_are_cached_and_recorded(tmp_path: Path) -> None:
    config = tiny_config(tmp_path / "out", n_starts=1, axis_aligned=False, ablations=("full",), poses="odometry")
    (record,) = E.run_eval(config)
    assert record.ok and record.pose_source == E.ODOMETRY_POSE_SOURCE
    assert (tmp_path / "out" / "odometry" / "synthetic_default.npz").is_file()
    assert E.ODOMETRY_POSE_SOURCE in (tmp_path / "out" / "summary.md").read_text()


def test_failed_odometry_fails_the_runs_of_its_dataset_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args, **kwargs):
        raise DegenerateError("too few points after the range filter")

    monkeypatch.setattr(odometry_module, "cached_lidar_poses", broken)
    config = tiny_config(tmp_path / "out", n_starts=1, axis_aligned=True, ablations=("full",), poses="odometry")
    records = E.run_eval(config)
    assert [r.status for r in records] == ["failed", "failed"]
    assert all(r.error.startswith("LiDAR odometry failed: DegenerateError") for r in records)
    assert (tmp_path / "out" / "summary.md").is_file()


def test_main_with_config_file_prints_table_and_refuses_existing_folder(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    argv = ["--config", str(TINY), "--starts", "1", "--no-axis-aligned", "--perturb", "1,0.1", "--out", str(out)]
    assert E.main(argv) == 0, capsys.readouterr().err
    captured = capsys.readouterr()
    assert "## Calibration accuracy (ablation: full)" in captured.out
    assert "| synthetic:default | 1 deg / 0.1 m | 1 |" in captured.out
    assert "[1/1] synthetic:default | full | 1 deg / 0.1 m #1: E_r" in captured.err
    (row,) = read_csv(out / "results.csv")
    assert np.isclose(float(row["E_r_init_deg"]), 1.0) and np.isclose(float(row["E_t_init_m"]), 0.1)
    effective = json.loads((out / "eval_config.json").read_text())
    assert effective["calibration"]["schedule"]["pyramid_scales"] == [1.0]
    assert effective["calibration"]["map"]["voxel_size_m"] == 0.3 and ["n_frames", 3] in effective["synthetic_overrides"]
    assert E.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not empty" in err[0] and err[0].startswith("lsq-calib eval: error:")


def test_pictures_option_writes_the_run_pictures_and_times_them(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    argv = ["--config", str(TINY), "--starts", "1", "--no-axis-aligned", "--perturb", "1,0.1", "--pictures",
            "--out", str(out)]
    assert E.main(argv) == 0, capsys.readouterr().err
    (folder,) = (out / "pictures").iterdir()
    assert folder.name == "synthetic_default_full_1_deg_0.1_m_1"
    names = {p.name for p in folder.iterdir()}
    assert "convergence.png" in names
    assert all(any(n.startswith(kind) for n in names) for kind in ("overlay_final", "proxy_render", "cloud_colou"))
    (row,) = read_csv(out / "results.csv")
    assert float(row["time_pictures_s"]) > 0


@pytest.mark.parametrize("argv, code", [
    (["--dataset", "nonsense:1"], 3),
    (["--dataset", "synthetic:no_such_preset"], 3),
    (["--dataset", "kitti"], 3),
    (["--dataset", "kitti-raw:/no/such/2011_09_26_drive_0001_sync"], 2),
    (["--dataset", "kitti:00", "--root", "/no/such/kitti"], 2),
    (["--perturb", "2"], 3),
    (["--ablation", "magic"], 3),
    (["--ablation", "no-reprojection"], 3),
    (["--success", "0,0.1"], 3),
    (["--noise-sweep", "--perturb", "2,0.2"], 3),
    (["--config", "/no/such/config.yaml"], 2),
])
def test_bad_input_gives_exit_code_and_one_line(argv: list[str], code: int, tmp_path: Path, capsys) -> None:
    out = tmp_path / "never"
    assert E.main([*argv, "--out", str(out)]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lsq-calib eval: error:"), err
    assert not out.exists()  # nothing is written before every dataset opened


def test_usage_errors_are_bad_options_and_help_explains_units(capsys) -> None:
    assert E.main(["--starts", "many"]) == 3
    assert "lsq-calib eval: error:" in capsys.readouterr().err
    assert E.main(["--help"]) == 0
    text = capsys.readouterr().out
    for word in ("--dataset", "--starts", "--perturb", "--noise-sweep", "--axis-aligned", "--ablation", "--config", "--success",
                 "degrees", "metres", "exit codes", *E.ABLATIONS):
        assert word in text, word
    help_run = subprocess.run([sys.executable, "-m", "lsq_calib.eval", "--help"], capture_output=True, text=True)
    assert help_run.returncode == 0 and "usage: lsq-calib eval" in help_run.stdout


def _record(template: E.RunRecord, deg: float, E_r: float, E_t: float, verdict: str, ok: bool = True) -> E.RunRecord:
    return replace(template, start=f"{deg:g} deg #", start_group=E.start_group(deg, deg / 10), perturbation_deg=deg,
                   perturbation_m=deg / 10, E_r_deg=E_r if ok else np.nan, E_t_m=E_t if ok else np.nan,
                   verdict=verdict if ok else "", status="ok" if ok else "failed")


def test_noise_sweep_levels_hold_only_without_unflagged_wrong_answers(evaluated, tmp_path: Path) -> None:
    _, records, _ = evaluated
    template = records[0]
    config = E.EvalConfig(perturbations=((1, 0.1), (2, 0.2), (3, 0.3)), n_starts=2, axis_aligned=False,
                          out=tmp_path)
    runs = [_record(template, 1, 0.05, 0.01, "calibrated"), _record(template, 1, 0.07, 0.02, "calibrated"),
            _record(template, 2, 0.06, 0.01, "calibrated"), _record(template, 2, 3.0, 0.5, "failed"),
            _record(template, 3, 0.06, 0.01, "calibrated"), _record(template, 3, 1.2, 0.05, "poorly_constrained"),
            replace(_record(template, 2, 0.1, 0.01, "calibrated"), ablation="no-edges")]  # not the first ablation
    levels = E.sweep_levels(runs, config)
    assert [(lv.label, len(lv.runs), lv.n_within, lv.n_failed, lv.n_wrong_unflagged, lv.holds) for lv in levels] == [
        ("1 deg / 0.1 m", 2, 2, 0, 0, True), ("2 deg / 0.2 m", 2, 1, 1, 0, True),
        ("3 deg / 0.3 m", 2, 1, 0, 1, False)]
    assert np.allclose(levels[1].E_r_deg, [0.06, 3.0]) and levels[2].n_calibrated_wrong == 0
    assert E.largest_holding_level(levels, template.dataset).label == "2 deg / 0.2 m"
    # a run that raised counts as flagged, and a calibrated wrong answer breaks its level
    raised = E.sweep_levels([_record(template, 1, 0, 0, "", ok=False), _record(template, 2, 0.9, 0.01, "calibrated")],
                            config)
    assert [(lv.holds, lv.n_calibrated_wrong) for lv in raised] == [(True, 0), (False, 1)]
    lines = E.sweep_markdown(levels)
    assert "| synthetic:default | 3 deg / 0.3 m | 2 | 0.630 | 0.060 - 1.200 |" in "\n".join(lines)
    assert f"- {template.dataset}: every level up to 2 deg / 0.2 m holds; every start within up to 1 deg / 0.1 m" in lines
    assert E.largest_holding_level(levels, template.dataset, within=True).label == "1 deg / 0.1 m"
    image = E.sweep_plot(levels)
    assert image.shape == (470, 1100, 3) and image.dtype == np.uint8 and (image < 255).any()
    assert E.sweep_levels(runs, replace(config, perturbations=((1, 0.1),))) == []  # one size: no sweep
    E.write_tables(runs, config, tmp_path)
    assert (tmp_path / "noise_sweep.png").stat().st_size > 1000
    assert "## Noise sweep" in (tmp_path / "summary.md").read_text()
    args = E.build_parser().parse_args(["--noise-sweep"])
    assert np.allclose(E.config_from_args(args).perturbations, [(k, 0.1 * k) for k in range(1, 10)])
    assert E.config_from_args(args).perturbations[2] == (3.0, 0.3)  # the labels read 0.3 m, not 0.30000000000000004


def test_merged_parts_give_the_tables_of_the_whole(evaluated, tmp_path: Path, capsys) -> None:
    config, records, _ = evaluated
    read = E.read_results_csv(config.out / "results.csv")

    def cells(r: E.RunRecord) -> dict[str, str]:  # NaN-aware; the matrices are written with 9 digits
        return {k: repr(v) for k, v in r.as_row().items()}

    assert [cells(r) for r in read] == [cells(r) for r in records]
    assert all(np.allclose(a.T_cam_lidar, b.T_cam_lidar, rtol=1e-8, atol=1e-9) for a, b in zip(read, records))
    lines = (config.out / "results.csv").read_text().splitlines()
    for name, rows in (("a", lines[1:4]), ("b", lines[4:])):  # one ablation per part
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.csv").write_text("\n".join([lines[0], *rows]) + "\n")
    out = tmp_path / "merged"
    argv = ["--merge", str(tmp_path / "a"), "--merge", str(tmp_path / "b"), "--out", str(out)]
    assert E.main([*argv, "--config", str(TINY)]) == 0
    assert (out / "summary.csv").read_text() == (config.out / "summary.csv").read_text()
    assert (out / "summary.md").read_text() == (config.out / "summary.md").read_text()
    assert "results: " in capsys.readouterr().out
    assert E.main([*argv, "--config", str(TINY)]) == 2  # the folder is not empty now
    twice = ["--merge", str(tmp_path / "a"), "--merge", str(tmp_path / "a"), "--out", str(tmp_path / "x")]
    assert E.main(twice) == 3 and "merge each run once" in capsys.readouterr().err
    assert E.main(["--merge", str(tmp_path / "nothing"), "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "results.csv" in err[0]
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "results.csv").write_text("a,b\n1,2\n")
    assert E.main(["--merge", str(tmp_path / "c"), "--out", str(tmp_path / "z")]) == 2
    assert "not a results table" in capsys.readouterr().err


def test_config_validation_and_dataset_specs() -> None:
    with pytest.raises(ConfigError):
        E.EvalConfig(ablations=("full", "full"))
    with pytest.raises(ConfigError):
        E.EvalConfig(n_starts=0, axis_aligned=False)
    with pytest.raises(ConfigError):
        E.EvalConfig(datasets=("synthetic", "synthetic:default"))  # the same scene twice
    spec = E.parse_dataset_spec("kitti:/data/odometry/sequences/07")
    assert (spec.root, spec.seq, spec.label) == (Path("/data/odometry"), "07", "kitti:odometry/07")
    assert E.parse_dataset_spec("kitti:5", Path("/r")).root == Path("/r")
    k360 = E.parse_dataset_spec("kitti360:/data/kitti360_excerpt")
    assert (k360.kind, k360.root, k360.label) == ("kitti360", Path("/data/kitti360_excerpt"), "kitti360:kitti360_excerpt")
    with pytest.raises(ConfigError, match="KITTI-360 root"):
        E.parse_dataset_spec("kitti360")
    base = CalibrationConfig()
    assert E.EvalConfig().ablation_config("base") == replace(base, schedule=replace(base.schedule, decoupled=False),
                                                             depth=replace(base.depth, dense=False))


def test_config_file_sections(tmp_path: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("calibration:\n  schedule: {max_frames: 4}\n  map:\n    voxel_size_m: 0.5\n"
                   "odometry:\n  window_size: 4\n")
    config = merge_config_file(E.EvalConfig(), cfg)
    cal = config.calibration
    assert (cal.schedule.max_frames, cal.map.voxel_size_m, config.odometry.window_size) == (4, 0.5, 4)
    cfg.write_text("calibration:\n  schedule: {max_frame: 4}\n")
    with pytest.raises(ConfigError, match="max_frame"):
        merge_config_file(E.EvalConfig(), cfg)
    cfg.write_text("calibration:\n  max_frames: 4\n")  # a flat field of an earlier version
    with pytest.raises(ConfigError, match="calibration.max_frames is now calibration.schedule.max_frames"):
        merge_config_file(E.EvalConfig(), cfg)


@pytest.mark.kitti
def test_kitti_sequence_folder_spec_opens_the_real_sample(kitti_sample: Path) -> None:
    spec = E.parse_dataset_spec(f"kitti:{kitti_sample / 'sequences' / '00'}")
    seq = E.open_spec(spec, E.EvalConfig(datasets=(spec.text,), frames="0:3"))
    assert len(seq) == 3 and seq.T_cam_lidar_gt is not None and not seq.has_poses
    assert spec.label == f"kitti:{kitti_sample.name}/00"


def test_the_package_has_one_module_per_job_and_short_functions() -> None:
    import ast

    package = Path(E.__file__).parent
    assert {p.name for p in package.glob("*.py")} >= {"__init__.py", "__main__.py", "specs.py", "records.py",
                                                      "runner.py", "tables.py", "cli.py"}
    for path in package.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                assert node.end_lineno - node.lineno + 1 <= 80, f"{path.name}: {node.name}"
    # the public names the benchmarks and the tests use
    for name in ("EvalConfig", "RunRecord", "fmt", "run_eval", "summarise", "main", "ABLATIONS", "parse_dataset_spec"):
        assert hasattr(E, name), name
