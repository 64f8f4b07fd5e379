"""Edge features: LiDAR depth-edge points of a scan, Canny edges of an image, their distance field.

These feed :class:`lsq_calib.residuals.edge_alignment.EdgeAlignmentResidual`; none depends on a
parameter of the calibration. Also :func:`edge_support`, the count of world cells the edges in
view cover (the rule that switches the edge term off on scenes with too few structures).
"""
from __future__ import annotations

import math

import numpy as np

from ..camera import Camera
from ..geometry import transform_points
from ..residuals.base import world_cell_groups


def scan_rings(points_lidar: np.ndarray, elevation_bin_deg: float = 0.4,
               cluster_gap_deg: float = 0.03) -> np.ndarray:
    """Ring (beam) index (M,) of each point of one scan, 0 for the top ring.

    Three sources, in order:

    1. **Scan order.** A scan stored ring after ring (KITTI's ``.bin`` files, many drivers' dumps)
       wraps its azimuth once per ring: the runs between wraps are the rings, ranked by the
       median elevation of their far (> 10 m) points (the beams' origins sit centimetres off the
       sensor centre, which moves a near return's elevation by up to a degree on an HDL-64).
    2. **Elevation clusters.** A scan whose elevations take a few distinct values (simulators,
       motion-free sensors) is split at gaps wider than ``cluster_gap_deg``.
    3. **Elevation bins** of ``elevation_bin_deg``, when neither structure is there; two rings
       closer than a bin then share a row.

    Why it matters: binning by elevation merged the HDL-64's upper rings (1/3 deg apart, bins
    0.4 deg) and mixed KITTI's rings at near range; edges across rings then came from beams two
    rings apart or from the same ring. Fitted from the truth, the edge term alone ended 0.132 deg
    off on the synthetic default with bins and 0.075 deg with these rings.
    """
    p = np.asarray(points_lidar, dtype=float)[:, :3]
    r = np.linalg.norm(p, axis=1)
    el = np.degrees(np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0)))
    m = len(p)
    if m < 2:
        return np.zeros(m, dtype=np.int64)
    az = np.arctan2(p[:, 1], p[:, 0])
    step = np.diff(az)
    for wraps in (step < -np.pi, step > np.pi):  # azimuth rising along a ring, or falling
        runs = np.concatenate([[0], np.cumsum(wraps)])
        n_runs = int(runs[-1]) + 1
        if 8 <= n_runs <= 512 and m / n_runs >= 100:
            far = r > 10.0
            median_el = np.array([np.median(el[(runs == k) & far]) if np.count_nonzero((runs == k) & far) >= 20
                                  else np.median(el[runs == k]) for k in range(n_runs)])
            rank = np.empty(n_runs, dtype=np.int64)
            rank[np.argsort(-median_el, kind="stable")] = np.arange(n_runs)
            return rank[runs]
    order = np.argsort(-el, kind="stable")
    breaks = np.concatenate([[0], np.cumsum(-np.diff(el[order]) > cluster_gap_deg)])
    n_clusters = int(breaks[-1]) + 1
    if 8 <= n_clusters <= 512 and m / n_clusters >= 100:
        rings = np.empty(m, dtype=np.int64)
        rings[order] = breaks
        return rings
    top = np.floor((90.0 - el) / elevation_bin_deg).astype(np.int64)
    return np.unique(top, return_inverse=True)[1].reshape(-1)


