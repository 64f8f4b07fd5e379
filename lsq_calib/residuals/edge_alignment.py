"""Edge alignment: LiDAR depth edges of each frame's own scan against the image's edges.

For every frame ``t`` the foreground points of the scan's depth discontinuities ``p_i`` (LiDAR
frame, fixed: they depend on no parameter) are projected with the extrinsic and read in a
distance field of the image's edges::

    r_i = D_t(pi(T_cam_lidar p_i))        pixels of the level

``D_t`` is the Euclidean distance (px) to the nearest Canny edge of image ``t``, clipped at
``max_px`` and smoothed so its gradient is defined. The calibration keeps the full-resolution
edges at every pyramid level and widens the clip and the blur by ``1 / scale`` instead (Canny on
a quarter-resolution KITTI image, 310 x 94, misled the coarse level). It is a point-to-edge distance, so
a Gauss-Newton step behaves like point-to-line ICP. A point that leaves the image reads the
clip value with a zero Jacobian (the residual count stays fixed within a solve).

Why the calibration needs it: photo-consistency measures parallax between views. For a rig
moving along its optical axis a roll of the extrinsic about that axis moves projected points
along the surfaces they lie on, the free colours follow, and the consistency cost barely
changes (measured: runs walked 0.7-4 degrees in roll on the real KITTI sample). The edges of
one scan in its own image constrain every axis without any motion.

It touches only ``T_cam_lidar``: geometry and appearance are untouched, so gradient decoupling
holds. Residuals are unweighted pixels; the term's weight is ``1 / sigma_edge_px``.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field

import numpy as np

from ..camera import Camera
from ..errors import ConfigError
from ..geometry import transform_points
from ..sampling import sample_image_with_gradient
from .base import EXTRINSIC, world_cell_groups


def lidar_edge_points(
    points_lidar: np.ndarray,
    azimuth_bin_deg: float = 0.2,
    elevation_bin_deg: float = 0.4,
    rel_jump: float = 0.1,
    min_jump_m: float = 0.3,
    min_range: float = 2.5,
    max_range: float = 80.0,
    vertical: bool = True,
) -> np.ndarray:
    """Foreground points of the depth discontinuities of one scan, in its own frame.

    The scan is binned into a range image (nearest return per azimuth x elevation bin); a bin is
    an edge when a neighbouring bin (along the ring, and with ``vertical`` across rings) holds a
    return farther by more than ``rel_jump * r + min_jump_m`` (the near side of a jump: the
    occluding contour). Bins next to an empty bin (sky, no return) are not edges: no-data is not
    a depth jump. The last beam on an object lies up to one beam step inside its silhouette (a
    ring spacing, 0.4 deg on an HDL-64, is 5 px on KITTI), so the point is put midway in direction
    between that beam and the first one past the object: the error becomes +-half a step instead
    of a one-sided bias. Measured on the synthetic default (cost profiles at the truth): with
    edges along the rings only (vertical silhouettes) the pitch was unconstrained and its minimum
    sat 1 deg off; with the edges across rings it is at the truth.

    Parameters
    ----------
    points_lidar : (M, >=3) scan points, metres.
    azimuth_bin_deg, elevation_bin_deg : range-image bin size, degrees (choose the elevation bin
        below the sensor's ring spacing so rings stay apart).
    rel_jump, min_jump_m : the jump threshold (relative, metres).
    min_range, max_range : returns kept, metres from the sensor.
    vertical : also jumps between neighbouring rings (the horizontal edges of the image).

    Returns
    -------
    (E, 3) edge points, metres, LiDAR frame: for each edge bin and each neighbour it jumps to,
    the direction midway between the bin's nearest return and the neighbour's, at the near range.
    """
    p = np.asarray(points_lidar, dtype=float)[:, :3]
    p = p[np.all(np.isfinite(p), axis=1)]
    r = np.linalg.norm(p, axis=1)
    keep = (r > min_range) & (r < max_range)
    p, r = p[keep], r[keep]
    if len(p) == 0:
        return np.zeros((0, 3))
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0])) + 180.0
    el = np.degrees(np.arcsin(np.clip(p[:, 2] / r, -1.0, 1.0))) + 90.0
    n_az = int(math.ceil(360.0 / azimuth_bin_deg))
    n_el = int(math.ceil(180.0 / elevation_bin_deg))
    ia = np.minimum((az / azimuth_bin_deg).astype(np.int64), n_az - 1)
    ie = np.minimum((el / elevation_bin_deg).astype(np.int64), n_el - 1)
    cell = ie * n_az + ia
    order = np.lexsort((r, cell))  # by cell, nearest first
    first = np.ones(len(order), dtype=bool)
    first[1:] = cell[order[1:]] != cell[order[:-1]]
    owner_cells, owner_points = cell[order[first]], order[first]
    used_el = np.unique(owner_cells // n_az)
    # a compact range image over the used elevation rows only
    row_of = np.full(n_el, -1, dtype=np.int64)
    row_of[used_el] = np.arange(len(used_el))
    rows, cols = row_of[owner_cells // n_az], owner_cells % n_az
    rng_img = np.full((len(used_el), n_az), np.inf)
    rng_img[rows, cols] = r[owner_points]
    owner_img = np.full((len(used_el), n_az), -1, dtype=np.int64)
    owner_img[rows, cols] = owner_points
    unit = p / r[:, None]
    neighbours = ((1, 1), (1, -1), (0, 1), (0, -1)) if vertical else ((1, 1), (1, -1))
    out = []
    for axis, shift in neighbours:
        other = np.roll(rng_img, shift, axis=axis)
        other_owner = np.roll(owner_img, shift, axis=axis)
        if axis == 0:  # no wrap across the top and bottom rows
            other[0 if shift == 1 else -1, :] = np.inf
        near = np.isfinite(rng_img) & np.isfinite(other) & (other > rng_img * (1.0 + rel_jump) + min_jump_m)
        fg, bg = owner_img[near], other_owner[near]
        # the contour lies between the last beam on the object and the first one past it: put the
        # point midway in direction (at the object's range), which removes the half-step bias of
        # the beam on the object (always inside the silhouette)
        mid = unit[fg] + unit[bg]
        out.append(r[fg, None] * mid / np.linalg.norm(mid, axis=1, keepdims=True))
    return np.concatenate(out) if out else np.zeros((0, 3))


def canny_edges(gray: np.ndarray, canny_low: float = 40.0, canny_high: float = 120.0,
                blur_sigma: float = 1.0) -> np.ndarray:
    """(H, W) bool Canny edges of a grey image (float in [0, 1] or uint8; 8-bit thresholds)."""
    import cv2

    g = np.asarray(gray)
    if g.dtype != np.uint8:
        g = np.clip(np.rint(np.asarray(g, dtype=float) * 255.0), 0, 255).astype(np.uint8)
    if blur_sigma > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur_sigma)
    return cv2.Canny(g, canny_low, canny_high) > 0


def distance_field(edges: np.ndarray, max_px: float, smooth_sigma: float = 1.0) -> np.ndarray:
    """Distance (px) to the nearest edge pixel, clipped at ``max_px``, Gaussian-smoothed.

    Parameters
    ----------
    edges : (H, W) bool edge mask.
    max_px : clip distance, pixels; beyond it a point carries no pull.
    smooth_sigma : Gaussian blur (px) of the field: its gradient is then defined, and a wider
        blur widens the basin (coarse pyramid levels).

    Returns
    -------
    (H, W) float32 distances, pixels.
    """
    import cv2

    edges = np.asarray(edges, dtype=bool)
    if not edges.any():
        return np.full(edges.shape, float(max_px), dtype=np.float32)
    dist = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 5)
    dist = np.minimum(dist, float(max_px)).astype(np.float32)
    if smooth_sigma > 0:
        dist = cv2.GaussianBlur(dist, (0, 0), smooth_sigma)
    return dist


def edge_distance_field(gray: np.ndarray, max_px: float, smooth_sigma: float = 1.0) -> np.ndarray:
    """:func:`distance_field` of the :func:`canny_edges` of a grey image (H, W) -> (H, W) float32 px."""
    return distance_field(canny_edges(gray), max_px, smooth_sigma)


def points_in_view(camera: Camera, T_cam_lidar: np.ndarray, points_lidar: np.ndarray,
                   margin: float = 0.25) -> np.ndarray:
    """The points (E', 3) in front of the camera that project inside the image grown by
    ``margin`` of its size on every side (a scan covers 360 degrees; the camera a part of it)."""
    p_cam = transform_points(np.asarray(T_cam_lidar, dtype=float), points_lidar)
    front = p_cam[:, 2] > 0.1
    uv = np.full((len(p_cam), 2), np.inf)
    uv[front], _ = camera.project(p_cam[front])
    mu, mv = margin * camera.width, margin * camera.height
    keep = (front & (uv[:, 0] >= -mu) & (uv[:, 0] <= camera.width - 1 + mu)
            & (uv[:, 1] >= -mv) & (uv[:, 1] <= camera.height - 1 + mv))
    return np.asarray(points_lidar)[keep]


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

    parameter_names = (EXTRINSIC,)

    def __init__(self, camera: Camera, frames: Sequence[EdgeFrame], max_px: float, group_cell_m: float = 2.0) -> None:
        if camera.has_distortion:
            raise ConfigError("residual blocks need an undistorted camera")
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
            J = np.zeros((len(p_cam), 6)) if need_J else None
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
                if need_J:
                    J[idx] = np.einsum("ni,nij,njk->nk", grad[:, 0], duv, dp[idx])
            r_parts.append(r)
            if need_J:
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
