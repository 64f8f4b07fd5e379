"""KITTI-360 reader: the real excerpt (LSQ_CALIB_KITTI360_SAMPLE) and a tiny fake layout in tmp_path."""
from __future__ import annotations

import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from lsq_calib.datasets.kitti360 import load_kitti360
from lsq_calib.datasets.registry import open_dataset
from lsq_calib.errors import ConfigError, InputError
from lsq_calib.geometry import se3_from_rt

#: T_rect00_velo of the excerpt, as its README prints it.
README_GT = np.array([
    [0.0436118536, -0.9990378964, -0.0045044689, 0.2631825582],
    [-0.0912138516, 0.0005078484, -0.9958309662, -0.1030649515],
    [0.9948760901, 0.0438411379, -0.0911047496, -0.8295212095],
    [0.0, 0.0, 0.0, 1.0],
])




# ------------------------------------------------------------------------------------ real excerpt
def test_excerpt_frames_camera_and_ground_truth(kitti360_sample: Path) -> None:
    seq = load_kitti360(kitti360_sample, "drive_excerpt_sync")
    assert seq.name == "kitti360/drive_excerpt_sync"
    assert len(seq) == 25
    np.testing.assert_array_equal(seq.frame_ids, np.arange(3000, 3025))
    np.testing.assert_allclose(seq.timestamps, np.arange(25) * 0.1, atol=1e-12)
    assert not seq.has_poses and seq.pose_source == "none" and seq.T_cam_lidar_init is None
    cam = seq.camera
    assert cam.shape == (376, 1408) and seq.lens is None
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [552.554261, 552.554261, 682.049453, 238.769549],
                               atol=1e-9)
    np.testing.assert_allclose(seq.T_cam_lidar_gt, README_GT, atol=1e-6, rtol=0)
    img = seq.image(0)
    assert img.shape == (376, 1408, 3) and img.dtype == np.uint8
    scan = seq.scan(0)
    assert scan.dtype == np.float32 and scan.shape[1] == 4
    assert scan.shape[0] == (seq.scan_paths[0].stat().st_size // 16) and scan.shape[0] > 50_000
    assert np.all(np.isfinite(scan))


def test_excerpt_drive_omitted_registry_and_selection(kitti360_sample: Path) -> None:
    seq = open_dataset("kitti360", root=kitti360_sample, camera="cam0")  # the root holds one drive
    assert seq.name == "kitti360/drive_excerpt_sync" and len(seq) == 25
    sel = open_dataset("kitti360", root=kitti360_sample, drive="drive_excerpt_sync", camera="cam0", frames="2:20:5")
    np.testing.assert_array_equal(sel.frame_ids, [3002, 3007, 3012, 3017])
    assert [p.name for p in sel.image_paths] == [f"000000{f}.png" for f in (3002, 3007, 3012, 3017)]
    assert [p.name for p in sel.scan_paths] == [f"000000{f}.bin" for f in (3002, 3007, 3012, 3017)]
    np.testing.assert_allclose(sel.T_cam_lidar_gt, README_GT, atol=1e-6, rtol=0)


def test_excerpt_camera1_ground_truth_agrees_with_cam_to_pose(kitti360_sample: Path, tmp_path: Path) -> None:
    """cam1 from P_rect_01's baseline equals the devkit's route through calib_cam_to_pose.txt."""
    root = tmp_path / "k360"
    shutil.copytree(kitti360_sample / "calibration", root / "calibration")
    drive = "2013_05_28_drive_0007_sync"
    src = kitti360_sample / "data_2d_raw" / "drive_excerpt_sync" / "image_00" / "data_rect"
    for cam in ("image_00", "image_01"):  # the excerpt has no image_01: camera 00's pixels stand in
        (root / "data_2d_raw" / drive / cam / "data_rect").mkdir(parents=True)
        shutil.copy(src / "0000003000.png", root / "data_2d_raw" / drive / cam / "data_rect")
    (root / "data_3d_raw" / drive / "velodyne_points" / "data").mkdir(parents=True)
    shutil.copy(kitti360_sample / "data_3d_raw" / "drive_excerpt_sync" / "velodyne_points" / "data" / "0000003000.bin",
                root / "data_3d_raw" / drive / "velodyne_points" / "data")
    seq0 = load_kitti360(root, 7, camera="cam0")
    seq1 = load_kitti360(root, "7", camera="cam1")
    assert seq1.name == f"kitti360/{drive}" and len(seq1) == 1
    calib = {k: np.array(v.split(), float) for k, v in (
        ln.split(":", 1) for ln in (root / "calibration" / "perspective.txt").read_text().splitlines()
        if ":" in ln and not ln.startswith("calib_time"))}
    pose = {k: np.array(v.split(), float) for k, v in (
        ln.split(":", 1) for ln in (root / "calibration" / "calib_cam_to_pose.txt").read_text().splitlines())}

    def rt(flat: np.ndarray) -> np.ndarray:
        return se3_from_rt(flat.reshape(3, 4)[:, :3], flat.reshape(3, 4)[:, 3])

    def rect(key: str) -> np.ndarray:
        return se3_from_rt(calib[key].reshape(3, 3), np.zeros(3))

    # rect01 <- cam01 <- pose <- cam00 <- rect00 (R_rect_0i rotates unrectified cam i into rectified)
    T_rect01_rect00 = rect("R_rect_01") @ np.linalg.inv(rt(pose["image_01"])) @ rt(pose["image_00"]) @ np.linalg.inv(
        rect("R_rect_00"))
    np.testing.assert_allclose(seq1.T_cam_lidar_gt, T_rect01_rect00 @ seq0.T_cam_lidar_gt, atol=2e-5)
    assert seq1.T_cam_lidar_gt[0, 3] - seq0.T_cam_lidar_gt[0, 3] == pytest.approx(-0.594184, abs=1e-6)


# ------------------------------------------------------------------------------ tiny fake layout
PERSPECTIVE = """calib_time: 17-Feb-2016 14:23:48
S_rect_00: 40.000000 20.000000
R_rect_00: 1.000000 0.000000 0.000000 0.000000 1.000000 0.000000 0.000000 0.000000 1.000000
P_rect_00: 30.000000 0.000000 20.000000 0.000000 0.000000 30.000000 10.000000 0.000000 0.000000 0.000000 1.000000 0.000000
S_rect_01: 40.000000 20.000000
R_rect_01: 1.000000 0.000000 0.000000 0.000000 1.000000 0.000000 0.000000 0.000000 1.000000
P_rect_01: 30.000000 0.000000 20.000000 -15.000000 0.000000 30.000000 10.000000 0.000000 0.000000 0.000000 1.000000 0.000000
"""
# camera 00 -> Velodyne: camera z forward = LiDAR x, camera x right = -LiDAR y, camera y down = -LiDAR z
CAM_TO_VELO = "0 0 1 0.8 -1 0 0 0.3 0 -1 0 -0.2\n"
DRIVE = "2013_05_28_drive_0003_sync"


def _fake_root(tmp_path: Path, frames: tuple[int, ...] = (10, 11), scan_frames: tuple[int, ...] | None = None) -> Path:
    root = tmp_path / "KITTI-360"
    (root / "calibration").mkdir(parents=True)
    (root / "calibration" / "perspective.txt").write_text(PERSPECTIVE)
    (root / "calibration" / "calib_cam_to_velo.txt").write_text(CAM_TO_VELO)
    img_dir = root / "data_2d_raw" / DRIVE / "image_00" / "data_rect"
    scan_dir = root / "data_3d_raw" / DRIVE / "velodyne_points" / "data"
    img_dir.mkdir(parents=True)
    scan_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for f in frames:
        cv2.imwrite(str(img_dir / f"{f:010d}.png"), rng.integers(0, 255, (20, 40, 3), dtype=np.uint8))
    for f in frames if scan_frames is None else scan_frames:
        pts = np.column_stack([rng.uniform(2, 10, 50), rng.uniform(-3, 3, 50), rng.uniform(-1, 1, 50), rng.uniform(0, 1, 50)])
        pts.astype(np.float32).tofile(scan_dir / f"{f:010d}.bin")
    return root


def _expected_gt() -> np.ndarray:
    T_velo_cam = np.eye(4)
    T_velo_cam[:3] = np.array(CAM_TO_VELO.split(), float).reshape(3, 4)
    return np.linalg.inv(T_velo_cam)


def test_fake_layout_reads(tmp_path: Path) -> None:
    root = _fake_root(tmp_path)
    seq = load_kitti360(root)
    assert len(seq) == 2 and seq.name == f"kitti360/{DRIVE}"
    np.testing.assert_array_equal(seq.frame_ids, [10, 11])
    assert seq.camera.shape == (20, 40) and (seq.camera.fx, seq.camera.cx, seq.camera.cy) == (30.0, 20.0, 10.0)
    np.testing.assert_allclose(seq.T_cam_lidar_gt, _expected_gt(), atol=1e-12)
    assert seq.image(1).shape == (20, 40, 3) and seq.scan(1).shape == (50, 4)
    # a LiDAR point straight ahead lands on the principal point
    p_cam = seq.T_cam_lidar_gt @ np.array([5.8, 0.3, -0.2, 1.0])
    np.testing.assert_allclose(p_cam[:3], [0, 0, 5.0], atol=1e-12)
    for drive in (3, "3", "0003", DRIVE):
        assert open_dataset("kitti360", root=root, drive=drive, camera="cam0").name == f"kitti360/{DRIVE}"


def test_fake_layout_camera1_baseline(tmp_path: Path) -> None:
    root = _fake_root(tmp_path)
    shutil.copytree(root / "data_2d_raw" / DRIVE / "image_00", root / "data_2d_raw" / DRIVE / "image_01")
    seq = load_kitti360(root, camera="cam1")
    expected = _expected_gt()
    expected[0, 3] -= 0.5  # P_rect_01[0, 3] / fx = -15 / 30
    np.testing.assert_allclose(seq.T_cam_lidar_gt, expected, atol=1e-12)


def test_fake_unpaired_frames_dropped_with_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    root = _fake_root(tmp_path, frames=(10, 11, 12), scan_frames=(11, 12, 13))
    with caplog.at_level(logging.WARNING, logger="lsq_calib.datasets.kitti360"):
        seq = load_kitti360(root, DRIVE, frames="1:")
    np.testing.assert_array_equal(seq.frame_ids, [12])
    assert "dropped 1 frame(s) with an image but no scan and 1 with a scan but no image" in caplog.text


def test_fake_timestamps_and_poses(tmp_path: Path) -> None:
    root = _fake_root(tmp_path, frames=(1, 2, 3))
    (root / "data_2d_raw" / DRIVE / "image_00" / "timestamps.txt").write_text(
        "2013-05-28 08:46:02.000000000\n2013-05-28 08:46:02.100000000\n2013-05-28 08:46:02.250000000\n"
        "2013-05-28 08:46:02.300000000\n")
    # poses for frames 2 and 3 only (KITTI-360 skips frames where the car stands): frame 1 is dropped
    (root / "data_poses" / DRIVE).mkdir(parents=True)
    (root / "data_poses" / DRIVE / "poses.txt").write_text(
        "2 1 0 0 100 0 1 0 200 0 0 1 5\n3 1 0 0 101 0 1 0 200 0 0 1 5\n")
    (root / "calibration" / "calib_cam_to_pose.txt").write_text(
        "image_00: 0 0 1 1.5 -1 0 0 0 0 -1 0 -0.7\nimage_01: 0 0 1 1.5 -1 0 0 0.5 0 -1 0 -0.7\n")
    seq = load_kitti360(root)
    np.testing.assert_array_equal(seq.frame_ids, [2, 3])
    np.testing.assert_allclose(seq.timestamps, [0.25, 0.3], atol=1e-9)  # line k = frame k
    assert seq.has_poses and "poses.txt" in seq.pose_source
    np.testing.assert_allclose(seq.T_world_lidar[0], np.eye(4), atol=1e-12)
    # the IMU moves 1 m along its x axis; the LiDAR is rotated by the same rigid offset: the motion
    # in the LiDAR frame is that offset's rotation applied to (1, 0, 0)
    T_imu_cam = np.eye(4)
    T_imu_cam[:3] = np.array([[0, 0, 1, 1.5], [-1, 0, 0, 0], [0, -1, 0, -0.7]])
    T_imu_lidar = T_imu_cam @ _expected_gt()
    np.testing.assert_allclose(seq.T_world_lidar[1][:3, 3], T_imu_lidar[:3, :3].T @ [1.0, 0, 0], atol=1e-12)


# ------------------------------------------------------------------------------------ bad input
def test_bad_missing_p_rect(tmp_path: Path) -> None:
    root = _fake_root(tmp_path)
    path = root / "calibration" / "perspective.txt"
    path.write_text("".join(ln + "\n" for ln in PERSPECTIVE.splitlines() if not ln.startswith("P_rect_00")))
    with pytest.raises(InputError, match="lacks the field 'P_rect_00'") as exc:
        load_kitti360(root)
    assert exc.value.path == path and "\n" not in str(exc.value)


def test_bad_cam_to_velo_11_numbers(tmp_path: Path) -> None:
    root = _fake_root(tmp_path)
    path = root / "calibration" / "calib_cam_to_velo.txt"
    path.write_text(" ".join(CAM_TO_VELO.split()[:11]) + "\n")
    with pytest.raises(InputError, match="has 11 numbers, expected 12") as exc:
        load_kitti360(root)
    assert exc.value.path == path


def test_bad_missing_image_folder(tmp_path: Path) -> None:
    root = _fake_root(tmp_path)
    shutil.rmtree(root / "data_2d_raw" / DRIVE / "image_00")
    with pytest.raises(InputError, match="rectified image folder not found") as exc:
        load_kitti360(root)
    assert exc.value.path == root / "data_2d_raw" / DRIVE / "image_00" / "data_rect"


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda r: (r / "calibration" / "calib_cam_to_velo.txt").write_text(CAM_TO_VELO.replace("0.8", "abc")),
         "calib_cam_to_velo.txt: T_velo_cam00 is not numeric"),
        (lambda r: (r / "calibration" / "calib_cam_to_velo.txt").write_text("0 0 2 0.8 -1 0 0 0.3 0 -1 0 -0.2"),
         "T_velo_cam00 is not a rigid transform"),
        (lambda r: (r / "calibration" / "perspective.txt").write_text(PERSPECTIVE.replace("P_rect_00: 30.000000", "P_rect_00: x")),
         "perspective.txt: field 'P_rect_00' is not numeric"),
        (lambda r: (r / "calibration" / "perspective.txt").write_text(PERSPECTIVE.replace("S_rect_00: 40.000000", "S_rect_00: 41.000000")),
         "image is 40x20 but S_rect_00 of perspective.txt says 41x20"),
        (lambda r: (r / "calibration" / "perspective.txt").write_text(PERSPECTIVE.replace("R_rect_00: 1.000000", "R_rect_00: 1.100000")),
         "R_rect_00 is not a rotation matrix"),
        (lambda r: (r / "calibration" / "calib_cam_to_velo.txt").unlink(), "calib_cam_to_velo.txt: calibration file not found"),
        (lambda r: shutil.rmtree(r / "data_3d_raw"), "velodyne_points/data: scan folder not found"),
    ],
    ids=["non-numeric-T", "non-rigid-T", "non-numeric-P", "size-vs-S_rect", "bad-R_rect", "no-cam-to-velo", "no-scans"],
)
def test_bad_input_one_line_messages(tmp_path: Path, edit, match: str) -> None:
    root = _fake_root(tmp_path)
    edit(root)
    with pytest.raises(InputError, match=match) as exc:
        load_kitti360(root)
    assert "\n" not in str(exc.value)