def lidar_edge_points(
    points_lidar: np.ndarray,
    azimuth_bin_deg: float = 0.2,
    elevation_bin_deg: float = 0.4,
    rel_jump: float = 0.1,
    min_jump_m: float = 0.3,
    min_range: float = 2.5,
    max_range: float = 80.0,
    vertical: bool = True,
    max_azimuth_gap_deg: float = 0.3,
    grazing_ratio: float = 3.0,
    on_surface: bool = False,
) -> np.ndarray:
    """Foreground points of the depth discontinuities of one scan, in its own frame.

    Two returns are neighbours when they are consecutive in azimuth on one ring (at most
    ``max_azimuth_gap_deg`` apart: a lost return, sky, is no data, not a depth jump) or, with
    ``vertical``, in the same ``azimuth_bin_deg`` column of adjacent rings (nearest return per
    ring and column). Rings come from :func:`scan_rings`. A pair is an edge when the far return
    lies beyond the near one by more than ``rel_jump * r + min_jump_m`` (the near side of a jump:
    the occluding contour). The last beam on an object lies up to one beam step inside its
    silhouette (a ring spacing, 1/3 deg on an HDL-64, is 5 px on KITTI), so the point is put
    midway in direction between that beam and the first one past the object: the error becomes
    +-half a step instead of a one-sided bias. A jump that merely continues a surface receding at
    a grazing angle is no contour (``grazing_ratio``). Edges along the rings alone (vertical
    silhouettes) leave the pitch unconstrained; the edges across rings fix it.

    Parameters
    ----------
    points_lidar : (M, >=3) scan points, metres, in the order the sensor stored them.
    azimuth_bin_deg : column width for the neighbours across rings, degrees (about the sensor's
        horizontal step).
    elevation_bin_deg : ring rows when the scan shows no ring structure (:func:`scan_rings`).
    rel_jump, min_jump_m : the jump threshold (relative, metres).
    min_range, max_range : returns kept, metres from the sensor.
    vertical : also jumps between neighbouring rings (the horizontal edges of the image).
    max_azimuth_gap_deg : the widest azimuth step between neighbours on a ring, degrees.
    grazing_ratio : a jump counts only when it exceeds this many times the range step from the
        near return's other neighbour up to it (a missing neighbour or a falling step never
        vetoes; 0 turns the test off). It rejects the road in the upper rings, whose ranges grow
        by 10-20 % per ring with no contour: on the synthetic default they were a sixth of the
        edge points, and the edge term alone fitted from the truth ended 0.075 deg / 2.4 cm off
        with them and 0.051 deg / 1.7 cm without (ratio 3; 2: 0.038 deg, 5: 0.064 deg).
    on_surface : put the point where the midway ray meets the foreground surface extended from
        the near return's other neighbour through it (kept between the near range and half the
        jump beyond it), instead of at the near range. On a surface facing the sensor this is the
        near range; on one the beams graze (the top face of a car cab a few centimetres below the
        sensor, a limb of a cylinder) the contour lies farther than the last return on it, and at
        the near range the point sits above / outside the surface: seen from a camera 7 cm lower,
        the cab roofs' top-edge points of the synthetic default lie 0.5 px outside their
        silhouettes on average and cause about half the edge term's +1.9 cm along the optical
        axis. Edge term alone from the truth, off -> on: synthetic default 0.060 deg / 1.92 cm
        -> 0.060 deg / 1.58 cm (z +1.89 -> +1.51 cm), ``traffic`` 0.085 deg / 2.30 cm -> 0.072 deg
        / 2.07 cm, KITTI sample 0.096 deg / 2.49 cm -> 0.093 deg / 2.49 cm, KITTI-360 excerpt
        0.511 deg / 18.8 cm -> 0.526 deg / 18.9 cm. Off by default until full runs confirm it.

    Returns
    -------
    (E, 3) edge points, metres, LiDAR frame: for each jumping pair, the direction midway between
    the near return and the far one, at the near range.
    """
    p = np.asarray(points_lidar, dtype=float)[:, :3]
    finite = np.all(np.isfinite(p), axis=1)
    rings = scan_rings(p[finite], elevation_bin_deg)  # on the whole scan: its order is the structure
    p = p[finite]
    r = np.linalg.norm(p, axis=1)
    keep = (r > min_range) & (r < max_range)
    p, r, rings = p[keep], r[keep], rings[keep]
    if len(p) == 0:
        return np.zeros((0, 3))
    unit = p / r[:, None]
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0])) + 180.0
    m = len(p)
    # neighbour index arrays (m,), -1 where there is none: (before, after) along the ring, and
    # (above, below) across rings
    before, after = np.full(m, -1), np.full(m, -1)
    along = np.lexsort((az, rings))  # ring by ring, in azimuth
    a, b = along[:-1], along[1:]
    same = (rings[a] == rings[b]) & (az[b] - az[a] <= max_azimuth_gap_deg)
    after[a[same]], before[b[same]] = b[same], a[same]
    directions = [(after, before), (before, after)]
    if vertical:
        n_az = int(math.ceil(360.0 / azimuth_bin_deg))
        column = np.minimum((az / azimuth_bin_deg).astype(np.int64), n_az - 1)
        cell = rings * n_az + column
        order = np.lexsort((r, cell))  # by cell, nearest first
        first = np.ones(len(order), dtype=bool)
        first[1:] = cell[order[1:]] != cell[order[:-1]]
        owner = np.full((int(rings.max()) + 1) * n_az, -1, dtype=np.int64)
        owner[cell[order[first]]] = order[first]
        above, below = np.full(m, -1), np.full(m, -1)
        upper, lower = owner[:-n_az], owner[n_az:]  # the same column, one ring apart
        both = (upper >= 0) & (lower >= 0)
        below[upper[both]], above[lower[both]] = lower[both], upper[both]
        directions += [(above, below), (below, above)]
    fg_parts, bg_parts, prior_parts = [], [], []
    for ahead, behind in directions:
        near = np.flatnonzero(ahead >= 0)
        far = ahead[near]
        jump = r[far] - r[near]
        hit = jump > rel_jump * r[near] + min_jump_m
        # a surface seen at a grazing angle (the road in the upper rings) recedes in growing steps
        # without any contour: the jump must outgrow the step that led to the near return
        prior = behind[near]
        lead = np.where(prior >= 0, r[near] - r[np.maximum(prior, 0)], 0.0)
        hit &= jump > grazing_ratio * lead
        fg_parts.append(near[hit])
        bg_parts.append(far[hit])
        prior_parts.append(prior[hit])
    fg, bg, prior = np.concatenate(fg_parts), np.concatenate(bg_parts), np.concatenate(prior_parts)
    # the contour lies between the last beam on the object and the first one past it: put the
    # point midway in direction (at the object's range), which removes the half-step bias of
    # the beam on the object (always inside the silhouette)
    mid = unit[fg] + unit[bg]
    mid /= np.linalg.norm(mid, axis=1, keepdims=True)
    rng = r[fg]
    if on_surface:
        rng = _range_on_surface(mid, p[fg], np.where(prior[:, None] >= 0, p[np.maximum(prior, 0)], p[fg]),
                                r[fg], r[fg] + 0.5 * (r[bg] - r[fg]))
    return rng[:, None] * mid


