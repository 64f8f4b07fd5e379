"""Synthetic driving sequences with exact ground truth, rendered by ray casting (open3d).

A street world of triangle meshes with procedural textures (:mod:`.synthetic_scene`), an ego
rig driving through it at 10 Hz, a spinning multi-beam LiDAR and a pinhole camera. Both sensors
are ray cast against the same meshes at the frame's time, so the extrinsic, the poses, the scans
and the images agree exactly (up to the optional noise the config asks for). Our own Gaussian
renderer is never used here: the synthetic world must be independent of the thing it tests.

Output layout (KITTI odometry, read back by :func:`lsq_calib.datasets.kitti.load_kitti_odometry`)::

    out_dir/
      sequences/00/image_2/000000.png ...   RGB 8-bit
      sequences/00/velodyne/000000.bin ...  float32 (x, y, z, intensity), LiDAR frame, metres
      sequences/00/dynamic/000000.npy ...   int16 (M,) per scan point: index of the moving body it
                                            lies on, -1 static (only when the config has moving
                                            objects; see load_dynamic_labels)
      sequences/00/calib.txt                P0..P3 = K [I | t_i], Tr = T_cam0_lidar (3x4 each)
      sequences/00/times.txt                seconds
      poses/00.txt                          T_world_cam0 = T_world_lidar @ inv(Tr)
      ground_truth.json                     T_cam_lidar, T_world_lidar per frame, config, ...

Default rig (KITTI 2011_09_26, hard-coded from the shared sample's ``calib.txt``)
---------------------------------------------------------------------------------
``Tr`` (velodyne -> rectified cam0) and the cam2 offset ``t2 = inv(K2) P2[:, 3]`` are KITTI's
numbers; ``Tr``'s rotation is re-orthonormalised (KITTI's is off by ~5e-8) so that the truth is an
exact rigid transform. ``T_cam_lidar = [I | t2] @ Tr``: LiDAR x forward, y left, z up; camera x
right, y down, z forward; the camera centre sits at about (0.270, 0.058, -0.072) m in the LiDAR
frame. Intrinsics are KITTI's rectified ``K`` (1242 x 375), scaled by ``image_scale``.

Simplifications (say them when results are compared with real data): the LiDAR fires all its
rays at the frame instant (no rolling sweep, i.e. perfectly de-skewed), the camera is a global
shutter exposed at the same instant, there is no ego-car body, and no lens distortion unless the
config asks for the ``fisheye`` lens.

Ground truth of moving objects
------------------------------
Every LiDAR ray knows whether it hit a moving body (:attr:`.synthetic_scene.Hits.body`); the
generator stores that per scan point in ``sequences/00/dynamic/`` for configs with moving objects
(:attr:`SyntheticConfig.has_moving_objects`) and :func:`load_dynamic_labels` reads it back as a
boolean mask per frame (and builds it, once, for a cached dataset made before the labels existed).
"""
from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import shutil
import time
import uuid
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import ConfigError, InputError
from ..geometry import is_rigid, se3_inverse
from ..lens import Lens, equidistant_radius, lens_to_dict
from .base import Sequence
from .io import write_poses_txt
from .synthetic_scene import (
    LANE_WIDTH,
    RoadPath,
    VehicleSpec,
    World,
    build_world,
    profile_integral,
    validate_speed_profile,
)

log = logging.getLogger(__name__)

GENERATOR_VERSION = "2"
CACHE_ENV = "LSQ_CALIB_CACHE"
SEQUENCE = "00"

# KITTI 2011_09_26 rectified calibration (shared sample sequences/00/calib.txt).
KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
KITTI_IMAGE_SIZE = (1242, 375)
KITTI_P_COLUMN4 = {  # P_i[:, 3] = K t_i
    0: np.array([0.0, 0.0, 0.0]),
    1: np.array([-387.5744, 0.0, 0.0]),
    2: np.array([44.85728, 0.2163791, 0.002745884]),
    3: np.array([-339.5242, 2.199936, 0.002729905]),
}
KITTI_TR = np.array(
    [
        [2.347736981471e-04, -9.999441545438e-01, -1.056347781105e-02, -2.796816941295e-03],
        [1.044940741659e-02, 1.056535364138e-02, -9.998895741176e-01, -7.510879138296e-02],
        [9.999453885620e-01, 1.243653783865e-04, 1.045130299567e-02, -2.721327964059e-01],
    ]
)

_NUMBER_FORMAT = "%.12e"


