"""Moving objects out: object-level motion detection across LiDAR scans.

The proxy's free-space test (:func:`lsq_calib.proxy.dynamic_mask`) finds map points that other
scans *see through*. It misses the commonest moving objects of slow traffic: a long vehicle driving
along its own side keeps occupying the same space over a short window, so no beam passes where
it was (only its swept ends are freed). This module looks at whole objects instead.

1. **Segmentation** (:func:`segment_scan`), per scan in its LiDAR frame: points outside
   ``[min_range, max_range]`` are left out; the ground is the first near-horizontal RANSAC plane
   (open3d ``segment_plane``) and every point less than ``ground_band`` above it is ground; the
   rest is voxel-downsampled (``voxel_size``) and clustered (open3d ``cluster_dbscan``), and every
   point takes its voxel's cluster. Clusters are then moved to the world frame (``T_world_lidar``).
2. **Registration** (:func:`cluster_motion`): each cluster of scan t is registered against the
   non-ground points near it of every scan t-k .. t+k (``window = k``), outward from t, each
   registration starting from the previous one's result (identity for the first), in the world
   frame. A registration is *valid* when at least ``min_fitness`` of the cluster lies within
   ``fit_distance`` of the other scan afterwards and it moves the cluster no faster than
   ``max_speed``. With ``icp_method="consensus"`` (default) point-to-point ICP registers, and a
   displacement above ``max(min_displacement, min_speed |dt|)`` is only valid when generalized ICP
   (plane-to-plane), started independently, finds the same within ``agreement``: point-to-point ICP
   of LiDAR rings slides along a surface seen from elsewhere (a parked car's side 15 m behind slides
   by about the ego's own motion), generalized ICP along a featureless one (a plain wall); a moving
   truck's side is pinned for both by its wheels, chassis and ends.
3. **Decision**: the horizontal displacements of the valid registrations (at least ``min_support``)
   are fitted by one velocity through the origin, ``d_j ~ v dt_j``. A cluster is moving when
   ``|v| >= min_speed``, the fitted motion over the window exceeds ``min_displacement``, and the fit
   explains the registrations (RMS residual at most ``max(max_residual, residual_ratio |v| max|dt|)``):
   a static object seen from a new side gives a registration that jumps between neighbours, which
   one velocity does not explain. Vertical motion is ignored (vehicles do not move vertically; a
   static object's rings fall at other heights as its range changes). Clusters lower than
   ``min_height`` (car roofs and bonnets seen from close by: flat, so horizontal motion is
   unobservable), wider than ``max_extent`` (buildings, walls) or smaller than
   ``min_cluster_points`` / ``min_cluster_voxels`` are never moving.
4. **Propagation** (:func:`propagate_moving`): a vehicle that stops for a few frames is caught from
   its moving frames: ``moving`` spreads, ``propagate_frames`` steps, to a cluster of an adjacent
   scan whose voxels lie, for a share of at least ``propagate_overlap``, within
   ``propagate_distance`` of a moving cluster's voxels (the same object, standing still).

Thresholds and the noise they assume (defaults of :class:`DynamicConfig`): odometry between frames
up to 0.4 s apart good to ~3 cm and ~0.1 deg (about 5 cm at 25 m), and the registration of a
cluster sampled differently by two scans good to ~5 cm, so that a static cluster's apparent
displacement stays below ~0.1 m. ``min_displacement = 0.25 m`` is 2.5 times that, and
``min_speed = 0.5 m/s`` over the +-0.4 s window (``window = 4`` at 10 Hz) is 0.2 m: a vehicle at
1 m/s moves 0.4 m. ``max_residual = 0.12 m`` is about the same registration noise; a vehicle that
brakes to a stop inside the window leaves larger residuals and is caught by propagation instead.
Poorer odometry (real data) calls for a larger ``min_displacement``; on the KITTI sample (odometry
poses) static structure registers at 0.01..0.05 m.

Measured with ``benchmarks/dynamic_removal.py`` (scan points within the proxy's range cut): see
its output; the detector and the free-space test are complementary (slow vehicles alongside vs.
fast ones), their union is the recommended opt-in (``ProxyConfig.remove_moving_clusters``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from scipy.spatial import cKDTree

from .errors import ConfigError
from .geometry import transform_points

ICP_METHODS = ("consensus", "point_to_point", "generalized", "point_to_plane")


@dataclass(frozen=True)
class DynamicConfig:
    """Settings of :func:`moving_points` (units in brackets; see the module docstring).

    Attributes
    ----------
    min_range, max_range : scan points considered, distance from the sensor [m]; the others are
        never moving and take no part in clustering or registration.
    ground_threshold : RANSAC inlier distance of the ground plane [m].
    ground_band : points less than this above the ground plane (or below it) are ground [m].
    voxel_size : voxel edge of the copy that DBSCAN clusters (and that propagation compares) [m].
    cluster_eps : DBSCAN neighbourhood radius [m].
    dbscan_min_points : DBSCAN core-point count [voxels].
    min_cluster_voxels, min_cluster_points : smaller clusters are never moving [voxels, scan points].
    min_height : clusters of a smaller vertical extent are never moving [m].
    max_extent : clusters whose horizontal bounding box is longer than this are never moving [m].
    window : k, each cluster of scan t is registered against scans t-k .. t+k [frames].
    icp_method : ``"consensus"`` (point-to-point, large displacements confirmed by generalized ICP),
        or one of ``"point_to_point"``, ``"generalized"``, ``"point_to_plane"`` alone.
    icp_max_distance : ICP correspondence distance [m].
    icp_iterations : ICP iterations per registration.
    icp_max_points : a cluster is registered with at most this many of its points (evenly
        strided), against at most 4 times as many of the other scan's.
    fit_distance : a cluster point fits when it lies this close to the other scan after alignment [m].
    min_fitness : share of the cluster that must fit for a registration to be valid [0..1].
    agreement : consensus: the generalized ICP's horizontal displacement may differ from the
        point-to-point one by this share of it [0..1].
    confirm_displacement : consensus: point-to-point displacements above the larger of this [m]
        and ``min_speed |dt|`` need the generalized ICP's confirmation to be valid.
    max_speed : a registration that moves the cluster faster than this is not valid [m/s].
    min_support : valid registrations needed to decide [count].
    min_speed : slowest moving speed [m/s].
    min_displacement : the fitted motion over the window must exceed this [m].
    max_residual, residual_ratio : RMS residual of the velocity fit allowed, the larger of
        ``max_residual`` [m] and ``residual_ratio`` [0..1] times the fitted motion over the window.
    propagate_frames : steps of spreading ``moving`` to the same object in adjacent scans [frames].
    propagate_distance : a voxel belongs to a moving cluster of the adjacent scan within this [m].
    propagate_overlap : share of a cluster's voxels that must do so [0..1].
    frame_rate_hz : scan rate when :func:`moving_points` gets no times [Hz].
    """

    min_range: float = 2.5
    max_range: float = 80.0
    ground_threshold: float = 0.1
    ground_band: float = 0.25
    voxel_size: float = 0.15
    cluster_eps: float = 0.45
    dbscan_min_points: int = 3
    min_cluster_voxels: int = 15
    min_cluster_points: int = 50
    min_height: float = 0.3
    max_extent: float = 20.0
    window: int = 4
    icp_method: str = "consensus"
    icp_max_distance: float = 1.0
    icp_iterations: int = 30
    icp_max_points: int = 2000
    fit_distance: float = 0.2
    min_fitness: float = 0.6
    agreement: float = 0.5
    confirm_displacement: float = 0.2
    max_speed: float = 25.0
    min_support: int = 3
    min_speed: float = 0.5
    min_displacement: float = 0.25
    max_residual: float = 0.12
    residual_ratio: float = 0.15
    propagate_frames: int = 3
    propagate_distance: float = 0.5
    propagate_overlap: float = 0.5
    frame_rate_hz: float = 10.0

    def __post_init__(self) -> None:
        if self.icp_method not in ICP_METHODS:
            raise ConfigError(f"DynamicConfig.icp_method must be one of {', '.join(ICP_METHODS)}, got {self.icp_method!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "icp_method":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"DynamicConfig.{f.name} must be a finite number, got {v!r}")
        for name in ("max_range", "ground_threshold", "voxel_size", "cluster_eps", "max_extent", "icp_max_distance",
                     "fit_distance", "max_speed", "propagate_distance", "frame_rate_hz"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"DynamicConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("min_range", "ground_band", "min_height", "min_speed", "min_displacement", "confirm_displacement",
                 "max_residual",
                     "residual_ratio"):
            if getattr(self, name) < 0:
                raise ConfigError(f"DynamicConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.min_range >= self.max_range:
            raise ConfigError(f"DynamicConfig needs min_range < max_range, got {self.min_range} >= {self.max_range}")
        if self.min_speed >= self.max_speed:
            raise ConfigError(f"DynamicConfig needs min_speed < max_speed, got {self.min_speed} >= {self.max_speed}")
        for name in ("min_fitness", "agreement", "propagate_overlap"):
            if not 0 < getattr(self, name) <= 1:
                raise ConfigError(f"DynamicConfig.{name} must be in (0, 1], got {getattr(self, name)}")
        for name, low in (("dbscan_min_points", 1), ("min_cluster_voxels", 1), ("min_cluster_points", 3),
                          ("window", 1), ("icp_iterations", 1), ("icp_max_points", 10), ("min_support", 1),
                          ("propagate_frames", 0)):
            v = getattr(self, name)
            if int(v) != v or v < low:
                raise ConfigError(f"DynamicConfig.{name} must be an integer >= {low}, got {v}")
        if self.min_support > 2 * self.window:
            raise ConfigError(f"DynamicConfig.min_support ({self.min_support}) exceeds the 2 * window = "
                              f"{2 * self.window} neighbours a scan has")


# =========================================================================== segmentation
@dataclass(frozen=True)
class ScanSegments:
    """One scan cut into ground and clusters (:func:`segment_scan`).

    Attributes
    ----------
    points : (P, 3) world positions of the scan's non-ground points in range [m].
    point_index : (P,) their rows in the scan.
    point_cluster : (P,) their cluster, -1 for DBSCAN noise.
    voxels : (V, 3) world centroids of the non-ground voxels (what DBSCAN clustered) [m].
    voxel_cluster : (V,) cluster of each voxel, -1 for noise.
    n_clusters : number of clusters.
    """

    points: np.ndarray
    point_index: np.ndarray
    point_cluster: np.ndarray
    voxels: np.ndarray
    voxel_cluster: np.ndarray
    n_clusters: int

    def point_mask(self, n_points: int, cluster_flags: np.ndarray) -> np.ndarray:
        """(n_points,) bool per scan point: on a cluster whose flag (n_clusters,) is set."""
        out = np.zeros(n_points, dtype=bool)
        ok = self.point_cluster >= 0
        out[self.point_index[ok]] = np.asarray(cluster_flags, dtype=bool)[self.point_cluster[ok]]
        return out


def ground_mask(xyz: np.ndarray, config: DynamicConfig) -> np.ndarray:
    """(M,) bool: points (LiDAR frame, m) less than ``ground_band`` above the ground plane.

    The plane is the first near-horizontal (normal within 20 deg of z) of up to three RANSAC
    planes of a 0.2 m voxel copy (the largest plane may be a wall); without one, the lowest 5 %.
    """
    import open3d as o3d

    xyz = np.asarray(xyz, dtype=float)
    if len(xyz) < 50:
        return np.zeros(len(xyz), dtype=bool)
    rest = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)).voxel_down_sample(max(config.voxel_size, 0.2))
    for _ in range(3):
        if len(rest.points) < 50:
            break
        o3d.utility.random.seed(0)  # reproducible RANSAC
        (a, b, c, d), inliers = rest.segment_plane(config.ground_threshold, 3, 200)
        norm = math.sqrt(a * a + b * b + c * c)
        if abs(c) / norm > math.cos(math.radians(20.0)):
            sign = math.copysign(1.0 / norm, c)
            return xyz @ (np.array([a, b, c]) * sign) + d * sign < config.ground_band
        rest = rest.select_by_index(inliers, invert=True)
    return xyz[:, 2] < np.percentile(xyz[:, 2], 5) + config.ground_band


def _voxelise(p: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (V, 3) of the occupied voxels and the voxel (M,) of each point."""
    keys = np.floor(p / size).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    centroids = np.stack([np.bincount(inverse, weights=p[:, j]) for j in range(3)], axis=1) / counts[:, None]
    return centroids, inverse


