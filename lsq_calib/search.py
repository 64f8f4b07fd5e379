"""A global start for the LM stages: the rotation of the camera about its centre that best fits
the LiDAR depth edges to the image edges, found on grids (``schedule.coarse_search_step_deg``).

The LM stages are local. From a start a few degrees off, the coarse edges stage can settle in a
local minimum of its blurred, Huber-weighted cost: on the synthetic default, start #2 of the
noise sweep at 5 deg / 0.5 m ended that stage 8.75 deg off, while a grid from the same start
found a rotation 2.1 deg off. The score of an extrinsic ``T`` is the edge evidence above chance,

    S(T) = mean_i [ f(x_i) - m(x_i) ],    f = min(d, tau)^2 / tau^2,

over the edge points in view at the start: ``x_i`` the projected point, ``d`` the distance (px,
full resolution) to the nearest image edge, ``m`` the mean of ``f`` over a window of
:data:`CONTRAST_WINDOW_TAU` ``tau`` around ``x`` (what a point dropped anywhere near ``x`` would
score). A point on an isolated edge scores about ``-m`` (down to -1); one in empty image or in
dense texture (a hedge, foliage: edges everywhere, so ``f = m = 0``) scores 0, as does a point
that leaves the image or falls behind the camera. The plain truncated score ``mean f`` rewards
texture: on the KITTI-360 excerpt its minimum lay 4-6 deg off in yaw, where the distant depth
edges fall on the hedge, and from the reference itself it turned 4.2 deg away.

The candidates turn the start about the camera centre (``T = [dR | 0] T_start``, as the
edges-only stage does) by rotation vectors on a cube grid of ``step`` degrees, half-width the
start's stated rotation uncertainty plus the turn its translation uncertainty can mimic
(:func:`lsq_calib.verdict.turn_allowed_deg`, the bound of the rotation-only stages); then
:data:`REFINEMENTS` grids of a quarter of the previous step around the best. Each grid scores
with ``tau`` = the larger of :data:`SEARCH_TAU_PX` and its own step in pixels (``fx`` times the
step): a basin 3 px wide is invisible to a grid 10 px apart, so the coarse grid sees the
edges blurred to its own resolution. The translation is not searched: the LM stages that follow
fit it.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numba as nb
import numpy as np

from .camera import Camera
from .features.edges import distance_field, points_in_view
from .geometry import rotation_angle_deg, so3_exp
from .verdict import StartUncertainty, turn_allowed_deg

log = logging.getLogger(__name__)

#: the truncation of the finest grid's score, full-resolution pixels (a point within a few pixels of its edge)
SEARCH_TAU_PX = 3.0
#: side of the window of the chance level ``m``, in units of the grid's ``tau``
CONTRAST_WINDOW_TAU = 7.0
#: grids after the first, each a quarter of the previous step
REFINEMENTS = 2
#: most candidates of the first grid; a wider cube takes a coarser step
MAX_CANDIDATES = 40_000


@dataclass(frozen=True)
class SearchResult:
    """The outcome of :func:`coarse_rotation_search`.

    Attributes
    ----------
    T_cam_lidar : (4, 4) the best candidate (the start when none scored lower).
    score_start, score_best : S at the start and at the best candidate, on the finest grid's
        ``tau`` (dimensionless, -1..1; 0 is chance).
    turned_deg : angle between the start's rotation and the best's, degrees.
    n_candidates : candidates scored (all grids).
    n_points : edge points scored.
    """

    T_cam_lidar: np.ndarray
    score_start: float
    score_best: float
    turned_deg: float
    n_candidates: int
    n_points: int


@nb.njit(cache=True, parallel=True)
def _scores(rotations, p_cam, frame, fields, fx, fy, cx, cy):
    """(K,) mean field value at the points ``p_cam`` (P, 3) turned by each of ``rotations``
    (K, 3, 3); ``fields`` (F, H, W), ``frame`` (P,) into it; 0 off the image or behind the camera."""
    n_k, n_p = rotations.shape[0], p_cam.shape[0]
    height, width = fields.shape[1], fields.shape[2]
    out = np.empty(n_k)
    for k in nb.prange(n_k):
        R = rotations[k]
        total = 0.0
        for i in range(n_p):
            z = R[2, 0] * p_cam[i, 0] + R[2, 1] * p_cam[i, 1] + R[2, 2] * p_cam[i, 2]
            if z < 0.5:
                continue
            x = R[0, 0] * p_cam[i, 0] + R[0, 1] * p_cam[i, 1] + R[0, 2] * p_cam[i, 2]
            y = R[1, 0] * p_cam[i, 0] + R[1, 1] * p_cam[i, 1] + R[1, 2] * p_cam[i, 2]
            u = fx * x / z + cx
            v = fy * y / z + cy
            if u < -0.5 or v < -0.5 or u >= width - 0.5 or v >= height - 0.5:
                continue
            total += fields[frame[i], int(v + 0.5), int(u + 0.5)]
        out[k] = total / max(n_p, 1)
    return out


def evidence_field(image_edges: np.ndarray, tau_px: float) -> np.ndarray:
    """(H, W) float32 ``f - m`` of the module docstring for one image's (H, W) bool edges."""
    f = (distance_field(image_edges, tau_px, smooth_sigma=0.0) / tau_px) ** 2
    window = 2 * int(round(CONTRAST_WINDOW_TAU * tau_px / 2.0)) + 1
    chance = cv2.blur(f.astype(np.float32), (window, window), borderType=cv2.BORDER_REFLECT)
    return (f - chance).astype(np.float32)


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
    points, frame = [], []
    for k, (pts, _) in enumerate(edges.values()):
        in_view = points_in_view(camera, T_cam_lidar, pts, margin=0.0)[:, :3]
        points.append(in_view @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3])
        frame.append(np.full(len(in_view), k, dtype=np.int64))
    p_cam, frame_of = np.concatenate(points), np.concatenate(frame)
    half = turn_allowed_deg(start)
    per_side = (int(MAX_CANDIDATES ** (1 / 3) + 1e-9) - 1) // 2  # ticks on each side of 0 at most
    step = max(step_deg, half / per_side)

    fields_by_tau: dict[float, np.ndarray] = {}  # the finer grids often share the 3 px tau

    def scorer(tau_px: float):
        if tau_px not in fields_by_tau:
            fields_by_tau[tau_px] = np.ascontiguousarray(
                np.stack([evidence_field(image_edges, tau_px) for _, image_edges in edges.values()]))
        fields = fields_by_tau[tau_px]
        return lambda rotations: _scores(rotations, p_cam, frame_of, fields, camera.fx, camera.fy, camera.cx, camera.cy)

    best, width, n_candidates = np.eye(3), half, 0
    for level in range(REFINEMENTS + 1):
        level_step = step / 4.0 ** level
        score = scorer(max(SEARCH_TAU_PX, camera.fx * math.radians(level_step)))
        candidates = np.einsum("kij,jl->kil", _grid(width, level_step), best)
        s_level = score(candidates)
        best, width = candidates[int(np.argmin(s_level))], level_step
        n_candidates += len(candidates)
    s_best = float(s_level.min())
    s_start = float(score(np.eye(3)[None])[0])  # on the finest grid's tau, as the best
    dR = best if s_best < s_start else np.eye(3)
    T = np.eye(4)
    T[:3, :3] = dR
    T_best = T @ T_cam_lidar
    turned = float(rotation_angle_deg(dR))
    result = SearchResult(T_best, s_start, min(s_best, s_start), turned, n_candidates, len(p_cam))
    log.info("coarse rotation search: %d candidates (first step %.2f deg over +-%.1f deg), %d edge points: score "
             "%.4f -> %.4f, turned %.2f deg", result.n_candidates, step, half, result.n_points, s_start, result.score_best,
             turned)
    return result
