"""The lens the images were recorded through, and their undistortion to a pinhole at load time.

The calibration itself sees pinhole images only (:class:`~lsq_calib.camera.Camera`): the
Gaussian renderer's local affine projection, the residual Jacobians and the edge fields are
written for a pinhole. A distorted or fisheye recording is resampled once per frame, as it is
read, onto a pinhole that shares the lens's centre and orientation, so ``T_cam_lidar`` means the
same for both and nothing downstream changes. The maps are built once per lens (OpenCV's
``initUndistortRectifyMap``, or its ``fisheye`` variant) and applied with bilinear ``remap``.

Models (OpenCV's coefficient order, as ROS ``CameraInfo.distortion_model`` names them):

* ``plumb_bob``: radial-tangential ``k1, k2, p1, p2[, k3]`` (4 or 5 numbers);
* ``rational_polynomial``: ``k1, k2, p1, p2, k3, k4, k5, k6`` (8 numbers);
* ``equidistant``: the OpenCV fisheye / Kannala-Brandt model ``k1, k2, k3, k4``, radius
  ``theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`` in normalised units.

The pinhole keeps the lens's image size and principal point and scales both focal lengths by
one factor, the smallest for which every border pixel of the pinhole maps inside the recorded
image and the horizontal field of view stays within ``max_fov_deg`` (a pinhole cannot show
180 deg: a fisheye keeps its central 120 deg by default). No pixel of the undistorted image is
then blank. Without distortion the pinhole is the lens's own ``K``.
"""
from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .camera import Camera, require_pinhole
from .errors import InputError

#: distortion models and how many coefficients each takes
MODEL_COEFFICIENTS: dict[str, tuple[int, ...]] = {
    "plumb_bob": (4, 5),
    "rational_polynomial": (8,),
    "equidistant": (4,),
}

#: other names users write for them (OpenCV, Kalibr, ROS 2)
MODEL_ALIASES: dict[str, str] = {
    "radtan": "plumb_bob", "radial-tangential": "plumb_bob", "pinhole": "plumb_bob",
    "rational": "rational_polynomial",
    "fisheye": "equidistant", "kannala_brandt": "equidistant", "kannala-brandt": "equidistant",
}

#: default widest horizontal field of view of the undistorted pinhole, degrees
DEFAULT_MAX_FOV_DEG = 120.0


def equidistant_radius(theta: np.ndarray, k) -> np.ndarray:
    """Normalised image radius of rays ``theta`` (rad) off axis through an equidistant lens with
    coefficients ``k`` (k1..k4): ``theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``."""
    t2 = theta * theta
    return theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def border_pixels(width: int, height: int) -> np.ndarray:
    """(2 (W + H), 2) the centres of an image's border pixels (corners twice), ``(u, v)``."""
    u, v = np.arange(width, dtype=float), np.arange(height, dtype=float)
    return np.concatenate([np.column_stack([u, np.zeros(width)]), np.column_stack([u, np.full(width, height - 1.0)]),
                           np.column_stack([np.zeros(height), v]), np.column_stack([np.full(height, width - 1.0), v])])


def canonical_model(name: str, source: str | Path) -> str:
    """The model name of :data:`MODEL_COEFFICIENTS` for ``name`` (or an alias); else :class:`InputError`."""
    key = str(name).strip().lower()
    key = MODEL_ALIASES.get(key, key)
    if key not in MODEL_COEFFICIENTS:
        known = ", ".join([*MODEL_COEFFICIENTS, *MODEL_ALIASES])
        raise InputError(source, f"unknown distortion model '{name}' (known: {known})")
    return key


