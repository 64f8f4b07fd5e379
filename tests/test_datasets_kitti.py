"""KITTI odometry adaptor on the shared real sample, poses from a pose file, and the registry."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lsq_calib.datasets.kitti import KITTI_ROOT_ENV, kitti_root_from_env, load_kitti_odometry, sequence_name
from lsq_calib.datasets.registry import DATASETS, open_dataset
from lsq_calib.errors import ConfigError, InputError
from lsq_calib.geometry import se3_exp
from lsq_calib.viz import project_scan


def _calib_matrices(path: Path) -> dict[str, np.ndarray]:
    """Independent parse of calib.txt (not the library's reader)."""
    out = {}
    for line in path.read_text().splitlines():
        key, value = line.split(":", 1)
        out[key] = np.array(value.split(), dtype=float).reshape(3, 4)
    return out


def _linked_sample(sample: Path, tmp_path: Path) -> Path:
    """A copy of the sample's sequence 00 made of symlinks (the sample stays read-only)."""
    src = sample / "sequences" / "00"
    dst = tmp_path / "kitti" / "sequences" / "00"
    dst.mkdir(parents=True)
    for item in src.iterdir():
        (dst / item.name).symlink_to(item)
    return tmp_path / "kitti"


@pytest.mark.kitti
def test_sample_frames_camera_and_scan(kitti_sample: Path) -> None:
    seq = load_kitti_odometry(kitti_sample, 0)
    assert len(seq) == 30
    assert seq.name == "kitti/00"
    assert (seq.camera.width, seq.camera.height) == (1242, 375)
    assert seq.camera.fx == pytest.approx(721.5377)
    assert seq.camera.cx == pytest.approx(609.5593)
    assert seq.lens is None  # rectified images: read as they are
    assert seq.image_paths[0].name == "000000.png" and seq.scan_paths[29].name == "000029.bin"
    img = seq.image(0)
    assert img.shape == (375, 1242, 3) and img.dtype == np.uint8
    scan = seq.scan(0)
    assert scan.dtype == np.float32 and scan.ndim == 2 and scan.shape[1] == 4
    assert 100_000 < scan.shape[0] < 130_000
    np.testing.assert_allclose(seq.timestamps, np.arange(30) * 0.1, atol=1e-9)
    assert not seq.has_poses and seq.pose_source == "none"
    np.testing.assert_array_equal(seq.frame_ids, np.arange(30))


@pytest.mark.kitti
def test_sample_ground_truth_extrinsic(kitti_sample: Path) -> None:
    seq = load_kitti_odometry(kitti_sample, "00")
    calib = _calib_matrices(kitti_sample / "sequences" / "00" / "calib.txt")
    P2, Tr = calib["P2"], np.vstack([calib["Tr"], [0, 0, 0, 1]])
    t2 = np.linalg.inv(P2[:, :3]) @ P2[:, 3]
    T_expected = np.eye(4)
    T_expected[:3, 3] = t2
    T_expected = T_expected @ Tr
    np.testing.assert_allclose(seq.T_cam_lidar_gt, T_expected, atol=1e-9, rtol=0)
    # README: camera-2 centre at about (0.270, 0.058, -0.072) m in the velodyne frame
    np.testing.assert_allclose(np.linalg.inv(seq.T_cam_lidar_gt)[:3, 3], [0.270, 0.058, -0.072], atol=1e-3)
    # x ~ P2 @ Tr @ X: the metric extrinsic reproduces KITTI's projective chain
    X = np.array([[10.0, 2.0, -1.0, 1.0], [25.0, -4.0, 0.5, 1.0]])
    x_kitti = (P2 @ Tr @ X.T).T
    uv_kitti = x_kitti[:, :2] / x_kitti[:, 2:]
    p_cam = (seq.T_cam_lidar_gt @ X.T).T[:, :3]
    uv_ours, _ = seq.camera.project(p_cam)
    np.testing.assert_allclose(uv_ours, uv_kitti, atol=1e-6)


@pytest.mark.kitti
def test_sample_frame_selection(kitti_sample: Path) -> None:
    seq = load_kitti_odometry(kitti_sample, 0, frames="0:30:10")
    assert len(seq) == 3
    np.testing.assert_array_equal(seq.frame_ids, [0, 10, 20])
    assert [p.name for p in seq.image_paths] == ["000000.png", "000010.png", "000020.png"]
    assert [p.name for p in seq.scan_paths] == ["000000.bin", "000010.bin", "000020.bin"]
    np.testing.assert_allclose(seq.timestamps, [0.0, 1.0, 2.0], atol=1e-9)
    assert len(load_kitti_odometry(kitti_sample, 0, frames=slice(5, 8))) == 3


@pytest.mark.kitti
def test_sample_ground_truth_projects_into_image(kitti_sample: Path) -> None:
    seq = load_kitti_odometry(kitti_sample, 0)
    scan = seq.scan(0)
    uv, depth = project_scan(seq.camera, seq.T_cam_lidar_gt, scan)
    assert len(uv) > 10_000  # a 64-beam scan fills the lower part of a 1242x375 image
    assert np.all(depth > 0.1)
    assert np.all((uv >= -0.5) & (uv <= np.array([1241.5, 374.5])))
    # the visible points are in front of the car (LiDAR x forward), not behind it
    front = scan[:, 0] > 0
    assert len(uv) < front.sum()
    # the LiDAR looks down at the road: points cover most image columns in the lower half
    lower = uv[:, 1] > 375 / 2
    assert np.unique(np.floor(uv[lower, 0] / 10)).size > 0.9 * 124


@pytest.mark.kitti
def test_missing_camera_folder_named(kitti_sample: Path) -> None:
    with pytest.raises(InputError) as err:
        load_kitti_odometry(kitti_sample, 0, camera="cam3")
    assert err.value.path == kitti_sample / "sequences" / "00" / "image_3"
    assert "not found" in str(err.value)


@pytest.mark.kitti
@pytest.mark.parametrize("where", ["root/poses", "sequence"])
def test_poses_from_cam0_via_Tr(kitti_sample: Path, tmp_path: Path, where: str) -> None:
    root = _linked_sample(kitti_sample, tmp_path)
    rng = np.random.default_rng(3)
    xi = np.zeros((30, 6))
    xi[:, 2] = np.linspace(0.0, 6.0, 30)  # cam0 z forward: the car drives 6 m
    xi[:, 4] = np.linspace(0.0, 0.1, 30)  # and turns a little about cam0 y (down)
    T_world_cam0 = se3_exp(xi + rng.normal(scale=1e-3, size=xi.shape))
    T_world_cam0 = se3_exp(np.array([5.0, 1.0, -3.0, 0.1, 0.2, 0.3])) @ T_world_cam0  # world far from frame 0
    pose_file = root / "poses" / "00.txt" if where == "root/poses" else root / "sequences" / "00" / "poses.txt"
    pose_file.parent.mkdir(exist_ok=True)
    np.savetxt(pose_file, T_world_cam0[:, :3, :4].reshape(30, 12), fmt="%.15e")

    seq = load_kitti_odometry(root, 0)
    calib = _calib_matrices(root / "sequences" / "00" / "calib.txt")
    Tr = np.vstack([calib["Tr"], [0, 0, 0, 1]])
    expected = np.linalg.inv(T_world_cam0[0] @ Tr) @ T_world_cam0 @ Tr
    assert seq.has_poses
    np.testing.assert_allclose(seq.T_world_lidar, expected, atol=1e-9)
    np.testing.assert_allclose(seq.T_world_lidar[0], np.eye(4), atol=1e-12)
    assert "(cam0) via Tr" in seq.pose_source
    assert ("poses/00.txt" if where == "root/poses" else "poses.txt") in seq.pose_source
    # relative LiDAR motion is the cam0 motion seen from the LiDAR
    rel_cam0 = np.linalg.inv(T_world_cam0[3]) @ T_world_cam0[17]
    rel_lidar = np.linalg.inv(seq.T_world_lidar[3]) @ seq.T_world_lidar[17]
    np.testing.assert_allclose(rel_lidar, np.linalg.inv(Tr) @ rel_cam0 @ Tr, atol=1e-9)
    # a selection is anchored at its own first frame
    sub = load_kitti_odometry(root, 0, frames="10:20:5")
    np.testing.assert_allclose(sub.T_world_lidar[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(sub.T_world_lidar[1], np.linalg.inv(expected[10]) @ expected[15], atol=1e-9)


@pytest.mark.kitti
def test_pose_count_mismatch(kitti_sample: Path, tmp_path: Path) -> None:
    root = _linked_sample(kitti_sample, tmp_path)
    (root / "poses").mkdir()
    np.savetxt(root / "poses" / "00.txt", np.tile(np.eye(4)[:3].ravel(), (29, 1)))
    with pytest.raises(InputError) as err:
        load_kitti_odometry(root, 0)
    assert err.value.path == root / "poses" / "00.txt"
    assert "29 poses but 30 frames" in str(err.value)


def test_sequence_names_and_cameras() -> None:
    assert sequence_name(5) == "05" and sequence_name("5") == "05" and sequence_name("12") == "12"
    with pytest.raises(ConfigError):
        load_kitti_odometry("/nonexistent", 0, camera="cam7")


def test_root_from_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv(KITTI_ROOT_ENV, raising=False)
    with pytest.raises(ConfigError, match=KITTI_ROOT_ENV):
        kitti_root_from_env()
    monkeypatch.setenv(KITTI_ROOT_ENV, str(tmp_path))
    assert kitti_root_from_env() == tmp_path


@pytest.mark.kitti
def test_registry_opens_kitti(kitti_sample: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    seq = open_dataset("kitti", root=kitti_sample, seq=0, frames="0:4")
    assert len(seq) == 4 and seq.name == "kitti/00"
    monkeypatch.setenv(KITTI_ROOT_ENV, str(kitti_sample))
    assert len(open_dataset("kitti", seq="00")) == 30  # root from the environment


def test_registry_errors_and_extension(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown dataset kind 'nope'"):
        open_dataset("nope")
    with pytest.raises(ConfigError, match="sequence"):
        open_dataset("kitti", root=tmp_path)
    with pytest.raises(ConfigError, match="path"):
        open_dataset("kitti-raw")
    with pytest.raises(ConfigError, match="path"):
        open_dataset("folder")
    with pytest.raises(InputError):
        open_dataset("folder", path=tmp_path / "missing")
    seen = {}

    def fake_opener(**kwargs):
        seen.update(kwargs)
        return "a sequence"

    monkeypatch.setitem(DATASETS, "fake", fake_opener)  # one line extends the registry
    assert open_dataset("fake", seq=3, frames="0:2") == "a sequence"
    assert seen == {"root": None, "seq": 3, "camera": "cam2", "frames": slice(0, 2), "path": None}
    with pytest.raises(ConfigError, match="integers"):
        open_dataset("fake", frames="a:b")