def segment_scan(scan: np.ndarray, T_world_lidar: np.ndarray, config: DynamicConfig) -> ScanSegments:
    """Ground removal, voxelisation and DBSCAN clustering of one scan (step 1 of the module docstring).

    Parameters
    ----------
    scan : (M, >=3) points in the LiDAR frame [m].
    T_world_lidar : (4, 4) its pose.
    config : settings.
    """
    import open3d as o3d

    xyz = np.asarray(scan, dtype=float)[:, :3]
    r = np.linalg.norm(xyz, axis=1)
    idx = np.flatnonzero((r > config.min_range) & (r < config.max_range))
    idx = idx[~ground_mask(xyz[idx], config)]
    if len(idx) == 0:
        empty, none = np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
        return ScanSegments(empty, none, none, empty, none, 0)
    p_world = transform_points(np.asarray(T_world_lidar, dtype=float), xyz[idx])
    voxels, inverse = _voxelise(p_world, config.voxel_size)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(voxels))
    labels = np.asarray(pcd.cluster_dbscan(config.cluster_eps, int(config.dbscan_min_points)), dtype=np.int64)
    return ScanSegments(p_world, idx, labels[inverse], voxels, labels, int(labels.max()) + 1)


# =========================================================================== registration
@dataclass(frozen=True)
class ScanIndex:
    """Look-up structures of one scan's ``points`` for registration (:func:`index_scan`).

    Attributes
    ----------
    tree : KD-tree of the points (None for an empty scan).
    covariances : (P, 3, 3) surface covariances for generalized ICP (None when not needed).
    """

    tree: cKDTree | None
    covariances: np.ndarray | None


