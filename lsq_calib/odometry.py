"""LiDAR odometry for sequences without poses: scan-to-map point-to-plane ICP.

Each scan is registered against a local map built from the last ``window_size`` registered
scans (world frame, voxelised, with normals). Registration is point-to-plane ICP (open3d) with
a robust kernel (Tukey or Huber) so that moving cars and clutter do not pull the pose, started
from a constant-velocity prediction ``T_world_lidar[t-1] @ inv(T_world_lidar[t-2]) @
T_world_lidar[t-1]`` and run coarse to fine: a coarsely downsampled scan with a wide
correspondence gate first, a finer scan with a tight gate after.

Each frame is checked after registration: a low fitness (the fraction of scan points with a
map correspondence) or an ill-conditioned point-to-plane information matrix (a scene that does
not constrain some direction: one plane, one line) raises :class:`DegenerateError` instead of
returning a silently wrong pose.

Conventions follow :mod:`lsq_calib.geometry`: ``T_world_lidar[t]`` maps LiDAR points of frame
``t`` into the world frame, which is the LiDAR frame of the first scan.

KISS-ICP 1.3 (the field's reference pipeline) was compared with this on the shared KITTI and
KITTI-360 samples and on synthetic sequences with true poses (``benchmarks/odometry_compare.py``,
``docs/results.md``): it is about ten times faster, but on these 20-30 frame sequences its poses
are less accurate (tens of mm per frame against about 1 mm here on the synthetic ones; a less
crisp accumulated map on both real samples), so this stays the only backend.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable, Sized
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .datasets.base import Sequence
from .errors import ConfigError, DegenerateError, DivergedError, InputError
from .geometry import transform_points

logger = logging.getLogger(__name__)

CACHE_FORMAT = "lsq_calib.odometry/2"  # 2: keyed by scan content, not names and sizes
# Bump when the algorithm changes in a way that changes poses for the same config: old caches
# then stop matching.
ALGORITHM_VERSION = 1

ProgressCallback = Callable[[int, int], None]


@dataclass(frozen=True)
class OdometryConfig:
    """Settings of :func:`estimate_lidar_poses` (defaults tuned on the KITTI HDL-64E sample).

    Attributes
    ----------
    voxel_sizes : per ICP stage, coarse to fine, the voxel size the scan is downsampled to (m).
    max_correspondence_distances : per stage, the largest scan-to-map distance accepted as a
        correspondence (m). Also the gate of the reported fitness (last stage).
    kernel_scales : per stage, the scale of the robust kernel on point-to-plane residuals (m).
    kernel : ``"tukey"`` (redescending: far outliers get zero weight) or ``"huber"``.
    max_iterations : ICP iterations per stage.
    map_voxel_size : voxel size of the local map and of the scans added to it (m).
    normal_radius, normal_max_nn : neighbourhood of the map normal estimation (m, count).
    min_range, max_range : keep scan points whose range lies in between (m); the lower bound
        removes returns from the ego vehicle.
    window_size : number of recent registered scans the local map is built from.
    min_points : fewest points a scan may keep after the range filter.
    min_fitness : smallest accepted fitness of a registration, in [0, 1].
    min_conditioning : smallest accepted ratio of the smallest to the largest eigenvalue of the
        point-to-plane information matrix (rotation scaled by the RMS point range, so both
        blocks are in metres).
    """

    voxel_sizes: tuple[float, ...] = (1.0, 0.3)
    max_correspondence_distances: tuple[float, ...] = (1.5, 0.5)
    kernel_scales: tuple[float, ...] = (0.5, 0.1)
    kernel: str = "tukey"
    max_iterations: int = 30
    map_voxel_size: float = 0.2
    normal_radius: float = 1.0
    normal_max_nn: int = 20
    min_range: float = 2.5
    max_range: float = 80.0
    window_size: int = 10
    min_points: int = 100
    min_fitness: float = 0.3
    min_conditioning: float = 1e-3

    def __post_init__(self) -> None:
        stages = {len(self.voxel_sizes), len(self.max_correspondence_distances), len(self.kernel_scales)}
        if len(stages) != 1 or not self.voxel_sizes:
            raise ConfigError(
                "odometry: voxel_sizes, max_correspondence_distances and kernel_scales need the "
                f"same, non-zero number of stages (got {len(self.voxel_sizes)}, "
                f"{len(self.max_correspondence_distances)}, {len(self.kernel_scales)})"
            )
        positive = {
            "voxel_sizes": min(self.voxel_sizes),
            "max_correspondence_distances": min(self.max_correspondence_distances),
            "kernel_scales": min(self.kernel_scales),
            "map_voxel_size": self.map_voxel_size,
            "normal_radius": self.normal_radius,
        }
        for name, value in positive.items():
            if not value > 0:
                raise ConfigError(f"odometry: {name} must be positive, got {value}")
        if self.kernel not in ("tukey", "huber"):
            raise ConfigError(f"odometry: kernel must be 'tukey' or 'huber', got '{self.kernel}'")
        if not 0 <= self.min_range < self.max_range:
            raise ConfigError(f"odometry: need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")
        if self.window_size < 1 or self.max_iterations < 1 or self.normal_max_nn < 3 or self.min_points < 3:
            raise ConfigError("odometry: window_size, max_iterations >= 1, normal_max_nn, min_points >= 3 required")
        if not 0 <= self.min_fitness <= 1:
            raise ConfigError(f"odometry: min_fitness must lie in [0, 1], got {self.min_fitness}")


@dataclass(frozen=True)
class OdometryResult:
    """Estimated LiDAR trajectory and per-frame registration quality.

    Attributes
    ----------
    T_world_lidar : (N, 4, 4) LiDAR poses; frame 0 is the identity (world = first LiDAR frame).
    fitness : (N,) fraction of the (finest) downsampled scan points with a map correspondence
        within the last correspondence gate; NaN for frame 0, which is the reference.
    inlier_rmse : (N,) RMS point-to-point distance of those correspondences (m); NaN for frame 0.
    conditioning : (N,) smallest / largest eigenvalue of the normalised point-to-plane
        information matrix; small means a direction the scene barely constrains. NaN for frame 0.
    seconds : (N,) wall-clock time spent on each frame (s).
    """

    T_world_lidar: np.ndarray
    fitness: np.ndarray
    inlier_rmse: np.ndarray
    conditioning: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seconds: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        T = np.asarray(self.T_world_lidar, dtype=float)
        n = len(T)
        if T.shape != (n, 4, 4):
            raise ValueError(f"T_world_lidar must be (N, 4, 4), got {T.shape}")
        object.__setattr__(self, "T_world_lidar", T)
        for name in ("fitness", "inlier_rmse", "conditioning", "seconds"):
            values = np.asarray(getattr(self, name), dtype=float)
            if name in ("conditioning", "seconds") and values.size == 0:
                values = np.full(n, np.nan)
            if values.shape != (n,):
                raise ValueError(f"{name} must be ({n},) like the poses, got {values.shape}")
            object.__setattr__(self, name, values)

    def __len__(self) -> int:
        return len(self.T_world_lidar)

    @property
    def path_length(self) -> float:
        """Total distance travelled by the LiDAR origin (m)."""
        steps = np.diff(self.T_world_lidar[:, :3, 3], axis=0)
        return float(np.linalg.norm(steps, axis=1).sum())

    def save(self, path: str | Path, cache_key: str = "") -> None:
        """Write the result to ``path`` as ``.npz`` (exactly that name; written atomically)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(
                    fh,
                    format=np.array(CACHE_FORMAT),
                    cache_key=np.array(cache_key),
                    T_world_lidar=self.T_world_lidar,
                    fitness=self.fitness,
                    inlier_rmse=self.inlier_rmse,
                    conditioning=self.conditioning,
                    seconds=self.seconds,
                )
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path) -> OdometryResult:
        """Read a result written by :meth:`save`; :class:`InputError` for anything else."""
        result, _ = _load_npz(Path(path))
        return result


