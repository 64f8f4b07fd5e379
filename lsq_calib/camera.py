"""Pinhole camera with OpenCV radial-tangential distortion.

Pixels ``(u, v)`` have their origin at the centre of the top-left pixel. Points are in the
camera frame (x right, y down, z forward), metres.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import InputError

#: the largest skew ``|K[0, 1]|`` read as zero, relative to ``fx`` (a pinhole without skew is modelled)
SKEW_TOLERANCE = 1e-6

#: the number of distortion coefficients of the OpenCV model this camera has (k1, k2, p1, p2, k3)
N_DISTORTION = 5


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
    distortion : OpenCV ``(k1, k2, p1, p2, k3)``; all zeros for a rectified image.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int, distortion=None) -> Camera:
        """From a 3x3 intrinsic matrix (its skew, if any, is not modelled: readers of files check
        it with :func:`require_pinhole`); ``distortion`` has at most 5 coefficients."""
        K = np.asarray(K, dtype=float)
        d = [float(x) for x in (distortion if distortion is not None else np.zeros(5))]
        if len(d) > N_DISTORTION and any(x != 0.0 for x in d[N_DISTORTION:]):
            raise ValueError(f"distortion has {len(d)} coefficients; the camera model has {N_DISTORTION} "
                             "(k1, k2, p1, p2, k3)")
        d += [0.0] * N_DISTORTION
        dist = (d[0], d[1], d[2], d[3], d[4])
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height), dist)

    @classmethod
    def from_kitti_P(cls, P: np.ndarray, width: int, height: int) -> Camera:
        """From a KITTI rectified 3x4 projection ``P = K [I | t]`` (rectified: no distortion)."""
        return cls.from_K(np.asarray(P, dtype=float).reshape(3, 4)[:, :3], width, height)

    @classmethod
    def from_file(cls, path: str | Path) -> Camera:
        """From a JSON or YAML intrinsics file.

        Keys: ``width``, ``height`` and either ``K`` (3x3, nested or flat) or ``fx, fy, cx, cy``;
        optional ``distortion``, which must be zero (or absent): images with lens distortion must
        be undistorted first. A ``K`` with skew or a last row other than ``0 0 1`` is refused.
        """
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "intrinsics file not found")
        try:
            text = path.read_text()
            if path.suffix.lower() in (".yaml", ".yml"):
                import yaml

                data = yaml.safe_load(text)
            else:
                data = json.loads(text)
        except Exception as exc:  # malformed file: say which and why
            raise InputError(path, f"cannot parse intrinsics ({exc.__class__.__name__}: {exc})") from None
        if not isinstance(data, dict):
            raise InputError(path, "intrinsics file must hold a mapping")
        missing = [k for k in ("width", "height") if k not in data]
        if "K" not in data:
            missing += [k for k in ("fx", "fy", "cx", "cy") if k not in data]
        if missing:
            raise InputError(path, f"intrinsics file lacks {', '.join(missing)}")
        try:
            if "K" in data:
                K = np.asarray(data["K"], dtype=float).reshape(3, 3)
            else:
                K = np.array([[data["fx"], data.get("skew", 0.0), data["cx"]], [0, data["fy"], data["cy"]],
                              [0, 0, 1]], dtype=float)
            dist = np.asarray(data.get("distortion", [0.0] * N_DISTORTION) or [], dtype=float).ravel()
            width, height = data["width"], data["height"]
        except (ValueError, TypeError) as exc:
            raise InputError(path, f"bad intrinsics value ({exc})") from None
        for name, value in (("width", width), ("height", height)):
            if (isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value)
                    or value != int(value) or value <= 0):
                raise InputError(path, f"{name} must be a positive whole number of pixels, got {value!r}")
        require_pinhole(K, path)
        if not np.all(np.isfinite(dist)):
            raise InputError(path, "distortion has NaN or infinite values")
        if np.any(dist != 0.0):
            raise InputError(
                path, f"distortion {dist.tolist()} is not supported: the calibration needs undistorted images; "
                "undistort them first (e.g. cv2.undistort with these coefficients) and give the undistorted "
                "camera's K with zero or no distortion")
        cam = cls.from_K(K, int(width), int(height))
        cam.validate(path)
        return cam

    def validate(self, source: str | Path = "camera") -> None:
        """Raise :class:`InputError` unless the intrinsics are finite and positive."""
        vals = np.array([self.fx, self.fy, self.cx, self.cy, *self.distortion])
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
    def has_distortion(self) -> bool:
        return any(d != 0.0 for d in self.distortion)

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
    def _distort(self, x: np.ndarray, y: np.ndarray, with_jacobian: bool):
        k1, k2, p1, p2, k3 = self.distortion
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        if not with_jacobian:
            return xd, yd, None
        dradial_dr2 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        drx, dry = 2.0 * x * dradial_dr2, 2.0 * y * dradial_dr2
        J = np.empty(x.shape + (2, 2))
        J[..., 0, 0] = radial + x * drx + 2.0 * p1 * y + 6.0 * p2 * x
        J[..., 0, 1] = x * dry + 2.0 * p1 * x + 2.0 * p2 * y
        J[..., 1, 0] = y * drx + 2.0 * p1 * x + 2.0 * p2 * y
        J[..., 1, 1] = radial + y * dry + 6.0 * p1 * y + 2.0 * p2 * x
        return xd, yd, J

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
        if self.has_distortion:
            xd, yd, Jd = self._distort(x, y, with_jacobian)
        else:
            xd, yd, Jd = x, y, None
        uv = np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=-1)
        if not with_jacobian:
            return uv, Z
        # d(x, y)/d p
        Jn = np.zeros(p_cam.shape[:-1] + (2, 3))
        Jn[..., 0, 0] = inv_z
        Jn[..., 0, 2] = -x * inv_z
        Jn[..., 1, 1] = inv_z
        Jn[..., 1, 2] = -y * inv_z
        if Jd is not None:
            Jn = Jd @ Jn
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

    def undistort_normalized(self, uv: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Normalised image coordinates ``(x, y)`` (N, 2) of pixels ``uv`` (N, 2), undistorted."""
        uv = np.asarray(uv, dtype=float)
        xd = (uv[..., 0] - self.cx) / self.fx
        yd = (uv[..., 1] - self.cy) / self.fy
        if not self.has_distortion:
            return np.stack([xd, yd], axis=-1)
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):  # Newton on the distortion map: converges in a few steps
            fx_, fy_, J = self._distort(x, y, True)
            ex, ey = fx_ - xd, fy_ - yd
            det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
            x = x - (J[..., 1, 1] * ex - J[..., 0, 1] * ey) / det
            y = y - (-J[..., 1, 0] * ex + J[..., 0, 0] * ey) / det
        return np.stack([x, y], axis=-1)

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) of pixels ``uv`` (N, 2) at z = ``depth`` (N,) metres."""
        xy = self.undistort_normalized(uv)
        depth = np.asarray(depth, dtype=float)
        return np.stack([xy[..., 0] * depth, xy[..., 1] * depth, depth], axis=-1)

    def pixel_grid(self) -> np.ndarray:
        """(H*W, 2) pixel centres in row-major order (v slow, u fast)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        return np.stack([u.ravel(), v.ravel()], axis=-1).astype(float)