# --------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class SyntheticConfig:
    """Everything that defines a synthetic sequence; equal configs give byte-identical output.

    Attributes
    ----------
    seed : scene layout, colours, textures, body sway, exposures, and (unless ``noise_seed``
        is given) sensor noise.
    noise_seed : seed of the sensor-noise draws alone (pixel noise, range noise, dropout);
        ``None``: ``seed``. Changing it redraws the noise over the same scene (Monte-Carlo
        checks of the covariance).
    n_frames : number of frames, at ``frame_rate_hz``.
    frame_rate_hz : frame rate (KITTI: 10 Hz).
    speed_mps : ego speed along the road centre line, m/s.
    trajectory : ``"mixed"`` (straight for the first half of the distance, then a left curve of
        ``curve_radius_m``) or ``"straight"``.
    curve_radius_m : radius of the road centre line in the curve, m.
    scene : ``"street"`` (facades with recessed windows, kerbs, pavements, poles, signs, trees,
        parked cars, crates) or ``"open_road"`` (flat road in grass with a few poles).
    body_motion_deg : amplitude of the smooth roll/pitch sway of the car body, degrees (0: planar
        motion). The height bobs by ``body_motion_deg * 0.03`` m.
    image_scale : camera resolution relative to KITTI's 1242 x 375 (0.5 -> 621 x 188).
    supersample : ``k``: k x k rays per pixel (anti-aliasing).
    exposure_gain_sigma, exposure_bias_sigma : per-frame exposure ``I = gain * L + bias`` with
        ``gain ~ 1 + N(0, sigma_g)`` and ``bias ~ N(0, sigma_b)`` (grey levels of 255).
    pixel_noise_sigma : Gaussian pixel noise, grey levels of 255.
    lidar_beams : 64 (HDL-64E-like, +2 to -24.9 deg), 32 (HDL-32E-like) or 16 (VLP-16-like).
    lidar_azimuth_step_deg : horizontal angular step, degrees (HDL-64E: ~0.17).
    lidar_max_range_m, lidar_min_range_m : returns outside are dropped, m.
    lidar_height_m : LiDAR height above the road, m.
    lidar_range_noise_m : sigma of Gaussian range noise, m.
    lidar_dropout : probability that a return is lost.
    n_moving_cars : cars driving on the road (even ones oncoming in the left lane, odd ones ahead
        in the ego lane, never slower than the ego + 1 m/s).
    moving_car_speed_mps : their speed, m/s.
    T_cam_lidar : row-major 16 numbers of a custom rigid extrinsic; ``None``: the KITTI rig.
    speed_profile : ego speed over time as knots ``((time_s, factor), ...)``: the ego drives at
        ``speed_mps * factor(t)``, the factor (dimensionless, >= 0) interpolated linearly between
        knots (times in s, strictly increasing) and held before the first and after the last; a
        factor of 0 between two knots is a stop (identical poses; the body sway follows the
        distance driven, so it pauses too). Empty (default): constant ``speed_mps``.
    extra_cameras : KITTI camera numbers rendered besides camera 2 (``(3,)``: the right colour
        camera, 0.54 m to its right, into ``image_3``), for multi-camera rigs.
    lens : ``"pinhole"`` (KITTI's camera 2) or ``"fisheye"``: an equidistant (Kannala-Brandt)
        lens with a 180 deg horizontal field of view over ``1242 * image_scale`` x half that
        pixels (:data:`FISHEYE_COEFFICIENTS`), centred, at camera 2's pose; the sequence then
        undistorts its images to a 120 deg pinhole as it reads them (:mod:`lsq_calib.lens`).
    traffic : extra moving vehicles, ``"none"`` or ``"crawl"`` (stop-and-go city traffic, see
        :func:`traffic_vehicles`: a 10 m box truck alongside the ego in the adjacent (left) lane
        that stops and starts, a faster car ahead in that lane, and a car crossing the road ahead
        at right angles through a cross street). Meant for a crawling ego (``speed_mps`` ~ 1).
    """

    seed: int = 0
    n_frames: int = 20
    frame_rate_hz: float = 10.0
    speed_mps: float = 8.0
    trajectory: str = "mixed"
    curve_radius_m: float = 30.0
    scene: str = "street"
    body_motion_deg: float = 0.3
    image_scale: float = 0.5
    supersample: int = 2
    exposure_gain_sigma: float = 0.0
    exposure_bias_sigma: float = 0.0
    pixel_noise_sigma: float = 0.0
    lidar_beams: int = 64
    lidar_azimuth_step_deg: float = 0.17
    lidar_max_range_m: float = 80.0
    lidar_min_range_m: float = 1.0
    lidar_height_m: float = 1.73
    lidar_range_noise_m: float = 0.0
    lidar_dropout: float = 0.0
    n_moving_cars: int = 0
    moving_car_speed_mps: float = 10.0
    T_cam_lidar: tuple[float, ...] | None = None
    noise_seed: int | None = None
    speed_profile: tuple[tuple[float, float], ...] = ()
    traffic: str = "none"
    lens: str = "pinhole"
    extra_cameras: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        def need(ok: bool, what: str) -> None:
            if not ok:
                raise ConfigError(f"SyntheticConfig: {what}")

        need(self.n_frames >= 1, f"n_frames must be >= 1, got {self.n_frames}")
        need(self.frame_rate_hz > 0, f"frame_rate_hz must be > 0, got {self.frame_rate_hz}")
        need(self.speed_mps >= 0, f"speed_mps must be >= 0, got {self.speed_mps}")
        need(self.trajectory in ("mixed", "straight"),
             f"trajectory must be 'mixed' or 'straight', got '{self.trajectory}'")
        need(self.curve_radius_m >= 10.0, f"curve_radius_m must be >= 10 m, got {self.curve_radius_m}")
        need(self.scene in ("street", "open_road"), f"scene must be 'street' or 'open_road', got '{self.scene}'")
        need(0.05 <= self.image_scale <= 2.0, f"image_scale must be in [0.05, 2], got {self.image_scale}")
        need(1 <= self.supersample <= 4, f"supersample must be 1..4, got {self.supersample}")
        need(self.lidar_beams in (16, 32, 64), f"lidar_beams must be 16, 32 or 64, got {self.lidar_beams}")
        need(0.05 <= self.lidar_azimuth_step_deg <= 5.0,
             f"lidar_azimuth_step_deg must be in [0.05, 5], got {self.lidar_azimuth_step_deg}")
        need(0 < self.lidar_min_range_m < self.lidar_max_range_m, "need 0 < lidar_min_range_m < lidar_max_range_m")
        need(0.3 <= self.lidar_height_m <= 5.0, f"lidar_height_m must be in [0.3, 5], got {self.lidar_height_m}")
        need(0.0 <= self.lidar_dropout < 1.0, f"lidar_dropout must be in [0, 1), got {self.lidar_dropout}")
        for name in ("exposure_gain_sigma", "exposure_bias_sigma", "pixel_noise_sigma", "lidar_range_noise_m",
                     "body_motion_deg"):
            need(getattr(self, name) >= 0, f"{name} must be >= 0")
        need(self.n_moving_cars >= 0, "n_moving_cars must be >= 0")
        need(self.moving_car_speed_mps >= 0, "moving_car_speed_mps must be >= 0")
        if self.T_cam_lidar is not None:
            T = np.asarray(self.T_cam_lidar, dtype=float)
            need(T.size == 16, f"T_cam_lidar needs 16 numbers (row-major 4x4), got {T.size}")
            need(is_rigid(T.reshape(4, 4)), "T_cam_lidar must be a rigid transform")
            object.__setattr__(self, "T_cam_lidar", tuple(float(x) for x in T.ravel()))
        try:
            object.__setattr__(self, "speed_profile", validate_speed_profile(self.speed_profile))
        except ValueError as exc:
            raise ConfigError(f"SyntheticConfig: speed_profile: {exc}") from None
        object.__setattr__(self, "extra_cameras", tuple(int(c) for c in self.extra_cameras))
        need(all(c in (0, 1, 3) for c in self.extra_cameras) and len(set(self.extra_cameras)) == len(self.extra_cameras),
             f"extra_cameras must be distinct KITTI cameras 0, 1 or 3 (camera 2 is always rendered), got {self.extra_cameras}")
        need(self.lens in LENS_KINDS, f"lens must be one of {', '.join(LENS_KINDS)}, got '{self.lens}'")
        need(self.traffic in TRAFFIC_KINDS, f"traffic must be one of {', '.join(TRAFFIC_KINDS)}, got '{self.traffic}'")

    @property
    def has_moving_objects(self) -> bool:
        """Whether the world holds moving bodies (then the scans come with dynamic labels)."""
        return self.n_moving_cars > 0 or self.traffic != "none"

    def as_dict(self) -> dict:
        """The fields as written to ``ground_truth.json``: those added after generator version 2
        (:data:`_LATE_FIELDS`) are left out while at their defaults, so that older datasets' files
        and keys stay as they were."""
        config = asdict(self)
        for name, default in _LATE_FIELDS.items():
            if config[name] == default:
                del config[name]
        return config

    @classmethod
    def from_dict(cls, data: dict) -> SyntheticConfig:
        """The config of a ``ground_truth.json`` ``config`` entry (lists back to tuples)."""
        def tuples(v):
            return tuple(tuples(x) for x in v) if isinstance(v, (list, tuple)) else v

        return cls(**{k: tuples(v) for k, v in data.items()})

    def hash(self) -> str:
        """Stable 16-hex-digit key of this config and the generator version (cache folder name)."""
        config = self.as_dict()
        if self.noise_seed is None:
            del config["noise_seed"]  # keys of configs from before the field existed stay valid
        payload = json.dumps({"version": GENERATOR_VERSION, "config": config}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


TRAFFIC_KINDS = ("none", "crawl")
LENS_KINDS = ("pinhole", "fisheye")

#: the ``fisheye`` lens's equidistant coefficients k1..k4 (a mild Kannala-Brandt lens)
FISHEYE_COEFFICIENTS = (0.02, -0.004, 0.0005, 0.0)

#: Fields added while GENERATOR_VERSION stayed "2", with their defaults: left out of the hash and of
#: ``ground_truth.json`` at these values, so that existing cache keys and files do not change.
_LATE_FIELDS: dict[str, object] = {"speed_profile": (), "traffic": "none", "lens": "pinhole", "extra_cameras": ()}


#: Ready-made hard and easy cases; ``replace(PRESETS[name], seed=...)`` for variations.
PRESETS: dict[str, SyntheticConfig] = {
    "default": SyntheticConfig(),
    "realistic": SyntheticConfig(
        lidar_range_noise_m=0.02, lidar_dropout=0.05, exposure_gain_sigma=0.08, exposure_bias_sigma=4.0,
        pixel_noise_sigma=2.0, n_moving_cars=2,
    ),
    "dynamic": SyntheticConfig(n_moving_cars=3),
    "degenerate_straight": SyntheticConfig(trajectory="straight", scene="open_road", body_motion_deg=0.0),
    "sparse16": SyntheticConfig(lidar_beams=16, lidar_azimuth_step_deg=0.2),
    # stop-and-go city traffic: 0.08 m per frame, standing still at frames 8..11 (t = 0.8..1.1 s),
    # a truck and a car alongside in the adjacent lane, a car crossing ahead (traffic_vehicles)
    "traffic": SyntheticConfig(
        speed_mps=0.8, trajectory="straight", traffic="crawl",
        speed_profile=((0.6, 1.0), (0.8, 0.0), (1.1, 0.0), (1.3, 1.0)),
    ),
    # 1 m per frame on a straight street (parked cars, poles, facades): large steps between frames,
    # no turning (only the default body sway rotates the rig)
    "straight_fast": SyntheticConfig(speed_mps=10.0, trajectory="straight"),
    # the default street seen through a 180 deg fisheye (undistorted to a 120 deg pinhole when read)
    "fisheye": SyntheticConfig(lens="fisheye"),
}


# --------------------------------------------------------------------------------------- rig
def _fmt(values: np.ndarray) -> str:
    return " ".join(_NUMBER_FORMAT % v for v in np.asarray(values, float).ravel())


def _roundtrip(values: np.ndarray) -> np.ndarray:
    """Values as they read back from the calibration text (so the truth matches the files exactly)."""
    arr = np.asarray(values, float)
    return np.array([float(x) for x in _fmt(arr).split()]).reshape(arr.shape)


def _orthonormalise(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    R_out = U @ Vt
    if np.linalg.det(R_out) < 0:
        U[:, -1] *= -1
        R_out = U @ Vt
    return R_out


@dataclass(frozen=True)
class Rig:
    """Sensor rig of a synthetic sequence.

    Attributes
    ----------
    camera : the pinhole the sequence's images show (KITTI K scaled by ``image_scale``; with a
        fisheye ``lens``, its undistorted pinhole).
    lens : the lens the images are rendered through (a pinhole lens without distortion, or the fisheye).
    T_cam_lidar : (4, 4) the ground truth, ``[I | t2] @ Tr``.
    Tr : (4, 4) ``T_cam0_lidar`` as written to ``calib.txt``.
    projections : ``P0..P3`` (3, 4) as written to ``calib.txt``.
    """

    camera: Camera
    T_cam_lidar: np.ndarray
    Tr: np.ndarray
    projections: dict[int, np.ndarray]
    lens: Lens

    def T_cam_lidar_of(self, camera: int) -> np.ndarray:
        """(4, 4) ``T_cam_lidar`` of KITTI camera ``camera`` as a reader computes it from ``calib.txt``:
        ``[I | inv(K_i) P_i[:, 3]] @ Tr``."""
        P = self.projections[camera]
        T = np.eye(4)
        T[:3, 3] = np.linalg.solve(P[:, :3], P[:, 3])
        return T @ self.Tr


def make_rig(config: SyntheticConfig) -> Rig:
    """The KITTI-like rig of ``config`` (or its custom ``T_cam_lidar``), exactly as the files store it."""
    width, height = KITTI_IMAGE_SIZE
    camera = Camera.from_K(KITTI_K, width, height).scaled(config.image_scale)
    lens = Lens.from_K(camera.K, camera.width, camera.height)
    if config.lens == "fisheye":
        lens = fisheye_lens(camera.width)
        camera = lens.undistorted_camera()
    K = lens.K
    t_cams = {i: np.linalg.solve(KITTI_K, col) for i, col in KITTI_P_COLUMN4.items()}
    t_cams = {i: _roundtrip(t) for i, t in t_cams.items()}
    cam2_from_cam0 = np.eye(4)
    cam2_from_cam0[:3, 3] = t_cams[2]
    if config.T_cam_lidar is None:
        Tr = np.eye(4)
        Tr[:3, :3] = _orthonormalise(KITTI_TR[:, :3])
        Tr[:3, 3] = KITTI_TR[:, 3]
    else:
        Tr = se3_inverse(cam2_from_cam0) @ np.asarray(config.T_cam_lidar, float).reshape(4, 4)
    Tr[:3, :4] = _roundtrip(Tr[:3, :4])
    projections = {i: _roundtrip(K @ np.hstack([np.eye(3), t[:, None]])) for i, t in t_cams.items()}
    # the truth as a reader computes it from the written numbers: [I | inv(K2) P2[:, 3]] @ Tr
    T_cam2_cam0 = np.eye(4)
    T_cam2_cam0[:3, 3] = np.linalg.solve(projections[2][:, :3], projections[2][:, 3])
    return Rig(camera=camera, T_cam_lidar=T_cam2_cam0 @ Tr, Tr=Tr, projections=projections, lens=lens)


def fisheye_lens(width: int) -> Lens:
    """The ``fisheye`` preset's lens: ``width`` x ``width // 2`` pixels, centred, equidistant with
    :data:`FISHEYE_COEFFICIENTS` and a focal length that puts 90 deg off axis at the left and right
    edges (a 180 deg horizontal field of view)."""
    height = width // 2
    theta = np.pi / 2
    k = FISHEYE_COEFFICIENTS
    radius = float(equidistant_radius(np.array(theta), k))
    f = _roundtrip(np.array([(width / 2) / radius]))[0]
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return Lens.from_K(K, width, height, "equidistant", k)


# --------------------------------------------------------------------------------------- motion
def ego_arc_length(config: SyntheticConfig, times: np.ndarray) -> np.ndarray:
    """Arc length (m) the ego has driven along the road at ``times`` (s): ``speed_mps * t`` or, with
    a ``speed_profile``, ``speed_mps * profile_integral(speed_profile, t)``."""
    if not config.speed_profile:
        return config.speed_mps * times
    return config.speed_mps * profile_integral(config.speed_profile, times)


def _planned_distance(config: SyntheticConfig) -> float:
    """Distance the ego covers in the sequence (for the layout; at least one frame's worth)."""
    if not config.speed_profile:
        return config.speed_mps * max(config.n_frames - 1, 1) / config.frame_rate_hz
    return float(ego_arc_length(config, np.array([max(config.n_frames - 1, 1) / config.frame_rate_hz]))[0])


def road_path(config: SyntheticConfig) -> RoadPath:
    """Centre line of the road: straight, or straight then a left arc (<= 80 deg) then straight."""
    distance = _planned_distance(config)
    if config.trajectory == "straight":
        return RoadPath(((1000.0, 0.0),))
    straight = max(0.5 * distance, 2.0)
    arc = config.curve_radius_m * np.radians(80.0)
    return RoadPath(((straight, 0.0), (arc, 1.0 / config.curve_radius_m), (1000.0, 0.0)))


EGO_LANE_D = -LANE_WIDTH / 2.0  # right-hand traffic: the ego drives in the right lane


def ego_trajectory(config: SyntheticConfig, path: RoadPath | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (N,) s and LiDAR poses ``T_world_lidar`` (N, 4, 4) of the ego drive.

    The LiDAR sits ``lidar_height_m`` above the road in the ego lane, x along the lane, with a
    smooth roll/pitch sway of ``body_motion_deg`` (phases from the seed). The sway runs on the
    clock, or with a ``speed_profile`` on the time driven at full speed (it pauses in a stop).
    """
    path = path or road_path(config)
    times = np.arange(config.n_frames) / config.frame_rate_hz
    s = ego_arc_length(config, times)
    xy, heading = path.pose(s)
    left = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    pos = xy + EGO_LANE_D * left
    rng = np.random.default_rng([config.seed, 3])
    phase = rng.uniform(0, 2 * np.pi, 3)
    amp = np.radians(config.body_motion_deg)
    clock = profile_integral(config.speed_profile, times) if config.speed_profile else times
    roll = amp * np.sin(2 * np.pi * 0.7 * clock + phase[0])
    pitch = amp * np.sin(2 * np.pi * 1.1 * clock + phase[1])
    bob = 0.03 * config.body_motion_deg * np.sin(2 * np.pi * 1.6 * clock + phase[2])
    T = np.tile(np.eye(4), (config.n_frames, 1, 1))
    for i in range(config.n_frames):
        cz, sz = np.cos(heading[i]), np.sin(heading[i])
        cy, sy = np.cos(pitch[i]), np.sin(pitch[i])
        cx, sx = np.cos(roll[i]), np.sin(roll[i])
        Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        T[i, :3, :3] = Rz @ Ry @ Rx
        T[i, :3, 3] = [pos[i, 0], pos[i, 1], config.lidar_height_m + bob[i]]
    return times, T


def moving_car_specs(config: SyntheticConfig) -> tuple[tuple[float, float, float], ...]:
    """``(s0 m, d m, speed m/s)`` of each moving car (see :class:`SyntheticConfig`)."""
    distance = _planned_distance(config)
    specs = []
    for k in range(config.n_moving_cars):
        if k % 2 == 0:  # oncoming in the left lane, meeting the ego during the sequence
            specs.append((0.5 * distance + 25.0 + 15.0 * (k // 2), -EGO_LANE_D, -config.moving_car_speed_mps))
        else:  # ahead in the ego lane, pulling away
            speed = max(config.moving_car_speed_mps, config.speed_mps + 1.0)
            specs.append((12.0 + 9.0 * (k // 2), EGO_LANE_D, speed))
    return tuple(specs)


#: The crawl scenario: truck (length, width, height), m, and the stop-and-go profile of the truck
#: (it brakes a little after the ego and moves off later: ego standing 0.8..1.1 s, truck 0.9..1.3 s).
CRAWL_TRUCK_SIZE = (10.0, 2.5, 3.5)
CRAWL_TRUCK_PROFILE = ((0.7, 1.0), (0.9, 0.0), (1.3, 0.0), (1.5, 1.0))
CRAWL_CROSS_STREET_AHEAD_M = 20.0  # cross street centre beyond the end of the ego's drive


def cross_streets(config: SyntheticConfig) -> tuple[float, ...]:
    """Arc lengths (m) of the cross streets of ``config``'s world (``traffic="crawl"``: one ahead)."""
    if config.traffic == "crawl":
        return (_planned_distance(config) + CRAWL_CROSS_STREET_AHEAD_M,)
    return ()


def traffic_vehicles(config: SyntheticConfig) -> tuple[VehicleSpec, ...]:
    """The vehicles of ``config.traffic`` (after the ``n_moving_cars`` cars in ``World.moving``).

    ``"crawl"`` (road coordinates: s along the road from the ego's start, d to the left; the ego
    drives at d = -1.75 m, the adjacent lane is at d = +1.75 m, same direction of travel):

    0. a box truck of :data:`CRAWL_TRUCK_SIZE` in the adjacent lane, centred 1 m behind the ego's
       start (it covers the ego from 6 m behind to 4 m ahead), 1.0 m/s with a stop
       (:data:`CRAWL_TRUCK_PROFILE`): 2.25 m from the LiDAR to its side;
    1. a car in the adjacent lane 8 m ahead, 2.5 m/s (pulling away);
    2. a car crossing the road at right angles (heading +90 deg: from right to left) in the cross
       street :func:`cross_streets`, from 11 m right of the centre line, 6 m/s: it crosses the
       camera's view during the stop.
    """
    if config.traffic != "crawl":
        return ()
    lane = -EGO_LANE_D
    return (
        VehicleSpec("truck", s0=-1.0, d0=lane, speed=1.0, speed_profile=CRAWL_TRUCK_PROFILE, size=CRAWL_TRUCK_SIZE),
        VehicleSpec("car", s0=8.0, d0=lane, speed=2.5),
        VehicleSpec("car", s0=cross_streets(config)[0], d0=-11.0, speed=6.0, heading=np.pi / 2),
    )


def lidar_elevations_deg(beams: int) -> np.ndarray:
    """Beam elevation angles (beams,), degrees, top to bottom."""
    if beams == 64:  # HDL-64E: two blocks, denser above
        return np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.87, -24.9, 32)])
    if beams == 32:
        return np.linspace(10.67, -30.67, 32)
    if beams == 16:
        return np.linspace(15.0, -15.0, 16)
    raise ConfigError(f"lidar_beams must be 16, 32 or 64, got {beams}")


