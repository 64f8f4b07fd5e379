"""``lsq-calib batch``: a manifest of tiny-scene jobs on a 2-worker Dask LocalCluster (one with bad
input), the fleet table and plot, resume, folder safety, and the one-line errors of bad manifests."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import TINY_CONFIG

from lsq_calib.cli import main
from lsq_calib.errors import ConfigError, InputError
from lsq_calib.fleet import calibrate_many, change_between, plan_batch, read_manifest
from lsq_calib.fleet.batch import BATCH_FILE, JOB_FILE, job_folder
from lsq_calib.geometry import se3_exp

psutil = pytest.importorskip("psutil")
distributed = pytest.importorskip("distributed")

TINY = "synthetic:default"


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory):
    """The tiny scene built once into a cache the worker processes inherit (``LSQ_CALIB_CACHE``)."""
    from lsq_calib.config_file import apply_overrides, read_config_file
    from lsq_calib.datasets.synthetic import PRESETS, load_synthetic

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("LSQ_CALIB_CACHE", str(tmp_path_factory.mktemp("cache")))
        synthetic = apply_overrides(PRESETS["default"], read_config_file(TINY_CONFIG)["synthetic"], "synthetic")
        yield load_synthetic(synthetic)


def write_csv(path: Path, rows: list[dict[str, str]]) -> Path:
    columns = list(dict.fromkeys(k for row in rows for k in row))
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return path


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def manifest(scene, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CSV manifest: three tiny jobs (two vehicles, dates, a reference for one) and a dataset
    folder that exists but is not a dataset (the bad input); relative paths from its folder."""
    base = tmp_path_factory.mktemp("fleet")
    (base / "tiny.yaml").write_text(TINY_CONFIG.read_text())
    (base / "not_a_dataset").mkdir()
    moved = se3_exp(np.array([0.03, 0.0, 0.0, 0.0, 0.0, np.radians(0.3)])) @ scene.T_cam_lidar_gt
    (base / "in_service.json").write_text(json.dumps({"T_cam_lidar": moved.tolist()}))
    common = {"dataset": TINY, "config": "tiny.yaml"}
    return write_csv(base / "fleet.csv", [
        {**common, "vehicle": "car1", "date": "2026-12-01", "init": "gt", "reference": "in_service.json"},
        {**common, "vehicle": "car1", "date": "2026-12-08", "init": "perturb:0.5,0.05", "seed": "1"},
        {**common, "vehicle": "car2", "date": "2026-12-03", "init": "gt", "seed": "2"},
        {**common, "vehicle": "car2", "date": "2026-12-09", "dataset": "folder:not_a_dataset"},
    ])


def children() -> set[int]:
    return {p.pid for p in psutil.Process().children(recursive=True)}


@pytest.fixture(scope="module")
def batch(manifest: Path):
    """The batch on a 2-worker LocalCluster (the caller's client), then its resume by the command line."""
    from distributed import Client, LocalCluster

    out = manifest.parent / "out"
    jobs = read_manifest(manifest)
    before = children()
    seen: list[tuple[int, int, str]] = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        assert len(client.scheduler_info()["workers"]) == 2
        records = calibrate_many(jobs, client, out=out, progress=lambda d, n, r: seen.append((d, n, r.name)))
    left_after_first = children() - before
    mtimes = {r.name: (Path(r.out_dir) / "result.json").stat().st_mtime_ns for r in records if r.ok}
    code = main(["batch", str(manifest), "--out", str(out), "--workers", "1"])
    left_after_resume = children() - before
    return {"out": out, "jobs": jobs, "records": records, "seen": seen, "mtimes": mtimes, "code": code,
            "left": (left_after_first, left_after_resume)}


def test_three_results_one_recorded_failure(batch) -> None:
    records = batch["records"]
    assert [r.name for r in records] == [j.name for j in batch["jobs"]]
    ok = [r for r in records if r.ok]
    failed = [r for r in records if not r.ok]
    assert len(ok) == 3 and len(failed) == 1
    assert failed[0].name == "car2_2026-12-09" and failed[0].status == "error"
    assert "InputError" in failed[0].message and "intrinsics" in failed[0].message
    for r in ok:
        assert r.status in ("calibrated", "poorly_constrained", "failed")
        result = json.loads((Path(r.out_dir) / "result.json").read_text())
        assert result["status"] == r.status
        np.testing.assert_allclose(np.array(r.T_cam_lidar).reshape(4, 4), result["T_cam_lidar"]["matrix"], atol=1e-9)
        assert json.loads((Path(r.out_dir) / JOB_FILE).read_text())["state"] == "finished"
    bad = json.loads((job_folder(batch["out"], batch["jobs"][3]) / JOB_FILE).read_text())
    assert bad["state"] == "error" and bad["record"]["message"] == failed[0].message
    # one progress step per job, in completion order, counting up to 4
    assert [(d, n) for d, n, _ in batch["seen"]] == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert sorted(name for _, _, name in batch["seen"]) == sorted(r.name for r in records)


