"""Data association for photo-consistency: which Gaussian is seen, unoccluded, in which frame.

:func:`select_observations` renders the proxy's depth in each frame and keeps the views of
Gaussians whose camera depth agrees with it, away from occluding contours, on image texture;
:func:`contour_window_px` decides the contour window from how sharp the map is.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera
from ..mapping import surface_thickness
from ..proxy import GaussianProxy
from ..render import RenderConfig, render
from ..residuals.base import ALPHA_THRESHOLD
from ..sampling import image_gradients, sample_image

#: contour window (px of the level) on a map whose surfaces are thicker than
#: :data:`SHARP_MAP_THICKNESS_M` (real scans), and on a sharper one (synthetic, noise-free scans)
CONTOUR_WINDOW_PX = 5
CONTOUR_WINDOW_SHARP_PX = 3
#: median local surface thickness (m) below which a map counts as sharp
SHARP_MAP_THICKNESS_M = 0.005


def contour_window_px(means_world: np.ndarray, neighbours: int) -> tuple[int, float]:
    """(window px, median surface thickness m) of the contour test for a map of Gaussian centres (G, 3).

    On a thick (real) map a Gaussian near a silhouette may lie a few pixels off it, so a wider
    window drops more contour views; a sharp map needs only the narrow one.
    """
    thickness = surface_thickness(means_world, neighbours)
    return (CONTOUR_WINDOW_PX if thickness > SHARP_MAP_THICKNESS_M else CONTOUR_WINDOW_SHARP_PX), thickness


#: angular size (deg) a moving object's LiDAR point covers when it occludes: about the vertical
#: step between an HDL-64's rings (0.4 deg), so that an object's points close into a silhouette
OCCLUDER_SPLAT_DEG = 0.5


def ui_of(uv: np.ndarray, camera: Camera) -> np.ndarray:
    """(K,) column of the pixel nearest to each of (K, 2) projections, clipped into the image."""
    return np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, camera.width - 1)


def vi_of(uv: np.ndarray, camera: Camera) -> np.ndarray:
    """(K,) row of the pixel nearest to each of (K, 2) projections, clipped into the image."""
    return np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, camera.height - 1)


def occluder_depth(camera: Camera, T_cam_world: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """(H, W) float32 depth (m) of the nearest of ``points_world`` (K, 3) over each pixel, each
    point splatted over :data:`OCCLUDER_SPLAT_DEG`; ``inf`` where none lies."""
    depth = np.full((camera.height, camera.width), np.inf, dtype=np.float32)
    p = np.asarray(points_world, dtype=float)[:, :3] @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    p = p[p[:, 2] > 0.1]
    if len(p) == 0:
        return depth
    uv, _ = camera.project(p)
    inside = camera.in_image(uv, margin=0.0)
    ui, vi, z = ui_of(uv[inside], camera), vi_of(uv[inside], camera), p[inside, 2]
    order = np.argsort(-z)  # nearest written last
    depth[vi[order], ui[order]] = z[order]
    side = 2 * int(np.ceil(0.5 * np.radians(OCCLUDER_SPLAT_DEG) * camera.fy)) + 1
    return cv2.erode(depth, np.ones((side, side), np.uint8))


class DepthMaps:
    """The proxy's rendered depth per frame (H, W; m, 0 where nothing opaque), rendered again
    only when it could have changed.

    A frame's map is reused while the proxy's geometry is the very same arrays, the camera and
    the renderer settings are the same, and the camera pose moved by less than ``max_shift_px``:
    ``f (angle + |camera centre shift| / z)`` with ``z`` the map's median depth. Between image
    stages without a geometry refit the extrinsic moves by hundredths of a degree, and the
    visibility test on these maps allows a relative depth margin and a contour window.
    """

    def __init__(self, max_shift_px: float = 0.5) -> None:
        self.max_shift_px = max_shift_px
        self._key: tuple | None = None
        self._maps: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
        self.renders = self.reuses = 0

    def depth(self, proxy: GaussianProxy, camera: Camera, T_cam_world: np.ndarray, frame: int,
              render_config: RenderConfig = RenderConfig()) -> np.ndarray:
        """Depth map of ``frame`` seen from ``T_cam_world`` (4, 4)."""
        geometry = tuple(_owner(a) for a in (proxy.means, proxy.log_scales, proxy.rotations, proxy.opacity_logits))
        key = (geometry, camera, render_config)
        if self._key is None or any(a is not b for a, b in zip(geometry, self._key[0])) or key[1:] != self._key[1:]:
            self._key, self._maps = key, {}
        if frame in self._maps:
            T_then, depth, z = self._maps[frame]
            if self._shift_px(camera, T_then, T_cam_world, z) < self.max_shift_px:
                self.reuses += 1
                return depth
        out = render(proxy, camera, T_cam_world, None, None, False, render_config)
        alpha = out.alpha.reshape(camera.height, camera.width)
        depth = np.where(alpha > ALPHA_THRESHOLD, out.depth.reshape(alpha.shape) / np.maximum(alpha, 1e-12), 0.0)
        z = float(np.median(depth[depth > 0])) if np.any(depth > 0) else 1.0
        self._maps[frame] = (np.array(T_cam_world, dtype=float), depth, z)
        self.renders += 1
        return depth

    @staticmethod
    def _shift_px(camera: Camera, T_a: np.ndarray, T_b: np.ndarray, z: float) -> float:
        R = T_b[:3, :3] @ T_a[:3, :3].T
        angle = float(np.arccos(np.clip(0.5 * (np.trace(R) - 1.0), -1.0, 1.0)))
        centre_shift = float(np.linalg.norm(T_b[:3, :3].T @ T_b[:3, 3] - T_a[:3, :3].T @ T_a[:3, 3]))
        return max(camera.fx, camera.fy) * (angle + centre_shift / max(z, 1e-6))


def _owner(a: np.ndarray) -> np.ndarray:
    """The array that owns ``a``'s memory (a proxy built from solver values holds fresh views of
    the same arrays each time)."""
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


@dataclass(frozen=True)
class Observations:
    """Which Gaussian is seen in which frame: parallel arrays of length K.

    Attributes
    ----------
    frame : (K,) frame index (into ``T_world_lidar`` and the exposures).
    gaussian : (K,) Gaussian index.
    pixel : (K, 2) pixel of the Gaussian's centre when selected (for image-tile groups).
    """

    frame: np.ndarray
    gaussian: np.ndarray
    pixel: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)

    @property
    def n_gaussians(self) -> int:
        """Number of distinct Gaussians observed."""
        return len(np.unique(self.gaussian))


def select_observations(
    proxy: GaussianProxy,
    camera: Camera,
    T_cam_world: Mapping[int, np.ndarray],
    images: Mapping[int, np.ndarray],
    max_gaussians: int,
    rng: np.random.Generator,
    min_views: int = 3,
    min_gradient: float = 0.02,
    depth_margin: float = 0.05,
    border_px: float = 3.0,
    min_depth: float = 1.0,
    render_config: RenderConfig = RenderConfig(),
    priority: np.ndarray | None = None,
    edge_window_px: int = CONTOUR_WINDOW_PX,
    occluders_world: Mapping[int, np.ndarray] | None = None,
    depth_maps: DepthMaps | None = None,
) -> Observations:
    """Gaussians seen unoccluded in at least ``min_views`` frames, drawn with weight ``|grad I|``.

    Parameters
    ----------
    proxy : the current proxy (its rendered depth decides visibility).
    camera : camera of the level images.
    T_cam_world : frame -> (4, 4) camera pose under the current extrinsic.
    images : frame -> (H, W) level image in [0, 1] (same frames as ``T_cam_world``).
    max_gaussians : most Gaussians kept.
    rng : random generator of the weighted draw.
    min_views : frames a Gaussian must be seen in.
    min_gradient : largest image gradient over its views a Gaussian needs, intensity per pixel
        (flat regions carry no alignment signal).
    depth_margin : relative depth agreement with the rendered depth that counts as visible.
    border_px : projections closer than this to the image border are not used, pixels.
    min_depth : Gaussians closer than this to the camera are not used, m.
    edge_window_px : a view is used only when the rendered depth over this window around the
        projection stays within ``depth_margin`` (no depth discontinuity, no sky): at an occluding
        contour the image mixes foreground and background differently in each frame, which
        biases the extrinsic (0 disables the test).
    occluders_world : frame -> (K, 3) points (m, world frame) of that frame's moving objects,
        which are not in the proxy: a view is dropped where they lie in front of the Gaussian
        (each point covers :data:`OCCLUDER_SPLAT_DEG` of view, about a LiDAR ring step).
    depth_maps : where the rendered depth maps come from (kept between calls when given, see
        :class:`DepthMaps`; ``None``: every frame rendered).
    priority : (G,) uniform numbers in (0, 1], one per Gaussian, of the weighted draw (keys
        ``log(priority) / gradient``); pass the same array every round so that the selection
        changes only where visibility or gradients do. Drawn from ``rng`` when ``None``.

    Returns
    -------
    Observations, sorted by Gaussian then frame.
    """
    n = len(proxy.means)
    frames = sorted(T_cam_world)
    visible = np.zeros((len(frames), n), dtype=bool)
    pixels = np.zeros((len(frames), n, 2))
    grad_max = np.zeros(n)
    maps = depth_maps if depth_maps is not None else DepthMaps(max_shift_px=0.0)
    for k, t in enumerate(frames):
        T = np.asarray(T_cam_world[t], dtype=float)
        depth = maps.depth(proxy, camera, T, t, render_config)
        p = proxy.means @ T[:3, :3].T + T[:3, 3]
        front = p[:, 2] > min_depth
        uv = np.zeros((n, 2))
        uv[front], _ = camera.project(p[front])
        ok = front & camera.in_image(uv, margin=border_px)
        idx = np.flatnonzero(ok)
        d = sample_image(depth, uv[idx])
        seen = (d > 0) & (np.abs(d - p[idx, 2]) <= depth_margin * p[idx, 2])
        if edge_window_px > 1:
            kernel = np.ones((edge_window_px, edge_window_px), np.uint8)
            far = np.where(depth > 0, depth, np.inf).astype(np.float32)
            d_max = cv2.dilate(np.where(depth > 0, depth, 1e6).astype(np.float32), kernel)
            d_min = cv2.erode(far, kernel)
            ui, vi = ui_of(uv[idx], camera), vi_of(uv[idx], camera)
            seen &= (d_max[vi, ui] - d_min[vi, ui]) <= depth_margin * p[idx, 2]
        if occluders_world is not None and len(occluders_world.get(t, ())):
            in_front = occluder_depth(camera, T, occluders_world[t])[vi_of(uv[idx], camera), ui_of(uv[idx], camera)]
            seen &= ~(in_front < (1.0 - depth_margin) * p[idx, 2])
        idx = idx[seen]
        visible[k, idx] = True
        pixels[k, idx] = uv[idx]
        g_u, g_v = image_gradients(np.asarray(images[t], dtype=float))
        g = np.hypot(sample_image(g_u, uv[idx]), sample_image(g_v, uv[idx]))
        grad_max[idx] = np.maximum(grad_max[idx], g)
    views = visible.sum(axis=0)
    eligible = np.flatnonzero((views >= min_views) & (grad_max >= min_gradient))
    if len(eligible) > max_gaussians:
        u = rng.uniform(size=len(eligible)) if priority is None else np.asarray(priority)[eligible]
        keys = np.log(np.maximum(u, 1e-300)) / grad_max[eligible]
        eligible = np.sort(eligible[np.argpartition(-keys, max_gaussians - 1)[:max_gaussians]])
    k_idx, g_idx = np.nonzero(visible[:, eligible])
    order = np.lexsort((k_idx, g_idx))
    k_idx, g_idx = k_idx[order], eligible[g_idx[order]]
    frame_ids = np.asarray(frames, dtype=np.int64)[k_idx]
    return Observations(frame_ids, g_idx.astype(np.int64), pixels[k_idx, g_idx])


