"""Pixel sampling and depth targets for the residual blocks (small vectorised helpers).

* :func:`lidar_inverse_depth_samples`: a frame's own scan seen from the virtual camera at the
  LiDAR origin ``[R_cam_lidar | 0]``, z-buffered per pixel (sparse-depth targets);
* :func:`dense_inverse_depth_image`: the accumulated map seen from a camera pose, z-buffered
  into an inverse-depth image (dense-depth targets);
* :func:`sample_dense_targets`: random valid pixels of such an image;
* :func:`gradient_pixel_samples`: pixels drawn with probability growing with the image gradient;
* :func:`sample_image` / :func:`sample_image_with_gradient`: bilinear interpolation.

Pixels are ``(u, v)`` with the origin at the centre of the top-left pixel; a pixel centre has
integer coordinates. Depth is camera z in metres, inverse depth in 1/m.
"""
from __future__ import annotations

import logging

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


def _bilinear_setup(shape: tuple[int, ...], pixels: np.ndarray):
    H, W = shape[0], shape[1]
    if H < 2 or W < 2:
        raise ConfigError(f"bilinear sampling needs an image of at least 2x2 pixels, got {H}x{W}")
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
    a, b, u0, v0 = _bilinear_setup(image.shape, pixels)
    if image.ndim == 3:
        a, b = a[:, None], b[:, None]
    i00 = image[v0, u0].astype(float)
    i01 = image[v0, u0 + 1].astype(float)
    i10 = image[v0 + 1, u0].astype(float)
    i11 = image[v0 + 1, u0 + 1].astype(float)
    return (1 - b) * ((1 - a) * i00 + a * i01) + b * ((1 - a) * i10 + a * i11)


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
    img = image if image.ndim == 3 else image[:, :, None]
    a, b, u0, v0 = _bilinear_setup(img.shape, pixels)
    a, b = a[:, None], b[:, None]
    i00 = img[v0, u0].astype(float)
    i01 = img[v0, u0 + 1].astype(float)
    i10 = img[v0 + 1, u0].astype(float)
    i11 = img[v0 + 1, u0 + 1].astype(float)
    values = (1 - b) * ((1 - a) * i00 + a * i01) + b * ((1 - a) * i10 + a * i11)
    if grad_u is None and grad_v is None:
        d_u = (1 - b) * (i01 - i00) + b * (i11 - i10)
        d_v = (1 - a) * (i10 - i00) + a * (i11 - i01)
    elif grad_u is not None and grad_v is not None:
        if np.shape(grad_u) != image.shape or np.shape(grad_v) != image.shape:
            raise ConfigError("gradient images must have the image's shape")
        d_u = sample_image(grad_u, pixels).reshape(values.shape)
        d_v = sample_image(grad_v, pixels).reshape(values.shape)
    else:
        raise ConfigError("give both gradient images or neither")
    return values, np.stack([d_u, d_v], axis=-1) * _inside_axes(img.shape, pixels)[:, None, :]