def index_scan(seg: ScanSegments, config: DynamicConfig) -> ScanIndex:
    """KD-tree and, for generalized ICP, the points' surface covariances.

    The covariances come from the 20 nearest neighbours in the full scan, regularised as open3d
    does for those it estimates itself (it takes pre-computed ones as they are, and a noise-free
    plane's are singular): variance 1 in the surface, 1e-3 along its normal.
    """
    import open3d as o3d

    if len(seg.points) == 0:
        return ScanIndex(None, None)
    cov = None
    if config.icp_method in ("consensus", "generalized"):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(seg.points))
        pcd.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(20))
        normal = np.linalg.eigh(np.asarray(pcd.covariances))[1][:, :, 0]
        cov = np.eye(3)[None] - (1.0 - 1e-3) * normal[:, :, None] * normal[:, None, :]
    return ScanIndex(cKDTree(seg.points), cov)


def _cloud(points: np.ndarray, covariances: np.ndarray | None, config: DynamicConfig):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if covariances is not None:
        pcd.covariances = o3d.utility.Matrix3dVector(covariances)
    if config.icp_method == "point_to_plane":
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(3 * config.voxel_size, 20))
    return pcd


def _subsample(n: int, at_most: int) -> np.ndarray:
    """Indices of an evenly strided subset of ``range(n)`` of at most ``at_most`` elements."""
    return np.arange(n) if n <= at_most else np.linspace(0, n - 1, at_most).round().astype(np.int64)


