"""Pixel sampling and depth targets for the residual blocks (small vectorised helpers).

* :func:`lidar_inverse_depth_samples`: a frame's own scan seen from the virtual camera at the
  LiDAR origin ``[R_cam_lidar | 0]``, z-buffered per pixel (sparse-depth targets);
* :func:`dense_inverse_depth_image`: the accumulated map seen from a camera pose, z-buffered
  into an inverse-depth image (dense-depth targets);
* :func:`sample_dense_targets`: random valid pixels of such an image;
* :func:`gradient_pixel_samples`: pixels drawn with probability growing with the image gradient;
* :func:`sample_image` / :func:`sample_image_with_gradient`: bilinear interpolation (numba
  kernels, one pass over the samples).

Pixels are ``(u, v)`` with the origin at the centre of the top-left pixel; a pixel centre has
integer coordinates. Depth is camera z in metres, inverse depth in 1/m.
"""
from __future__ import annotations

import logging
import math

import numba as nb
import numpy as np

from .camera import Camera
from .errors import ConfigError
from .geometry import transform_points

log = logging.getLogger(__name__)


def _zbuffer(camera: Camera, uv: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest depth per pixel centre: ``(flat pixel index (P,) ascending, depth (P,))``.

    ``uv`` (M, 2) must lie inside the image (:meth:`Camera.in_image`); each point goes to the
    pixel whose centre is nearest (rounding).
    """
    ui = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, camera.width - 1)
    vi = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, camera.height - 1)
    flat = vi * camera.width + ui
    order = np.lexsort((depth, flat))  # by pixel, then nearest first
    flat_sorted = flat[order]
    first = np.ones(flat_sorted.size, dtype=bool)
    first[1:] = flat_sorted[1:] != flat_sorted[:-1]
    return flat_sorted[first], depth[order][first]


def lidar_inverse_depth_samples(
    camera: Camera, R_cam_lidar: np.ndarray, scan_lidar: np.ndarray, min_depth: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse depth of a scan seen from the virtual camera ``[R_cam_lidar | 0]`` (LiDAR origin).

    Parameters
    ----------
    camera : intrinsics of the (possibly scaled) image.
    R_cam_lidar : (3, 3) rotation of the extrinsic; the translation is deliberately left out so
        the targets do not depend on the uncertain lever arm (paper, sparse depth anchoring).
    scan_lidar : (M, >=3) points in the LiDAR frame, m (extra columns such as intensity ignored).
    min_depth : points with virtual-camera z at or below this are dropped, m.

    Returns
    -------
    pixels : (P, 2) pixel centres (integer-valued floats), row-major order, one per pixel.
    inv_depth : (P,) ``1 / z`` of the nearest point that falls in each pixel, 1/m.
    """
    R_cam_lidar = np.asarray(R_cam_lidar, dtype=float)
    scan_lidar = np.asarray(scan_lidar, dtype=float)
    if R_cam_lidar.shape != (3, 3):
        raise ConfigError(f"R_cam_lidar must be (3, 3), got {R_cam_lidar.shape}")
    if scan_lidar.ndim != 2 or scan_lidar.shape[1] < 3:
        raise ConfigError(f"scan must be (M, >=3), got {scan_lidar.shape}")
    p_virtual = scan_lidar[:, :3] @ R_cam_lidar.T
    p_virtual = p_virtual[np.all(np.isfinite(p_virtual), axis=1)]
    _, uv, z = camera.visible(p_virtual, min_depth=min_depth)
    flat, z_near = _zbuffer(camera, uv, z)
    v, u = np.divmod(flat, camera.width)
    return np.column_stack([u, v]).astype(float), 1.0 / z_near


def dense_inverse_depth_image(
    camera: Camera, T_cam_world_virtual: np.ndarray, p_world: np.ndarray, min_depth: float = 1.0
) -> np.ndarray:
    """Z-buffered inverse-depth image of a point cloud (the dense-depth prior).

    Parameters
    ----------
    camera : intrinsics.
    T_cam_world_virtual : (4, 4) pose of the (virtual) camera, usually
        ``[R_cam_lidar | 0] @ inv(T_world_lidar[t])``.
    p_world : (K, 3) accumulated map points, m.
    min_depth : points with camera z at or below this are dropped, m.

    Returns
    -------
    (H, W) inverse depth of the nearest point per pixel, 1/m; 0 where no point falls.
    """
    p_world = np.asarray(p_world, dtype=float)
    if p_world.ndim != 2 or p_world.shape[1] < 3:
        raise ConfigError(f"map points must be (K, >=3), got {p_world.shape}")
    p_cam = transform_points(np.asarray(T_cam_world_virtual, dtype=float), p_world[:, :3])
    _, uv, z = camera.visible(p_cam, min_depth=min_depth)
    flat, z_near = _zbuffer(camera, uv, z)
    out = np.zeros(camera.height * camera.width)
    out[flat] = 1.0 / z_near
    return out.reshape(camera.height, camera.width)


def sample_dense_targets(image: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``n`` distinct valid pixels (value > 0) of a target image, uniformly at random.

    Parameters
    ----------
    image : (H, W) e.g. inverse depth, 1/m (0 = no target).
    n : number of samples; all valid pixels when fewer exist.
    rng : random generator.

    Returns
    -------
    pixels : (P, 2) pixel centres, ``P = min(n, #valid)``, in row-major order.
    values : (P,) image values there.
    """
    image = np.asarray(image)
    if image.ndim != 2:
        raise ConfigError(f"target image must be (H, W), got {image.shape}")
    flat = np.flatnonzero(image.ravel() > 0)
    if flat.size > n:
        flat = np.sort(rng.choice(flat, size=int(n), replace=False))
    v, u = np.divmod(flat, image.shape[1])
    return np.column_stack([u, v]).astype(float), image.ravel()[flat].astype(float)


def image_gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference gradients ``(d/du, d/dv)`` per pixel (one-sided at the border).

    ``image`` (H, W) or (H, W, C); returns two arrays of the same shape, intensity per pixel.
    """
    image = np.asarray(image, dtype=float)
    if image.ndim not in (2, 3):
        raise ConfigError(f"image must be (H, W) or (H, W, C), got {image.shape}")
    g_v, g_u = np.gradient(image, axis=(0, 1))
    return g_u, g_v


def gradient_pixel_samples(
    image_gray: np.ndarray, n: int, rng: np.random.Generator, min_grad: float = 0.01, border: int = 2
) -> np.ndarray:
    """Distinct pixels drawn with probability proportional to ``max(|grad I|, min_grad)``.

    Weighted sampling without replacement (Efraimidis & Spirakis, "Weighted random sampling
    with a reservoir", 2006: keep the ``n`` largest ``log(U) / w``), no non-maximum suppression.
    The floor ``min_grad`` keeps some samples in flat regions (colour/exposure still need them);
    with ``min_grad = 0`` pixels of zero gradient are never drawn.

    Parameters
    ----------
    image_gray : (H, W) intensities (any scale; ``min_grad`` in the same units per pixel).
    n : number of samples (fewer when fewer eligible pixels exist).
    rng : random generator.
    min_grad : floor of the sampling weight, intensity per pixel.
    border : pixels closer than this to the image edge are never drawn.

    Returns
    -------
    (n, 2) pixel centres ``(u, v)`` as floats, in row-major order.
    """
    image_gray = np.asarray(image_gray, dtype=float)
    if image_gray.ndim != 2:
        raise ConfigError(f"gradient sampling needs a single-channel (H, W) image, got {image_gray.shape}")
    if min_grad < 0 or border < 0 or n < 0:
        raise ConfigError("gradient sampling needs n >= 0, min_grad >= 0 and border >= 0")
    H, W = image_gray.shape
    g_u, g_v = image_gradients(image_gray)
    weight = np.maximum(np.hypot(g_u, g_v), min_grad)
    inner = np.zeros((H, W), dtype=bool)
    inner[border : H - border, border : W - border] = True
    weight = np.where(inner, weight, 0.0).ravel()
    eligible = np.flatnonzero(weight > 0)
    n = min(int(n), eligible.size)
    if n == 0:
        return np.zeros((0, 2))
    keys = np.log(rng.uniform(size=eligible.size)) / weight[eligible]  # <= 0; larger is likelier
    chosen = np.sort(eligible[np.argpartition(-keys, n - 1)[:n]])
    v, u = np.divmod(chosen, W)
    return np.column_stack([u, v]).astype(float)


def _check_bilinear_size(shape: tuple[int, ...]) -> None:
    if shape[0] < 2 or shape[1] < 2:
        raise ConfigError(f"bilinear sampling needs an image of at least 2x2 pixels, got {shape[0]}x{shape[1]}")


def _bilinear_setup(shape: tuple[int, ...], pixels: np.ndarray):
    H, W = shape[0], shape[1]
    _check_bilinear_size(shape)
    pixels = np.asarray(pixels, dtype=float).reshape(-1, 2)
    u = np.clip(pixels[:, 0], 0.0, W - 1.0)
    v = np.clip(pixels[:, 1], 0.0, H - 1.0)
    u0 = np.minimum(np.floor(u).astype(np.int64), W - 2)
    v0 = np.minimum(np.floor(v).astype(np.int64), H - 2)
    return u - u0, v - v0, u0, v0


def _inside_axes(shape: tuple[int, ...], pixels: np.ndarray) -> np.ndarray:
    """(P, 2) bool: whether ``u`` lies in ``[0, W-1]`` and ``v`` in ``[0, H-1]``."""
    H, W = shape[0], shape[1]
    pixels = np.asarray(pixels, dtype=float).reshape(-1, 2)
    return np.column_stack([(pixels[:, 0] >= 0) & (pixels[:, 0] <= W - 1),
                            (pixels[:, 1] >= 0) & (pixels[:, 1] <= H - 1)])


@nb.njit(cache=True, inline="always")
def _cell(x, n):
    """Cell ``i`` (``0 <= i <= n - 2``) of the clamped position ``xc = min(max(x, 0), n - 1)``, the
    fraction ``xc - i``, and 1.0 where ``x`` lies in ``[0, n - 1]`` (0.0 outside)."""
    xc = min(max(x, 0.0), n - 1.0)
    i = min(int(math.floor(xc)), n - 2)
    inside = 1.0 if (x >= 0.0 and x <= n - 1.0) else 0.0
    return i, xc - i, inside


@nb.njit(cache=True, inline="always")
def _lerp(img, v0, u0, c, a, b):
    i00 = float(img[v0, u0, c])
    i01 = float(img[v0, u0 + 1, c])
    i10 = float(img[v0 + 1, u0, c])
    i11 = float(img[v0 + 1, u0 + 1, c])
    return (1 - b) * ((1 - a) * i00 + a * i01) + b * ((1 - a) * i10 + a * i11)


@nb.njit(cache=True, parallel=True)
def _bilinear(img, px, py):
    """(P, C) bilinear values of ``img`` (H, W, C) at ``(px, py)``, clamped to the border."""
    H, W, C = img.shape
    out = np.empty((px.size, C))
    for p in nb.prange(px.size):
        u0, a, _ = _cell(px[p], W)
        v0, b, _ = _cell(py[p], H)
        for c in range(C):
            out[p, c] = _lerp(img, v0, u0, c, a, b)
    return out


@nb.njit(cache=True, parallel=True)
def _bilinear_with_gradient(img, gu, gv, px, py):
    """(P, C) values of ``img`` and (P, C, 2) values of ``(gu, gv)`` at ``(px, py)``, the gradient
    component zero along an axis the position is clamped on."""
    H, W, C = img.shape
    values = np.empty((px.size, C))
    grad = np.empty((px.size, C, 2))
    for p in nb.prange(px.size):
        u0, a, in_u = _cell(px[p], W)
        v0, b, in_v = _cell(py[p], H)
        for c in range(C):
            values[p, c] = _lerp(img, v0, u0, c, a, b)
            grad[p, c, 0] = _lerp(gu, v0, u0, c, a, b) * in_u
            grad[p, c, 1] = _lerp(gv, v0, u0, c, a, b) * in_v
    return values, grad


def _sample_coordinates(shape: tuple[int, ...], pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Contiguous ``u`` (P,) and ``v`` (P,) of ``pixels`` (P, 2), checked free of NaN (infinities
    clamp to the border), the image at least 2x2."""
    _check_bilinear_size(shape)
    pixels = np.asarray(pixels, dtype=float).reshape(-1, 2)
    if np.isnan(pixels).any():
        raise ConfigError("bilinear sampling at a NaN pixel position")
    return np.ascontiguousarray(pixels[:, 0]), np.ascontiguousarray(pixels[:, 1])


def _as_channels(image: np.ndarray) -> np.ndarray:
    """(H, W, C) view of an (H, W) or (H, W, C) image."""
    image = np.asarray(image)
    if image.ndim not in (2, 3):
        raise ConfigError(f"an image must be (H, W) or (H, W, C), got shape {image.shape}")
    return image if image.ndim == 3 else image[:, :, None]


def sample_image(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of an image at sub-pixel positions.

    Parameters
    ----------
    image : (H, W) or (H, W, C).
    pixels : (P, 2) ``(u, v)``; positions outside ``[0, W-1] x [0, H-1]`` are clamped to the
        border (replicate).

    Returns
    -------
    (P,) or (P, C) float64 values.
    """
    image = np.asarray(image)
    px, py = _sample_coordinates(image.shape, pixels)
    values = _bilinear(_as_channels(image), px, py)
    return values if image.ndim == 3 else values[:, 0]


def sample_image_with_gradient(
    image: np.ndarray,
    pixels: np.ndarray,
    grad_u: np.ndarray | None = None,
    grad_v: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear values and image gradients at sub-pixel positions.

    Parameters
    ----------
    image : (H, W) or (H, W, C).
    pixels : (P, 2) ``(u, v)`` (clamped to the image as in :func:`sample_image`). Outside the
        image the value is the border's, constant across it, so the gradient's component along
        an axis the position is clamped on is zero: a residual that keeps sampling a point as it
        crosses the border stays continuous and its Jacobian is that of what it reads.
    grad_u, grad_v : precomputed gradient images of the same shape (e.g. :func:`image_gradients`),
        bilinearly interpolated; when both are ``None`` the exact derivative of the bilinear
        interpolant is returned instead (piecewise constant, discontinuous at pixel boundaries).

    Returns
    -------
    values : (P, C) (C = 1 for a 2-D image).
    gradient : (P, C, 2) ``d value / d (u, v)``, intensity per pixel.
    """
    image = np.asarray(image)
    img = _as_channels(image)
    if grad_u is not None and grad_v is not None:
        if np.shape(grad_u) != image.shape or np.shape(grad_v) != image.shape:
            raise ConfigError("gradient images must have the image's shape")
        px, py = _sample_coordinates(img.shape, pixels)
        return _bilinear_with_gradient(img, _as_channels(grad_u), _as_channels(grad_v), px, py)
    if grad_u is not None or grad_v is not None:
        raise ConfigError("give both gradient images or neither")
    a, b, u0, v0 = _bilinear_setup(img.shape, pixels)
    a, b = a[:, None], b[:, None]
    i00 = img[v0, u0].astype(float)
    i01 = img[v0, u0 + 1].astype(float)
    i10 = img[v0 + 1, u0].astype(float)
    i11 = img[v0 + 1, u0 + 1].astype(float)
    values = (1 - b) * ((1 - a) * i00 + a * i01) + b * ((1 - a) * i10 + a * i11)
    d_u = (1 - b) * (i01 - i00) + b * (i11 - i10)
    d_v = (1 - a) * (i10 - i00) + a * (i11 - i01)
    return values, np.stack([d_u, d_v], axis=-1) * _inside_axes(img.shape, pixels)[:, None, :]
