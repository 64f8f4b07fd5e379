"""Every bad input gives an InputError that names the file and says what is wrong.

Each case builds a small KITTI-odometry tree (or folder dataset) in tmp_path, breaks one thing,
and checks the error's path and message. The shared sample is not needed (nor touched).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from lsq_calib.datasets.folder import load_folder
from lsq_calib.datasets.kitti import load_kitti_odometry
from lsq_calib.datasets.kitti_raw import load_kitti_raw
from lsq_calib.errors import InputError

W, H = 80, 40
CALIB = {
    "P0": "7.215377e+02 0 6.095593e+02 0 0 7.215377e+02 1.728540e+02 0 0 0 1 0",
    "P1": "7.215377e+02 0 6.095593e+02 -3.875744e+02 0 7.215377e+02 1.728540e+02 0 0 0 1 0",
    "P2": "7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 2.163791e-01 0 0 1 2.745884e-03",
    "P3": "7.215377e+02 0 6.095593e+02 -3.395242e+02 0 7.215377e+02 1.728540e+02 2.199936e+00 0 0 1 2.729905e-03",
    "Tr": "0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27",
}


def _points(n: int = 20) -> np.ndarray:
    rng = np.random.default_rng(7)
    return np.column_stack([rng.uniform(2, 30, n), rng.uniform(-5, 5, (n, 2)), rng.uniform(0, 1, n)]).astype(np.float32)


def _kitti_tree(tmp_path: Path, n: int = 3, calib: dict[str, str] | None = None) -> Path:
    """root/sequences/00 with calib.txt, image_2/, velodyne/ and times.txt; returns root."""
    root = tmp_path / "kitti"
    seq = root / "sequences" / "00"
    (seq / "image_2").mkdir(parents=True)
    (seq / "velodyne").mkdir()
    calib = CALIB if calib is None else calib
    (seq / "calib.txt").write_text("".join(f"{k}: {v}\n" for k, v in calib.items()))
    for i in range(n):
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), np.full((H, W, 3), 40 * i, np.uint8))
        _points().tofile(seq / "velodyne" / f"{i:06d}.bin")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(n)))
    return root


def _seq_dir(root: Path) -> Path:
    return root / "sequences" / "00"


def _expect(path: Path, *words: str):
    """Context manager: an InputError naming ``path`` whose message holds every word."""

    class _Check:
        def __enter__(self):
            self.ctx = pytest.raises(InputError)
            self.info = self.ctx.__enter__()
            return self.info

        def __exit__(self, *exc):
            handled = self.ctx.__exit__(*exc)
            err = self.info.value
            assert err.path == path, f"error names {err.path}, expected {path}"
            assert str(path) in str(err)
            for word in words:
                assert word in str(err), f"'{word}' not in '{err}'"
            return handled

    return _Check()


def test_good_tree_loads(tmp_path: Path) -> None:
    """The base case really loads, so each failure below is due to the one broken thing."""
    root = _kitti_tree(tmp_path)
    seq = load_kitti_odometry(root, 0)
    assert len(seq) == 3 and seq.camera.shape == (H, W)
    assert seq.image(2).shape == (H, W, 3) and seq.scan(1).shape == (20, 4)


def test_missing_root(tmp_path: Path) -> None:
    with _expect(tmp_path / "nowhere", "not found", "sequences/XX", "calib.txt"):
        load_kitti_odometry(tmp_path / "nowhere", 0)


def test_missing_sequence_folder(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    with _expect(root / "sequences" / "05", "sequence folder not found", "found sequences: 00", "velodyne"):
        load_kitti_odometry(root, 5)


def test_missing_calib(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    (_seq_dir(root) / "calib.txt").unlink()
    with _expect(_seq_dir(root) / "calib.txt", "not found", "Tr"):
        load_kitti_odometry(root, 0)


@pytest.mark.parametrize("field, camera", [("P2", "cam2"), ("P3", "cam3"), ("Tr", "cam2")])
def test_calib_without_field(tmp_path: Path, field: str, camera: str) -> None:
    root = _kitti_tree(tmp_path, calib={k: v for k, v in CALIB.items() if k != field})
    with _expect(_seq_dir(root) / "calib.txt", f"lacks the field '{field}'"):
        load_kitti_odometry(root, 0, camera=camera)


def test_calib_field_wrong_size(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path, calib={**CALIB, "Tr": "1 0 0 0 0 1 0 0 0 0 1"})
    with _expect(_seq_dir(root) / "calib.txt", "'Tr' has 11 numbers, expected 12"):
        load_kitti_odometry(root, 0)


@pytest.mark.parametrize("Tr, problem", [
    ("2 0 0 0 0 3 0 0 0 0 5 0", "not a rotation"),
    (" ".join(["0"] * 12), "singular"),
    ("0 -1 0 0 0 0 -1 -0.08 -1 0 0 -0.27", "reflection"),
])
def test_calib_Tr_not_rigid_is_refused_at_read_time(tmp_path: Path, Tr: str, problem: str) -> None:
    root = _kitti_tree(tmp_path, calib={**CALIB, "Tr": Tr})
    with _expect(_seq_dir(root) / "calib.txt", "Tr is not a rigid transform", problem):
        load_kitti_odometry(root, 0)


def test_calib_Tr_as_kitti_stores_it_is_accepted(tmp_path: Path) -> None:
    """KITTI's stored Tr is orthonormal only to about 1e-6: the rigidity check must not be stricter."""
    kitti_tr = ("2.347736981471e-04 -9.999441545438e-01 -1.056347781105e-02 -2.796816941295e-03 "
                "1.044940741659e-02 1.056535364138e-02 -9.998895741176e-01 -7.510879138296e-02 "
                "9.999453885620e-01 1.243653783865e-04 1.045130299567e-02 -2.721327964059e-01")
    root = _kitti_tree(tmp_path, calib={**CALIB, "Tr": kitti_tr})
    assert load_kitti_odometry(root, 0).T_cam_lidar_gt is not None