def _load_npz(path: Path) -> tuple[OdometryResult, str]:
    """(result, cache key) from an odometry ``.npz``; InputError when it is not one."""
    if not path.is_file():
        raise InputError(path, "odometry file not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            if "format" not in data.files or str(data["format"]) != CACHE_FORMAT:
                raise InputError(path, f"is not an lsq_calib odometry file (no '{CACHE_FORMAT}' marker)")
            arrays = {k: np.asarray(data[k]) for k in ("T_world_lidar", "fitness", "inlier_rmse", "conditioning", "seconds")}
            key = str(data["cache_key"])
    except InputError:
        raise
    except Exception as exc:  # not a zip, truncated, missing arrays, ...
        raise InputError(path, f"is not a readable lsq_calib odometry file ({exc})") from None
    T = arrays["T_world_lidar"]
    n = len(T)
    if T.shape != (n, 4, 4) or any(arrays[k].shape != (n,) for k in arrays if k != "T_world_lidar"):
        raise InputError(path, "odometry arrays have inconsistent shapes")
    return OdometryResult(**arrays), key


# --------------------------------------------------------------------------- building blocks
def _filter_range(scan: np.ndarray, config: OdometryConfig, frame: int) -> np.ndarray:
    """(M, >=3) scan -> (K, 3) float64 points with range in (min_range, max_range)."""
    scan = np.asarray(scan)
    if scan.ndim != 2 or scan.shape[1] < 3:
        raise DegenerateError(f"odometry: frame {frame}: scan must be (M, >=3), got shape {scan.shape}")
    p_lidar = scan[:, :3].astype(float)
    r = np.linalg.norm(p_lidar, axis=1)
    p_lidar = p_lidar[np.isfinite(r) & (r > config.min_range) & (r < config.max_range)]
    if len(p_lidar) < config.min_points:
        raise DegenerateError(
            f"odometry: frame {frame}: only {len(p_lidar)} points between {config.min_range} and "
            f"{config.max_range} m (need {config.min_points}): empty or broken scan"
        )
    # A scan on (nearly) one line or one point constrains no rotation about it.
    s = np.linalg.svd(p_lidar - p_lidar.mean(axis=0), compute_uv=False)
    if s[1] <= 1e-3 * s[0]:
        raise DegenerateError(f"odometry: frame {frame}: scan points are (nearly) collinear: pose unobservable")
    return p_lidar


def _to_o3d(points: np.ndarray):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=float)))


