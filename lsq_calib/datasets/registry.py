"""Open any dataset by kind: ``open_dataset("kitti", root=..., seq=5)``.

``DATASETS`` maps a kind to an opener, a callable taking the keyword arguments of
:func:`open_dataset` (``root, seq, camera, frames, path``, and ``drive`` when given) and returning a
:class:`~lsq_calib.datasets.base.Sequence`. An opener uses the arguments it needs, raises
:class:`~lsq_calib.errors.ConfigError` when one it needs is missing, and ignores the rest.
A new kind is one line::

    DATASETS["synthetic"] = open_synthetic

Kinds here:

* ``"kitti"``: KITTI odometry; ``root`` (default: ``$KITTI_ODOMETRY_ROOT``), ``seq``, ``camera``.
* ``"kitti-raw"``: KITTI raw synced drive; ``path`` = the drive folder, ``root`` = optional
  calibration folder (default: the drive folder or its parent), ``camera``.
* ``"kitti360"``: KITTI-360 in its own layout; ``root`` (holds ``calibration/``, ``data_2d_raw/``,
  ``data_3d_raw/``), ``drive`` (folder name or number; optional when the root holds one drive),
  ``camera`` (``cam0`` or ``cam1``).
* ``"folder"``: the generic folder format of :mod:`lsq_calib.datasets.folder`; ``path``.
* ``"synthetic"``: the built-in synthetic scene (default preset), built once and cached.
* ``"rosbag"``: a ROS 1 ``.bag`` or ROS 2 bag folder (:mod:`lsq_calib.datasets.rosbag`); ``path``,
  and the options of :class:`~lsq_calib.datasets.rosbag.BagOptions` as keywords.

Keyword options beyond the common ones (``**options`` of :func:`open_dataset`) reach the opener.
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .base import Sequence, parse_frame_selection
from .folder import load_folder
from .kitti import kitti_root_from_env, load_kitti_odometry
from .kitti360 import load_kitti360
from .kitti_raw import load_kitti_raw

DatasetOpener = Callable[..., Sequence]


def _open_kitti(*, root: str | Path | None, seq: int | str | None, camera: str, frames: Any, **_: Any) -> Sequence:
    if seq is None:
        raise ConfigError("dataset 'kitti' needs a sequence number (seq, e.g. 0 or 5)")
    return load_kitti_odometry(root if root is not None else kitti_root_from_env(), seq, camera=camera, frames=frames)


def _open_kitti_raw(*, root: str | Path | None, path: str | Path | None, camera: str, frames: Any, **_: Any) -> Sequence:
    if path is None:
        raise ConfigError("dataset 'kitti-raw' needs path: the ..._drive_NNNN_sync folder")
    return load_kitti_raw(path, calib_dir=root, camera=camera, frames=frames)


def _open_kitti360(*, root: str | Path | None, drive: int | str | None = None, camera: str, frames: Any,
                   **_: Any) -> Sequence:
    if root is None:
        raise ConfigError("dataset 'kitti360' needs root: the folder holding calibration/, data_2d_raw/ and data_3d_raw/")
    return load_kitti360(root, drive, camera=camera, frames=frames)


def _open_folder(*, path: str | Path | None, frames: Any, **_: Any) -> Sequence:
    if path is None:
        raise ConfigError("dataset 'folder' needs path: the folder holding images/, scans/ and intrinsics.yaml")
    return load_folder(path, frames=frames)


def _open_rosbag(*, path: str | Path | None, frames: Any, image_topic: str | None = None,
                 points_topic: str | None = None, info_topic: str | None = None, poses_topic: str | None = None,
                 intrinsics: str | Path | None = None, pair_tolerance_ms: float = 20.0, **_: Any) -> Sequence:
    if path is None:
        raise ConfigError("dataset 'rosbag' needs path: a ROS 1 .bag file or a ROS 2 bag folder")
    from .rosbag import BagOptions, load_rosbag  # imports rosbags: only when asked for

    options = BagOptions(image_topic=image_topic, points_topic=points_topic, info_topic=info_topic,
                         poses_topic=poses_topic, intrinsics=None if intrinsics is None else Path(intrinsics),
                         pair_tolerance_ms=float(pair_tolerance_ms))
    return load_rosbag(path, options, frames=frames)


def _open_synthetic(*, frames: Any, **_: Any) -> Sequence:
    from .synthetic import load_synthetic  # imports open3d's ray caster: only when asked for

    return load_synthetic(frames=frames)


DATASETS: dict[str, DatasetOpener] = {
    "synthetic": _open_synthetic,
    "kitti": _open_kitti,
    "kitti-raw": _open_kitti_raw,
    "kitti360": _open_kitti360,
    "folder": _open_folder,
    "rosbag": _open_rosbag,
}


def open_dataset(
    kind: str,
    *,
    root: str | Path | None = None,
    seq: int | str | None = None,
    camera: str = "cam2",
    frames: slice | str | None = None,
    path: str | Path | None = None,
    drive: int | str | None = None,
    **options: Any,
) -> Sequence:
    """Open a dataset of a registered ``kind`` (see ``DATASETS``).

    Raises
    ------
    ConfigError
        Unknown kind, a malformed ``frames`` string, or a missing argument the kind needs.
    InputError
        From the adaptor, naming the file or folder at fault.
    """
    opener = DATASETS.get(kind)
    if opener is None:
        raise ConfigError(f"unknown dataset kind '{kind}': choose one of {', '.join(sorted(DATASETS))}")
    if isinstance(frames, str):
        frames = parse_frame_selection(frames)  # ConfigError when malformed
    extra = {} if drive is None else {"drive": drive}  # only the kinds with drives take one
    return opener(root=root, seq=seq, camera=camera, frames=frames, path=path, **extra, **options)
