"""The pinhole camera every part of the calibration works with (no distortion, no skew).

Lens distortion and fisheye lenses are undistorted at load time (:mod:`lsq_calib.lens`).
Pixels ``(u, v)`` have their origin at the centre of the top-left pixel. Points are in the
camera frame (x right, y down, z forward), metres.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError

#: the largest skew ``|K[0, 1]|`` read as zero, relative to ``fx`` (a pinhole without skew is modelled)
SKEW_TOLERANCE = 1e-6

def require_pinhole(K: np.ndarray, source: str | Path, what: str = "K") -> np.ndarray:
    """``K`` (3, 3) when it is a pinhole without skew: ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``;
    else :class:`InputError` naming ``source`` (a file) and ``what`` (the matrix), saying what to do."""
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise InputError(source, f"{what} must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise InputError(source, f"{what} (fx, fy, cx, cy) has NaN or infinite values")
    if not np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0.0, atol=1e-9):
        raise InputError(source, f"the last row of {what} is {' '.join(f'{v:g}' for v in K[2])}, not 0 0 1: "
                                 "not a pinhole intrinsic matrix (divide it by its K[2, 2] if it is a scaled one)")
    if abs(K[1, 0]) > SKEW_TOLERANCE * abs(K[1, 1]):
        raise InputError(source, f"{what}[1, 0] is {K[1, 0]:g}, not 0: not a pinhole intrinsic matrix")
    if abs(K[0, 1]) > SKEW_TOLERANCE * abs(K[0, 0]):
        raise InputError(source, f"{what} has skew {what}[0, 1] = {K[0, 1]:g}; the camera model has none: "
                                 "resample the images to a camera without skew and give its K")
    return K


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one camera.

    Attributes
    ----------
    fx, fy, cx, cy : focal lengths and principal point, pixels.
    width, height : image size, pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> Camera:
        """From a 3x3 intrinsic matrix (its skew, if any, is not modelled: readers of files check
        it with :func:`require_pinhole`)."""
        K = np.asarray(K, dtype=float)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @classmethod
    def from_kitti_P(cls, P: np.ndarray, width: int, height: int) -> Camera:
        """From a KITTI rectified 3x4 projection ``P = K [I | t]`` (rectified: no distortion)."""
        return cls.from_K(np.asarray(P, dtype=float).reshape(3, 4)[:, :3], width, height)

    def validate(self, source: str | Path = "camera") -> None:
        """Raise :class:`InputError` unless the intrinsics are finite and positive."""
        vals = np.array([self.fx, self.fy, self.cx, self.cy])
        if not np.all(np.isfinite(vals)) or self.fx <= 0 or self.fy <= 0:
            raise InputError(source, "intrinsics must be finite with positive focal lengths")
        if self.width <= 0 or self.height <= 0:
            raise InputError(source, "image width and height must be positive")

    # ----------------------------------------------------------------- properties
    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape ``(height, width)`` as numpy orders it."""
        return (self.height, self.width)

    def scaled(self, factor: float) -> Camera:
        """The same camera at ``factor`` times the resolution (image pyramids).

        Pixel centres stay consistent: ``c' = (c + 0.5) * factor - 0.5``.
        """
        w = max(1, int(round(self.width * factor)))
        h = max(1, int(round(self.height * factor)))
        sx, sy = w / self.width, h / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=w,
            height=h,
        )

    # ----------------------------------------------------------------- projection
    def project(self, p_cam: np.ndarray, with_jacobian: bool = False):
        """Project camera-frame points to pixels.

        Parameters
        ----------
        p_cam : (N, 3) points, metres. Points with z <= 0 give non-finite pixels; use
            :meth:`visible` to select points in front of the camera and inside the image.
        with_jacobian : also return ``d uv / d p_cam``.

        Returns
        -------
        uv : (N, 2) pixels.
        depth : (N,) z in metres.
        J : (N, 2, 3) only when ``with_jacobian``.
        """
        p_cam = np.asarray(p_cam, dtype=float)
        X, Y, Z = p_cam[..., 0], p_cam[..., 1], p_cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_z = 1.0 / Z
        x, y = X * inv_z, Y * inv_z
        uv = np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=-1)
        if not with_jacobian:
            return uv, Z
        # d(x, y)/d p
        Jn = np.zeros(p_cam.shape[:-1] + (2, 3))
        Jn[..., 0, 0] = inv_z
        Jn[..., 0, 2] = -x * inv_z
        Jn[..., 1, 1] = inv_z
        Jn[..., 1, 2] = -y * inv_z
        Jn[..., 0, :] *= self.fx
        Jn[..., 1, :] *= self.fy
        return uv, Z, Jn

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: pixel lies inside the image (pixel centres from 0 to size-1), with a margin."""
        u, v = uv[..., 0], uv[..., 1]
        return (
            np.isfinite(u)
            & np.isfinite(v)
            & (u >= -0.5 + margin)
            & (u <= self.width - 0.5 - margin)
            & (v >= -0.5 + margin)
            & (v <= self.height - 0.5 - margin)
        )

    def visible(self, p_cam: np.ndarray, min_depth: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project and keep points in front of the camera and inside the image.

        Returns ``(mask (N,), uv (M, 2), depth (M,))`` for the ``M`` visible points.
        """
        p_cam = np.asarray(p_cam, dtype=float)
        front = p_cam[:, 2] > min_depth
        uv, depth = self.project(p_cam[front])
        inside = self.in_image(uv)
        mask = np.zeros(len(p_cam), dtype=bool)
        mask[np.flatnonzero(front)[inside]] = True
        return mask, uv[inside], depth[inside]

    def normalized(self, uv: np.ndarray) -> np.ndarray:
        """Normalised image coordinates ``(x, y)`` (N, 2) of pixels ``uv`` (N, 2)."""
        uv = np.asarray(uv, dtype=float)
        return np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) of pixels ``uv`` (N, 2) at z = ``depth`` (N,) metres."""
        xy = self.normalized(uv)
        depth = np.asarray(depth, dtype=float)
        return np.stack([xy[..., 0] * depth, xy[..., 1] * depth, depth], axis=-1)

    def pixel_grid(self) -> np.ndarray:
        """(H*W, 2) pixel centres in row-major order (v slow, u fast)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        return np.stack([u.ravel(), v.ravel()], axis=-1).astype(float)