@dataclass(frozen=True)
class ClusterMotion:
    """Registration of the clusters of one scan against its neighbours (:func:`cluster_motion`).

    Attributes
    ----------
    neighbours : (K,) indices of the neighbouring scans.
    displacement : (C, K, 3) world displacement of each cluster's centroid towards each
        neighbour [m] (generalized ICP's where it confirmed a point-to-point one), NaN where not
        registered.
    fitness : (C, K) share of the cluster within ``fit_distance`` after alignment (0: not registered).
    valid : (C, K) registrations that count (fitness, speed limit and, for consensus, agreement).
    eligible : (C,) clusters that may be moving (size, height and extent limits).
    velocity : (C, 2) fitted horizontal velocity [m/s] (NaN: too few valid registrations).
    residual : (C,) RMS residual of that fit [m].
    moving : (C,) the decision (before propagation).
    """

    neighbours: np.ndarray
    displacement: np.ndarray
    fitness: np.ndarray
    valid: np.ndarray
    eligible: np.ndarray
    velocity: np.ndarray
    residual: np.ndarray
    moving: np.ndarray


def cluster_motion(t: int, segments: list[ScanSegments], times: np.ndarray, config: DynamicConfig,
                   indexes: list[ScanIndex] | None = None) -> ClusterMotion:
    """Register every eligible cluster of scan ``t`` against scans ``t-k .. t+k`` and decide
    which move (steps 2 and 3 of the module docstring).

    Parameters
    ----------
    t : the scan.
    segments : :func:`segment_scan` of every scan.
    times : (N,) scan times [s].
    config : settings.
    indexes : :func:`index_scan` of every scan (built here when not given).
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    seg = segments[t]
    n = len(segments)
    nb = np.array([s for s in range(t - config.window, t + config.window + 1) if 0 <= s < n and s != t],
                  dtype=np.int64)
    C, K = seg.n_clusters, len(nb)
    disp = np.full((C, K, 3), np.nan)
    fit = np.zeros((C, K))
    valid = np.zeros((C, K), dtype=bool)
    eligible = np.zeros(C, dtype=bool)
    if C == 0:
        return ClusterMotion(nb, disp, fit, valid, eligible, np.full((0, 2), np.nan), np.zeros(0), eligible.copy())
    if indexes is None:
        indexes = [index_scan(sg, config) for sg in segments]
    dt = times[nb] - times[t]
    threshold = np.maximum(config.confirm_displacement, config.min_speed * np.abs(dt))
    criteria = reg.ICPConvergenceCriteria(1e-7, 1e-7, int(config.icp_iterations))
    estimators = {"point_to_point": reg.TransformationEstimationPointToPoint(),
                  "point_to_plane": reg.TransformationEstimationPointToPlane(),
                  "generalized": reg.TransformationEstimationForGeneralizedICP()}
    first = "point_to_point" if config.icp_method == "consensus" else config.icp_method

    def register(source, target, centroid, shift, method, dt_j):
        """Displacement (3,) of the centroid and fitness of one registration started at ``shift``."""
        init = np.eye(4)
        init[:3, 3] = shift
        run = reg.registration_generalized_icp if method == "generalized" else reg.registration_icp
        T = np.asarray(run(source, target, config.icp_max_distance, init, estimators[method], criteria).transformation)
        if not np.all(np.isfinite(T)):
            return np.full(3, np.nan), 0.0
        d = T[:3, :3] @ centroid + T[:3, 3] - centroid
        if np.linalg.norm(d[:2]) > config.max_speed * abs(dt_j) + config.min_displacement:
            return d, 0.0  # faster than any vehicle: slid along a featureless surface
        return d, reg.evaluate_registration(source, target, config.fit_distance, T).fitness

    n_voxels = np.bincount(seg.voxel_cluster[seg.voxel_cluster >= 0], minlength=C)
    order = np.argsort(seg.point_cluster, kind="stable")
    bounds = np.searchsorted(seg.point_cluster[order], np.arange(C + 1))
    reach = config.icp_max_distance + config.voxel_size
    own_cov = indexes[t].covariances
    # outward from t on each side, each registration starting from the previous valid one (not
    # extrapolated to constant velocity: that pushes static surfaces along their degenerate directions)
    chains = [np.flatnonzero(nb < t)[::-1], np.flatnonzero(nb > t)]
    for c in range(C):
        members = order[bounds[c]:bounds[c + 1]]
        if n_voxels[c] < config.min_cluster_voxels or len(members) < config.min_cluster_points:
            continue
        members = members[_subsample(len(members), config.icp_max_points)]
        pts = seg.points[members]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        if np.max(hi[:2] - lo[:2]) > config.max_extent or hi[2] - lo[2] < config.min_height:
            continue
        eligible[c] = True
        centroid = pts.mean(axis=0)
        source = _cloud(pts, None if own_cov is None else own_cov[members], config)
        radius = 0.5 * float(np.linalg.norm(hi - lo)) + reach
        for chain in chains:
            shift = np.zeros(3)  # start of the main registration
            check_shift = np.zeros(3)  # start of the confirming one (its own chain)
            for j in chain:
                index, other = indexes[nb[j]], segments[nb[j]]
                if index.tree is None:
                    continue
                near = np.asarray(index.tree.query_ball_point(centroid + shift, radius), dtype=np.int64)
                if len(near):
                    q = other.points[near]
                    near = near[np.all((q >= lo + shift - reach) & (q <= hi + shift + reach), axis=1)]
                if len(near) < config.min_cluster_points:
                    continue
                near = near[_subsample(len(near), 4 * config.icp_max_points)]
                target = _cloud(other.points[near], None if index.covariances is None else index.covariances[near],
                                config)
                d, f = register(source, target, centroid, shift, first, dt[j])
                disp[c, j], fit[c, j] = d, f
                if f < config.min_fitness:
                    continue
                shift = d
                h = float(np.linalg.norm(d[:2]))
                if config.icp_method != "consensus" or h <= threshold[j]:
                    valid[c, j] = True
                    continue
                dg, fg = register(source, target, centroid, check_shift, "generalized", dt[j])
                if fg >= config.min_fitness:
                    check_shift = dg
                    if np.linalg.norm(dg[:2] - d[:2]) <= config.agreement * h:
                        valid[c, j] = True
                        disp[c, j] = dg

    velocity, residual, moving = decide(dt, disp, valid, eligible, config)
    return ClusterMotion(nb, disp, fit, valid, eligible, velocity, residual, moving)


def decide(dt: np.ndarray, displacement: np.ndarray, valid: np.ndarray, eligible: np.ndarray,
           config: DynamicConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 3 of the module docstring: which clusters move, from their registrations.

    Parameters
    ----------
    dt : (K,) time of each neighbour minus the scan's [s].
    displacement : (C, K, 3) [m]; valid : (C, K); eligible : (C,) (see :class:`ClusterMotion`).

    Returns
    -------
    velocity : (C, 2) least-squares horizontal velocity through the origin, ``d_j ~ v dt_j`` [m/s]
        (NaN with fewer than ``min_support`` valid registrations or not eligible).
    residual : (C,) its RMS residual [m].
    moving : (C,) ``|v| >= min_speed``, the largest valid displacement above ``min_displacement``,
        and the residual at most ``max(max_residual, residual_ratio * |v| * longest valid |dt|)``.
    """
    w = valid.astype(float)
    dh = np.where(valid[:, :, None], np.nan_to_num(displacement[:, :, :2]), 0.0)
    support = valid.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        velocity = np.einsum("ckx,k->cx", dh, dt) / (w @ dt**2)[:, None]
        resid = dh - velocity[:, None, :] * dt[None, :, None]
        residual = np.sqrt(np.sum(w * np.sum(resid**2, axis=2), axis=1) / support)
    ok = eligible & (support >= config.min_support)
    velocity[~ok] = np.nan
    residual[~ok] = np.nan
    speed = np.linalg.norm(velocity, axis=1)
    span = np.max(np.where(valid, np.abs(dt)[None, :], 0.0), axis=1) if valid.size else np.zeros(len(valid))
    largest = np.max(np.where(valid, np.linalg.norm(dh, axis=2), 0.0), axis=1) if valid.size else np.zeros(len(valid))
    with np.errstate(invalid="ignore"):
        moving = (ok & (speed >= config.min_speed) & (largest > config.min_displacement)
                  & (residual <= np.maximum(config.max_residual, config.residual_ratio * speed * span)))
    return velocity, residual, moving