def lidar_directions(config: SyntheticConfig) -> np.ndarray:
    """Unit ray directions (B * A, 3) in the LiDAR frame, azimuth-major (one column per firing)."""
    el = np.radians(lidar_elevations_deg(config.lidar_beams))
    az = np.radians(np.arange(0.0, 360.0, config.lidar_azimuth_step_deg))
    A, E = np.meshgrid(az, el, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)


def camera_directions(lens: Lens, supersample: int) -> np.ndarray:
    """Unit ray directions (H * W * k * k, 3) in the camera frame of ``lens``'s pixels, pixel-major,
    k x k sub-pixel grid."""
    k = supersample
    offsets = (np.arange(k) + 0.5) / k - 0.5
    v, u, dv, du = np.meshgrid(np.arange(lens.height), np.arange(lens.width), offsets, offsets, indexing="ij")
    uv = np.stack([(u + du).ravel(), (v + dv).ravel()], axis=1).astype(float)
    return lens.rays(uv)


def rotate(R_a_b: np.ndarray, v_b: np.ndarray) -> np.ndarray:
    """Vectors (N, 3) rotated by ``R_a_b`` (3, 3) (einsum: much faster than ``@`` for tall arrays here)."""
    return np.einsum("ij,nj->ni", R_a_b, v_b)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 601 luma of RGB (N, 3) -> (N,)."""
    return rgb @ np.array([0.299, 0.587, 0.114], dtype=rgb.dtype)


# --------------------------------------------------------------------------------------- the drive
@dataclass
class SyntheticDrive:
    """World, rig and trajectory of one config; renders any frame on demand.

    Attributes
    ----------
    config, world, rig : what :func:`build_drive` made.
    timestamps : (N,) s. T_world_lidar : (N, 4, 4) LiDAR poses in the world (road) frame.
    exposures : (N, 2) per-frame ``(gain, bias)``, bias in [0, 1] units.
    """

    config: SyntheticConfig
    world: World
    rig: Rig
    timestamps: np.ndarray
    T_world_lidar: np.ndarray
    exposures: np.ndarray
    _lidar_dirs: np.ndarray = field(repr=False, default=None)
    _cam_dirs: np.ndarray = field(repr=False, default=None)

    @property
    def noise_seed(self) -> int:
        """Seed of the sensor-noise draws (``config.noise_seed``, else ``config.seed``)."""
        return self.config.seed if self.config.noise_seed is None else self.config.noise_seed

    @property
    def T_world_cam(self) -> np.ndarray:
        """(N, 4, 4) camera-2 poses ``T_world_lidar @ inv(T_cam_lidar)``."""
        return self.T_world_lidar @ se3_inverse(self.rig.T_cam_lidar)

    def T_world_cam_of(self, camera: int) -> np.ndarray:
        """(N, 4, 4) poses of KITTI camera ``camera`` (2: :attr:`T_world_cam`)."""
        return self.T_world_cam if camera == 2 else self.T_world_lidar @ se3_inverse(self.rig.T_cam_lidar_of(camera))

    def render_scan(self, i: int, with_noise: bool = True) -> np.ndarray:
        """Scan of frame ``i``: (M, 4) float32 ``x, y, z`` (m, LiDAR frame) and intensity (albedo luma)."""
        return self.render_scan_with_labels(i, with_noise)[0]

    def render_scan_with_labels(self, i: int, with_noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Scan of frame ``i`` (as :meth:`render_scan`) and, per point, the index into
        ``world.moving`` of the moving body it lies on (-1: static): ``((M, 4) float32, (M,) int16)``."""
        cfg = self.config
        if self._lidar_dirs is None:
            self._lidar_dirs = lidar_directions(cfg)
        d_lidar = self._lidar_dirs
        T = self.T_world_lidar[i]
        d_world = rotate(T[:3, :3], d_lidar)
        hits = self.world.cast(T[:3, 3], d_world, self.timestamps[i])
        r = hits.distance
        keep = hits.hit & (r <= cfg.lidar_max_range_m) & (r >= cfg.lidar_min_range_m)
        intensity = luminance(self.world.albedo(hits))
        if with_noise:
            rng = np.random.default_rng([self.noise_seed, 4, i])
            if cfg.lidar_range_noise_m > 0:
                r = r + rng.normal(0.0, cfg.lidar_range_noise_m, size=r.shape)
            if cfg.lidar_dropout > 0:
                keep &= rng.random(r.shape) >= cfg.lidar_dropout
        p_lidar = d_lidar[keep] * r[keep, None]
        return np.column_stack([p_lidar, intensity[keep]]).astype(np.float32), hits.body[keep].astype(np.int16)

    def camera_rays(self, i: int, camera: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """World origin (3,) and unit directions (H * W * k * k, 3) of frame ``i``'s camera rays
        (KITTI camera ``camera``: all share the lens)."""
        if self._cam_dirs is None:
            self._cam_dirs = camera_directions(self.rig.lens, self.config.supersample)
        T = self.T_world_cam_of(camera)[i]
        return T[:3, 3].copy(), rotate(T[:3, :3], self._cam_dirs)

    def render_radiance(self, i: int, camera: int = 2) -> np.ndarray:
        """Noise-free radiance image (H, W, 3) float32 in [0, 1] of frame ``i`` (box-filtered sub-pixels),
        as the rig's lens records it from KITTI camera ``camera``."""
        cam = self.rig.lens
        origin, d_world = self.camera_rays(i, camera)
        hits = self.world.cast(origin, d_world, self.timestamps[i])
        rad = self.world.radiance(hits, d_world)
        k2 = self.config.supersample**2
        return rad.reshape(cam.height, cam.width, k2, 3).mean(axis=2)

    def render_image(self, i: int, camera: int = 2) -> np.ndarray:
        """RGB uint8 image (H, W, 3) of frame ``i`` from KITTI camera ``camera``, with its exposure
        (shared by the cameras) and pixel noise."""
        gain, bias = self.exposures[i]
        img = gain * self.render_radiance(i, camera) + bias
        if self.config.pixel_noise_sigma > 0:
            rng = np.random.default_rng([self.noise_seed, 5, i] + ([] if camera == 2 else [camera]))
            img = img + rng.normal(0.0, self.config.pixel_noise_sigma / 255.0, size=img.shape)
        return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


def build_drive(config: SyntheticConfig = SyntheticConfig()) -> SyntheticDrive:
    """World, rig, trajectory and exposures of ``config`` (deterministic; nothing is rendered yet)."""
    path = road_path(config)
    times, T_world_lidar = ego_trajectory(config, path)
    distance = float(ego_arc_length(config, times[-1:])[0])
    world = build_world(
        config.seed,
        path,
        s_min=-45.0,
        s_max=distance + config.lidar_max_range_m + 15.0,
        kind=config.scene,
        ego_s_range=(0.0, distance),
        moving_cars=moving_car_specs(config),
        vehicles=traffic_vehicles(config),
        cross_streets=cross_streets(config),
    )
    rng = np.random.default_rng([config.seed, 6])
    gains = 1.0 + config.exposure_gain_sigma * rng.standard_normal(config.n_frames)
    gains = np.clip(gains, 0.3, 3.0)
    biases = config.exposure_bias_sigma / 255.0 * rng.standard_normal(config.n_frames)
    return SyntheticDrive(config, world, make_rig(config), times, T_world_lidar, np.column_stack([gains, biases]))


# --------------------------------------------------------------------------------------- files
def _write_calib(path: Path, rig: Rig) -> None:
    lines = [f"P{i}: {_fmt(rig.projections[i])}" for i in range(4)]
    lines.append(f"Tr: {_fmt(rig.Tr[:3, :4])}")
    path.write_text("\n".join(lines) + "\n")


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise InputError(path, "cannot write image")


def generate_synthetic(config: SyntheticConfig, out_dir: str | Path) -> Path:
    """Render the sequence of ``config`` into ``out_dir`` (KITTI odometry layout, see module doc).

    ``ground_truth.json`` is written last, so its presence marks a complete dataset. Existing files
    of the same names are overwritten. Returns ``out_dir``.
    """
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    drive = build_drive(config)
    seq = out_dir / "sequences" / SEQUENCE
    for c in (2, *config.extra_cameras):
        (seq / f"image_{c}").mkdir(parents=True, exist_ok=True)
    (seq / "velodyne").mkdir(parents=True, exist_ok=True)
    (out_dir / "poses").mkdir(parents=True, exist_ok=True)
    _write_calib(seq / "calib.txt", drive.rig)
    (seq / "times.txt").write_text("".join(f"{t:.6e}\n" for t in drive.timestamps))
    write_poses_txt(out_dir / "poses" / f"{SEQUENCE}.txt", drive.T_world_lidar @ se3_inverse(drive.rig.Tr))
    if config.has_moving_objects:
        (seq / DYNAMIC_DIR).mkdir(parents=True, exist_ok=True)
    n_points = []
    for i in range(config.n_frames):
        scan, body = drive.render_scan_with_labels(i)
        scan.tofile(seq / "velodyne" / f"{i:06d}.bin")
        if config.has_moving_objects:
            np.save(seq / DYNAMIC_DIR / f"{i:06d}.npy", body)
        for c in (2, *config.extra_cameras):
            _write_png(seq / f"image_{c}" / f"{i:06d}.png", drive.render_image(i, c))
        n_points.append(len(scan))
    cam = drive.rig.lens
    truth = {
        "generator": "lsq_calib.datasets.synthetic",
        "generator_version": GENERATOR_VERSION,
        "config": config.as_dict(),
        "config_hash": config.hash(),
        "T_cam_lidar": drive.rig.T_cam_lidar.tolist(),
        "T_cam0_lidar": drive.rig.Tr.tolist(),
        "camera": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "width": cam.width, "height": cam.height},
        "world_frame": "road frame: z up, road surface at z = 0; poses/00.txt holds T_world_cam0 in this frame",
        "timestamps": drive.timestamps.tolist(),
        "T_world_lidar": drive.T_world_lidar.tolist(),
        "exposure_gain_bias": drive.exposures.tolist(),
        "exposure_model": "image/255 = clip(gain * radiance + bias + noise), radiance in [0, 1]",
        "moving_cars_s0_d_speed": [list(s) for s in moving_car_specs(config)],
        "points_per_scan": n_points,
    }
    if drive.rig.lens.has_distortion:
        truth["lens"] = lens_to_dict(drive.rig.lens)
    if config.traffic != "none":  # (only for the newer configs: older datasets' files stay as they were)
        truth["moving_bodies"] = [
            {"kind": b.kind, "s0": b.s0, "d0": b.d, "speed_mps": b.speed, "heading_rad": b.heading,
             "speed_profile": [list(k) for k in b.speed_profile],
             "bounds_local": b.bounds_local.tolist()}
            for b in drive.world.moving
        ]
        truth["cross_streets_s"] = list(cross_streets(config))
        truth["dynamic_labels"] = f"sequences/{SEQUENCE}/{DYNAMIC_DIR}/NNNNNN.npy: int16 moving-body index, -1 static"
    (out_dir / "ground_truth.json").write_text(json.dumps(truth, indent=1))
    log.info("synthetic sequence %s: %d frames in %.1f s -> %s", config.hash(), config.n_frames,
             time.perf_counter() - t_start, out_dir)
    return out_dir


