"""Edge alignment: LiDAR depth edges of each frame's own scan against the image's edges.

For every frame ``t`` the foreground points of the scan's depth discontinuities ``p_i`` (LiDAR
frame, fixed: they depend on no parameter) are projected with the extrinsic and read in a
distance field of the image's edges::

    r_i = D_t(pi(T_cam_lidar p_i))        pixels of the level

``D_t`` is the Euclidean distance (px) to the nearest Canny edge of image ``t``, clipped at
``max_px`` and smoothed so its gradient is defined. The calibration keeps the full-resolution
edges at every pyramid level and widens the clip and the blur by ``1 / scale`` instead (Canny on
a quarter-resolution KITTI image, 310 x 94, misled the coarse level). It is a point-to-edge distance, so
a Gauss-Newton step behaves like point-to-line ICP. A point that leaves the image mid-solve reads the
nearest border pixel (zero derivative across the border), one behind the camera the clip value
with a zero Jacobian: the residual count stays fixed within a solve and the cost continuous.

Why the calibration needs it: photo-consistency measures parallax between views. For a rig
moving along its optical axis a roll of the extrinsic about that axis moves projected points
along the surfaces they lie on, the free colours follow, and the consistency cost barely
changes (measured: runs walked 0.7-4 degrees in roll on the real KITTI sample). The edges of
one scan in its own image constrain every axis without any motion.

It touches only ``T_cam_lidar``: geometry and appearance are untouched, so gradient decoupling
holds. Residuals are unweighted pixels; the term's weight is ``sqrt(weight_edge) / SIGMA_EDGE_PX`` (:mod:`lsq_calib.calibrate`).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field

import numpy as np

from ..camera import Camera
from ..errors import ConfigError
from ..geometry import transform_points
from ..sampling import sample_image_with_gradient
from .base import EXTRINSIC, world_cell_groups


@dataclass(frozen=True)
class EdgeFrame:
    """One frame's edge data: LiDAR edge points (E, 3) in metres, the image's distance field
    (H, W) in pixels, and the frame's LiDAR pose (4, 4) (only to group the points by world cell)."""

    frame: int
    points_lidar: np.ndarray
    distance: np.ndarray
    T_world_lidar: np.ndarray = field(default_factory=lambda: np.eye(4))


class EdgeAlignmentResidual:
    """Residuals (sum_t E_t,) in pixels: distance of each projected LiDAR edge point to the image edges.

    Parameters
    ----------
    camera : the level's (undistorted) camera; the distance fields must have its size.
    frames : per-frame :class:`EdgeFrame` data.
    max_px : the fields' clip value, read by points behind the camera. Points in front of it
        but outside the image read the field at the nearest border pixel (zero derivative
        across the border), so the cost is continuous for a fixed set of points: choose the
        points inside the image at the start (:func:`points_in_view` with ``margin=0``).
    group_cell_m : edge of the world cells that group correlated points (:meth:`sample_groups`), m.

    ``parameter_names = ("T_cam_lidar",)``.
    """

    parameter_names: tuple[str, ...] = (EXTRINSIC,)

    def __init__(self, camera: Camera, frames: Sequence[EdgeFrame], max_px: float, group_cell_m: float = 2.0) -> None:
        if not frames or sum(len(f.points_lidar) for f in frames) == 0:
            raise ConfigError("edge alignment needs at least one LiDAR edge point")
        for f in frames:
            if f.distance.shape != (camera.height, camera.width):
                raise ConfigError(f"frame {f.frame}: distance field {f.distance.shape} does not match the camera "
                                  f"({camera.height}, {camera.width})")
        if not group_cell_m > 0:
            raise ConfigError(f"group_cell_m must be > 0 m, got {group_cell_m}")
        self.group_cell_m = float(group_cell_m)
        self.camera = camera
        self.frames = list(frames)
        self.max_px = float(max_px)
        self._grads = [np.gradient(f.distance.astype(float)) for f in self.frames]  # (d/dv, d/du)
        self.n_residuals = sum(len(f.points_lidar) for f in self.frames)

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool = False,
                 active: AbstractSet[str] = frozenset()) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        T_cam_lidar = np.asarray(values[EXTRINSIC], dtype=float)
        need_J = want_jacobians and EXTRINSIC in active
        cam = self.camera
        r_parts, J_parts = [], []
        for f, (g_v, g_u) in zip(self.frames, self._grads):
            if need_J:
                p_cam, dp = transform_points(T_cam_lidar, f.points_lidar, with_jacobian=True)
            else:
                p_cam = transform_points(T_cam_lidar, f.points_lidar)
            r = np.full(len(p_cam), self.max_px)
            J: np.ndarray | None = np.zeros((len(p_cam), 6)) if need_J else None  # None unless need_J
            front = p_cam[:, 2] > 0.1
            if np.any(front):
                if need_J:
                    uv, _, duv = cam.project(p_cam[front], with_jacobian=True)
                else:
                    uv, _ = cam.project(p_cam[front])
                idx = np.flatnonzero(front)
                # outside the image the field is read at the nearest border pixel: the cost
                # stays continuous as a point crosses the border (a jump to max_px there stalled
                # LM: every step that pushed one point out cost +90 at half resolution)
                vals, grad = sample_image_with_gradient(f.distance, uv, g_u, g_v)  # (n, 1), (n, 1, 2)
                r[idx] = vals[:, 0]
                if J is not None:
                    J[idx] = np.einsum("ni,nij,njk->nk", grad[:, 0], duv, dp[idx])
            r_parts.append(r)
            if J is not None:
                J_parts.append(J)
        r_all = np.concatenate(r_parts)
        return r_all, ({EXTRINSIC: np.concatenate(J_parts)} if need_J else {})

    def sample_groups(self, tile_px: int) -> np.ndarray:
        """Group id per residual for the sandwich covariance: one group per world cell of edge
        ``group_cell_m`` (``tile_px`` is not used).

        Consecutive frames see the same contour with the same error (its Canny position, the
        beam pattern on it), so the points of one physical edge in every frame form one group,
        as the photo-consistency views of one place do.
        """
        p_world = np.concatenate([transform_points(np.asarray(f.T_world_lidar, dtype=float), f.points_lidar)
                                  for f in self.frames])
        return world_cell_groups(p_world, self.group_cell_m)
