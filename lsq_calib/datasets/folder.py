"""Generic folder format for a user's own rig -> :class:`~lsq_calib.datasets.base.Sequence`.

Format
------
::

    folder/
      images/                 one image per frame: *.png, *.jpg or *.jpeg (RGB or grey, 8 or 16 bit)
      scans/                  one scan per frame: *.bin (KITTI float32 x, y, z, intensity),
                              *.pcd or *.ply (x, y, z and optional intensity), metres, LiDAR frame
      intrinsics.yaml         camera intrinsics (or intrinsics.yml / intrinsics.json), see below
      poses.txt               optional: LiDAR poses T_world_lidar, one line per frame, 12 numbers
                              (row-major 3x4, KITTI pose format)
      timestamps.txt          optional: one time in seconds per line, one line per frame
                              (absent: 0.1 s steps)
      extrinsic_init.yaml     optional: initial guess T_cam_lidar (.yaml, .yml, .json or .txt)
      extrinsic_gt.yaml       optional: known ground truth T_cam_lidar (same forms)

Frames are paired by **sorted file name**: the k-th image with the k-th scan (names need not
match), and the two counts must agree. Every image must have the size given in the intrinsics.

``intrinsics.*`` (read by :func:`lsq_calib.lens.read_lens`) is a mapping with ``width``,
``height`` (pixels) and either ``K`` (3x3, nested or 9 numbers; no skew, last row ``0 0 1``) or
``fx, fy, cx, cy``. Images with lens distortion are undistorted as they are read
(:mod:`lsq_calib.lens`): give ``distortion`` (OpenCV order) and, unless it is radial-tangential,
``distortion_model``: ``plumb_bob`` (``k1, k2, p1, p2[, k3]``), ``rational_polynomial`` (8
coefficients) or ``equidistant`` (fisheye ``k1..k4``); ``undistorted_fov_deg`` (default 120)
caps the undistorted pinhole's horizontal field of view::

    width: 1242
    height: 375
    fx: 721.5377
    fy: 721.5377
    cx: 609.5593
    cy: 172.854
    # distortion_model: equidistant
    # distortion: [0.02, -0.005, 0.001, 0.0]

``extrinsic_*`` files hold ``T_cam_lidar`` (maps LiDAR points into the camera frame: x right, y
down, z forward; metres) as a 4x4 matrix, written as any of

* YAML / JSON: a nested list ``[[r00, r01, r02, tx], ..., [0, 0, 0, 1]]``, a flat list of 16
  numbers (row-major), or a mapping with the key ``T_cam_lidar`` holding either of these;
* text (``.txt``): 16 numbers (row-major) separated by spaces, commas or newlines; ``#``
  starts a comment.

A 3x4 matrix (12 numbers, the last row ``0 0 0 1`` implied) is also accepted. The rotation must
be orthonormal (within 1e-4) with determinant +1 (a scale, a shear or a reflection is refused).
"""
from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..lens import read_lens
from .base import Sequence
from .io import read_point_cloud, read_poses_txt, read_text_file, require_rigid
from .kitti import IMAGE_SUFFIXES, list_files, read_timestamps

log = logging.getLogger(__name__)

SCAN_SUFFIXES = (".bin", ".pcd", ".ply")
_EXTRINSIC_SUFFIXES = (".yaml", ".yml", ".json", ".txt")
_LAYOUT_HINT = "a dataset folder holds images/, scans/ and intrinsics.yaml (see lsq_calib.datasets.folder)"


def _find_one(folder: Path, stem: str, suffixes: tuple[str, ...]) -> Path | None:
    """``folder/stem.<suffix>`` for the first suffix that exists; ``InputError`` when several do."""
    found = [folder / f"{stem}{s}" for s in suffixes if (folder / f"{stem}{s}").is_file()]
    if len(found) > 1:
        raise InputError(folder, f"several {stem} files ({', '.join(p.name for p in found)}): keep one")
    return found[0] if found else None


def _parse_structured(path: Path, text: str) -> Any:
    if path.suffix.lower() == ".json":
        return json.loads(text)
    import yaml

    return yaml.safe_load(text)