@dataclass(frozen=True)
class Lens:
    """A recorded camera: pinhole intrinsics plus a distortion model.

    Attributes
    ----------
    fx, fy, cx, cy : pixels, as in the recorded (distorted) image.
    width, height : recorded image size, pixels.
    model : ``plumb_bob``, ``rational_polynomial`` or ``equidistant`` (:data:`MODEL_COEFFICIENTS`).
    coefficients : the model's coefficients in OpenCV order (all zero: a plain pinhole).
    max_fov_deg : widest horizontal field of view of the undistorted pinhole, degrees.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    model: str = "plumb_bob"
    coefficients: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    max_fov_deg: float = DEFAULT_MAX_FOV_DEG

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int, model: str = "plumb_bob",
               coefficients=None, source: str | Path = "camera", max_fov_deg: float = DEFAULT_MAX_FOV_DEG) -> Lens:
        """From a 3x3 ``K`` (no skew), a model name (or alias) and its coefficients (``None``: zeros).

        Raises :class:`InputError` naming ``source`` for a wrong number of coefficients, NaNs,
        or a field of view outside (0, 170) deg."""
        K = require_pinhole(K, source)
        model = canonical_model(model, source)
        d = np.asarray([] if coefficients is None else coefficients, dtype=float).ravel()
        allowed = MODEL_COEFFICIENTS[model]
        if d.size == 0:
            d = np.zeros(allowed[-1])
        if model == "plumb_bob" and d.size == 8 and not np.any(d[5:]):
            d = d[:5]  # rational_polynomial with k4..k6 = 0 (as ROS writes plumb_bob at times)
        if d.size not in allowed:
            raise InputError(source, f"distortion model {model} takes {' or '.join(map(str, allowed))} coefficients, "
                                     f"got {d.size}")
        if not np.all(np.isfinite(d)):
            raise InputError(source, "distortion has NaN or infinite values")
        if not (0.0 < max_fov_deg < 170.0):
            raise InputError(source, f"undistorted_fov_deg must be in (0, 170) deg, got {max_fov_deg:g}")
        lens = cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height), model,
                   tuple(float(x) for x in d), float(max_fov_deg))
        lens.pinhole_camera().validate(source)
        try:
            lens.undistorted_camera()  # (cached) a lens no pinhole fits is refused here, naming the source
        except InputError as exc:
            raise InputError(source, exc.problem) from None
        return lens

    # ----------------------------------------------------------------- properties
    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix of the recorded image."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        """The coefficients as OpenCV takes them, (n,) float64."""
        return np.asarray(self.coefficients, dtype=float)

    @property
    def has_distortion(self) -> bool:
        """Any coefficient non-zero, or a fisheye (an equidistant lens with zero coefficients is still
        no pinhole)."""
        return self.model == "equidistant" or any(c != 0.0 for c in self.coefficients)

    @property
    def is_fisheye(self) -> bool:
        return self.model == "equidistant"

    @property
    def shape(self) -> tuple[int, int]:
        """Recorded image shape ``(height, width)``."""
        return (self.height, self.width)

    def pinhole_camera(self) -> Camera:
        """The lens's ``K`` as a pinhole camera of the recorded size (what a lens without distortion is)."""
        return Camera(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    # ----------------------------------------------------------------- projection
    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of camera-frame points (N, 3) in the recorded image (OpenCV's ``projectPoints``;
        the equidistant model in numpy).

        A fisheye projects points up to and beyond 90 deg off axis; the pinhole models only
        points with z > 0 (others give non-finite pixels)."""
        import cv2

        p = np.ascontiguousarray(np.asarray(p_cam, dtype=np.float64).reshape(-1, 3))
        if len(p) == 0:
            return np.zeros((0, 2))
        if self.is_fisheye:  # (OpenCV's fisheye.projectPoints folds points behind the camera forward)
            rho = np.hypot(p[:, 0], p[:, 1])
            theta = np.arctan2(rho, p[:, 2])
            rd = equidistant_radius(theta, self.coefficients)
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(rho > 1e-300, rd / np.maximum(rho, 1e-300), 1.0 / np.where(p[:, 2] > 0, p[:, 2], np.nan))
            return np.column_stack([self.fx * p[:, 0] * scale + self.cx, self.fy * p[:, 1] * scale + self.cy])
        zero = np.zeros(3)
        uv = cv2.projectPoints(p.reshape(-1, 1, 3), zero, zero, self.K, self.D)[0].reshape(-1, 2)
        uv[p[:, 2] <= 0.0] = np.nan
        return uv

    def rays(self, uv: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Unit ray directions (N, 3) in the camera frame of recorded pixels ``uv`` (N, 2).

        Fisheye rays may point more than 90 deg off axis (the equidistant radius is inverted by
        Newton's method on ``theta``); the pinhole's are undistorted with OpenCV's iterative
        ``undistortPoints``, iterated to convergence."""
        import cv2

        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if self.is_fisheye:
            xd = (uv[:, 0] - self.cx) / self.fx
            yd = (uv[:, 1] - self.cy) / self.fy
            rd = np.hypot(xd, yd)
            k = self.coefficients
            theta = rd.copy()
            for _ in range(iterations):
                t2 = theta * theta
                f = equidistant_radius(theta, k) - rd
                df = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
                theta = theta - f / df
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(rd > 1e-12, np.sin(theta) / np.maximum(rd, 1e-300), 1.0)
            return np.column_stack([xd * scale, yd * scale, np.cos(theta)])
        if self.has_distortion:
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations * 5, 1e-12)
            xy = cv2.undistortPoints(np.ascontiguousarray(uv.reshape(-1, 1, 2)), self.K, self.D,
                                     criteria=criteria).reshape(-1, 2)
        else:
            xy = np.column_stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy])
        d = np.column_stack([xy, np.ones(len(xy))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    # ----------------------------------------------------------------- the undistorted pinhole
    def undistorted_camera(self) -> Camera:
        """The pinhole the images are undistorted to (module docstring); ``K`` itself without distortion."""
        return _undistorted_camera(self)

    def _maps_inside(self, camera: Camera) -> bool:
        """Every border pixel of ``camera`` maps inside the recorded image, and radially outwards
        (the distortion polynomial does not fold back)."""
        border = border_pixels(camera.width, camera.height)
        p = camera.unproject(border, np.ones(len(border)))
        # along each border ray from the axis the recorded radius must grow (no fold-back)
        t = np.linspace(0.05, 1.0, 20)
        along = t[:, None, None] * (p * [1.0, 1.0, 0.0])[None] + [0.0, 0.0, 1.0]
        uv = self.project(along.reshape(-1, 3)).reshape(len(t), len(border), 2)
        if not np.all(np.isfinite(uv)):
            return False
        r = np.hypot(uv[..., 0] - self.cx, uv[..., 1] - self.cy)
        if np.any(np.diff(r, axis=0) <= 0.0):
            return False
        last = uv[-1]
        return bool(np.all((last[:, 0] >= 0.0) & (last[:, 0] <= self.width - 1.0)
                           & (last[:, 1] >= 0.0) & (last[:, 1] <= self.height - 1.0)))


@functools.lru_cache(maxsize=16)
def _undistorted_camera(lens: Lens) -> Camera:
    base = lens.pinhole_camera()
    if not lens.has_distortion:
        return base
    half = math.radians(lens.max_fov_deg) / 2.0
    # the smallest focal scale within the field-of-view cap ...
    reach = max(lens.cx + 0.5, lens.width - 0.5 - lens.cx)
    low = reach / (lens.fx * math.tan(half))
    high = max(low, 1.0) * 2.0

    def scaled(s: float) -> Camera:
        return Camera(lens.fx * s, lens.fy * s, lens.cx, lens.cy, lens.width, lens.height)

    while not lens._maps_inside(scaled(high)):
        high *= 2.0
        if high > 1e3:
            raise InputError(f"{lens.model} lens", f"distortion {list(lens.coefficients)}: no pinhole of the image's "
                             "size maps inside it (the model folds back near the centre); check the coefficients")
    if lens._maps_inside(scaled(low)):
        return scaled(low)
    for _ in range(40):  # ... for which every border pixel still lands inside the recorded image
        mid = 0.5 * (low + high)
        if lens._maps_inside(scaled(mid)):
            high = mid
        else:
            low = mid
    return scaled(high)


@functools.lru_cache(maxsize=4)
def undistortion_maps(lens: Lens) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV ``remap`` maps (H, W) float32 from the undistorted pinhole's pixels to the recorded image."""
    import cv2

    cam = lens.undistorted_camera()
    size = (cam.width, cam.height)
    if lens.is_fisheye:
        return cv2.fisheye.initUndistortRectifyMap(lens.K, lens.D, np.eye(3), cam.K, size, cv2.CV_32FC1)
    return cv2.initUndistortRectifyMap(lens.K, lens.D, np.eye(3), cam.K, size, cv2.CV_32FC1)


def undistort_image(lens: Lens, image: np.ndarray) -> np.ndarray:
    """A recorded image (H, W[, C]) resampled (bilinear) onto :meth:`Lens.undistorted_camera`."""
    import cv2

    if image.shape[:2] != lens.shape:
        raise ValueError(f"image of shape {image.shape[:2]} for a lens of {lens.shape}")
    map_x, map_y = undistortion_maps(lens)
    return cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def distort_image(lens: Lens, image: np.ndarray, camera: Camera) -> np.ndarray:
    """The inverse resampling: a pinhole image of ``camera`` (same centre and orientation) as
    ``lens`` would record it (bilinear; pixels whose rays leave ``camera``'s view are black).
    For tests and for re-distorting rectified data."""
    import cv2

    if image.shape[:2] != camera.shape:
        raise ValueError(f"image of shape {image.shape[:2]} for a camera of {camera.shape}")
    grid = np.stack(np.meshgrid(np.arange(lens.width, dtype=float), np.arange(lens.height, dtype=float)), -1)
    rays = lens.rays(grid.reshape(-1, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        uv, _ = camera.project(np.where(rays[:, 2:3] > 1e-6, rays, np.nan))
    uv = np.where(np.isfinite(uv), uv, -1e4).astype(np.float32).reshape(lens.height, lens.width, 2)
    return cv2.remap(image, uv[..., 0], uv[..., 1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def lens_within(camera: Camera, model: str, coefficients, tolerance: float = 1e-4) -> Lens:
    """A lens of ``model`` and ``coefficients`` on ``camera``'s size and principal point whose
    every pixel looks inside ``camera``'s view: ``camera``'s focal lengths scaled by the smallest
    factor (to ``tolerance``) that allows it. For re-distorting pinhole images (:func:`distort_image`)
    without blank pixels: tests, and the benchmark on real rectified data."""
    border = border_pixels(camera.width, camera.height)
    base = Lens.from_K(camera.K, camera.width, camera.height, model, coefficients)  # checked once

    def lens(scale: float) -> Lens:
        return replace(base, fx=camera.fx * scale, fy=camera.fy * scale)

    def inside(scale: float) -> bool:
        rays = lens(scale).rays(border)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv, _ = camera.project(np.where(rays[:, 2:3] > 1e-6, rays, np.nan))
        return bool(camera.in_image(uv).all())

    low, high = 1e-3, 1.0
    while not inside(high):
        low, high = high, high * 2.0
        if high > 1e3:
            raise ValueError(f"no {model} lens with {coefficients} sees inside the camera")
    while high - low > tolerance:
        mid = 0.5 * (low + high)
        low, high = (low, mid) if inside(mid) else (mid, high)
    return Lens.from_K(lens(high).K, camera.width, camera.height, model, coefficients)


# --------------------------------------------------------------------------------------- files
def read_lens(path: str | Path) -> Lens:
    """The lens of a JSON or YAML intrinsics file.

    Keys: ``width``, ``height`` and either ``K`` (3x3, nested or flat) or ``fx, fy, cx, cy``;
    optional ``distortion`` (the coefficients, OpenCV order), ``distortion_model`` (a name of
    :data:`MODEL_COEFFICIENTS` or an alias; default ``plumb_bob``, or ``rational_polynomial``
    for 8 coefficients) and ``undistorted_fov_deg`` (default 120). A ``K`` with skew or a last
    row other than ``0 0 1`` is refused. Every problem is an :class:`InputError` naming the file.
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
        dist = np.asarray(data.get("distortion") or [], dtype=float).ravel()
        fov = float(data.get("undistorted_fov_deg", DEFAULT_MAX_FOV_DEG))
        width, height = data["width"], data["height"]
    except (ValueError, TypeError) as exc:
        raise InputError(path, f"bad intrinsics value ({exc})") from None
    for name, value in (("width", width), ("height", height)):
        if (isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value)
                or value != int(value) or value <= 0):
            raise InputError(path, f"{name} must be a positive whole number of pixels, got {value!r}")
    model = data.get("distortion_model") or ("rational_polynomial" if dist.size == 8 and np.any(dist[5:]) else "plumb_bob")
    return Lens.from_K(K, int(width), int(height), str(model), dist, source=path, max_fov_deg=fov)


def lens_to_dict(lens: Lens) -> dict:
    """The intrinsics-file mapping of ``lens`` (:func:`read_lens` reads it back)."""
    data: dict = {"width": lens.width, "height": lens.height, "fx": lens.fx, "fy": lens.fy, "cx": lens.cx, "cy": lens.cy}
    if lens.has_distortion:
        data["distortion_model"] = lens.model
        data["distortion"] = [float(c) for c in lens.coefficients]
        if lens.max_fov_deg != DEFAULT_MAX_FOV_DEG:
            data["undistorted_fov_deg"] = lens.max_fov_deg
    return data
