"""The one dataset interface every adaptor returns: a lazily read :class:`Sequence`."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import ConfigError, InputError
from ..lens import Lens, undistort_image
from .io import read_image, read_point_cloud


def parse_frame_selection(text: str | None) -> slice:
    """``"start:stop:step"`` (any part optional, Python slice semantics) -> slice. ``None`` -> all.

    Raises :class:`ConfigError` for a malformed selection.
    """
    if text is None or text == "":
        return slice(None)
    parts = text.split(":")
    if len(parts) > 3:
        raise ConfigError(f"frame selection '{text}' must look like start:stop:step")
    try:
        nums = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise ConfigError(f"frame selection '{text}' must hold integers, like 0:40:2") from None
    if len(nums) == 1:  # a single number means "frames 0..n-1"
        return slice(0, nums[0])
    if len(nums) == 3 and nums[2] is not None and nums[2] <= 0:
        raise ConfigError(f"frame selection '{text}': the step must be a positive integer, got {nums[2]}")
    return slice(*nums)


@dataclass(frozen=True)
class SweepModel:
    """When a spinning LiDAR measured each azimuth, relative to its frame's time.

    Attributes
    ----------
    reference_azimuth_deg : azimuth (deg, LiDAR frame, from +x towards +y) the sensor faces at
        the frame's time (KITTI and KITTI-360: 0, the cameras are triggered when it faces forward).
    clockwise : the sensor turns clockwise seen from above (azimuth decreasing with time), as
        the Velodyne HDL-64E does.
    """

    reference_azimuth_deg: float = 0.0
    clockwise: bool = True


#: KITTI, KITTI raw and KITTI-360: a Velodyne HDL-64E turning clockwise at 10 Hz, the cameras
#: triggered as it faces forward. On the KITTI-360 excerpt (about 1 m per frame), de-skewing with
#: this model lowers the mean distance of the LiDAR depth edges to the image edges at the true
#: extrinsic from 10.45 to 9.57 px; the opposite turning direction leaves it at 10.43 px.
VELODYNE_KITTI = SweepModel(reference_azimuth_deg=0.0, clockwise=True)


@dataclass(frozen=True)
class Sequence:
    """A driving sequence: N frames of image + LiDAR scan, a camera, poses and known extrinsics.

    Images and scans are read on demand (``image(i)``, ``scan(i)``); nothing is cached here.

    Attributes
    ----------
    name : human-readable name (``"kitti/05"``).
    camera : the pinhole the calibration sees: ``image(i)`` returns images of this camera.
    lens : the recorded camera when it has distortion or is a fisheye; its images are
        undistorted onto ``camera`` (:meth:`lsq_calib.lens.Lens.undistorted_camera`) as they are
        read. ``None``: the files are already pinhole images of ``camera``.
    image_paths, scan_paths : one file per frame.
    timestamps : (N,) seconds.
    T_world_lidar : (N, 4, 4) LiDAR poses, or ``None`` when the dataset has none (run odometry).
    pose_source : where the poses came from (``"poses/05.txt via Tr"``, ``"lidar odometry"``, ``"none"``).
    T_cam_lidar_gt : (4, 4) ground-truth extrinsic when known.
    T_cam_lidar_init : (4, 4) initial guess shipped with the data, when any.
    frame_ids : (N,) original frame numbers (after selection).
    sweep : when the LiDAR measured each azimuth of a scan (:class:`SweepModel`), for de-skew;
        ``None``: the scans are instantaneous or already motion-compensated (or their timing is
        unknown), and are used as stored.
    """

    name: str
    camera: Camera
    image_paths: tuple[Path, ...]
    scan_paths: tuple[Path, ...]
    timestamps: np.ndarray
    T_world_lidar: np.ndarray | None = None
    pose_source: str = "none"
    T_cam_lidar_gt: np.ndarray | None = None
    T_cam_lidar_init: np.ndarray | None = None
    frame_ids: np.ndarray | None = None
    scan_reader: Callable[[Path], np.ndarray] = field(default=read_point_cloud, repr=False)
    sweep: SweepModel | None = None
    lens: Lens | None = None

    def __post_init__(self) -> None:
        n = len(self.image_paths)
        if len(self.scan_paths) != n:
            folder = self.scan_paths[0].parent if self.scan_paths else Path(self.name)
            raise InputError(folder, f"{len(self.scan_paths)} scans but {n} images: frame counts differ")
        if len(self.timestamps) != n:
            raise InputError(Path(self.name), f"{len(self.timestamps)} timestamps but {n} frames")
        if self.T_world_lidar is not None and len(self.T_world_lidar) != n:
            raise InputError(Path(self.name), f"{len(self.T_world_lidar)} poses but {n} frames")
        if self.frame_ids is None:
            object.__setattr__(self, "frame_ids", np.arange(n))
        if self.lens is not None and self.lens.undistorted_camera() != self.camera:
            raise ValueError("Sequence.camera must be lens.undistorted_camera() when a lens is given")

    def __len__(self) -> int:
        return len(self.image_paths)

    @property
    def recorded_shape(self) -> tuple[int, int]:
        """``(height, width)`` of the image files (the lens's, else the camera's)."""
        return self.camera.shape if self.lens is None else self.lens.shape

    def image(self, i: int) -> np.ndarray:
        """RGB uint8 image (H, W, 3) of frame ``i`` as ``camera`` sees it: the file, checked against
        the recorded size, and undistorted when the sequence has a ``lens``."""
        image = read_image(self.image_paths[i], self.recorded_shape)
        return image if self.lens is None else undistort_image(self.lens, image)

    def scan(self, i: int) -> np.ndarray:
        """(M, 4) float32 scan of frame ``i`` in the LiDAR frame: x, y, z (m), intensity."""
        return self.scan_reader(self.scan_paths[i])

    @property
    def has_poses(self) -> bool:
        return self.T_world_lidar is not None

    def select(self, frames: slice | str | None) -> Sequence:
        """A sub-sequence (``slice`` or ``"start:stop:step"``); poses and ids follow."""
        if not isinstance(frames, slice):
            frames = parse_frame_selection(frames)
        elif frames.step is not None and frames.step <= 0:
            raise ConfigError(f"frame selection {frames}: the step must be a positive integer")
        idx = np.arange(len(self))[frames]
        if len(idx) == 0:
            raise InputError(Path(self.name), f"frame selection {frames} leaves no frames of {len(self)}")
        return replace(
            self,
            image_paths=tuple(self.image_paths[i] for i in idx),
            scan_paths=tuple(self.scan_paths[i] for i in idx),
            timestamps=np.asarray(self.timestamps)[idx],
            T_world_lidar=None if self.T_world_lidar is None else self.T_world_lidar[idx],
            frame_ids=np.asarray(self.frame_ids)[idx],
        )

    def with_poses(self, T_world_lidar: np.ndarray, source: str) -> Sequence:
        """The same sequence with poses (N, 4, 4) from ``source`` (e.g. LiDAR odometry)."""
        return replace(self, T_world_lidar=np.asarray(T_world_lidar, dtype=float), pose_source=source)