# =========================================================================== propagation
def propagate_moving(segments: list[ScanSegments], moving: list[np.ndarray], eligible: list[np.ndarray],
                     config: DynamicConfig) -> list[np.ndarray]:
    """Spread ``moving`` (per scan (C_t,) bool) to overlapping eligible clusters of adjacent scans,
    ``propagate_frames`` steps (step 4 of the module docstring); returns the new flags."""
    moving = [np.asarray(m, dtype=bool).copy() for m in moving]
    for _ in range(int(config.propagate_frames)):
        new = [m.copy() for m in moving]
        for t, seg in enumerate(segments):
            if not np.any(moving[t]):
                continue
            tree = cKDTree(seg.voxels[(seg.voxel_cluster >= 0) & moving[t][np.maximum(seg.voxel_cluster, 0)]])
            for s in (t - 1, t + 1):
                if not 0 <= s < len(segments) or segments[s].n_clusters == 0:
                    continue
                lab = segments[s].voxel_cluster
                ok = lab >= 0
                dist, _ = tree.query(segments[s].voxels[ok], distance_upper_bound=config.propagate_distance)
                near = np.bincount(lab[ok], weights=np.isfinite(dist), minlength=segments[s].n_clusters)
                size = np.bincount(lab[ok], minlength=segments[s].n_clusters)
                new[s] |= eligible[s] & (near >= config.propagate_overlap * np.maximum(size, 1))
        if all(np.array_equal(a, b) for a, b in zip(new, moving)):
            break
        moving = new
    return moving