def _range_on_surface(ray: np.ndarray, p1: np.ndarray, p0: np.ndarray, lo: np.ndarray, hi: np.ndarray
                      ) -> np.ndarray:
    """Range (E,) along unit ``ray`` (E, 3) of its closest approach to the line from ``p0`` through
    ``p1`` (E, 3), clipped to [lo, hi]; ``lo`` where the line is degenerate (p0 == p1) or parallel."""
    d = p1 - p0
    a12 = -np.einsum("ij,ij->i", ray, d)
    a22 = np.einsum("ij,ij->i", d, d)
    b1 = np.einsum("ij,ij->i", ray, p1)
    b2 = -np.einsum("ij,ij->i", d, p1)
    det = a22 - a12 * a12  # |ray| = 1
    ok = det > 1e-9 * np.maximum(a22, 1e-12)
    lam = np.where(ok, (a22 * b1 - a12 * b2) / np.where(ok, det, 1.0), lo)
    return np.clip(lam, lo, hi)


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


#: Texture suppression (:func:`without_texture`): window side (px, full resolution) and the
#: largest fraction of its pixels that may be edge pixels. One straight edge through the window
#: covers 1/15 of it (7 %); a quarter means edges about 4 px apart, so any point lies within
#: 2 px of one and the distance to the nearest edge carries no information about the extrinsic.
TEXTURE_WINDOW_PX = 15
TEXTURE_MAX_DENSITY = 0.25