def test_bad_drive_and_camera(tmp_path: Path) -> None:
    root = _fake_root(tmp_path)
    with pytest.raises(InputError, match="no drive folder numbered 9 .*found drives: " + DRIVE):
        load_kitti360(root, 9)
    with pytest.raises(InputError, match="drive folder not found"):
        load_kitti360(root, "other_drive")
    with pytest.raises(ConfigError, match="fisheye"):
        load_kitti360(root, camera="cam2")
    with pytest.raises(ConfigError, match="unknown KITTI-360 camera"):
        load_kitti360(root, camera="cam7")
    with pytest.raises(ConfigError, match="needs root"):
        open_dataset("kitti360", camera="cam0")
    (root / "data_2d_raw" / "2013_05_28_drive_0004_sync").mkdir()
    with pytest.raises(ConfigError, match="holds 2 drives: choose one"):
        load_kitti360(root)
    with pytest.raises(InputError, match="KITTI-360 root not found"):
        load_kitti360(tmp_path / "nowhere")


def test_cli_reads_kitti360_and_reports_a_broken_root_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """``--dataset kitti360 --root R`` opens the layout (camera 00 by default); a calibration file
    without P_rect_00 ends with exit 2 and one line naming the file, before any result folder exists."""
    from lsq_calib.cli import main

    root = _fake_root(tmp_path)
    persp = root / "calibration" / "perspective.txt"
    persp.write_text("\n".join(line for line in persp.read_text().splitlines() if not line.startswith("P_rect_00")))
    out = tmp_path / "result"
    code = main(["--dataset", "kitti360", "--root", str(root), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "perspective.txt" in err[0] and "P_rect_00" in err[0]
    assert not out.exists()
