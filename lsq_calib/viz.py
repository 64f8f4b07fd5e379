"""Pictures: LiDAR points projected on images, coloured by depth."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .camera import Camera
from .errors import InputError
from .geometry import transform_points


def project_scan(camera: Camera, T_cam_lidar: np.ndarray, points_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project LiDAR points into the camera, keeping those in front and inside the image.

    Parameters
    ----------
    camera : intrinsics.
    T_cam_lidar : (4, 4) extrinsic, LiDAR -> camera.
    points_lidar : (N, >=3) points in the LiDAR frame, metres (extra columns ignored).

    Returns
    -------
    uv : (M, 2) pixels of the visible points.
    depth : (M,) their depth along the camera z axis, metres.
    """
    p_cam = transform_points(T_cam_lidar, np.asarray(points_lidar)[:, :3])
    _, uv, depth = camera.visible(p_cam)
    return uv, depth


def depth_colours(depth: np.ndarray, max_depth: float = 50.0) -> np.ndarray:
    """(N, 3) uint8 RGB colours of depths (N,) m: jet colour map, near red, ``max_depth`` and beyond blue."""
    import cv2

    level = 255.0 * (1.0 - np.clip(np.asarray(depth, dtype=float) / max_depth, 0.0, 1.0))
    bgr = cv2.applyColorMap(level.round().astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)
    return bgr[:, ::-1].copy()


def overlay_points(
    image_rgb: np.ndarray,
    uv: np.ndarray,
    depth: np.ndarray,
    max_depth: float = 50.0,
    radius: int = 1,
) -> np.ndarray:
    """Draw points on a copy of an image, coloured by depth; nearer points cover farther ones.

    Parameters
    ----------
    image_rgb : (H, W, 3) uint8 image.
    uv : (N, 2) pixels (points outside the image are skipped).
    depth : (N,) metres, for the colour (see :func:`depth_colours`).
    max_depth : depth (m) mapped to the far end (blue) of the colour map.
    radius : disc radius in pixels (0: single pixels).

    Returns
    -------
    (H, W, 3) uint8 image.
    """
    out = np.array(image_rgb, dtype=np.uint8, copy=True)
    height, width = out.shape[:2]
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    depth = np.asarray(depth, dtype=float).reshape(-1)
    if len(uv) == 0:
        return out
    order = np.argsort(depth, kind="stable")  # near first: np.unique keeps the first hit per pixel
    u0 = np.rint(uv[order, 0]).astype(np.int64)
    v0 = np.rint(uv[order, 1]).astype(np.int64)
    colours = depth_colours(depth[order], max_depth)
    r = int(radius)
    du, dv = np.mgrid[-r : r + 1, -r : r + 1]
    disc = du * du + dv * dv <= r * r
    du, dv = du[disc], dv[disc]
    # (offset, point) grids flattened point-major so that every pixel's first hit is its nearest point
    u = (u0[:, None] + du[None, :]).ravel()
    v = (v0[:, None] + dv[None, :]).ravel()
    point = np.repeat(np.arange(len(u0)), len(du))
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    pixel = v[inside] * width + u[inside]
    _, first = np.unique(pixel, return_index=True)
    hit = pixel[first]
    out.reshape(-1, 3)[hit] = colours[point[inside][first]]
    return out


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 image (H, W, 3) as PNG, creating parent folders; returns the path."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"save_png needs an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise InputError(path, "cannot write PNG (folder not writable or bad file name)")
    return path