def without_texture(edges: np.ndarray, window_px: int = TEXTURE_WINDOW_PX,
                    max_density: float = TEXTURE_MAX_DENSITY) -> np.ndarray:
    """``edges`` (H, W) bool with the edge pixels of dense texture removed.

    An edge pixel is dropped when more than ``max_density`` of the ``window_px`` square around
    it are edge pixels: foliage, a hedge, gravel. There the distance field is near zero
    everywhere, so a LiDAR depth edge that lands in it scores as a match whatever the
    extrinsic, and the edge term pulls the depth edges into the texture. On the KITTI-360
    excerpt (a hedge fills a third of the image) Canny marks 12 % of the pixels, 5.9 % are kept;
    the coarse edges stage from five 2 deg starts then ends 0.5-1.6 deg from the truth instead
    of 1.8-7.6 deg. On the KITTI sample (cars, trucks, poles) 6.6 % -> 5.5 %: the same stage and
    the edge term alone change by at most 0.05 deg, full runs by 0.02-0.05 deg (worse), so the
    calibration uses it only when asked (``image.texture_max_density``).
    """
    import cv2

    edges = np.asarray(edges, dtype=bool)
    density = cv2.blur(edges.astype(np.float32), (int(window_px), int(window_px)))
    return edges & (density <= max_density)


def structure_edges(gray: np.ndarray, max_density: float = 0.0) -> np.ndarray:
    """(H, W) bool image edges the edge term matches: :func:`canny_edges`, and with ``max_density``
    > 0 :func:`without_texture` at that density."""
    edges = canny_edges(gray)
    return without_texture(edges, max_density=max_density) if max_density > 0 else edges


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
    """:func:`distance_field` of the :func:`structure_edges` of a grey image (H, W) -> (H, W) float32 px."""
    return distance_field(structure_edges(gray), max_px, smooth_sigma)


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




def edge_support(camera: Camera, T_cam_lidar: np.ndarray, T_world_lidar: np.ndarray,
                 edge_points: dict[int, np.ndarray], cell_m: float) -> tuple[int, int]:
    """(points, world cells of edge ``cell_m``) of the LiDAR depth-edge points in view.

    ``edge_points``: frame -> (P, 3+) edge points in that frame's LiDAR frame; ``T_world_lidar``
    (N, 4, 4) poses indexed by frame.
    """
    in_world = [transform_points(T_world_lidar[t], points_in_view(camera, T_cam_lidar, points, margin=0.0)[:, :3])
                for t, points in edge_points.items()]
    p_world = np.concatenate(in_world) if in_world else np.zeros((0, 3))
    if len(p_world) == 0:
        return 0, 0
    return len(p_world), int(world_cell_groups(p_world, cell_m).max()) + 1


def edge_distance_px(camera: Camera, T_cam_lidar: np.ndarray, edges: dict[int, tuple[np.ndarray, np.ndarray]],
                     clip_px: float = 20.0) -> float:
    """Mean distance (px) from the LiDAR depth-edge points in view to the nearest image edge.

    ``edges``: frame -> (edge points (P, 3+) in that frame's LiDAR frame, (H, W) bool image edges
    of ``camera``'s resolution). Each point's distance is clipped at ``clip_px`` so that points
    with no image edge near them (sky, texture-less walls) weigh no more than a clear miss.
    NaN when no point is in view.
    """
    from ..sampling import sample_image

    total, count = 0.0, 0
    for points, image_edges in edges.values():
        p_cam = transform_points(np.asarray(T_cam_lidar, dtype=float), points_in_view(camera, T_cam_lidar, points,
                                                                                      margin=0.0)[:, :3])
        if len(p_cam) == 0:
            continue
        uv, _ = camera.project(p_cam)
        inside = camera.in_image(uv, margin=0.0)
        if not np.any(inside):
            continue
        dist = sample_image(distance_field(image_edges, clip_px, smooth_sigma=0.0), uv[inside]).reshape(-1)
        total += float(dist.sum())
        count += int(dist.size)
    return total / count if count else float("nan")