def _downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    return np.asarray(_to_o3d(points).voxel_down_sample(float(voxel_size)).points)


class _LocalMap:
    """The last ``window_size`` registered scans (world frame), voxelised, with normals."""

    def __init__(self, config: OdometryConfig) -> None:
        self.config = config
        self.scans_world: deque[np.ndarray] = deque(maxlen=config.window_size)

    def add(self, p_lidar: np.ndarray, T_world_lidar: np.ndarray) -> None:
        self.scans_world.append(transform_points(T_world_lidar, _downsample(p_lidar, self.config.map_voxel_size)))

    def cloud(self):
        """open3d point cloud of the map with (unoriented) normals."""
        import open3d as o3d

        pcd = _to_o3d(np.concatenate(self.scans_world, axis=0)).voxel_down_sample(self.config.map_voxel_size)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(self.config.normal_radius, self.config.normal_max_nn))
        return pcd


def _conditioning(p_world: np.ndarray, n_world: np.ndarray) -> float:
    """Smallest / largest eigenvalue of the point-to-plane information matrix.

    Residual ``r_i = n_i . (p_i - q_i)``; for a left perturbation ``[rho, phi]`` of the pose its
    Jacobian row is ``[n_i, p_i x n_i]``. Points are centred and the rotation block is divided
    by the RMS range so that both blocks are in metres and the ratio does not depend on where
    the world origin lies.
    """
    if len(p_world) < 6:
        return 0.0
    p = p_world - p_world.mean(axis=0)
    scale = max(float(np.sqrt((p**2).sum(axis=1).mean())), 1e-9)
    J = np.hstack([n_world, np.cross(p, n_world) / scale])
    eig = np.linalg.eigvalsh(J.T @ J / len(J))
    return float(max(eig[0], 0.0) / eig[-1]) if eig[-1] > 0 else 0.0


def _kernel(config: OdometryConfig, scale: float):
    import open3d as o3d

    reg = o3d.pipelines.registration
    return reg.TukeyLoss(k=scale) if config.kernel == "tukey" else reg.HuberLoss(k=scale)


def _conditioning_at(
    p_lidar: np.ndarray, map_cloud, T_world_lidar: np.ndarray, max_dist: float
) -> tuple[float, float]:
    """(overlap, conditioning) of the scan placed at ``T_world_lidar``.

    ``overlap`` is the fraction of scan points with a map point within ``max_dist``;
    ``conditioning`` is :func:`_conditioning` of those pairs.
    """
    from scipy.spatial import cKDTree

    p_world = transform_points(T_world_lidar, p_lidar)
    dist, idx = cKDTree(np.asarray(map_cloud.points)).query(p_world, distance_upper_bound=max_dist, workers=-1)
    near = np.isfinite(dist)
    return float(near.mean()), _conditioning(p_world[near], np.asarray(map_cloud.normals)[idx[near]])