# --------------------------------------------------------------------------------------- dynamic labels
DYNAMIC_DIR = "dynamic"


def dynamic_label_path(scan_path: str | Path) -> Path:
    """Label file of a synthetic scan: ``sequences/00/velodyne/000007.bin`` -> ``sequences/00/dynamic/000007.npy``."""
    scan_path = Path(scan_path)
    return scan_path.parent.parent / DYNAMIC_DIR / f"{scan_path.stem}.npy"


@functools.lru_cache(maxsize=1)
def _drive_of(config: SyntheticConfig) -> SyntheticDrive:
    """The drive of ``config``, kept for labelling the next frames of the same dataset."""
    return build_drive(config)


def load_dynamic_labels(sequence: Sequence, i: int, instances: bool = False) -> np.ndarray:
    """Ground-truth moving-object labels of the points of ``sequence.scan(i)`` (a synthetic sequence).

    Parameters
    ----------
    sequence : a sequence from :func:`load_synthetic` (or the KITTI reader on a synthetic dataset),
        any frame selection: the labels follow the scan files.
    i : frame index within ``sequence``.
    instances : return the moving-body index per point instead of the mask.

    Returns
    -------
    (M,) bool, True where the point lies on a moving body at that frame's time (M = len(scan(i)));
    with ``instances``: (M,) int16, the index into ``build_drive(config).world.moving`` (the
    ``n_moving_cars`` cars, then :func:`traffic_vehicles`), -1 for static points.

    A config without moving objects has no label files: all False (-1). A cached dataset with
    moving objects built before the labels existed gets its label file now (the scan is re-cast
    and must match the stored one exactly; written atomically next to it).

    Raises
    ------
    InputError : not a synthetic dataset, or its scan cannot be reproduced to label it.
    """
    scan_path = Path(sequence.scan_paths[i])
    path = dynamic_label_path(scan_path)
    scan = sequence.scan(i)
    body = np.load(path) if path.is_file() else _label_scan(scan_path, scan)
    if body.shape != (len(scan),):
        raise InputError(path, f"labels of shape {body.shape} for {len(scan)} scan points")
    return body if instances else body >= 0