def read_transform(path: str | Path, key: str = "T_cam_lidar") -> np.ndarray:
    """Read a 4x4 rigid transform from YAML, JSON or text (forms in the module docstring).

    Parameters
    ----------
    path : the file.
    key : mapping key looked up when the file holds a mapping.

    Returns
    -------
    (4, 4) float array.

    Raises
    ------
    InputError
        Missing file, unparsable content, wrong number of values, non-finite or non-rigid matrix.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "transform file not found")
    text = read_text_file(path, "transform file")
    try:
        if path.suffix.lower() == ".txt":
            body = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
            data: Any = [float(x) for x in re.split(r"[\s,;\[\]]+", body) if x]
        else:
            data = _parse_structured(path, text)
    except Exception as exc:
        raise InputError(path, f"cannot parse transform ({exc.__class__.__name__}: {exc})") from None
    if isinstance(data, dict):
        if key not in data:
            raise InputError(path, f"mapping lacks the key '{key}' (found: {', '.join(map(str, data)) or 'none'})")
        data = data[key]
    try:
        values = np.asarray(data, dtype=float).ravel()
    except (TypeError, ValueError) as exc:
        raise InputError(path, f"transform must be numbers ({exc})") from None
    if values.size == 12:
        values = np.concatenate([values, [0.0, 0.0, 0.0, 1.0]])
    if values.size != 16:
        raise InputError(path, f"transform needs 16 numbers (4x4) or 12 (3x4), found {values.size}")
    T = values.reshape(4, 4)
    if not np.all(np.isfinite(T)):
        raise InputError(path, "transform has NaN or infinite values")
    return require_rigid(T, path, "transform", atol=1e-4)


def load_folder(path: str | Path, frames: slice | str | None = None) -> Sequence:
    """Open a dataset in the generic folder format (module docstring) lazily.

    Parameters
    ----------
    path : the dataset folder.
    frames : optional selection, a ``slice`` or ``"start:stop:step"``.

    Returns
    -------
    Sequence
        With poses (``pose_source = "poses.txt"``) when ``poses.txt`` exists, and
        ``T_cam_lidar_init`` / ``T_cam_lidar_gt`` when the extrinsic files exist. Poses are
        used as given (no re-anchoring).

    Raises
    ------
    InputError
        Naming the file or folder for every missing or malformed input.
    """
    folder = Path(path).expanduser()
    if not folder.is_dir():
        raise InputError(folder, f"dataset folder not found; {_LAYOUT_HINT}")
    intr_path = _find_one(folder, "intrinsics", (".yaml", ".yml", ".json"))
    if intr_path is None:
        raise InputError(folder / "intrinsics.yaml", f"intrinsics file not found (intrinsics.yaml, .yml or .json); {_LAYOUT_HINT}")
    lens = read_lens(intr_path)
    cam = lens.undistorted_camera()

    image_paths = list_files(folder / "images", IMAGE_SUFFIXES, "image")
    scan_paths = list_files(folder / "scans", SCAN_SUFFIXES, "scan")
    n = len(image_paths)
    if len(scan_paths) != n:
        raise InputError(folder, f"{n} images in images/ but {len(scan_paths)} scans in scans/: frame counts differ")
    timestamps = read_timestamps(folder / "timestamps.txt", n)

    T_world_lidar, pose_source = None, "none"
    pose_path = folder / "poses.txt"
    if pose_path.is_file():
        T_world_lidar = read_poses_txt(pose_path)
        if len(T_world_lidar) != n:
            raise InputError(pose_path, f"{len(T_world_lidar)} poses but {n} frames: counts differ")
        pose_source = "poses.txt"

    extrinsics: dict[str, np.ndarray | None] = {}
    for which in ("init", "gt"):
        ext_path = _find_one(folder, f"extrinsic_{which}", _EXTRINSIC_SUFFIXES)
        extrinsics[which] = None if ext_path is None else read_transform(ext_path)

    sequence = Sequence(
        name=f"folder/{folder.name}",
        camera=cam,
        image_paths=tuple(image_paths),
        scan_paths=tuple(scan_paths),
        timestamps=timestamps,
        T_world_lidar=T_world_lidar,
        pose_source=pose_source,
        T_cam_lidar_gt=extrinsics["gt"],
        T_cam_lidar_init=extrinsics["init"],
        frame_ids=np.arange(n),
        scan_reader=read_point_cloud,
        lens=lens if lens.has_distortion else None,
    )
    if frames is not None:
        sequence = sequence.select(frames)
    log.info("folder %s: %d frames, %dx%d, poses: %s%s", folder, len(sequence), lens.width, lens.height, pose_source,
             f"; {lens.model} lens undistorted to fx {cam.fx:.1f}" if lens.has_distortion else "")
    return sequence
