"""KITTI raw drives (built from the shared sample) and the generic folder format."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lsq_calib.datasets.folder import load_folder, read_transform
from lsq_calib.datasets.kitti import load_kitti_odometry
from lsq_calib.datasets.kitti_raw import EARTH_RADIUS_M, load_kitti_raw, oxts_to_T_world_imu, rotation_rpy
from lsq_calib.datasets.registry import open_dataset
from lsq_calib.errors import InputError
from lsq_calib.geometry import se3_exp, se3_from_rt

STAMPS = [
    "2011-09-26 13:02:25.964389445",
    "2011-09-26 13:02:26.074555000",
    "2011-09-26 13:02:26.180000001",
]


def _raw_drive(sample: Path, tmp_path: Path, n: int = 3, cameras: tuple[int, ...] = (2,)) -> Path:
    """KITTI raw layout in tmp_path from the sample's first ``n`` frames and its raw_calib files."""
    date = tmp_path / "2011_09_26"
    drive = date / "2011_09_26_drive_0060_sync"
    (drive / "velodyne_points" / "data").mkdir(parents=True)
    for f in (sample / "raw_calib").iterdir():
        shutil.copy(f, date / f.name)
    src = sample / "sequences" / "00"
    for cam in cameras:
        (drive / f"image_0{cam}" / "data").mkdir(parents=True)
        (drive / f"image_0{cam}" / "timestamps.txt").write_text("\n".join(STAMPS[:n]) + "\n")
    for i in range(n):
        for cam in cameras:  # the sample has only cam2 images; the same pixels stand in for cam3
            shutil.copy(src / "image_2" / f"{i:06d}.png", drive / f"image_0{cam}" / "data" / f"{i:010d}.png")
        shutil.copy(src / "velodyne" / f"{i:06d}.bin", drive / "velodyne_points" / "data" / f"{i:010d}.bin")
    return drive


@pytest.mark.kitti
@pytest.mark.parametrize("camera", ["cam2", "cam3"])
def test_raw_ground_truth_equals_odometry_calib(kitti_sample: Path, tmp_path: Path, camera: str) -> None:
    drive = _raw_drive(kitti_sample, tmp_path, cameras=(2, 3))
    raw = load_kitti_raw(drive, camera=camera)
    odo = load_kitti_odometry(kitti_sample, 0, camera="cam2")
    assert len(raw) == 3 and raw.camera.shape == (375, 1242)
    assert raw.scan(2).shape == odo.scan(2).shape
    if camera == "cam2":
        ref = odo.T_cam_lidar_gt
    else:  # the odometry calib of cam3, computed from P3 and Tr as the odometry adaptor documents
        calib = dict(line.split(":", 1) for line in (kitti_sample / "sequences/00/calib.txt").read_text().splitlines())
        P3 = np.array(calib["P3"].split(), float).reshape(3, 4)
        Tr = np.vstack([np.array(calib["Tr"].split(), float).reshape(3, 4), [0, 0, 0, 1]])
        ref = se3_from_rt(np.eye(3), np.linalg.solve(P3[:, :3], P3[:, 3])) @ Tr
    # calib.txt's Tr is R_rect_00 @ [R|T] of the raw files: they agree to rounding (measured ~5e-14)
    np.testing.assert_allclose(raw.T_cam_lidar_gt, ref, atol=1e-9, rtol=0)
    np.testing.assert_allclose(raw.camera.K, odo.camera.K, atol=1e-9)


@pytest.mark.kitti
def test_raw_timestamps_selection_and_registry(kitti_sample: Path, tmp_path: Path) -> None:
    drive = _raw_drive(kitti_sample, tmp_path)
    raw = load_kitti_raw(drive, calib_dir=drive.parent, frames="1:3")
    np.testing.assert_array_equal(raw.frame_ids, [1, 2])
    np.testing.assert_allclose(raw.timestamps, [0.110165555, 0.215610556], atol=1e-9)
    assert not raw.has_poses
    via = open_dataset("kitti-raw", path=drive)
    assert via.name == "kitti-raw/2011_09_26_drive_0060_sync" and len(via) == 3


@pytest.mark.kitti
def test_raw_unrectified_images_rejected(kitti_sample: Path, tmp_path: Path) -> None:
    drive = _raw_drive(kitti_sample, tmp_path, n=1)
    first = drive / "image_02" / "data" / "0000000000.png"
    cv2.imwrite(str(first), np.zeros((512, 1392, 3), np.uint8))  # the unrectified size
    with pytest.raises(InputError) as err:
        load_kitti_raw(drive)
    assert err.value.path == first and "S_rect_02" in str(err.value)


def test_rotation_rpy_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    angles = rng.uniform(-np.pi, np.pi, size=(20, 3))  # roll, pitch, yaw
    R = rotation_rpy(angles[:, 0], angles[:, 1], angles[:, 2])
    R_ref = Rotation.from_euler("ZYX", angles[:, ::-1]).as_matrix()  # intrinsic: Rz(yaw) Ry(pitch) Rx(roll)
    np.testing.assert_allclose(R, R_ref, atol=1e-12)


