"""KITTI odometry adaptor: ``root/sequences/XX`` -> :class:`~lsq_calib.datasets.base.Sequence`.

Expected layout (``XX`` is the two-digit sequence number, ``5`` -> ``05``)::

    root/
      sequences/XX/
        calib.txt          P0..P3 (3x4 rectified projections) and Tr (velodyne -> rectified cam0, 3x4)
        image_2/*.png      left colour camera (cam2); image_3/ for cam3, image_0/1 for the grey pair
        velodyne/*.bin     float32 (x, y, z, reflectance) scans, one per image
        times.txt          optional: one timestamp (s) per frame; 0.1 s steps when absent
        poses.txt          optional: cam0 poses (KITTI 3x4 lines), or instead ...
      poses/XX.txt         ... the official ground-truth cam0 poses

Ground-truth extrinsic
----------------------
With ``P_i = K_i [I | t_i]`` (rectified, so every camera shares the rectified cam0 orientation)
``t_i = inv(K_i) @ P_i[:, 3]`` and ``T_cami_velo = [I | t_i] @ Tr`` (4x4). This is
``Sequence.T_cam_lidar_gt``.

Poses
-----
KITTI poses are cam0 poses ``T_world_cam0[t]``. The LiDAR poses are
``T_world_lidar[t] = T_world_cam0[t] @ Tr`` (``Tr = T_cam0_velo``), then **re-anchored** so that
the world frame is the LiDAR frame of the first loaded frame (``T_world_lidar[0] = I``):
only relative motion matters for calibration, and small coordinates keep the maps tidy.
``pose_source`` says ``"poses/XX.txt (cam0) via Tr"`` (or ``"sequences/XX/poses.txt ..."``).

Command line: :func:`kitti_root_from_env` reads ``KITTI_ODOMETRY_ROOT`` (the folder that holds
``sequences/``) when no root is given.
"""
from __future__ import annotations

import logging
import os
import struct
from pathlib import Path

import numpy as np

from ..camera import Camera, require_pinhole
from ..errors import ConfigError, InputError
from .base import VELODYNE_KITTI, Sequence
from .io import (
    check_regular_file,
    decode_image,
    read_key_value_file,
    read_poses_txt,
    read_text_file,
    read_velodyne_bin,
    require_matrix,
    require_rigid,
)

log = logging.getLogger(__name__)

KITTI_ROOT_ENV = "KITTI_ODOMETRY_ROOT"

_LAYOUT_HINT = (
    "a KITTI odometry root holds sequences/XX/ with calib.txt, image_2/*.png, velodyne/*.bin "
    "and optionally times.txt (XX = two-digit sequence number)"
)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def kitti_root_from_env() -> Path:
    """The KITTI odometry root from the environment variable ``KITTI_ODOMETRY_ROOT``.

    Raises
    ------
    ConfigError
        When the variable is unset or empty (the CLI then asks for ``--root``).
    """
    value = os.environ.get(KITTI_ROOT_ENV, "").strip()
    if not value:
        raise ConfigError(
            f"no KITTI odometry root given: pass a root folder or set {KITTI_ROOT_ENV} "
            "to the folder that holds sequences/"
        )
    return Path(value).expanduser()


def sequence_name(seq: int | str) -> str:
    """KITTI folder name of a sequence: ``5`` or ``"5"`` -> ``"05"``; other strings unchanged."""
    text = str(seq).strip()
    if text.isdigit():
        return f"{int(text):02d}"
    if not text:
        raise ConfigError("empty KITTI sequence name")
    return text


def camera_index(camera: str) -> int:
    """``"cam2"`` (or ``"2"``, ``"image_2"``) -> 2; KITTI has cameras 0..3."""
    text = str(camera).strip().lower()
    for prefix in ("image_", "cam"):
        if text.startswith(prefix):
            text = text[len(prefix):]
    if text not in ("0", "1", "2", "3"):
        raise ConfigError(f"unknown KITTI camera '{camera}': use cam0, cam1, cam2 or cam3")
    return int(text)


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image, from the PNG header when possible (no decoding).

    Raises :class:`InputError` when the file is missing or cannot be decoded.
    """
    size = png_size(path)
    if size is not None:
        return size
    img = decode_image(path)  # not a PNG (or an odd one): decode it once
    return int(img.shape[1]), int(img.shape[0])


def png_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG header, ``None`` when ``path`` is not a PNG; :class:`InputError`
    when it is not a readable file."""
    check_regular_file(path, "image file")
    with path.open("rb") as fh:
        head = fh.read(24)
    if len(head) == 24 and head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        width, height = struct.unpack(">II", head[16:24])
        if width > 0 and height > 0:
            return int(width), int(height)
    return None