def _label_scan(scan_path: Path, scan: np.ndarray) -> np.ndarray:
    """Labels of one stored scan, computed by re-casting it (and saved when the config has moving objects)."""
    root = scan_path.parents[3]  # root/sequences/00/velodyne/NNNNNN.bin
    try:
        config = SyntheticConfig.from_dict(read_ground_truth(root)["config"])
    except (TypeError, KeyError) as exc:
        raise InputError(root / "ground_truth.json", f"config not readable by this version ({exc})") from None
    if not config.has_moving_objects:
        return np.full(len(scan), -1, dtype=np.int16)
    try:
        frame = int(scan_path.stem)
    except ValueError:
        raise InputError(scan_path, "not a synthetic scan name (NNNNNN.bin)") from None
    again, body = _drive_of(config).render_scan_with_labels(frame)
    if again.shape != scan.shape or not np.array_equal(again, scan):
        raise InputError(scan_path, "re-cast scan differs from the stored one: cannot label it "
                                    "(delete the cached dataset to rebuild it)")
    path = dynamic_label_path(scan_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}-{os.getpid()}-{uuid.uuid4().hex[:8]}.npy")
    np.save(tmp, body)
    os.replace(tmp, path)
    log.info("dynamic labels of %s built from the scene", scan_path)
    return body