# =========================================================================== entry point
def moving_points(scans: list[np.ndarray], T_world_lidar: np.ndarray, config: DynamicConfig = DynamicConfig(),
                  times: np.ndarray | None = None) -> list[np.ndarray]:
    """Which points of each scan lie on a moving object (see the module docstring).

    Parameters
    ----------
    scans : N scans, (M_t, >=3) points in the LiDAR frame [m] (extra columns ignored).
    T_world_lidar : (N, 4, 4) LiDAR poses.
    config : settings.
    times : (N,) scan times [s]; default ``arange(N) / frame_rate_hz``.

    Returns
    -------
    N arrays (M_t,) bool, True on moving clusters (never on ground points, DBSCAN noise or points
    outside ``[min_range, max_range]``).

    Raises
    ------
    ConfigError : poses or times of the wrong shape.
    """
    T_world_lidar = np.asarray(T_world_lidar, dtype=float)
    n = len(scans)
    if T_world_lidar.shape != (n, 4, 4):
        raise ConfigError(f"T_world_lidar has shape {T_world_lidar.shape}, expected ({n}, 4, 4)")
    times = np.arange(n) / config.frame_rate_hz if times is None else np.asarray(times, dtype=float)
    if times.shape != (n,) or not np.all(np.isfinite(times)):
        raise ConfigError(f"times must be {n} finite numbers, got shape {times.shape}")
    segments = [segment_scan(s, T, config) for s, T in zip(scans, T_world_lidar)]
    return labels_from_segments(segments, [len(s) for s in scans], times, config)


def labels_from_segments(segments: list[ScanSegments], n_points: list[int], times: np.ndarray,
                         config: DynamicConfig, motions: list[ClusterMotion] | None = None) -> list[np.ndarray]:
    """Steps 2 to 4 on segmented scans: per-point moving masks (M_t,) (``motions``: reuse
    :func:`cluster_motion` results)."""
    if motions is None:
        indexes = [index_scan(sg, config) for sg in segments]
        motions = [cluster_motion(t, segments, times, config, indexes) for t in range(len(segments))]
    moving = propagate_moving(segments, [m.moving for m in motions], [m.eligible for m in motions], config)
    return [seg.point_mask(m, mov) for seg, m, mov in zip(segments, n_points, moving)]