def test_fleet_table_and_plot(batch) -> None:
    out, records = batch["out"], batch["records"]
    rows = read_csv(out / "fleet.csv")
    assert [r["name"] for r in rows] == [r.name for r in records]
    assert [r["status"] for r in rows] == [r.status for r in records]
    assert rows[3]["status"] == "error" and "intrinsics" in rows[3]["message"] and rows[3]["tx_m"] == "nan"
    for row, record in zip(rows[:3], records[:3]):
        T = np.array(record.T_cam_lidar).reshape(4, 4)
        assert float(row["tx_m"]) == pytest.approx(T[0, 3]) and float(row["tz_m"]) == pytest.approx(T[2, 3])
        assert float(row["std_ty_m"]) == pytest.approx(record.std_translation_m[1], nan_ok=True)  # NaN: no covariance
        assert float(row["time_s"]) > 0
    # the change against the reference: only the first row has one
    job = batch["jobs"][0]
    expected = change_between(np.array(records[0].T_cam_lidar).reshape(4, 4), job.reference,
                              np.array(records[0].covariance).reshape(6, 6))
    assert float(rows[0]["ref_change_deg"]) == pytest.approx(expected.rotation_deg)
    assert float(rows[0]["ref_change_m"]) == pytest.approx(expected.translation_m)
    assert 0.1 < expected.rotation_deg < 1.0 and expected.translation_m > 0.01  # the reference is 0.3 deg / 3 cm off
    assert all(r["ref_change_deg"] == "nan" for r in rows[1:])
    md = (out / "fleet.md").read_text()
    assert "4 jobs, 3 with a result" in md and all(f"| {r.name} |" in md for r in records) and "**error**" in md
    import cv2

    picture = cv2.imread(str(out / "fleet_extrinsics.png"))
    assert picture is not None and picture.shape[0] > 400 and picture.std() > 10
    assert (out / BATCH_FILE).is_file()


def test_resume_skips_finished_jobs_and_reruns_the_failure(batch) -> None:
    out = batch["out"]
    assert batch["code"] == 6  # a job raised (and the tiny scene's results are not all calibrated)
    rows = read_csv(out / "fleet.csv")
    assert [r["resumed"] for r in rows] == ["1", "1", "1", "0"]
    for name, mtime in batch["mtimes"].items():
        assert (out / "jobs" / name / "result.json").stat().st_mtime_ns == mtime, f"{name} ran again"
    assert rows[3]["status"] == "error"  # run again, failing again


def test_no_processes_left_behind(batch) -> None:
    left_first, left_resume = batch["left"]
    alive = [psutil.Process(p) for p in left_first | left_resume if psutil.pid_exists(p)]
    # multiprocessing's resource tracker is one per interpreter and not Dask's to stop
    leaked = [p for p in alive if p.is_running() and p.status() != psutil.STATUS_ZOMBIE
              and "resource_tracker" not in " ".join(p.cmdline())]
    assert not leaked, [p.cmdline() for p in leaked]


# ------------------------------------------------------------------------------ folder safety
def test_foreign_folders_are_not_overwritten(manifest: Path, tmp_path: Path) -> None:
    jobs = read_manifest(manifest)
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("a user's file")
    with pytest.raises(InputError, match="not a batch's result folder"):
        plan_batch(jobs, user)
    out = tmp_path / "out"
    folder = job_folder(out, jobs[1])
    folder.mkdir(parents=True)
    (out / BATCH_FILE).write_text("{}")
    (folder / "result.json").write_text("{}")  # a result of the user's own, not this batch's
    with pytest.raises(InputError, match=r"fleet.csv row 2: result folder exists and is not a job of this batch"):
        plan_batch(jobs, out)
    plan = plan_batch(jobs, out, force=True)
    assert [(j.name, overwrite) for j, overwrite in plan.to_run][1] == (jobs[1].name, True)
    assert main(["batch", str(manifest), "--out", str(out)]) == 2
    assert (folder / "result.json").read_text() == "{}"


def test_a_finished_job_with_other_settings_is_not_redone_silently(batch, manifest: Path, tmp_path: Path) -> None:
    rows = read_csv(manifest)
    rows[0]["seed"] = "9"  # the first job's settings changed since it finished
    changed = write_csv(manifest.parent / "changed.csv", rows)
    with pytest.raises(InputError, match="holds a finished job with other settings"):
        plan_batch(read_manifest(changed), batch["out"])
    plan = plan_batch(read_manifest(manifest), batch["out"])
    assert len(plan.skipped) == 3 and [j.name for j, _ in plan.to_run] == ["car2_2026-12-09"]


