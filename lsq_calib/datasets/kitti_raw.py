"""KITTI raw adaptor: one synced drive -> :class:`~lsq_calib.datasets.base.Sequence`.

Expected layout (the official download unpacked; ``calib_dir`` defaults to the drive's parent,
the date folder, and the drive folder itself is tried first)::

    2011_09_26/                          calib_dir
      calib_cam_to_cam.txt               P_rect_0i (3x4), R_rect_00 (3x3), S_rect_0i (width height)
      calib_velo_to_cam.txt              R (3x3), T (3): velodyne -> unrectified cam0
      calib_imu_to_velo.txt              R, T: IMU -> velodyne (only needed for oxts poses)
      2011_09_26_drive_0060_sync/        drive_dir
        image_02/data/*.png              rectified images of camera i (image_03 for cam3, ...)
        image_02/timestamps.txt          optional: 'YYYY-MM-DD HH:MM:SS.fffffffff' per frame
        velodyne_points/data/*.bin       float32 (x, y, z, reflectance) scans
        oxts/data/*.txt                  optional: GPS/IMU, lat lon alt roll pitch yaw first

Ground-truth extrinsic
----------------------
``T_cami_velo = [I | inv(K) P_rect_0i[:, 3]] @ R_rect_00 (4x4) @ T_cam0_velo`` with ``K =
P_rect_0i[:, :3]`` and ``T_cam0_velo = [R | T]`` from ``calib_velo_to_cam.txt``.

Timestamps
----------
Seconds since the first line of ``image_0i/timestamps.txt`` (nanosecond precision kept in the
difference); 0.1 s steps when the file is absent.

Poses (optional)
----------------
From ``oxts/data`` as in the KITTI devkit (``convertOxtsToPose``): Mercator projection with
scale ``cos(lat_0)`` and earth radius 6378137 m, ``R = Rz(yaw) Ry(pitch) Rx(roll)``, giving
``T_world_imu[t]``; then ``T_world_lidar[t] = T_world_imu[t] @ inv(T_velo_imu)`` re-anchored so
the first loaded frame is identity (world = LiDAR frame of that frame). ``pose_source`` says ``"oxts (GPS/IMU) via calib_imu_to_velo.txt"``.
Without ``oxts/`` (or without ``calib_imu_to_velo.txt``) the sequence has no poses.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..camera import Camera, require_pinhole
from ..errors import InputError
from ..geometry import se3_from_rt, se3_inverse
from .base import VELODYNE_KITTI, Sequence
from .io import read_key_value_file, read_text_file, read_velodyne_bin, require_matrix, require_rigid
from .kitti import IMAGE_SUFFIXES, anchor_first, camera_index, check_stems, image_size, list_files, require_increasing

log = logging.getLogger(__name__)

EARTH_RADIUS_M = 6378137.0

_LAYOUT_HINT = (
    "a KITTI raw drive folder (…_drive_NNNN_sync) holds image_0i/data/*.png and "
    "velodyne_points/data/*.bin; calib_cam_to_cam.txt and calib_velo_to_cam.txt sit in it or in its parent"
)


def find_calib_dir(drive_dir: Path, calib_dir: str | Path | None) -> Path:
    """The folder holding ``calib_cam_to_cam.txt``: ``calib_dir``, else the drive folder, else its parent."""
    if calib_dir is not None:
        calib_dir = Path(calib_dir).expanduser()
        if not calib_dir.is_dir():
            raise InputError(calib_dir, "KITTI raw calibration folder not found")
        return calib_dir
    for candidate in (drive_dir, drive_dir.parent):
        if (candidate / "calib_cam_to_cam.txt").is_file():
            return candidate
    return drive_dir.parent


def raw_T_cam_velo(calib_dir: Path, cam_idx: int) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    """Projection ``P_rect_0i`` (3, 4), ``T_cami_velo`` (4, 4) and ``S_rect_0i`` (w, h) from a raw calib folder."""
    c2c_path = calib_dir / "calib_cam_to_cam.txt"
    v2c_path = calib_dir / "calib_velo_to_cam.txt"
    if not c2c_path.is_file():
        raise InputError(c2c_path, f"calibration file not found; {_LAYOUT_HINT}")
    if not v2c_path.is_file():
        raise InputError(v2c_path, f"calibration file not found; {_LAYOUT_HINT}")
    c2c = read_key_value_file(c2c_path)
    P = require_matrix(c2c, f"P_rect_0{cam_idx}", (3, 4), c2c_path)
    R_rect = np.eye(4)
    R_rect[:3, :3] = require_matrix(c2c, "R_rect_00", (3, 3), c2c_path)
    require_rigid(R_rect, c2c_path, "R_rect_00")
    size = None
    if f"S_rect_0{cam_idx}" in c2c:
        w, h = require_matrix(c2c, f"S_rect_0{cam_idx}", (2,), c2c_path)
        size = (int(round(w)), int(round(h)))
    v2c = read_key_value_file(v2c_path)
    T_cam0_velo = se3_from_rt(require_matrix(v2c, "R", (3, 3), v2c_path), require_matrix(v2c, "T", (3,), v2c_path))
    require_rigid(T_cam0_velo, v2c_path, "R, T (velodyne to cam0)")
    K = P[:, :3]
    if abs(np.linalg.det(K)) < 1e-12:
        raise InputError(c2c_path, f"P_rect_0{cam_idx}[:, :3] is singular: not a projection matrix")
    require_pinhole(K, c2c_path, f"P_rect_0{cam_idx}[:, :3]")
    T_cam_rect0 = np.eye(4)
    T_cam_rect0[:3, 3] = np.linalg.solve(K, P[:, 3])
    return P, T_cam_rect0 @ R_rect @ T_cam0_velo, size


def read_raw_timestamps(path: Path, n_frames: int) -> np.ndarray:
    """(N,) seconds since the first line of a KITTI raw ``timestamps.txt`` (0.1 s steps when absent)."""
    if not path.is_file():
        log.info("%s not found: using 0.1 s steps as timestamps", path)
        return np.arange(n_frames, dtype=float) * 0.1
    lines = [ln.strip() for ln in read_text_file(path, "timestamp file").splitlines() if ln.strip()]
    if len(lines) != n_frames:
        raise InputError(path, f"{len(lines)} timestamps but {n_frames} frames: counts differ")
    try:
        stamps = np.array([np.datetime64(ln.replace(" ", "T"), "ns") for ln in lines])
    except ValueError as exc:
        raise InputError(path, f"cannot parse timestamp ({exc}); expected 'YYYY-MM-DD HH:MM:SS.fffffffff'") from None
    seconds = (stamps - stamps[0]).astype("timedelta64[ns]").astype(np.int64) * 1e-9
    return require_increasing(seconds, path)


def rotation_rpy(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` for angles (N,) in radians -> (N, 3, 3)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def oxts_to_T_world_imu(oxts: np.ndarray) -> np.ndarray:
    """IMU poses (N, 4, 4) from oxts rows (N, >=6: lat, lon (deg), alt (m), roll, pitch, yaw (rad)).

    KITTI devkit convention: Mercator with scale ``cos(lat_0)``; not re-anchored.
    """
    lat, lon, alt = oxts[:, 0], oxts[:, 1], oxts[:, 2]
    scale = np.cos(np.radians(lat[0]))
    t = np.stack(
        [
            scale * EARTH_RADIUS_M * np.radians(lon),
            scale * EARTH_RADIUS_M * np.log(np.tan(np.radians(90.0 + lat) / 2.0)),
            alt,
        ],
        axis=-1,
    )
    return se3_from_rt(rotation_rpy(oxts[:, 3], oxts[:, 4], oxts[:, 5]), t)


def read_oxts(folder: Path, n_frames: int) -> np.ndarray:
    """(N, 6) lat, lon, alt, roll, pitch, yaw from ``oxts/data/*.txt`` (one file per frame)."""
    files = list_files(folder, (".txt",), "oxts")
    if len(files) != n_frames:
        raise InputError(folder, f"{len(files)} oxts files but {n_frames} frames: counts differ")
    rows = np.empty((n_frames, 6))
    for i, path in enumerate(files):
        try:
            values = np.array(read_text_file(path, "oxts file").split()[:6], dtype=float)
        except ValueError as exc:
            raise InputError(path, f"cannot parse oxts values ({exc})") from None
        if values.size != 6 or not np.all(np.isfinite(values)):
            raise InputError(path, "oxts line needs finite lat, lon, alt, roll, pitch, yaw first")
        rows[i] = values
    return rows


def load_kitti_raw(
    drive_dir: str | Path,
    calib_dir: str | Path | None = None,
    camera: str = "cam2",
    frames: slice | str | None = None,
) -> Sequence:
    """Open a KITTI raw synced drive lazily (files are listed, not read).

    Parameters
    ----------
    drive_dir : the ``..._drive_NNNN_sync`` folder.
    calib_dir : folder with ``calib_cam_to_cam.txt`` and ``calib_velo_to_cam.txt``; default: the
        drive folder if it holds them, else its parent (the date folder).
    camera : ``"cam2"`` (default), ``"cam3"``, ``"cam0"`` or ``"cam1"``.
    frames : optional selection, a ``slice`` or ``"start:stop:step"``.

    Returns
    -------
    Sequence
        ``T_cam_lidar_gt`` (4, 4) from the raw calibration, timestamps (N,) s, and LiDAR poses
        (N, 4, 4) from oxts when present (first loaded frame = identity).

    Raises
    ------
    InputError
        Naming the file or folder for every missing or malformed input.
    """
    drive_dir = Path(drive_dir).expanduser()
    cam_idx = camera_index(camera)
    if not drive_dir.is_dir():
        raise InputError(drive_dir, f"KITTI raw drive folder not found; {_LAYOUT_HINT}")
    calib_dir = find_calib_dir(drive_dir, calib_dir)
    P, T_cam_lidar_gt, size = raw_T_cam_velo(calib_dir, cam_idx)

    cam_dir = drive_dir / f"image_0{cam_idx}"
    image_paths = list_files(cam_dir / "data", IMAGE_SUFFIXES, "image")
    scan_paths = list_files(drive_dir / "velodyne_points" / "data", (".bin",), "scan")
    check_stems(image_paths, scan_paths, drive_dir)
    n = len(image_paths)
    width, height = image_size(image_paths[0])
    if size is not None and size != (width, height):
        raise InputError(
            image_paths[0],
            f"image is {width}x{height} but S_rect_0{cam_idx} says {size[0]}x{size[1]}: "
            "unrectified (extract) data? use the rectified _sync drive",
        )
    cam = Camera.from_kitti_P(P, width, height)
    timestamps = read_raw_timestamps(cam_dir / "timestamps.txt", n)

    T_world_lidar, pose_source = None, "none"
    oxts_dir = drive_dir / "oxts" / "data"
    imu_path = calib_dir / "calib_imu_to_velo.txt"
    if oxts_dir.is_dir():
        if not imu_path.is_file():
            log.warning("%s not found: ignoring oxts poses", imu_path)
        else:
            imu = read_key_value_file(imu_path)
            T_velo_imu = se3_from_rt(require_matrix(imu, "R", (3, 3), imu_path), require_matrix(imu, "T", (3,), imu_path))
            require_rigid(T_velo_imu, imu_path, "R, T (IMU to velodyne)")
            T_world_imu = oxts_to_T_world_imu(read_oxts(oxts_dir, n))
            # Move to the first IMU frame while the rotations are still exactly orthonormal: the
            # Mercator coordinates are ~1e6 m and a general inverse would lose ~1e-10 m there.
            T_imu0_imu = se3_inverse(T_world_imu[0]) @ T_world_imu
            T_world_lidar = T_velo_imu @ T_imu0_imu @ np.linalg.inv(T_velo_imu)
            pose_source = "oxts (GPS/IMU) via calib_imu_to_velo.txt"

    sequence = Sequence(
        name=f"kitti-raw/{drive_dir.name}",
        camera=cam,
        image_paths=tuple(image_paths),
        scan_paths=tuple(scan_paths),
        timestamps=timestamps,
        T_world_lidar=T_world_lidar,
        pose_source=pose_source,
        T_cam_lidar_gt=T_cam_lidar_gt,
        frame_ids=np.arange(n),
        scan_reader=read_velodyne_bin,
        sweep=VELODYNE_KITTI,
    )
    if frames is not None:
        sequence = sequence.select(frames)
    if sequence.T_world_lidar is not None:
        sequence = sequence.with_poses(anchor_first(sequence.T_world_lidar), pose_source)
    log.info("KITTI raw %s %s: %d frames, %dx%d, poses: %s", drive_dir.name, camera, len(sequence), width, height, pose_source)
    return sequence
