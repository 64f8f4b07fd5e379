"""The command line on hostile inputs: each case builds a malformed dataset, config or option in
tmp_path, runs ``python -m lsq_calib`` in a subprocess and checks that it fails cleanly:

- an exit code from the documented set (2 bad input, 3 bad option; see lsq_calib.cli);
- stderr's last line is ``lsq-calib: error: ...`` naming the file or option and the problem;
- no traceback (and no crash: a signal gives a negative return code);
- the user's input folders unchanged (hashed before and after), and no result folder made: every
  case fails before odometry runs and before the result folder is created.

The bases are a small dataset in the generic folder format and a KITTI odometry tree, both
written here from synthetic arrays, and a copy of a few files of the shared KITTI sample
(``LSQ_CALIB_KITTI_SAMPLE``; those cases skip without it). The bases themselves load, so each
failure is due to the one thing broken.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

from lsq_calib.app import open_sequence
from lsq_calib.datasets.io import read_image

KITTI_SAMPLE_ENV = "LSQ_CALIB_KITTI_SAMPLE"  # as tests/conftest.py names it

REPO = Path(__file__).resolve().parents[1]
#: the exit codes lsq_calib.cli documents
DOCUMENTED_EXIT_CODES = {1, 2, 3, 4, 5, 6, 130}
W, H = 80, 40
P2 = "7.215377e+01 0 4.0e+01 4.485728e+00 0 7.215377e+01 2.0e+01 2.163791e-01 0 0 1 2.745884e-03"
TR = "0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27"
NON_UTF8 = os.fsdecode(b"caf\xe9")  # Latin-1 bytes: not UTF-8


# ------------------------------------------------------------------------------ bases
def _points(n: int = 200, seed: int = 7) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(2, 30, n), rng.uniform(-5, 5, (n, 2)), rng.uniform(0, 1, n)]).astype(np.float32)


def _png(path: Path, width: int = W, height: int = H, value: int = 90) -> None:
    ok, data = cv2.imencode(".png", np.full((height, width, 3), value, np.uint8))
    assert ok
    path.write_bytes(data.tobytes())


def folder_base(root: Path, n: int = 3) -> Path:
    """A dataset in the generic folder format (no poses: odometry would be next)."""
    folder = root / "rig"
    (folder / "images").mkdir(parents=True)
    (folder / "scans").mkdir()
    (folder / "intrinsics.yaml").write_text(f"width: {W}\nheight: {H}\nfx: 72.0\nfy: 72.0\ncx: 40.0\ncy: 20.0\n")
    for i in range(n):
        _png(folder / "images" / f"{i:06d}.png", value=40 * i)
        _points(seed=i).tofile(folder / "scans" / f"{i:06d}.bin")
    (folder / "timestamps.txt").write_text("".join(f"{0.1 * i:.3f}\n" for i in range(n)))
    (folder / "extrinsic_gt.yaml").write_text("T_cam_lidar: [[0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27], [0, 0, 0, 1]]\n")
    return folder


def kitti_base(root: Path, n: int = 3, calib: dict[str, str] | None = None) -> Path:
    """A KITTI odometry root with sequences/00 (calib.txt, image_2/, velodyne/, times.txt)."""
    seq = root / "kitti" / "sequences" / "00"
    (seq / "image_2").mkdir(parents=True)
    (seq / "velodyne").mkdir()
    calib = {"P0": P2, "P1": P2, "P2": P2, "P3": P2, "Tr": TR, **(calib or {})}
    (seq / "calib.txt").write_text("".join(f"{k}: {v}\n" for k, v in calib.items()))
    for i in range(n):
        _png(seq / "image_2" / f"{i:06d}.png", value=40 * i)
        _points(seed=i).tofile(seq / "velodyne" / f"{i:06d}.bin")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(n)))
    return root / "kitti"


def sample_base(root: Path, n: int = 3) -> Path:
    """A KITTI odometry root holding a copy of the first ``n`` frames of the shared sample."""
    sample = os.environ.get(KITTI_SAMPLE_ENV, "")
    if not sample or not Path(sample).is_dir():
        pytest.skip(f"real KITTI sample not configured: set {KITTI_SAMPLE_ENV} to the kitti_raw_2011_09_26_0060 folder")
    src = Path(sample) / "sequences" / "00"
    seq = root / "kitti" / "sequences" / "00"
    (seq / "image_2").mkdir(parents=True)
    (seq / "velodyne").mkdir()
    shutil.copy(src / "calib.txt", seq / "calib.txt")
    (seq / "times.txt").write_text("".join((src / "times.txt").read_text().splitlines(keepends=True)[:n]))
    for name in sorted(p.name for p in (src / "image_2").iterdir())[:n]:
        shutil.copy(src / "image_2" / name, seq / "image_2" / name)
    for name in sorted(p.name for p in (src / "velodyne").iterdir())[:n]:
        shutil.copy(src / "velodyne" / name, seq / "velodyne" / name)
    return root / "kitti"


def raw_base(root: Path, n: int = 3) -> Path:
    """A KITTI raw drive (date folder with the shared sample's raw calibration, image_02/ and
    velodyne_points/ holding its first ``n`` frames, and image_02/timestamps.txt); returns the drive."""
    kitti = sample_base(root / "copy", n)
    src = Path(os.environ[KITTI_SAMPLE_ENV]) / "raw_calib"
    date = root / "2011_09_26"
    drive = date / "2011_09_26_drive_0060_sync"
    (drive / "image_02").mkdir(parents=True)
    (drive / "velodyne_points").mkdir()
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        shutil.copy(src / name, date / name)
    shutil.move(str(_seq(kitti) / "image_2"), str(drive / "image_02" / "data"))
    shutil.move(str(_seq(kitti) / "velodyne"), str(drive / "velodyne_points" / "data"))
    shutil.rmtree(root / "copy")
    (drive / "image_02" / "timestamps.txt").write_text(
        "".join(f"2011-09-26 13:02:{25 + 0.1 * i:012.9f}\n" for i in range(n)))
    return drive


BASES: dict[str, Callable[[Path], Path]] = {"folder": folder_base, "kitti": kitti_base, "sample": sample_base,
                                            "raw": raw_base}
DATASET_ARGS = {
    "folder": lambda d: ["--dataset", "folder", "--path", str(d)],
    "kitti": lambda d: ["--dataset", "kitti", "--root", str(d), "--seq", "0"],
    "sample": lambda d: ["--dataset", "kitti", "--root", str(d), "--seq", "0"],
    "raw": lambda d: ["--dataset", "kitti-raw", "--path", str(d)],
}


# ------------------------------------------------------------------------------ breaking one thing
def _replace_line(path: Path, key: str, value: str) -> None:
    lines = [f"{key}: {value}" if ln.partition(":")[0].strip() == key else ln for ln in path.read_text().splitlines()]
    path.write_text("\n".join(lines) + "\n")


def _seq(d: Path) -> Path:
    return d / "sequences" / "00"


def _first(folder: Path, index: int = 1) -> Path:
    return sorted(folder.iterdir())[index]


def _rewrite_scan(path: Path, change: Callable[[np.ndarray], np.ndarray]) -> None:
    change(np.fromfile(path, np.float32).reshape(-1, 4)).astype(np.float32).tofile(path)


def _nan_point(points: np.ndarray) -> np.ndarray:
    points[3, 1] = np.nan
    return points


def _dangling(path: Path) -> None:
    path.unlink()
    path.symlink_to(path.parent / "gone.bin")


def _folder_in_place(path: Path) -> None:
    path.unlink()
    path.mkdir()


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:-5])


def _cut_half(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


BINARY = bytes(range(256)) * 8


@dataclass
class Case:
    id: str
    base: str
    breaks: Callable[[Path, Path], object] | None = None  # (dataset folder, tmp_path); may return a new folder
    args: Callable[[Path, Path], list[str]] = field(default=lambda d, t: [])  # extra options
    expect: tuple[str, ...] = ()  # words of the last stderr line (the file or option and the problem)
    code: int = 2
    dataset_args: bool = True


def _intr(text: str) -> Callable[[Path, Path], None]:
    return lambda d, t: (d / "intrinsics.yaml").write_text(f"width: {W}\nheight: {H}\n{text}\n")


def _gt(text: str) -> Callable[[Path, Path], None]:
    return lambda d, t: (d / "extrinsic_gt.yaml").write_text(text)


def _calib(key: str, value: str) -> Callable[[Path, Path], None]:
    return lambda d, t: _replace_line(_seq(d) / "calib.txt", key, value)


def _raw(name: str, key: str, value: str) -> Callable[[Path, Path], None]:
    return lambda d, t: _replace_line(d.parent / name, key, value)


def _write(rel: str, data: bytes | str) -> Callable[[Path, Path], None]:
    def go(d: Path, t: Path) -> None:
        path = d / rel
        path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)
    return go


def _config(text: str) -> Callable[[Path, Path], list[str]]:
    def go(d: Path, t: Path) -> list[str]:
        path = t / "config.yaml"
        path.write_text(text)
        return ["--config", str(path)]
    return go


def _config_bytes(data: bytes) -> Callable[[Path, Path], list[str]]:
    def go(d: Path, t: Path) -> list[str]:
        (t / "config.yaml").write_bytes(data)
        return ["--config", str(t / "config.yaml")]
    return go


def _init_file(data: bytes | str, name: str = "init.txt") -> Callable[[Path, Path], list[str]]:
    def go(d: Path, t: Path) -> list[str]:
        path = t / name
        path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)
        return ["--init", str(path)]
    return go


def _remove(rel: str) -> Callable[[Path, Path], None]:
    return lambda d, t: (d / rel).unlink()


def _non_utf8_image(d: Path, t: Path) -> None:
    (d / "images" / "000001.png").unlink()
    (d / "images" / f"000001_{NON_UTF8}.jpg").write_bytes(b"not a jpeg at all")


def _non_utf8_dataset_path(d: Path, t: Path) -> Path:
    """The dataset moved below a non-UTF-8 folder name, with a bad distortion entry in its intrinsics."""
    moved = d.parent / NON_UTF8 / "rig"
    moved.parent.mkdir()
    d.rename(moved)
    _intr("fx: 72\nfy: 72\ncx: 40\ncy: 20\ndistortion: [0.1, 0, 0]")(moved, t)
    return moved


def _pcd_scans(d: Path, t: Path) -> None:
    for path in sorted((d / "scans").iterdir()):
        path.unlink()
        path.with_suffix(".pcd").write_bytes(b"\x00garbage, not a point cloud" * 10)


def _ply_cut_short(d: Path, t: Path) -> None:
    """Binary PLY scans, the second cut short (open3d would read it zero-filled)."""
    for k, path in enumerate(sorted((d / "scans").iterdir())):
        xyz = np.fromfile(path, np.float32).reshape(-1, 4)[:, :3]
        path.unlink()
        header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\nproperty float x\n"
                  "property float y\nproperty float z\nend_header\n").encode()
        body = xyz.astype("<f4").tobytes()
        path.with_suffix(".ply").write_bytes(header + (body[: len(body) // 2] if k == 1 else body))


def _below_file(d: Path, t: Path) -> list[str]:
    (t / "a_file").write_text("x")
    return ["--out", str(t / "a_file" / "out")]


def _not_empty_out(d: Path, t: Path) -> list[str]:
    (t / "full").mkdir()
    (t / "full" / "keep.txt").write_text("mine")
    return ["--out", str(t / "full")]


CASES = [
    # --- folder format: intrinsics
    Case("intrinsics-distortion-count", "folder", _intr("fx: 72\nfy: 72\ncx: 40\ncy: 20\ndistortion: [0.1, 0, 0]"),
         expect=("intrinsics.yaml", "distortion model plumb_bob takes 4 or 5 coefficients, got 3")),
    Case("intrinsics-fisheye-6-coefficients", "folder",
         _intr("fx: 72\nfy: 72\ncx: 40\ncy: 20\ndistortion_model: equidistant\ndistortion: [0, 0, 0, 0, 0, 0.01]"),
         expect=("intrinsics.yaml", "equidistant takes 4 coefficients")),
    Case("intrinsics-unknown-model", "folder",
         _intr("fx: 72\nfy: 72\ncx: 40\ncy: 20\ndistortion_model: omnidirectional\ndistortion: [0.1, 0, 0, 0]"),
         expect=("intrinsics.yaml", "unknown distortion model 'omnidirectional'")),
    Case("intrinsics-skew", "folder", _intr("K: [[72, 2.5, 40], [0, 72, 20], [0, 0, 1]]"),
         expect=("intrinsics.yaml", "skew")),
    Case("intrinsics-last-row", "folder", _intr("K: [[72, 0, 40], [0, 72, 20], [0, 0, 3]]"),
         expect=("intrinsics.yaml", "last row")),
    Case("intrinsics-binary", "folder", _write("intrinsics.yaml", BINARY), expect=("intrinsics.yaml", "cannot parse")),
    Case("intrinsics-missing-fields", "folder", _intr("fx: 72"), expect=("intrinsics.yaml", "lacks")),
    Case("intrinsics-zero-width", "folder", _write("intrinsics.yaml", "width: 0\nheight: 40\nfx: 1\nfy: 1\ncx: 0\ncy: 0\n"),
         expect=("intrinsics.yaml", "width")),
    Case("intrinsics-nan-width", "folder", _write("intrinsics.yaml", "width: .nan\nheight: 40\nfx: 1\nfy: 1\ncx: 0\ncy: 0\n"),
         expect=("intrinsics.yaml", "width")),
    Case("intrinsics-nan-fx", "folder", _write("intrinsics.yaml", "width: 80\nheight: 40\nfx: .nan\nfy: 1\ncx: 0\ncy: 0\n"),
         expect=("intrinsics.yaml", "finite")),
    # --- folder format: extrinsic files
    Case("extrinsic-gt-binary", "folder", _write("extrinsic_gt.yaml", BINARY), expect=("extrinsic_gt.yaml", "binary")),
    Case("extrinsic-gt-scaled", "folder", _gt("T_cam_lidar: [2, 0, 0, 0, 0, 3, 0, 0, 0, 0, 5, 0, 0, 0, 0, 1]\n"),
         expect=("extrinsic_gt.yaml", "not a rigid transform")),
    Case("extrinsic-gt-zeros", "folder", _gt("T_cam_lidar: [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]\n"),
         expect=("extrinsic_gt.yaml", "not a rigid transform", "singular")),
    Case("extrinsic-gt-reflection", "folder", _gt("T_cam_lidar: [-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]\n"),
         expect=("extrinsic_gt.yaml", "reflection")),
    # --- folder format: scans
    Case("scan-truncated", "folder", lambda d, t: _truncate(d / "scans" / "000001.bin"),
         expect=("000001.bin", "multiple of 16")),
    Case("scan-nan", "folder", lambda d, t: _rewrite_scan(d / "scans" / "000002.bin", _nan_point),
         expect=("000002.bin", "NaN")),
    Case("scan-empty", "folder", _write("scans/000001.bin", b""), expect=("000001.bin", "empty")),
    Case("scan-is-a-folder", "folder", lambda d, t: _folder_in_place(d / "scans" / "000001.bin"),
         expect=("000001.bin", "folder")),
    Case("scan-dangling-link", "folder", lambda d, t: _dangling(d / "scans" / "000001.bin"),
         expect=("000001.bin", "dangling link")),
    Case("pcd-garbage", "folder", _pcd_scans, expect=("000000.pcd", "not a PCD file")),
    Case("ply-cut-short", "folder", _ply_cut_short, expect=("000001.ply", "cut short")),
    Case("scans-missing-one", "folder", _remove("scans/000002.bin"), expect=("frame counts differ",)),
    Case("scans-folder-empty", "folder", lambda d, t: [p.unlink() for p in (d / "scans").iterdir()],
         expect=("scans", "no scan files")),
    # --- folder format: images, poses, timestamps
    Case("image-wrong-size", "folder", lambda d, t: _png(d / "images" / "000002.png", W + 2, H),
         expect=("000002.png", f"{W + 2}x{H}", f"{W}x{H}")),
    Case("image-png-cut-short", "folder", lambda d, t: _cut_half(d / "images" / "000001.png"),
         expect=("000001.png", "cut short")),
    Case("sample-image-cut-short", "sample", lambda d, t: _cut_half(_first(_seq(d) / "image_2", 2)),
         expect=("000002.png", "cut short")),
    Case("image-garbage", "folder", _write("images/000001.png", b"\x89PNG but not really"),
         expect=("000001.png", "cannot decode")),
    Case("image-non-utf8-name", "folder", _non_utf8_image, expect=("000001_caf", "cannot decode")),
    Case("dataset-path-non-utf8", "folder", _non_utf8_dataset_path, expect=("intrinsics.yaml", "distortion")),
    Case("image-is-a-folder", "folder", lambda d, t: _folder_in_place(d / "images" / "000001.png"),
         expect=("000001.png", "folder")),
    Case("poses-empty", "folder", _write("poses.txt", ""), expect=("poses.txt", "empty")),
    Case("poses-binary", "folder", _write("poses.txt", BINARY), expect=("poses.txt", "binary")),
    Case("poses-wrong-count", "folder", _write("poses.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n"), expect=("poses.txt", "1 poses")),
    Case("poses-not-rigid", "folder",
         _write("poses.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0.1 0 3 0 0 0 0 5 0\n1 0 0 0.2 0 1 0 0 0 0 1 0\n"),
         expect=("poses.txt", "pose 2 of 3 is not a rigid transform")),
    Case("timestamps-not-increasing", "folder", _write("timestamps.txt", "0.0\n0.2\n0.1\n"),
         expect=("timestamps.txt", "not increasing")),
    Case("timestamps-binary", "folder", _write("timestamps.txt", BINARY), expect=("timestamps.txt", "binary")),
    Case("dataset-folder-empty", "folder", lambda d, t: shutil.rmtree(d) or d.mkdir(), expect=("intrinsics",)),
    # --- KITTI odometry tree
    Case("calib-binary", "kitti", lambda d, t: (_seq(d) / "calib.txt").write_bytes(BINARY),
         expect=("calib.txt", "binary")),
    Case("calib-Tr-scaled", "kitti", _calib("Tr", "2 0 0 0 0 3 0 0 0 0 5 0"), expect=("calib.txt", "Tr is not a rigid")),
    Case("calib-Tr-zeros", "kitti", _calib("Tr", " ".join(["0"] * 12)), expect=("calib.txt", "Tr", "singular")),
    Case("calib-Tr-reflection", "kitti", _calib("Tr", "0 -1 0 0 0 0 -1 -0.08 -1 0 0 -0.27"),
         expect=("calib.txt", "Tr", "reflection")),
    Case("calib-P2-not-numeric", "kitti", _calib("P2", "seven two one"), expect=("calib.txt", "'P2' is not numeric")),
    Case("calib-P2-skew", "kitti", _calib("P2", P2.replace("7.215377e+01 0 4.0e+01", "7.215377e+01 1.5 4.0e+01", 1)),
         expect=("calib.txt", "skew")),
    Case("calib-without-Tr", "kitti",
         lambda d, t: (_seq(d) / "calib.txt").write_text(f"P0: {P2}\nP1: {P2}\nP2: {P2}\nP3: {P2}\n"),
         expect=("calib.txt", "lacks the field 'Tr'")),
    Case("times-count-mismatch", "kitti", lambda d, t: (_seq(d) / "times.txt").write_text("0.0\n0.1\n"),
         expect=("times.txt", "counts differ")),
    # --- options and config files
    Case("frames-step-zero", "folder", args=lambda d, t: ["--frames", "0:4:0"], expect=("0:4:0", "step"), code=3),
    Case("two-frames", "folder", args=lambda d, t: ["--frames", "0:2"], expect=("2 frames", "min_views", "at least 3"),
         code=3),
    Case("frames-not-numbers", "folder", args=lambda d, t: ["--frames", "a:b"], expect=("a:b", "integers"), code=3),
    Case("perturb-nan", "folder", args=lambda d, t: ["--init", "perturb:nan,0"], expect=("perturb:nan,0", "finite"),
         code=3),
    Case("perturb-above-180", "folder", args=lambda d, t: ["--init", "perturb:200,0.1"], expect=("perturb:200", "180"),
         code=3),
    Case("init-binary-file", "folder", args=_init_file(BINARY), expect=("init.txt", "binary")),
    Case("init-not-rigid", "folder", args=_init_file("2 0 0 0 0 3 0 0 0 0 5 0 0 0 0 1"),
         expect=("init.txt", "not a rigid transform")),
    Case("init-uncertainty-garbage", "folder", args=lambda d, t: ["--init-uncertainty", "x"],
         expect=("--init-uncertainty", "DEG,M"), code=3),
    Case("init-uncertainty-above-180", "folder", args=lambda d, t: ["--init-uncertainty", "400,1"],
         expect=("--init-uncertainty", "180"), code=3),
    Case("init-is-a-folder", "folder", args=lambda d, t: ["--init", str(d / "images")],
         expect=("images", "folder")),
    Case("seed-negative", "folder", args=lambda d, t: ["--seed", "-1"], expect=("seed", ">= 0"), code=3),
    Case("starts-zero", "folder", args=lambda d, t: ["--starts", "0"], expect=("--starts",), code=3),
    Case("config-max-rounds-float", "folder", args=_config("calibration: {schedule: {max_rounds: 2.7}}\n"),
         expect=("config.yaml", "max_rounds", "integer"), code=3),
    Case("config-nan", "folder", args=_config("calibration: {map: {voxel_size_m: .nan}}\n"),
         expect=("config.yaml", "voxel_size_m", "finite"), code=3),
    Case("config-negative-count", "folder", args=_config("odometry: {window_size: -3}\n"),
         expect=("config.yaml", "window_size"), code=3),
    Case("config-scalar-for-list", "folder", args=_config("calibration: {schedule: {pyramid_scales: 0.5}}\n"),
         expect=("config.yaml", "pyramid_scales", "list"), code=3),
    Case("config-binary", "folder", args=_config_bytes(BINARY), expect=("config.yaml", "cannot parse")),
    Case("out-below-a-file", "folder", args=_below_file, expect=("a_file", "Not a directory")),
    Case("out-name-too-long", "folder", args=lambda d, t: ["--out", str(t / ("x" * 300) / "out")],
         expect=("File name too long",)),
    Case("out-not-empty", "folder", args=_not_empty_out, expect=("full", "not empty", "--force")),
    Case("path-name-too-long", "folder", args=lambda d, t: ["--dataset", "folder", "--path", str(t / ("y" * 300))],
         expect=("File name too long",), dataset_args=False),
    Case("path-is-a-file", "folder", args=lambda d, t: ["--dataset", "folder", "--path", str(d / "intrinsics.yaml")],
         expect=("intrinsics.yaml", "not found"), dataset_args=False),
    # --- a copy of the shared KITTI sample
    Case("sample-Tr-scaled", "sample", _calib("Tr", "2 0 0 0 0 3 0 0 0 0 5 0"), expect=("calib.txt", "Tr is not a rigid")),
    Case("sample-scan-truncated", "sample", lambda d, t: _truncate(_first(_seq(d) / "velodyne", 2)),
         expect=("000002.bin", "multiple of 16")),
    Case("sample-scan-nan", "sample", lambda d, t: _rewrite_scan(_first(_seq(d) / "velodyne", 1), _nan_point),
         expect=("000001.bin", "NaN")),
    Case("sample-image-wrong-size", "sample",
         lambda d, t: _png(_first(_seq(d) / "image_2", 1), 1000, 300), expect=("000001.png", "1000x300")),
    Case("sample-init-binary", "sample", args=_init_file(BINARY), expect=("init.txt", "binary")),
    Case("sample-P2-not-numeric", "sample", _calib("P2", "n/a"), expect=("calib.txt", "'P2' is not numeric")),
    # --- a KITTI raw drive from the shared sample's raw calibration
    Case("raw-velo-to-cam-scaled", "raw", _raw("calib_velo_to_cam.txt", "R", "2 0 0 0 3 0 0 0 5"),
         expect=("calib_velo_to_cam.txt", "not a rigid transform")),
    Case("raw-velo-to-cam-reflection", "raw", _raw("calib_velo_to_cam.txt", "R", "-1 0 0 0 1 0 0 0 1"),
         expect=("calib_velo_to_cam.txt", "reflection")),
    Case("raw-R-rect-scaled", "raw", _raw("calib_cam_to_cam.txt", "R_rect_00", "1 0 0 0 1 0 0 0 1.5"),
         expect=("calib_cam_to_cam.txt", "R_rect_00")),
    Case("raw-P-rect-skew", "raw", _raw("calib_cam_to_cam.txt", "P_rect_02",
                                        "721.5 4.0 609.6 44.9 0 721.5 172.9 0.2 0 0 1 0.003"),
         expect=("calib_cam_to_cam.txt", "skew")),
    Case("raw-P-rect-not-numeric", "raw", _raw("calib_cam_to_cam.txt", "P_rect_02", "see the paper"),
         expect=("calib_cam_to_cam.txt", "'P_rect_02' is not numeric")),
    Case("raw-cam-to-cam-binary", "raw", lambda d, t: (d.parent / "calib_cam_to_cam.txt").write_bytes(BINARY),
         expect=("calib_cam_to_cam.txt", "binary")),
    Case("raw-timestamps-not-increasing", "raw", lambda d, t: (d / "image_02" / "timestamps.txt").write_text(
        "2011-09-26 13:02:25.1\n2011-09-26 13:02:25.0\n2011-09-26 13:02:25.2\n"),
         expect=("timestamps.txt", "not increasing")),
]


def tree_digest(folder: Path) -> dict[str, str]:
    """Every entry under ``folder`` (not following links): its kind and content hash or link target."""
    out: dict[str, str] = {}
    for dirpath, dirnames, filenames in os.walk(os.fsencode(folder)):
        for name in dirnames + filenames:
            path = os.path.join(dirpath, name)
            rel = os.fsdecode(os.path.relpath(path, os.fsencode(folder)))
            if os.path.islink(path):
                out[rel] = "link:" + os.fsdecode(os.readlink(path))
            elif os.path.isdir(path):
                out[rel] = "dir"
            else:
                with open(path, "rb") as fh:
                    out[rel] = hashlib.sha256(fh.read()).hexdigest()
    return out


def run_cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess[bytes]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "lsq_calib", *args], cwd=cwd, env=env, capture_output=True,
                          timeout=180)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_input_fails_cleanly_before_side_effects(tmp_path: Path, case: Case) -> None:
    data_root = tmp_path / "data"
    dataset = BASES[case.base](data_root)
    given = dataset
    if case.breaks is not None:
        moved = case.breaks(dataset, tmp_path)
        given = moved if isinstance(moved, Path) else dataset
    if case.id == "image-non-utf8-name":
        assert any(os.fsencode(p.name).endswith(b"\xe9.jpg") for p in (dataset / "images").iterdir())
    args = (DATASET_ARGS[case.base](given) if case.dataset_args else []) + case.args(dataset, tmp_path)
    if "--out" not in args:
        args += ["--out", str(tmp_path / "result")]
    before = tree_digest(data_root)

    proc = run_cli(args, tmp_path)

    stderr = proc.stderr.decode("utf-8", "replace")
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    print(f"{case.id}: exit {proc.returncode}: {lines[-1] if lines else '(no stderr)'}")
    assert proc.returncode > 0, f"exit {proc.returncode} (a negative code is a crash by signal); stderr:\n{stderr}"
    assert proc.returncode in DOCUMENTED_EXIT_CODES and proc.returncode == case.code, stderr
    assert "Traceback" not in stderr, stderr
    assert lines and lines[-1].startswith("lsq-calib: error: "), stderr
    for word in case.expect:
        assert word in lines[-1], f"'{word}' not in the last stderr line: {lines[-1]}"
    assert tree_digest(data_root) == before, "the input folder was changed"
    assert not (tmp_path / "result").exists(), "the result folder was made although the inputs are bad"


@pytest.mark.parametrize("base", ["folder", "kitti", "sample", "raw"])
def test_bases_are_good(tmp_path: Path, base: str) -> None:
    """Each base loads, so the failures above are due to the one thing each case breaks."""
    dataset = BASES[base](tmp_path)
    kind = {"folder": "folder", "raw": "kitti-raw"}.get(base, "kitti")
    where = {"root": dataset, "seq": "0"} if kind == "kitti" else {"path": dataset}
    seq = open_sequence(kind, **where)
    assert len(seq) == 3 and seq.T_cam_lidar_gt is not None


def test_non_utf8_dataset_path_is_read(tmp_path: Path) -> None:
    """A dataset under a non-UTF-8 folder name, with a non-UTF-8 image name, loads and its images
    decode (cv2.imread segfaulted on such names)."""
    dataset = folder_base(tmp_path / NON_UTF8)
    image = dataset / "images" / "000001.png"
    image.rename(dataset / "images" / f"000001_{NON_UTF8}.png")
    seq = open_sequence("folder", path=dataset)
    assert seq.image(1).shape == (H, W, 3)
    assert read_image(seq.image_paths[1]).shape == (H, W, 3)


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root may write into a read-only folder")
def test_read_only_result_folder_is_refused_before_anything_runs(tmp_path: Path) -> None:
    dataset = folder_base(tmp_path / "data")
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        proc = run_cli(DATASET_ARGS["folder"](dataset) + ["--out", str(out), "--force"], tmp_path)
    finally:
        out.chmod(0o755)
    stderr = proc.stderr.decode("utf-8", "replace")
    assert proc.returncode == 2 and "Traceback" not in stderr, stderr
    assert "ro" in stderr.splitlines()[-1] and "cannot create or write" in stderr.splitlines()[-1]
    assert not any(out.iterdir())