def _oxts_rows(T_world_imu: np.ndarray, lat0: float) -> np.ndarray:
    """Inverse of the devkit's Mercator projection: lat, lon, alt, roll, pitch, yaw per pose."""
    scale = np.cos(np.radians(lat0))
    t = T_world_imu[:, :3, 3]
    lon = np.degrees(t[:, 0] / (scale * EARTH_RADIUS_M))
    lat = np.degrees(2.0 * np.arctan(np.exp(t[:, 1] / (scale * EARTH_RADIUS_M)))) - 90.0
    ypr = Rotation.from_matrix(T_world_imu[:, :3, :3]).as_euler("ZYX")
    return np.column_stack([lat, lon, t[:, 2], ypr[:, 2], ypr[:, 1], ypr[:, 0]])


@pytest.mark.kitti
def test_raw_oxts_poses(kitti_sample: Path, tmp_path: Path) -> None:
    drive = _raw_drive(kitti_sample, tmp_path)
    lat0 = 49.011
    # place the trajectory where lat0 lies on the Mercator y axis
    y0 = np.cos(np.radians(lat0)) * EARTH_RADIUS_M * np.log(np.tan(np.radians(90 + lat0) / 2))
    xi = np.array([[0, 0, 0, 0.01, -0.02, 1.0], [3.0, 1.0, 0.1, 0.01, -0.02, 1.05], [6.5, 2.5, 0.15, 0.0, -0.01, 1.1]])
    T_world_imu = se3_exp(xi)
    T_world_imu[:, :3, 3] += [950_000.0, y0, 110.0]
    rows = _oxts_rows(T_world_imu, lat0)
    assert rows[0, 0] == pytest.approx(lat0, abs=1e-9)
    (drive / "oxts" / "data").mkdir(parents=True)
    for i, row in enumerate(rows):  # 30 values per real file; the extra ones are unused here
        values = np.concatenate([row, np.zeros(24)])
        (drive / "oxts" / "data" / f"{i:010d}.txt").write_text(" ".join(f"{v:.15f}" for v in values) + "\n")
    np.testing.assert_allclose(oxts_to_T_world_imu(rows), T_world_imu, atol=1e-6)

    raw = load_kitti_raw(drive)
    imu = dict(line.split(":", 1) for line in (drive.parent / "calib_imu_to_velo.txt").read_text().splitlines())
    T_velo_imu = se3_from_rt(np.array(imu["R"].split(), float).reshape(3, 3), np.array(imu["T"].split(), float))
    T_world_lidar = T_world_imu @ np.linalg.inv(T_velo_imu)
    expected = np.linalg.inv(T_world_lidar[0]) @ T_world_lidar
    assert raw.pose_source.startswith("oxts")
    np.testing.assert_allclose(raw.T_world_lidar, expected, atol=1e-6)
    np.testing.assert_allclose(raw.T_world_lidar[0], np.eye(4), atol=1e-12)
    # bad oxts: a file with too few values is named
    bad = drive / "oxts" / "data" / "0000000001.txt"
    bad.write_text("49.0 8.4 110.0\n")
    with pytest.raises(InputError) as err:
        load_kitti_raw(drive)
    assert err.value.path == bad and "lat, lon, alt" in str(err.value)