def png_complete(path: Path, tail: int = 4096) -> bool:
    """Whether a PNG file's IEND chunk is in its last ``tail`` bytes (a truncated copy has none;
    bytes some tools append after it are allowed)."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        fh.seek(max(0, size - tail))
        return b"IEND" in fh.read()


def list_files(folder: Path, suffixes: tuple[str, ...], what: str) -> list[Path]:
    """Sorted files of ``folder`` with one of ``suffixes``; :class:`InputError` when none or no
    folder, or when an entry with such a suffix is a folder or a dangling link (it would only
    show as a count mismatch)."""
    if not folder.is_dir():
        raise InputError(folder, f"{what} folder not found")
    entries = sorted(p for p in folder.iterdir() if p.suffix.lower() in suffixes)
    for entry in entries:
        check_regular_file(entry, f"{what} file")
    files = entries
    if not files:
        raise InputError(folder, f"no {what} files ({', '.join(suffixes)}) in this folder")
    return files


def read_timestamps(path: Path, n_frames: int, default_step: float = 0.1) -> np.ndarray:
    """(N,) timestamps in seconds from a one-number-per-line file; ``default_step`` steps when absent."""
    if not path.is_file():
        log.info("%s not found: using %.3f s steps as timestamps", path, default_step)
        return np.arange(n_frames, dtype=float) * default_step
    lines = [ln for ln in read_text_file(path, "timestamp file").splitlines() if ln.split("#", 1)[0].strip()]
    if not lines:
        raise InputError(path, "timestamp file is empty")
    try:
        times = np.loadtxt(lines, dtype=float, ndmin=1)
    except ValueError as exc:
        raise InputError(path, f"cannot parse timestamps ({exc})") from None
    if times.ndim != 1:
        raise InputError(path, f"expected one timestamp per line, found {times.shape[1]} columns")
    if len(times) != n_frames:
        raise InputError(path, f"{len(times)} timestamps but {n_frames} frames: counts differ")
    if not np.all(np.isfinite(times)):
        raise InputError(path, "timestamps contain NaN or infinite values")
    return require_increasing(times, path)


def require_increasing(times: np.ndarray, path: Path) -> np.ndarray:
    """``times`` when strictly increasing, else :class:`InputError` naming the first line that is not."""
    steps = np.diff(np.asarray(times, dtype=float))
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0])
        raise InputError(path, f"timestamps are not increasing: line {k + 2} ({times[k + 1]!r}) is not after "
                               f"line {k + 1} ({times[k]!r})")
    return times


def check_stems(image_paths: list[Path], scan_paths: list[Path], folder: Path) -> None:
    """Raise :class:`InputError` when image and scan counts or file names (without suffix) differ."""
    if len(image_paths) != len(scan_paths):
        raise InputError(
            folder,
            f"{len(image_paths)} images in {image_paths[0].parent.name}/ but {len(scan_paths)} scans "
            f"in {scan_paths[0].parent.name}/: frame counts differ",
        )
    for img, scan in zip(image_paths, scan_paths):
        if img.stem != scan.stem:
            raise InputError(folder, f"image {img.name} pairs with scan {scan.name}: frame names differ")


def anchor_first(T_world_lidar: np.ndarray) -> np.ndarray:
    """Re-express poses (N, 4, 4) in the frame of the first one: ``inv(T[0]) @ T[t]`` (first = I).

    A general inverse, not :func:`~lsq_calib.geometry.se3_inverse`: KITTI's ``Tr`` is orthonormal
    only to about 5e-8, and the first pose should come out as the identity to rounding.
    """
    T_world_lidar = np.asarray(T_world_lidar, dtype=float)
    return np.linalg.inv(T_world_lidar[0]) @ T_world_lidar


def load_kitti_odometry(
    root: str | Path,
    seq: int | str,
    camera: str = "cam2",
    frames: slice | str | None = None,
) -> Sequence:
    """Open a KITTI odometry sequence lazily (files are listed, not read).

    Parameters
    ----------
    root : folder holding ``sequences/`` (and optionally ``poses/``).
    seq : sequence number or name (``5`` -> ``"05"``).
    camera : ``"cam2"`` (left colour, default), ``"cam3"``, or ``"cam0"``/``"cam1"`` (grey).
    frames : optional selection, a ``slice`` or ``"start:stop:step"``.

    Returns
    -------
    Sequence
        Camera from ``P<i>`` and the first image's size, ``T_cam_lidar_gt`` (4, 4) from ``P<i>`` and
        ``Tr``, timestamps (N,) s, and LiDAR poses (N, 4, 4) when a pose file exists
        (re-anchored: the first loaded frame is identity).

    Raises
    ------
    InputError
        Naming the file or folder: missing root, sequence or calib.txt, calib.txt without
        ``P<i>`` or ``Tr``, no images or scans, differing counts, malformed times or poses.
    ConfigError
        For an unknown camera name.
    """
    if not str(root).strip():
        raise ConfigError("empty KITTI odometry root")
    root = Path(root).expanduser()
    name = sequence_name(seq)
    cam_idx = camera_index(camera)
    if not root.is_dir():
        raise InputError(root, f"KITTI odometry root not found; {_LAYOUT_HINT}")
    seq_dir = root / "sequences" / name
    if not seq_dir.is_dir():
        found = sorted(p.name for p in (root / "sequences").iterdir() if p.is_dir()) if (root / "sequences").is_dir() else []
        have = f" (found sequences: {', '.join(found)})" if found else ""
        raise InputError(seq_dir, f"sequence folder not found{have}; {_LAYOUT_HINT}")

    calib_path = seq_dir / "calib.txt"
    if not calib_path.is_file():
        raise InputError(calib_path, "calibration file not found (needs P0..P3 and Tr lines)")
    calib = read_key_value_file(calib_path)
    P = require_matrix(calib, f"P{cam_idx}", (3, 4), calib_path)
    Tr = np.eye(4)
    Tr[:3, :4] = require_matrix(calib, "Tr", (3, 4), calib_path)
    require_rigid(Tr, calib_path, "Tr")
    K = P[:, :3]
    if abs(np.linalg.det(K)) < 1e-12:
        raise InputError(calib_path, f"P{cam_idx}[:, :3] is singular: not a projection matrix")
    require_pinhole(K, calib_path, f"P{cam_idx}[:, :3]")
    T_cam_rect0 = np.eye(4)
    T_cam_rect0[:3, 3] = np.linalg.solve(K, P[:, 3])
    T_cam_lidar_gt = T_cam_rect0 @ Tr

    image_paths = list_files(seq_dir / f"image_{cam_idx}", IMAGE_SUFFIXES, "image")
    scan_paths = list_files(seq_dir / "velodyne", (".bin",), "scan")
    check_stems(image_paths, scan_paths, seq_dir)
    n = len(image_paths)
    width, height = image_size(image_paths[0])
    cam = Camera.from_kitti_P(P, width, height)
    cam.validate(calib_path)
    timestamps = read_timestamps(seq_dir / "times.txt", n)

    T_world_cam0, pose_path = None, None
    for candidate in (root / "poses" / f"{name}.txt", seq_dir / "poses.txt"):
        if candidate.is_file():
            pose_path = candidate
            T_world_cam0 = read_poses_txt(candidate)
            break
    if T_world_cam0 is not None and len(T_world_cam0) != n:
        raise InputError(pose_path, f"{len(T_world_cam0)} poses but {n} frames: counts differ")

    sequence = Sequence(
        name=f"kitti/{name}",
        camera=cam,
        image_paths=tuple(image_paths),
        scan_paths=tuple(scan_paths),
        timestamps=timestamps,
        T_world_lidar=None if T_world_cam0 is None else T_world_cam0 @ Tr,
        pose_source="none" if pose_path is None else f"{pose_path.relative_to(root)} (cam0) via Tr",
        T_cam_lidar_gt=T_cam_lidar_gt,
        frame_ids=np.arange(n),
        scan_reader=read_velodyne_bin,
        sweep=VELODYNE_KITTI,
    )
    if frames is not None:
        sequence = sequence.select(frames)
    if sequence.T_world_lidar is not None:
        # Anchor at the first *loaded* frame (after selection).
        sequence = sequence.with_poses(anchor_first(sequence.T_world_lidar), sequence.pose_source)
    log.info(
        "KITTI %s %s: %d frames, %dx%d, poses: %s", name, camera, len(sequence), width, height, sequence.pose_source
    )
    return sequence