@pytest.mark.parametrize("P2, problem", [
    ("7.215377e+02 3.0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 0 0 0 1 0", "skew"),
    ("7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 0 0 0 2 0", "last row"),
])
def test_calib_P_that_is_not_a_plain_pinhole_is_refused(tmp_path: Path, P2: str, problem: str) -> None:
    root = _kitti_tree(tmp_path, calib={**CALIB, "P2": P2})
    with _expect(_seq_dir(root) / "calib.txt", "P2[:, :3]", problem):
        load_kitti_odometry(root, 0)


def test_calib_non_numeric_field_is_called_non_numeric(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path, calib={**CALIB, "P2": "seven two one five"})
    with _expect(_seq_dir(root) / "calib.txt", "field 'P2' is not numeric", "seven"):
        load_kitti_odometry(root, 0)


def test_binary_calib_is_refused_naming_the_file(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    (_seq_dir(root) / "calib.txt").write_bytes(bytes(range(256)) * 4)
    with _expect(_seq_dir(root) / "calib.txt", "binary"):
        load_kitti_odometry(root, 0)


def test_raw_velo_to_cam_not_rigid_is_refused(tmp_path: Path) -> None:
    calib = tmp_path / "2011_09_26"
    drive = calib / "2011_09_26_drive_0001_sync"
    (drive / "image_02" / "data").mkdir(parents=True)
    (calib / "calib_cam_to_cam.txt").write_text(
        f"P_rect_02: {CALIB['P2']}\nR_rect_00: 1 0 0 0 1 0 0 0 1\n")
    (calib / "calib_velo_to_cam.txt").write_text("R: 2 0 0 0 3 0 0 0 5\nT: 0 0 0\n")
    with _expect(calib / "calib_velo_to_cam.txt", "not a rigid transform"):
        load_kitti_raw(drive)


def test_timestamps_not_increasing(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    (_seq_dir(root) / "times.txt").write_text("0.0\n0.2\n0.1\n")
    with _expect(_seq_dir(root) / "times.txt", "not increasing", "line 3"):
        load_kitti_odometry(root, 0)


@pytest.mark.parametrize("kind", ["folder", "dangling link"])
def test_scan_replaced_by_a_folder_or_dangling_link_is_named(tmp_path: Path, kind: str) -> None:
    root = _kitti_tree(tmp_path)
    scan = _seq_dir(root) / "velodyne" / "000001.bin"
    scan.unlink()
    if kind == "folder":
        scan.mkdir()
    else:
        scan.symlink_to(tmp_path / "nowhere.bin")
    with _expect(scan, "folder" if kind == "folder" else "dangling link"):
        load_kitti_odometry(root, 0)


def test_bin_size_not_multiple_of_16(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    scan = _seq_dir(root) / "velodyne" / "000001.bin"
    scan.write_bytes(scan.read_bytes()[:-4])
    seq = load_kitti_odometry(root, 0)
    with _expect(scan, "not a multiple of 16"):
        seq.scan(1)


@pytest.mark.parametrize("value, word", [(np.nan, "NaN"), (np.inf, "infinite"), (-np.inf, "infinite")])
def test_non_finite_points(tmp_path: Path, value: float, word: str) -> None:
    root = _kitti_tree(tmp_path)
    scan = _seq_dir(root) / "velodyne" / "000002.bin"
    pts = _points()
    pts[5, 1] = value
    pts.tofile(scan)
    seq = load_kitti_odometry(root, 0)
    with _expect(scan, word, "1 NaN or infinite point(s) of 20"):
        seq.scan(2)


def test_empty_scan(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    scan = _seq_dir(root) / "velodyne" / "000000.bin"
    scan.write_bytes(b"")
    seq = load_kitti_odometry(root, 0)
    with _expect(scan, "empty"):
        seq.scan(0)


def test_garbage_first_image(tmp_path: Path) -> None:
    """The first image sets the camera size, so garbage there fails at load time."""
    root = _kitti_tree(tmp_path)
    img = _seq_dir(root) / "image_2" / "000000.png"
    img.write_bytes(b"this is not a png at all" * 10)
    with _expect(img, "cannot decode image"):
        load_kitti_odometry(root, 0)


def test_garbage_later_image(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    img = _seq_dir(root) / "image_2" / "000002.png"
    img.write_bytes(np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8).tobytes())
    seq = load_kitti_odometry(root, 0)
    with _expect(img, "cannot decode image"):
        seq.image(2)


def test_wrongly_sized_image(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    img = _seq_dir(root) / "image_2" / "000001.png"
    cv2.imwrite(str(img), np.zeros((H + 2, W - 10, 3), np.uint8))
    seq = load_kitti_odometry(root, 0)
    assert seq.image(0).shape == (H, W, 3)
    with _expect(img, f"image is {W - 10}x{H + 2} but the camera expects {W}x{H}"):
        seq.image(1)


def test_image_scan_count_mismatch(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    (_seq_dir(root) / "velodyne" / "000002.bin").unlink()
    (_seq_dir(root) / "times.txt").unlink()
    with _expect(_seq_dir(root), "3 images in image_2/ but 2 scans in velodyne/"):
        load_kitti_odometry(root, 0)


def test_image_scan_names_differ(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    velo = _seq_dir(root) / "velodyne"
    (velo / "000002.bin").rename(velo / "000003.bin")
    with _expect(_seq_dir(root), "000002.png pairs with scan 000003.bin"):
        load_kitti_odometry(root, 0)


def test_no_scans(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    for f in (_seq_dir(root) / "velodyne").iterdir():
        f.unlink()
    with _expect(_seq_dir(root) / "velodyne", "no scan files"):
        load_kitti_odometry(root, 0)


def test_times_count_mismatch(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    (_seq_dir(root) / "times.txt").write_text("0.0\n0.1\n")
    with _expect(_seq_dir(root) / "times.txt", "2 timestamps but 3 frames"):
        load_kitti_odometry(root, 0)


def test_times_absent_gives_steps(tmp_path: Path) -> None:
    root = _kitti_tree(tmp_path)
    (_seq_dir(root) / "times.txt").unlink()
    np.testing.assert_allclose(load_kitti_odometry(root, 0).timestamps, [0.0, 0.1, 0.2])


@pytest.mark.parametrize(
    "text, problem",
    [
        ("1 0 0 0 0 1 0 0 0 0 1\n" * 3, "needs 12 numbers"),
        ("1 0 0 0 0 1 0 0 0 0 1 zero\n" * 3, "cannot parse poses"),
        ("1 0 0 0 0 1 0 0 0 0 1 nan\n" * 3, "NaN or infinite"),
    ],
)
def test_malformed_pose_file(tmp_path: Path, text: str, problem: str) -> None:
    root = _kitti_tree(tmp_path)
    (root / "poses").mkdir()
    (root / "poses" / "00.txt").write_text(text)
    with _expect(root / "poses" / "00.txt", problem):
        load_kitti_odometry(root, 0)


# ----------------------------------------------------------------------------- folder format
def _folder(tmp_path: Path, n: int = 2) -> Path:
    folder = tmp_path / "rig"
    (folder / "images").mkdir(parents=True)
    (folder / "scans").mkdir()
    for i in range(n):
        cv2.imwrite(str(folder / "images" / f"{i}.png"), np.zeros((H, W, 3), np.uint8))
        _points().tofile(folder / "scans" / f"{i}.bin")
    (folder / "intrinsics.yaml").write_text(f"width: {W}\nheight: {H}\nfx: 60\nfy: 60\ncx: 40\ncy: 20\n")
    return folder


def test_intrinsics_missing_fields(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    assert len(load_folder(folder)) == 2
    (folder / "intrinsics.yaml").write_text(f"width: {W}\nfx: 60\nfy: 60\n")
    with _expect(folder / "intrinsics.yaml", "lacks height, cx, cy"):
        load_folder(folder)


def test_intrinsics_file_missing(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    (folder / "intrinsics.yaml").unlink()
    with _expect(folder / "intrinsics.yaml", "intrinsics file not found"):
        load_folder(folder)


def test_folder_count_mismatch(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    (folder / "scans" / "1.bin").unlink()
    with _expect(folder, "2 images in images/ but 1 scans in scans/"):
        load_folder(folder)


def test_folder_malformed_poses(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    (folder / "poses.txt").write_text("1 0 0 0\n0 1 0 0\n")
    with _expect(folder / "poses.txt", "needs 12 numbers"):
        load_folder(folder)
    (folder / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with _expect(folder / "poses.txt", "1 poses but 2 frames"):
        load_folder(folder)


def test_folder_bad_extrinsic(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    (folder / "extrinsic_init.yaml").write_text("T_cam_lidar: [1, 2, 3]\n")
    with _expect(folder / "extrinsic_init.yaml", "16 numbers"):
        load_folder(folder)


def test_folder_unsupported_scan_type_ignored_then_missing(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    for f in (folder / "scans").iterdir():
        f.rename(f.with_suffix(".xyz"))
    with _expect(folder / "scans", "no scan files", ".pcd"):
        load_folder(folder)


def test_raw_missing_calibration(tmp_path: Path) -> None:
    drive = tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync"
    (drive / "image_02" / "data").mkdir(parents=True)
    with _expect(tmp_path / "2011_09_26" / "calib_cam_to_cam.txt", "calibration file not found", "velodyne_points"):
        load_kitti_raw(drive)
    with _expect(tmp_path / "elsewhere", "not found"):
        load_kitti_raw(tmp_path / "elsewhere")


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
@pytest.mark.parametrize("ascii_format", [True, False])
def test_point_cloud_cut_short_is_refused_not_zero_filled(tmp_path: Path, suffix: str, ascii_format: bool) -> None:
    """open3d reads a PCD / PLY whose body is shorter than its header says as the declared number
    of points (zero-filled) with only a warning: the reader refuses it, and reads the whole file."""
    import open3d as o3d

    points = _points(50)[:, :3].astype(np.float64)
    path = tmp_path / f"scan{suffix}"
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)),
                             write_ascii=ascii_format)
    from lsq_calib.datasets.io import read_point_cloud

    np.testing.assert_allclose(read_point_cloud(path)[:, :3], points, rtol=1e-5, atol=1e-4)  # ascii: 6 digits
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - (len(data) // 3)])
    with _expect(path, "cut short"):
        read_point_cloud(path)