# ----------------------------------------------------------------------------- folder format
def _write_folder(tmp_path: Path, n: int = 4, size: tuple[int, int] = (64, 48)) -> Path:
    folder = tmp_path / "rig"
    (folder / "images").mkdir(parents=True)
    (folder / "scans").mkdir()
    rng = np.random.default_rng(1)
    w, h = size
    for i in range(n):
        cv2.imwrite(str(folder / "images" / f"img_{i:03d}.png"), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        pts = np.column_stack([rng.uniform(2, 20, 50), rng.uniform(-5, 5, (50, 2)), rng.uniform(0, 1, 50)])
        pts.astype(np.float32).tofile(folder / "scans" / f"scan_{i + 100:05d}.bin")  # names need not match
    (folder / "intrinsics.yaml").write_text(f"width: {w}\nheight: {h}\nfx: 50.0\nfy: 51.0\ncx: 31.5\ncy: 23.5\n")
    return folder


def test_folder_minimal(tmp_path: Path) -> None:
    folder = _write_folder(tmp_path)
    seq = load_folder(folder)
    assert len(seq) == 4 and seq.name == "folder/rig"
    assert (seq.camera.fx, seq.camera.fy, seq.camera.width, seq.camera.height) == (50.0, 51.0, 64, 48)
    assert seq.image(3).shape == (48, 64, 3)
    assert seq.scan(0).shape == (50, 4)
    assert seq.scan_paths[0].name == "scan_00100.bin"
    np.testing.assert_allclose(seq.timestamps, [0, 0.1, 0.2, 0.3])
    assert not seq.has_poses and seq.T_cam_lidar_gt is None and seq.T_cam_lidar_init is None


def test_folder_full(tmp_path: Path) -> None:
    import open3d as o3d

    folder = _write_folder(tmp_path)
    # one scan as .pcd with intensity: mixed scan formats are allowed
    xyz = np.array([[5.0, 0.0, 0.0], [6.0, 1.0, -1.0]])
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz.astype(np.float32)))
    pcd.point["intensity"] = o3d.core.Tensor(np.array([[0.25], [0.75]], np.float32))
    (folder / "scans" / "scan_00103.bin").unlink()
    o3d.t.io.write_point_cloud(str(folder / "scans" / "scan_00103.pcd"), pcd)
    T_world_lidar = se3_exp(np.column_stack([np.arange(4.0), np.zeros((4, 4)), np.linspace(0, 0.3, 4)]))
    np.savetxt(folder / "poses.txt", T_world_lidar[:, :3, :4].reshape(4, 12))
    (folder / "timestamps.txt").write_text("10.0\n10.05\n10.1\n10.15\n")
    T_gt = se3_exp(np.array([0.1, -0.05, 0.2, 1.2, -1.2, 1.2]))
    T_init = se3_exp(np.array([0.0, 0.0, 0.0, 1.2, -1.2, 1.2]))
    (folder / "extrinsic_gt.txt").write_text("# T_cam_lidar\n" + "\n".join(" ".join(f"{v:.17g}" for v in r) for r in T_gt))
    (folder / "extrinsic_init.json").write_text(json.dumps({"T_cam_lidar": T_init.tolist()}))
    seq = load_folder(folder, frames="1:")
    assert len(seq) == 3
    np.testing.assert_array_equal(seq.frame_ids, [1, 2, 3])
    np.testing.assert_allclose(seq.timestamps, [10.05, 10.1, 10.15])
    assert seq.pose_source == "poses.txt"
    np.testing.assert_allclose(seq.T_world_lidar, T_world_lidar[1:], atol=1e-12)  # used as given
    np.testing.assert_allclose(seq.T_cam_lidar_gt, T_gt, atol=1e-15)
    np.testing.assert_allclose(seq.T_cam_lidar_init, T_init, atol=1e-15)
    scan = seq.scan(2)
    np.testing.assert_allclose(scan, [[5, 0, 0, 0.25], [6, 1, -1, 0.75]])


@pytest.mark.parametrize(
    "name, text",
    [
        ("T.yaml", "- [{r0}]\n- [{r1}]\n- [{r2}]\n- [0, 0, 0, 1]\n"),
        ("T.yml", "T_cam_lidar: [{r0}, {r1}, {r2}, 0, 0, 0, 1]\n"),
        ("T.json", '[{r0}, {r1}, {r2}, 0, 0, 0, 1]'),
        ("T.json", '{{"T_cam_lidar": [[{r0}], [{r1}], [{r2}]]}}'),
        ("T.txt", "# comment\n{r0}\n{r1}\n{r2}\n0 0 0 1  # last row\n"),
        ("T.txt", "{r0}, {r1}, {r2}"),
    ],
)
def test_read_transform_forms(tmp_path: Path, name: str, text: str) -> None:
    T = se3_exp(np.array([0.3, -0.2, 0.1, 0.5, -0.4, 2.0]))
    rows = {f"r{i}": ", ".join(f"{v:.17g}" for v in T[i]) for i in range(3)}
    path = tmp_path / name
    path.write_text(text.format(**rows))
    np.testing.assert_allclose(read_transform(path), T, atol=1e-15)


@pytest.mark.parametrize(
    "name, text, problem",
    [
        ("T.txt", " ".join(["1"] * 15), "found 15"),
        ("T.txt", "1 0 0 0 0 2 0 0 0 0 1 0 0 0 0 1", "not a rigid transform"),
        ("T.txt", "1 0 0 0 0 1 0 0 0 0 1 nan 0 0 0 1", "NaN"),
        ("T.txt", "1 0 0 x", "cannot parse"),
        ("T.yaml", "other: [1, 2]\n", "lacks the key 'T_cam_lidar'"),
        ("T.json", "{not json", "cannot parse"),
        ("T.yaml", "T_cam_lidar: [[1, 0], [0, 1]]\n", "found 4"),
    ],
)
def test_read_transform_errors(tmp_path: Path, name: str, text: str, problem: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(InputError) as err:
        read_transform(path)
    assert err.value.path == path
    assert problem in str(err.value)


def test_folder_ambiguous_files_and_registry(tmp_path: Path) -> None:
    folder = _write_folder(tmp_path)
    assert len(open_dataset("folder", path=folder, frames="0:2")) == 2
    (folder / "intrinsics.json").write_text(json.dumps({"width": 64, "height": 48, "fx": 1, "fy": 1, "cx": 0, "cy": 0}))
    with pytest.raises(InputError, match="several intrinsics files"):
        load_folder(folder)