def _register(
    p_lidar: np.ndarray, map_cloud, T_init: np.ndarray, config: OdometryConfig, frame: int
) -> tuple[np.ndarray, float, float, float]:
    """Coarse-to-fine robust point-to-plane ICP of one scan against the map.

    Returns ``(T_world_lidar, fitness, inlier_rmse, conditioning)`` of the last stage; raises
    :class:`DegenerateError` / :class:`DivergedError` when the registration cannot be trusted.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = np.asarray(T_init, dtype=float)
    result = None
    source = None
    stages = zip(config.voxel_sizes, config.max_correspondence_distances, config.kernel_scales)
    for voxel, max_dist, scale in stages:
        source = _to_o3d(p_lidar).voxel_down_sample(voxel)
        result = reg.registration_icp(
            source,
            map_cloud,
            max_dist,
            T,
            reg.TransformationEstimationPointToPlane(_kernel(config, scale)),
            reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=config.max_iterations),
        )
        T = np.asarray(result.transformation, dtype=float).copy()
    fitness, rmse = float(result.fitness), float(result.inlier_rmse)
    corr = np.asarray(result.correspondence_set)
    ill_conditioned = DegenerateError(
        f"odometry: frame {frame}: the point-to-plane information matrix is ill-conditioned "
        f"(smallest/largest eigenvalue below {config.min_conditioning:.0e}): the scene does not "
        "constrain every direction of motion (one plane, a line, a featureless tunnel)"
    )
    if not np.all(np.isfinite(T)) or fitness < config.min_fitness:
        # A singular point-to-plane system (one plane, a line) makes ICP wander off: say so
        # when the scan did overlap the map at the prediction, rather than blaming the overlap.
        overlap, cond = _conditioning_at(
            np.asarray(source.points), map_cloud, T_init, config.max_correspondence_distances[-1]
        )
        if overlap >= config.min_fitness and cond < config.min_conditioning:
            raise ill_conditioned
        if not np.all(np.isfinite(T)):
            raise DivergedError(f"odometry: frame {frame}: ICP returned a non-finite pose")
        raise DegenerateError(
            f"odometry: frame {frame}: ICP fitness {fitness:.3f} below {config.min_fitness} (the scan "
            "does not overlap the local map: motion too fast, frames out of order, or a broken scan)"
        )
    p_world = transform_points(T, np.asarray(source.points)[corr[:, 0]])
    cond = _conditioning(p_world, np.asarray(map_cloud.normals)[corr[:, 1]])
    if cond < config.min_conditioning:
        raise ill_conditioned
    return T, fitness, rmse, cond


# --------------------------------------------------------------------------- public functions
def estimate_lidar_poses(
    scans: Iterable[np.ndarray],
    config: OdometryConfig = OdometryConfig(),
    progress: ProgressCallback | None = None,
) -> OdometryResult:
    """LiDAR poses of a scan sequence by scan-to-map ICP (frame 0 is the world frame).

    Parameters
    ----------
    scans : per frame, (M_t, >=3) points in the LiDAR frame, metres (extra columns ignored).
        Read one at a time, so a lazy generator keeps memory low.
    config : method settings.
    progress : called as ``progress(done, total)`` after each frame; ``total`` is 0 when
        ``scans`` has no length.

    Returns
    -------
    OdometryResult with (N, 4, 4) ``T_world_lidar`` and per-frame quality.

    Raises
    ------
    DegenerateError : no scan, a scan with too few or collinear points, or a registration with
        too low fitness or an ill-conditioned information matrix.
    DivergedError : ICP returned a non-finite pose.
    """
    total = len(scans) if isinstance(scans, Sized) else 0
    local_map = _LocalMap(config)
    poses: list[np.ndarray] = []
    fitness: list[float] = []
    rmse: list[float] = []
    conditioning: list[float] = []
    seconds: list[float] = []
    for i, scan in enumerate(scans):
        tic = time.perf_counter()
        p_lidar = _filter_range(scan, config, i)
        if i == 0:
            T_world_lidar = np.eye(4)
            fit, err, cond = np.nan, np.nan, np.nan
        else:
            # Constant velocity: repeat the last relative motion.
            T_prev = poses[-1]
            T_delta = np.linalg.inv(poses[-2]) @ T_prev if len(poses) > 1 else np.eye(4)
            T_world_lidar, fit, err, cond = _register(p_lidar, local_map.cloud(), T_prev @ T_delta, config, i)
        local_map.add(p_lidar, T_world_lidar)
        poses.append(T_world_lidar)
        fitness.append(fit)
        rmse.append(err)
        conditioning.append(cond)
        seconds.append(time.perf_counter() - tic)
        logger.debug(
            "odometry frame %d: fitness %.3f, inlier rmse %.3f m, conditioning %.2e, %.2f s",
            i, fit, err, cond, seconds[-1],
        )
        if progress is not None:
            progress(i + 1, total)
    if not poses:
        raise DegenerateError("odometry: no scans given")
    result = OdometryResult(
        T_world_lidar=np.stack(poses),
        fitness=np.array(fitness),
        inlier_rmse=np.array(rmse),
        conditioning=np.array(conditioning),
        seconds=np.array(seconds),
    )
    if len(result) > 1:
        logger.info(
            "odometry: %d frames, path %.2f m, median fitness %.3f, median inlier rmse %.3f m, %.2f s/frame",
            len(result), result.path_length, np.nanmedian(result.fitness),
            np.nanmedian(result.inlier_rmse), float(np.mean(result.seconds)),
        )
    return result


class _LazyScans:
    """The scans of a sequence, read one at a time, with a length (for progress)."""

    def __init__(self, sequence: Sequence) -> None:
        self.sequence = sequence

    def __len__(self) -> int:
        return len(self.sequence)

    def __iter__(self):
        return (self.sequence.scan(i) for i in range(len(self.sequence)))


#: bytes hashed at each sampled place of a scan file by :func:`scan_fingerprint`
FINGERPRINT_BLOCK = 64 * 1024
#: places between the first and the last block that are sampled too (evenly spaced)
FINGERPRINT_STRIDES = 8


def scan_fingerprint(path: str | Path) -> list[Any]:
    """What identifies a scan file's content for the odometry cache: its resolved path, size,
    modification time (ns) and a BLAKE2b hash of sampled bytes (the first and last
    :data:`FINGERPRINT_BLOCK` bytes and :data:`FINGERPRINT_STRIDES` blocks evenly between; the
    whole file when it is smaller than that). A scan edited in place, or another dataset's scan
    of the same name and size, gives another fingerprint."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "scan file not found")
    stat = path.stat()
    size = stat.st_size
    digest = hashlib.blake2b(digest_size=16)
    with path.open("rb") as fh:
        if size <= FINGERPRINT_BLOCK * (FINGERPRINT_STRIDES + 2):
            digest.update(fh.read())
        else:
            starts = np.linspace(0, size - FINGERPRINT_BLOCK, FINGERPRINT_STRIDES + 2).astype(np.int64)
            for start in starts:
                fh.seek(int(start))
                digest.update(fh.read(FINGERPRINT_BLOCK))
    return [str(path.resolve()), size, stat.st_mtime_ns, digest.hexdigest()]