def read_ground_truth(root: str | Path) -> dict:
    """``ground_truth.json`` of a synthetic dataset as a dict.

    ``T_cam_lidar`` (4, 4) and ``T_world_lidar`` (N, 4, 4, road frame) come as arrays; the rest as
    JSON gives it (``config``, ``timestamps``, ``exposure_gain_bias``, ...).
    """
    path = Path(root) / "ground_truth.json"
    if not path.is_file():
        raise InputError(path, "ground truth file not found (not a complete synthetic dataset)")
    try:
        data = json.loads(path.read_text())
        data["T_cam_lidar"] = np.asarray(data["T_cam_lidar"], float).reshape(4, 4)
        data["T_world_lidar"] = np.asarray(data["T_world_lidar"], float).reshape(-1, 4, 4)
    except (ValueError, KeyError) as exc:
        raise InputError(path, f"malformed ground truth ({exc})") from None
    return data


# --------------------------------------------------------------------------------------- cache
def synthetic_cache_root() -> Path:
    """Folder holding cached synthetic datasets: ``$LSQ_CALIB_CACHE/synthetic`` or ``~/.cache/lsq_calib/synthetic``."""
    base = os.environ.get(CACHE_ENV, "").strip()
    root = Path(base).expanduser() if base else Path.home() / ".cache" / "lsq_calib"
    return root / "synthetic"