# ------------------------------------------------------------------------------ bad manifests
@pytest.mark.parametrize("row, error, message", [
    ({"dataset": TINY, "colour": "red"}, ConfigError, "fleet.csv row 2: unknown column 'colour'"),
    ({"dataset": "kitty:5"}, ConfigError, "fleet.csv row 2: dataset spec 'kitty:5': unknown kind 'kitty'"),
    ({"dataset": "synthetic:nope"}, ConfigError, "fleet.csv row 2: dataset spec 'synthetic:nope': unknown synthetic preset"),
    ({"dataset": "folder:missing_dir"}, InputError, "fleet.csv row 2: dataset folder of 'folder:missing_dir' not found"),
    ({"dataset": TINY, "config": "missing.yaml"}, InputError, "fleet.csv row 2: config file not found"),
    ({"dataset": TINY, "reference": "missing.json"}, InputError, "fleet.csv row 2: extrinsic file not found"),
    ({"dataset": TINY, "init": "missing.txt"}, InputError, "fleet.csv row 2: init file not found"),
    ({"dataset": TINY, "date": "yesterday"}, ConfigError, "fleet.csv row 2: date 'yesterday' is not an ISO date"),
    ({"dataset": TINY, "seed": "x"}, ConfigError, "fleet.csv row 2: 'seed' must be an integer"),
    ({"dataset": TINY, "frames": "a:b"}, ConfigError, "fleet.csv row 2: frame selection 'a:b' must hold integers"),
    ({"vehicle": "car1"}, ConfigError, "fleet.csv row 2: no 'dataset'"),
    ({"dataset": TINY, "name": "job1"}, ConfigError, "fleet.csv row 2: job name 'job1' is already used by row 1"),
])
def test_bad_rows_give_one_line_naming_the_row(tmp_path: Path, row, error, message,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    path = write_csv(tmp_path / "fleet.csv", [{"dataset": TINY, "name": "job1"}, row])
    with pytest.raises(error) as info:
        read_manifest(path)
    text = str(info.value)
    assert "\n" not in text and "row 2" in text
    assert message in text
    code = main(["batch", str(path), "--out", str(tmp_path / "out")])
    assert code == error.exit_code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lsq-calib batch: error: ") and "row 2" in err[0]
    assert not (tmp_path / "out").exists()


def test_a_csv_row_longer_than_its_header(tmp_path: Path) -> None:
    (tmp_path / "fleet.csv").write_text("dataset,seed\nsynthetic:default,1\nsynthetic:default,2,extra\n")
    with pytest.raises(InputError, match="row 2 has more cells than the header has columns"):
        read_manifest(tmp_path / "fleet.csv")


def test_yaml_manifest_with_defaults_and_relative_paths(tmp_path: Path) -> None:
    (tmp_path / "cfg").mkdir()
    (tmp_path / "cfg" / "tiny.yaml").write_text(TINY_CONFIG.read_text())
    (tmp_path / "fleet.yaml").write_text(
        "defaults: {dataset: synthetic:default, config: cfg/tiny.yaml, init: gt}\n"
        "jobs:\n"
        "  - {vehicle: van-7, date: 2026-12-01}\n"
        "  - {name: straight, dataset: 'synthetic:degenerate_straight', frames: '0:5', seed: 3}\n")
    first, second = read_manifest(tmp_path / "fleet.yaml")
    assert (first.name, first.vehicle, first.date, first.row) == ("van-7_2026-12-01", "van-7", "2026-12-01", 1)
    assert first.run.calibration.schedule.max_rounds == 1  # the config file, found from the manifest's folder
    assert first.run.synthetic.n_frames == 3 and first.run.init == "gt"
    assert (second.name, second.run.frames, second.run.seed, second.run.calibration.seed) == ("straight", "0:5", 3, 3)
    assert second.run.synthetic.trajectory == "straight"
    assert first.fingerprint() != second.fingerprint()
    with pytest.raises(InputError, match="unknown top-level key 'job'"):
        (tmp_path / "bad.yaml").write_text("job: []\n")
        read_manifest(tmp_path / "bad.yaml")


def test_workers_option_is_checked(manifest: Path, tmp_path: Path) -> None:
    assert main(["batch", str(manifest), "--out", str(tmp_path / "o"), "--workers", "0"]) == 3
    assert not (tmp_path / "o").exists()


def test_command_line_on_an_existing_scheduler(manifest: Path, tmp_path: Path) -> None:
    """``--scheduler ADDRESS``: the jobs go to that cluster, which the batch leaves running."""
    from distributed import Client, LocalCluster

    one = write_csv(manifest.parent / "one.csv", [{"name": "bad", "dataset": "folder:not_a_dataset"}])
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        code = main(["batch", str(one), "--scheduler", cluster.scheduler_address, "--out", str(tmp_path / "out")])
        with Client(cluster) as client:
            assert len(client.scheduler_info()["workers"]) == 1  # still up: not the batch's to stop
    assert code == 6
    rows = read_csv(tmp_path / "out" / "fleet.csv")
    assert [(r["name"], r["status"]) for r in rows] == [("bad", "error")]
    assert not (tmp_path / "out" / "fleet_extrinsics.png").exists()  # no vehicles and dates, no plot


def test_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["batch", "--help"]) == 0
    assert "--scheduler" in capsys.readouterr().out
    assert main(["check", "--help"]) == 0
    text = capsys.readouterr().out
    assert all(option in text for option in ("--extrinsic", "--dataset", "--path", "--frames", "--config"))
    assert "--init-uncertainty" not in text and "--starts" not in text and "--ablation" not in text
