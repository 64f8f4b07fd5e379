"""KITTI-360 adaptor: one drive in KITTI-360's own layout -> :class:`~lsq_calib.datasets.base.Sequence`.

Expected layout (the official download unpacked; ``<drive>`` is e.g. ``2013_05_28_drive_0000_sync``)::

    root/
      calibration/calib_cam_to_velo.txt      T_velo_cam00: 12 numbers, 3x4 row-major (camera 00 -> Velodyne)
      calibration/perspective.txt            K_00, D_00, R_rect_00, P_rect_00, S_rect_00, ... ('key: values')
      calibration/calib_cam_to_pose.txt      optional: image_00: 3x4 camera 00 -> IMU/GPS (for poses)
      data_2d_raw/<drive>/image_00/data_rect/0000003000.png ...    rectified images (image_01 for cam1)
      data_2d_raw/<drive>/image_00/timestamps.txt                  optional: 'YYYY-MM-DD HH:MM:SS.fffffffff'
      data_3d_raw/<drive>/velodyne_points/data/0000003000.bin ...  float32 (x, y, z, reflectance) scans
      data_poses/<drive>/poses.txt           optional: 'frame r11 r12 r13 t1 ... t3' (IMU/GPS in world)

``drive`` is the folder name, or a number ``N`` for the one folder ``*_drive_{N:04d}_sync``; it
may be left out when ``data_2d_raw/`` holds a single drive.

Frames
------
Images and scans pair by frame number (the file stem); frames present in only one of the two
folders are dropped with a warning. ``Sequence.frame_ids`` are those frame numbers (after any
selection). Timestamps: seconds since the first line of ``image_0i/timestamps.txt`` (one line
per frame number from frame 0, or one line per image file), else 0.1 s per frame number from the
first paired frame.

Ground-truth extrinsic
----------------------
``T_rect0i_velo = [I | inv(K) P_rect_0i[:, 3]] @ R_rect_00 (4x4) @ inv(T_velo_cam00)`` with
``K = P_rect_0i[:, :3]``: for camera 00 the fourth column of ``P_rect_00`` is zero, for camera 01
it holds the stereo baseline (both rectified cameras share one orientation). Intrinsics:
``P_rect_0i`` (no distortion), image size ``S_rect_0i``. No initial extrinsic is shipped.

Poses (optional)
----------------
With ``data_poses/<drive>/poses.txt`` and ``calibration/calib_cam_to_pose.txt``:
``T_world_lidar = T_world_imu @ T_imu_cam00 @ inv(T_velo_cam00)``, re-anchored so the first loaded
frame is identity. KITTI-360 has poses for only some frames (not while the car stands): frames
without one are dropped with a warning. Without the two files the sequence has no poses
(the pipeline then runs LiDAR odometry).
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from ..camera import Camera, require_pinhole
from ..errors import ConfigError, InputError
from ..geometry import is_rigid
from .base import VELODYNE_KITTI, Sequence
from .io import (
    read_key_value_file,
    read_pose_rows,
    read_text_file,
    read_velodyne_bin,
    require_matrix,
    require_rigid_poses,
)
from .kitti import IMAGE_SUFFIXES, anchor_first, image_size, list_files
from .kitti_raw import read_raw_timestamps

log = logging.getLogger(__name__)

_LAYOUT_HINT = (
    "a KITTI-360 root holds calibration/ (calib_cam_to_velo.txt, perspective.txt), "
    "data_2d_raw/<drive>/image_00/data_rect/*.png and data_3d_raw/<drive>/velodyne_points/data/*.bin"
)

#: Tolerance of the rigidity checks: R_rect_00 is printed to 6 digits (off orthonormal by ~1e-6).
RIGID_ATOL = 1e-4


def kitti360_camera_index(camera: str) -> int:
    """``"cam0"`` (or ``"0"``, ``"00"``, ``"image_00"``) -> 0, ``"cam1"`` -> 1; the perspective pair only.

    Raises :class:`ConfigError` for the fisheye cameras 02/03 and for unknown names.
    """
    text = str(camera).strip().lower()
    for prefix in ("image_", "cam"):
        if text.startswith(prefix):
            text = text[len(prefix):]
    if text in ("2", "02", "3", "03"):
        raise ConfigError(
            f"KITTI-360 camera '{camera}' is a fisheye camera (image_0{text[-1]}), which this reader does not "
            "support: use cam0 (left perspective) or cam1 (right perspective)"
        )
    if text not in ("0", "00", "1", "01"):
        raise ConfigError(f"unknown KITTI-360 camera '{camera}': use cam0 (left perspective) or cam1 (right)")
    return int(text)


def find_drive(root: Path, drive: int | str | None) -> str:
    """Name of the drive folder under ``root/data_2d_raw`` that ``drive`` means.

    ``drive`` is a folder name, a number ``N`` (``*_drive_{N:04d}_sync``), or ``None`` when the
    root holds exactly one drive.

    Raises
    ------
    InputError
        No ``data_2d_raw/`` folder, or no drive folder matches.
    ConfigError
        ``drive`` left out while the root holds several drives, or a number that matches several.
    """
    raw2d = root / "data_2d_raw"
    if not raw2d.is_dir():
        raise InputError(raw2d, f"KITTI-360 image folder not found; {_LAYOUT_HINT}")
    found = sorted(p.name for p in raw2d.iterdir() if p.is_dir())
    have = f" (found drives: {', '.join(found)})" if found else " (it holds no drive folders)"
    text = "" if drive is None else str(drive).strip()
    if not text:
        if len(found) == 1:
            return found[0]
        if not found:
            raise InputError(raw2d, f"no drive folder in data_2d_raw/; {_LAYOUT_HINT}")
        raise ConfigError(f"{raw2d} holds {len(found)} drives: choose one with drive (a name or a number){have}")
    if text.isdigit():
        pattern = re.compile(rf".*_drive_{int(text):04d}_sync$")
        matches = [name for name in found if pattern.match(name)]
        if len(matches) == 1:
            return matches[0]
        if not matches:
            raise InputError(raw2d / f"*_drive_{int(text):04d}_sync", f"no drive folder numbered {int(text)}{have}")
        raise ConfigError(f"drive {text} matches several folders in {raw2d}: {', '.join(matches)}; give the folder name")
    if text not in found:
        raise InputError(raw2d / text, f"drive folder not found{have}")
    return text


def _fields(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise InputError(path, f"calibration file not found; {_LAYOUT_HINT}")
    return read_key_value_file(path)


def _require(values: dict[str, np.ndarray], key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    """:func:`~lsq_calib.datasets.io.require_matrix` (which tells a non-numeric field from a missing one)."""
    return require_matrix(values, key, shape, path)


def _pad(R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    return T


def _rigid_3x4(flat: np.ndarray, path: Path, what: str) -> np.ndarray:
    """12 numbers (3x4 row-major) -> (4, 4); :class:`InputError` unless rigid."""
    T = np.eye(4)
    T[:3, :4] = flat.reshape(3, 4)
    if not is_rigid(T, atol=RIGID_ATOL):
        raise InputError(path, f"{what} is not a rigid transform (its 3x3 part is not a rotation)")
    return T


def read_T_velo_cam00(path: Path) -> np.ndarray:
    """``T_velo_cam00`` (4, 4) from ``calib_cam_to_velo.txt`` (12 numbers, 3x4 row-major, no key)."""
    if not path.is_file():
        raise InputError(path, f"calibration file not found; {_LAYOUT_HINT}")
    words = read_text_file(path, "calibration file").split()
    try:
        flat = np.array([float(w) for w in words], dtype=float)
    except ValueError as exc:
        raise InputError(path, f"T_velo_cam00 is not numeric ({exc})") from None
    if flat.size != 12:
        raise InputError(path, f"has {flat.size} numbers, expected 12 (T_velo_cam00, 3x4 row-major)")
    if not np.all(np.isfinite(flat)):
        raise InputError(path, "T_velo_cam00 has non-finite values")
    return _rigid_3x4(flat, path, "T_velo_cam00")


def kitti360_calibration(calib_dir: Path, cam_idx: int) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """``P_rect_0i`` (3, 4), ``T_rect0i_velo`` (4, 4) and ``S_rect_0i`` ``(width, height)`` of camera ``i``."""
    T_velo_cam00 = read_T_velo_cam00(calib_dir / "calib_cam_to_velo.txt")
    persp_path = calib_dir / "perspective.txt"
    persp = _fields(persp_path)
    P = _require(persp, f"P_rect_0{cam_idx}", (3, 4), persp_path)
    R_rect = _require(persp, "R_rect_00", (3, 3), persp_path)
    if not is_rigid(_pad(R_rect), atol=RIGID_ATOL):
        raise InputError(persp_path, "R_rect_00 is not a rotation matrix")
    w, h = _require(persp, f"S_rect_0{cam_idx}", (2,), persp_path)
    if w <= 0 or h <= 0 or w != round(w) or h != round(h):
        raise InputError(persp_path, f"S_rect_0{cam_idx} must be a positive whole width and height, got {w:g} {h:g}")
    K = P[:, :3]
    if abs(np.linalg.det(K)) < 1e-12:
        raise InputError(persp_path, f"P_rect_0{cam_idx}[:, :3] is singular: not a projection matrix")
    require_pinhole(K, persp_path, f"P_rect_0{cam_idx}[:, :3]")
    T_cam_rect0 = np.eye(4)
    T_cam_rect0[:3, 3] = np.linalg.solve(K, P[:, 3])
    # A general inverse (not se3_inverse) keeps the file's numbers exactly as the devkit uses them.
    return P, T_cam_rect0 @ _pad(R_rect) @ np.linalg.inv(T_velo_cam00), (int(round(w)), int(round(h)))


def _frame_number(path: Path) -> int:
    if not path.stem.isdigit():
        raise InputError(path, "file name is not a frame number (KITTI-360 names frames 0000003000.png, ...)")
    return int(path.stem)


def pair_frames(image_paths: list[Path], scan_paths: list[Path], drive: str) -> tuple[np.ndarray, list[Path], list[Path]]:
    """Frame numbers (N,) and the images and scans of the frames that have both, in frame order."""
    images = {_frame_number(p): p for p in image_paths}
    scans = {_frame_number(p): p for p in scan_paths}
    common = sorted(images.keys() & scans.keys())
    only_img, only_scan = len(images) - len(common), len(scans) - len(common)
    if not common:
        raise InputError(
            image_paths[0].parent,
            f"no frame of drive {drive} has both an image and a scan ({len(images)} images, {len(scans)} scans: "
            "frame numbers differ)",
        )
    if only_img or only_scan:
        log.warning(
            "KITTI-360 %s: dropped %d frame(s) with an image but no scan and %d with a scan but no image; "
            "%d frames pair up", drive, only_img, only_scan, len(common),
        )
    return np.array(common, dtype=np.int64), [images[f] for f in common], [scans[f] for f in common]


def read_kitti360_timestamps(path: Path, frame_ids: np.ndarray, n_files: int, file_index: np.ndarray) -> np.ndarray:
    """(N,) seconds of ``frame_ids`` since the first line of ``timestamps.txt`` (absent: 0.1 s per frame number).

    The file has one line per frame number from frame 0 (the official layout), or one line per
    image file of the folder (``file_index`` gives each frame's position among the files).
    """
    if not path.is_file():
        log.info("%s not found: using 0.1 s per frame number as timestamps", path)
        return (frame_ids - frame_ids[0]) * 0.1
    n_lines = len([ln for ln in read_text_file(path, "timestamp file").splitlines() if ln.strip()])
    stamps = read_raw_timestamps(path, n_lines)
    if n_lines > int(frame_ids.max()):
        return stamps[frame_ids]
    if n_lines == n_files:
        return stamps[file_index]
    raise InputError(
        path,
        f"{n_lines} timestamps but frames run to {int(frame_ids.max())} and the folder has {n_files} images: "
        "expected one line per frame number or per image",
    )


def read_kitti360_poses(path: Path) -> dict[int, np.ndarray]:
    """``{frame: T_world_imu (4, 4)}`` from a KITTI-360 ``poses.txt`` (``frame`` then 12 numbers a line)."""
    rows = read_pose_rows(path, 13, "frame, then 3x4 row-major")
    if np.any(rows[:, 0] != np.round(rows[:, 0])) or np.any(rows[:, 0] < 0):
        raise InputError(path, "the first number of each pose line must be a frame number")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :4] = rows[:, 1:].reshape(-1, 3, 4)
    require_rigid_poses(T, path)
    return {int(f): T[k] for k, f in enumerate(rows[:, 0])}


def load_kitti360(
    root: str | Path,
    drive: int | str | None = None,
    camera: str = "cam0",
    frames: slice | str | None = None,
) -> Sequence:
    """Open a KITTI-360 drive lazily (files are listed, not read).

    Parameters
    ----------
    root : folder holding ``calibration/``, ``data_2d_raw/`` and ``data_3d_raw/``.
    drive : drive folder name, or number ``N`` (``*_drive_{N:04d}_sync``); ``None`` when the root
        holds a single drive.
    camera : ``"cam0"`` (left perspective camera, default) or ``"cam1"`` (right).
    frames : optional selection, a ``slice`` or ``"start:stop:step"`` over the paired frames.

    Returns
    -------
    Sequence
        Camera from ``P_rect_0i`` and ``S_rect_0i``, ``T_cam_lidar_gt`` (4, 4) (see the module
        docstring), timestamps (N,) s, frame numbers, and LiDAR poses (N, 4, 4) when
        ``data_poses/<drive>/poses.txt`` and ``calib_cam_to_pose.txt`` exist.

    Raises
    ------
    InputError
        Naming the file or folder: missing root, drive, calibration file, field, image or scan
        folder; non-numeric or wrongly sized fields; a non-rigid transform; images whose size
        differs from ``S_rect_0i``; no frame with both an image and a scan.
    ConfigError
        Unknown or fisheye camera, or no drive given while the root holds several.
    """
    if not str(root).strip():
        raise ConfigError("empty KITTI-360 root")
    root = Path(root).expanduser()
    cam_idx = kitti360_camera_index(camera)
    if not root.is_dir():
        raise InputError(root, f"KITTI-360 root not found; {_LAYOUT_HINT}")
    calib_dir = root / "calibration"
    if not calib_dir.is_dir():
        raise InputError(calib_dir, f"calibration folder not found; {_LAYOUT_HINT}")
    drive_name = find_drive(root, drive)
    P, T_cam_lidar_gt, size = kitti360_calibration(calib_dir, cam_idx)

    cam_dir = root / "data_2d_raw" / drive_name / f"image_0{cam_idx}"
    all_images = list_files(cam_dir / "data_rect", IMAGE_SUFFIXES, "rectified image")
    scan_dir = root / "data_3d_raw" / drive_name / "velodyne_points" / "data"
    all_scans = list_files(scan_dir, (".bin",), "scan")
    frame_ids, image_paths, scan_paths = pair_frames(all_images, all_scans, drive_name)
    width, height = image_size(image_paths[0])
    if (width, height) != size:
        raise InputError(
            image_paths[0],
            f"image is {width}x{height} but S_rect_0{cam_idx} of perspective.txt says {size[0]}x{size[1]}: "
            "use the rectified images (data_rect)",
        )
    cam = Camera.from_kitti_P(P, width, height)
    cam.validate(calib_dir / "perspective.txt")
    file_index = np.searchsorted(sorted(_frame_number(p) for p in all_images), frame_ids)
    timestamps = read_kitti360_timestamps(cam_dir / "timestamps.txt", frame_ids, len(all_images), file_index)

    T_world_lidar, pose_source = None, "none"
    pose_path = root / "data_poses" / drive_name / "poses.txt"
    c2p_path = calib_dir / "calib_cam_to_pose.txt"
    if pose_path.is_file():
        if not c2p_path.is_file():
            log.warning("%s not found: ignoring the poses of %s", c2p_path, pose_path)
        else:
            T_imu_cam00 = _rigid_3x4(_require(_fields(c2p_path), "image_00", (12,), c2p_path), c2p_path, "image_00")
            poses = read_kitti360_poses(pose_path)
            has_pose = np.array([f in poses for f in frame_ids])
            if not has_pose.any():
                raise InputError(pose_path, f"no pose for any of the {len(frame_ids)} frames of drive {drive_name}")
            if not has_pose.all():
                log.warning("KITTI-360 %s: dropped %d frame(s) without a pose in %s", drive_name,
                            int((~has_pose).sum()), pose_path)
                frame_ids, timestamps = frame_ids[has_pose], timestamps[has_pose]
                image_paths = [p for p, keep in zip(image_paths, has_pose) if keep]
                scan_paths = [p for p, keep in zip(scan_paths, has_pose) if keep]
            T_world_imu = np.stack([poses[int(f)] for f in frame_ids])
            T_world_lidar = T_world_imu @ T_imu_cam00 @ np.linalg.inv(read_T_velo_cam00(calib_dir / "calib_cam_to_velo.txt"))
            pose_source = f"data_poses/{drive_name}/poses.txt (IMU/GPS) via calib_cam_to_pose.txt"

    sequence = Sequence(
        name=f"kitti360/{drive_name}",
        camera=cam,
        image_paths=tuple(image_paths),
        scan_paths=tuple(scan_paths),
        timestamps=np.asarray(timestamps, dtype=float),
        T_world_lidar=T_world_lidar,
        pose_source=pose_source,
        T_cam_lidar_gt=T_cam_lidar_gt,
        frame_ids=frame_ids,
        scan_reader=read_velodyne_bin,
        sweep=VELODYNE_KITTI,
    )
    if frames is not None:
        sequence = sequence.select(frames)
    if sequence.T_world_lidar is not None:
        sequence = sequence.with_poses(anchor_first(sequence.T_world_lidar), pose_source)
    log.info("KITTI-360 %s cam%d: %d frames, %dx%d, poses: %s", drive_name, cam_idx, len(sequence), width, height,
             pose_source)
    return sequence