def default_synthetic_dataset(cache_dir: Path | None = None, config: SyntheticConfig = SyntheticConfig()) -> Path:
    """Path of the dataset of ``config`` under ``cache_dir`` (default :func:`synthetic_cache_root`), building it once.

    The dataset lives in ``<cache_dir>/<config.hash()>``. It is rendered into a temporary sibling
    folder and renamed into place, so a half-written dataset is never picked up, and concurrent
    builders do not clash (the first rename wins, the others discard their copy).
    """
    root = Path(cache_dir) if cache_dir is not None else synthetic_cache_root()
    final = root / config.hash()
    if (final / "ground_truth.json").is_file():
        return final
    root.mkdir(parents=True, exist_ok=True)
    if final.exists():  # left over without ground truth: incomplete, move it out of the way
        shutil.rmtree(final, ignore_errors=True)
    tmp = root / f".tmp-{config.hash()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        generate_synthetic(config, tmp)
        try:
            os.rename(tmp, final)
        except OSError:
            if not (final / "ground_truth.json").is_file():
                raise
            log.info("another process built %s first; using it", final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def load_synthetic(
    config: SyntheticConfig = SyntheticConfig(),
    cache_dir: Path | None = None,
    frames: slice | str | None = None,
    camera: str = "cam2",
) -> Sequence:
    """The synthetic sequence of ``config`` as a :class:`Sequence` (built or reused from the cache).

    ``camera``: KITTI's name of the camera whose images the sequence holds; a camera other than
    ``cam2`` is added to ``config.extra_cameras`` (another dataset, rendered once and cached).

    Read back through the KITTI odometry reader, so ``T_cam_lidar_gt`` and the poses come from
    ``calib.txt`` and ``poses/00.txt`` like for real data. That reader re-anchors the poses (the
    first loaded frame is the world origin); :func:`read_ground_truth` gives them in the road frame.
    """
    from .kitti import camera_index, load_kitti_odometry

    index = camera_index(camera)
    if index != 2 and index not in config.extra_cameras:
        config = replace(config, extra_cameras=(*config.extra_cameras, index))
    root = default_synthetic_dataset(cache_dir, config)
    seq = load_kitti_odometry(root, SEQUENCE, camera=camera, frames=frames)
    rig = make_rig(config)
    lens = rig.lens if rig.lens.has_distortion else None  # KITTI's layout holds no distortion
    return replace(seq, name=f"synthetic/{config.hash()}",  # scans cast at one instant: no sweep
                   pose_source=f"synthetic ground truth ({seq.pose_source})", sweep=None,
                   camera=rig.camera if lens is not None else seq.camera, lens=lens)