def odometry_cache_key(sequence: Sequence, config: OdometryConfig) -> str:
    """The key a cache must carry to be reused: each scan's content fingerprint
    (:func:`scan_fingerprint`), the scan reader, the config and the algorithm's version."""
    scans = [scan_fingerprint(path) for path in sequence.scan_paths]
    reader = getattr(sequence.scan_reader, "__qualname__", type(sequence.scan_reader).__qualname__)
    key = {"format": CACHE_FORMAT, "algorithm": ALGORITHM_VERSION, "config": asdict(config), "reader": reader,
           "scans": scans}
    return json.dumps(key, sort_keys=True)


def cached_lidar_poses(
    sequence: Sequence,
    cache_path: str | Path,
    config: OdometryConfig = OdometryConfig(),
    progress: ProgressCallback | None = None,
) -> OdometryResult:
    """:func:`estimate_lidar_poses` on ``sequence``, reusing ``cache_path`` when it matches.

    The cache matches when it was written for the same scan files with the same content (path,
    size, modification time and a sampled hash) and the same config (see
    :func:`odometry_cache_key`). A stale cache is recomputed and replaced; a file
    at ``cache_path`` that is not an odometry cache is never overwritten.

    Raises
    ------
    InputError : ``cache_path`` exists but is not an odometry cache, or a scan is missing.
    DegenerateError, DivergedError : as :func:`estimate_lidar_poses`.
    """
    cache_path = Path(cache_path)
    key = odometry_cache_key(sequence, config)
    if cache_path.exists():
        try:
            cached, cached_key = _load_npz(cache_path)
        except InputError as exc:
            raise InputError(
                cache_path, f"exists and is not an odometry cache; refusing to overwrite it ({exc.problem})"
            ) from None
        if cached_key == key and len(cached) == len(sequence):
            logger.info("odometry: poses of %s loaded from cache %s", sequence.name, cache_path)
            return cached
        logger.info("odometry: cache %s is stale (scans or config changed): recomputing", cache_path)
    result = estimate_lidar_poses(_LazyScans(sequence), config, progress)
    result.save(cache_path, cache_key=key)
    logger.info("odometry: poses written to cache %s", cache_path)
    return result
