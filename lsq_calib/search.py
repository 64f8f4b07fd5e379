"""A global start for the LM stages: the rotation of the camera about its centre that best fits
the LiDAR depth edges to the image edges, found on a grid (``schedule.coarse_search_step_deg``).

The LM stages are local. From a start a few degrees off, the coarse edges stage can settle in a
local minimum of its blurred, Huber-weighted cost: on the synthetic default, start #2 of the
noise sweep at 5 deg / 0.5 m ended that stage 8.75 deg off, while the grid below, from the same
start, found a rotation 2.1 deg off. The score of an extrinsic ``T`` is

    S(T) = mean_i min(d_i, tau)^2 / tau^2

over the edge points in view at the start, ``d_i`` the distance (px, full resolution) from the
projected point to the nearest image edge, ``tau`` = :data:`SEARCH_TAU_PX`; a point that leaves
the image or falls behind the camera scores 1. A truncated score lets go of the points whose
edge is elsewhere, which a least-squares cost cannot. The candidates turn the start about the
camera centre (``T = [dR | 0] T_start``, as the edges-only stage does) by rotation vectors on a
cube grid of ``step`` degrees, half-width the start's stated rotation uncertainty plus the turn
its translation uncertainty can mimic (:func:`lsq_calib.verdict.turn_allowed_deg`, the bound
of the rotation-only stages), then a grid of a quarter step around the best. The translation is not
searched: the LM stages that follow fit it.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from .camera import Camera
from .features.edges import distance_field, points_in_view
from .geometry import rotation_angle_deg, so3_exp
from .verdict import StartUncertainty, turn_allowed_deg

log = logging.getLogger(__name__)

#: the truncation of the score, full-resolution pixels (a point within a few pixels of its edge)
SEARCH_TAU_PX = 3.0
#: most candidates of the first grid; a wider cube takes a coarser step
MAX_CANDIDATES = 40_000


@dataclass(frozen=True)
class SearchResult:
    """The outcome of :func:`coarse_rotation_search`.

    Attributes
    ----------
    T_cam_lidar : (4, 4) the best candidate (the start when none scored lower).
    score_start, score_best : S at the start and at the best candidate (dimensionless, 0..1).
    turned_deg : angle between the start's rotation and the best's, degrees.
    n_candidates : candidates scored (both grids).
    n_points : edge points scored.
    """

    T_cam_lidar: np.ndarray
    score_start: float
    score_best: float
    turned_deg: float
    n_candidates: int
    n_points: int


@nb.njit(cache=True, parallel=True)
def _scores(rotations, p_cam, frame, fields, fx, fy, cx, cy, tau):
    """(K,) mean truncated score of the points ``p_cam`` (P, 3) turned by each of ``rotations``
    (K, 3, 3); ``fields`` (F, H, W) distances clipped at ``tau``, ``frame`` (P,) into it."""
    n_k, n_p = rotations.shape[0], p_cam.shape[0]
    height, width = fields.shape[1], fields.shape[2]
    out = np.empty(n_k)
    for k in nb.prange(n_k):
        R = rotations[k]
        total = 0.0
        for i in range(n_p):
            x = R[0, 0] * p_cam[i, 0] + R[0, 1] * p_cam[i, 1] + R[0, 2] * p_cam[i, 2]
            y = R[1, 0] * p_cam[i, 0] + R[1, 1] * p_cam[i, 1] + R[1, 2] * p_cam[i, 2]
            z = R[2, 0] * p_cam[i, 0] + R[2, 1] * p_cam[i, 1] + R[2, 2] * p_cam[i, 2]
            if z < 0.5:
                total += 1.0
                continue
            u = fx * x / z + cx
            v = fy * y / z + cy
            if u < -0.5 or v < -0.5 or u >= width - 0.5 or v >= height - 0.5:
                total += 1.0
                continue
            d = fields[frame[i], int(v + 0.5), int(u + 0.5)] / tau
            total += d * d
        out[k] = total / max(n_p, 1)
    return out


def _grid(half_deg: float, step_deg: float) -> np.ndarray:
    """(K, 3, 3) rotations by the rotation vectors ``step * (i, j, k)``, ``|i|, |j|, |k| <= half /
    step``: a cube grid symmetric about the identity, K = (2 n + 1)^3."""
    n = int(math.floor(half_deg / step_deg + 1e-9))
    ticks = np.radians(step_deg * np.arange(-n, n + 1))
    vectors = np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), axis=-1).reshape(-1, 3)
    return so3_exp(vectors)


def coarse_rotation_search(camera: Camera, T_cam_lidar: np.ndarray, edges: dict[int, tuple[np.ndarray, np.ndarray]],
                           start: StartUncertainty, step_deg: float) -> SearchResult:
    """The best rotation about the camera centre on the grids (see the module docstring).

    Parameters
    ----------
    camera : the dataset camera (full resolution, undistorted).
    T_cam_lidar : (4, 4) the start.
    edges : frame -> (LiDAR edge points (P, 3+) in the LiDAR frame, (H, W) bool image edges).
    start : the start's stated uncertainty (sets the half-width of the first grid).
    step_deg : step of the first grid, degrees (> 0).
    """
    points, frame, fields = [], [], []
    for k, (pts, image_edges) in enumerate(edges.values()):
        in_view = points_in_view(camera, T_cam_lidar, pts, margin=0.0)[:, :3]
        points.append(in_view @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3])
        frame.append(np.full(len(in_view), k, dtype=np.int64))
        fields.append(distance_field(image_edges, SEARCH_TAU_PX, smooth_sigma=0.0))
    p_cam, frame_of = np.concatenate(points), np.concatenate(frame)
    field_stack = np.ascontiguousarray(np.stack(fields), dtype=np.float32)
    half = turn_allowed_deg(start)
    per_side = (int(MAX_CANDIDATES ** (1 / 3) + 1e-9) - 1) // 2  # ticks on each side of 0 at most
    step = max(step_deg, half / per_side)

    def score(rotations: np.ndarray) -> np.ndarray:
        return _scores(rotations, p_cam, frame_of, field_stack, camera.fx, camera.fy, camera.cx, camera.cy,
                       SEARCH_TAU_PX)

    first = _grid(half, step)
    s_first = score(first)
    best = first[int(np.argmin(s_first))]
    fine = np.einsum("kij,jl->kil", _grid(step, step / 4.0), best)
    s_fine = score(fine)
    k = int(np.argmin(s_fine))
    s_start = float(score(np.eye(3)[None])[0])
    dR = fine[k] if s_fine[k] < s_start else np.eye(3)
    T = np.eye(4)
    T[:3, :3] = dR
    T_best = T @ T_cam_lidar
    turned = float(rotation_angle_deg(dR))
    result = SearchResult(T_best, s_start, float(min(s_fine[k], s_start)), turned, len(first) + len(fine), len(p_cam))
    log.info("coarse rotation search: %d candidates (step %.2f deg over +-%.1f deg), %d edge points: score %.4f -> "
             "%.4f, turned %.2f deg", result.n_candidates, step, half, result.n_points, s_start, result.score_best,
             turned)
    return result
