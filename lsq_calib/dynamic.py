"""Moving objects out: object-level motion detection across LiDAR scans.

The proxy's free-space test (:func:`lsq_calib.proxy.dynamic_mask`) finds map points that other
scans *see through*. It misses the commonest moving objects of slow traffic: a long vehicle driving
along its own side keeps occupying the same space over a short window, so no beam passes where
it was (only its swept ends are freed). This module looks at whole objects instead:

1. **Per scan** (:func:`segment_scan`): points outside ``[min_range, max_range]`` are left out;
   the ground is a RANSAC plane (open3d ``segment_plane``, fitted in the scan's LiDAR frame, the
   plane nearest to horizontal) and every point less than ``ground_band`` above it is ground; the
   rest is voxel-downsampled (``voxel_size``) and clustered (open3d ``cluster_dbscan``), and every
   point takes its voxel's cluster. Clusters live in the world frame (``T_world_lidar``).
2. **Motion** (:func:`cluster_motion`): each cluster of scan t is registered (open3d point-to-point
   ``registration_icp``, identity start in the world frame, correspondences within
   ``icp_max_distance``) against the non-ground voxels of each scan t-k .. t+k (``window = k``)
   near it. A neighbour *votes moving* when the registration is good (``fitness`` -- the share of
   the cluster within ``fit_distance`` of the other scan after alignment -- at least
   ``min_fitness``) and the cluster's centroid moved more than
   ``max(min_displacement, min_speed * |dt|)``. Static structure registers at ~0 displacement; a
   vehicle sliding along its own side is pinned by its wheels, cab and ends. Clusters wider than
   ``max_extent`` (facades, hedges, merged street furniture) or with fewer than
   ``min_cluster_voxels`` voxels are never moving. A cluster is moving with ``min_votes`` votes.
3. **Propagation** (:func:`moving_points`): a vehicle that stops for a few frames is caught from
   its moving frames twice over: the window reaches frames where it moved, and ``moving`` spreads
   (``propagate_frames`` steps) to a cluster of an adjacent scan whose voxels lie, for a share of at
   least ``propagate_overlap``, within ``propagate_distance`` of a moving cluster.

Thresholds and the noise they assume (defaults of :class:`DynamicConfig`): odometry between frames
up to 0.5 s apart is taken as good to ~3 cm and ~0.1 deg (about 5 cm at 25 m), and the ICP of a
cluster sampled differently by two scans to ~5 cm, so a static cluster's apparent displacement stays
below ~0.1 m. ``min_displacement = 0.2 m`` is twice that; ``min_speed = 0.5 m/s`` (over 2..5 frames
at 10 Hz: 0.1..0.25 m) keeps walking-pace objects static at short baselines, and a 1 m/s vehicle
needs 2 or more frames of baseline (``window >= 2``; the default 4 gives 0.4 m).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from scipy.spatial import cKDTree

from .errors import ConfigError
from .geometry import transform_points

ICP_METHODS = ("generalized", "point_to_plane", "point_to_point")


@dataclass(frozen=True)
class DynamicConfig:
    """Settings of :func:`moving_points` (units in brackets; see the module docstring).

    Attributes
    ----------
    min_range, max_range : scan points considered, distance from the sensor [m]; the others are
        never moving (and do not take part in clustering or registration).
    ground_threshold : RANSAC inlier distance of the ground plane [m].
    ground_band : points less than this above the ground plane (or below it) are ground [m].
    voxel_size : voxel edge of the downsampled copy that is clustered and registered [m].
    cluster_eps : DBSCAN neighbourhood radius [m].
    cluster_min_points : DBSCAN core-point count [voxels].
    min_cluster_voxels, min_cluster_points : smaller clusters are never moving [voxels, scan points].
    max_extent : clusters whose horizontal bounding box is longer than this are never moving
        (buildings, walls) [m].
    window : k, each cluster of scan t is registered against scans t-k .. t+k [frames].
    icp_method : ``"generalized"`` (open3d generalized ICP, plane-to-plane with 20-NN covariances),
        ``"point_to_plane"`` or ``"point_to_point"``.
    icp_max_distance : ICP correspondence distance [m].
    icp_iterations : ICP iterations.
    icp_max_points : a cluster is registered with at most this many of its points (evenly strided),
        against at most 4 times as many of the other scan's.
    fit_distance : a cluster voxel fits when it lies this close to the other scan after alignment [m].
    min_fitness : share of the cluster that must fit for a registration to count [0..1].
    min_speed : a neighbour votes moving when the centroid moved more than ``min_speed * |dt|`` ... [m/s]
    min_displacement : ... and more than this [m].
    min_votes : neighbours that must vote moving [count].
    propagate_frames : steps of spreading ``moving`` to the same object in adjacent scans [frames].
    propagate_distance : a voxel of an adjacent scan belongs to a moving cluster within this [m].
    propagate_overlap : share of a cluster's voxels that must do so [0..1].
    frame_rate_hz : scan rate when no timestamps are given [Hz].
    """

    min_range: float = 2.5
    max_range: float = 80.0
    ground_threshold: float = 0.1
    ground_band: float = 0.25
    voxel_size: float = 0.15
    cluster_eps: float = 0.45
    cluster_min_points: int = 3
    min_cluster_voxels: int = 15
    min_cluster_points: int = 50
    max_extent: float = 20.0
    window: int = 4
    icp_method: str = "generalized"
    icp_max_distance: float = 1.0
    icp_iterations: int = 30
    icp_max_points: int = 2000
    fit_distance: float = 0.2
    min_fitness: float = 0.6
    min_speed: float = 0.5
    min_displacement: float = 0.2
    min_votes: int = 1
    propagate_frames: int = 2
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
        positive = ("max_range", "ground_threshold", "voxel_size", "cluster_eps", "max_extent",
                    "icp_max_distance", "fit_distance", "propagate_distance", "frame_rate_hz")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ConfigError(f"DynamicConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("min_range", "ground_band", "min_speed", "min_displacement"):
            if getattr(self, name) < 0:
                raise ConfigError(f"DynamicConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.min_range >= self.max_range:
            raise ConfigError(f"DynamicConfig needs min_range < max_range, got {self.min_range} >= {self.max_range}")
        for name in ("min_fitness", "propagate_overlap"):
            if not 0 < getattr(self, name) <= 1:
                raise ConfigError(f"DynamicConfig.{name} must be in (0, 1], got {getattr(self, name)}")
        for name, low in (("cluster_min_points", 1), ("min_cluster_voxels", 1), ("min_cluster_points", 1), ("window", 1),
                          ("icp_iterations", 1), ("icp_max_points", 10), ("min_votes", 1), ("propagate_frames", 0)):
            v = getattr(self, name)
            if int(v) != v or v < low:
                raise ConfigError(f"DynamicConfig.{name} must be an integer >= {low}, got {v}")
        if self.min_votes > 2 * self.window:
            raise ConfigError(f"DynamicConfig.min_votes ({self.min_votes}) exceeds the 2 * window = "
                              f"{2 * self.window} neighbours a scan has")


@dataclass(frozen=True)
class ScanSegments:
    """One scan cut into ground and clusters (:func:`segment_scan`).

    Attributes
    ----------
    points : (P, 3) world positions of the scan's non-ground points in range [m].
    point_index : (P,) their rows in the scan.
    point_cluster : (P,) their cluster, -1 for DBSCAN noise.
    voxels : (V, 3) world centroids of the non-ground voxels [m] (what DBSCAN clustered).
    voxel_cluster : (V,) cluster of each voxel, -1 for noise.
    n_clusters : number of clusters.
    """

    points: np.ndarray
    point_index: np.ndarray
    point_cluster: np.ndarray
    voxels: np.ndarray
    voxel_cluster: np.ndarray
    n_clusters: int

    def cluster_labels(self, n_points: int, cluster_flags: np.ndarray) -> np.ndarray:
        """(n_points,) bool per scan point: on a cluster whose flag (C,) is set."""
        out = np.zeros(n_points, dtype=bool)
        ok = self.point_cluster >= 0
        out[self.point_index[ok]] = np.asarray(cluster_flags, dtype=bool)[self.point_cluster[ok]]
        return out


def _ground_mask(xyz: np.ndarray, config: DynamicConfig) -> np.ndarray:
    """(M,) bool: points less than ``ground_band`` above the most horizontal RANSAC plane (LiDAR frame)."""
    import open3d as o3d

    if len(xyz) < 50:
        return np.zeros(len(xyz), dtype=bool)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    sample = pcd.voxel_down_sample(max(config.voxel_size, 0.2))
    rest = sample
    for _ in range(3):  # the largest plane may be a wall: take the first near-horizontal one
        if len(rest.points) < 50:
            break
        o3d.utility.random.seed(0)  # reproducible RANSAC
        plane, inliers = rest.segment_plane(config.ground_threshold, 3, 200)
        a, b, c, d = plane
        norm = math.sqrt(a * a + b * b + c * c)
        if abs(c) / norm > math.cos(math.radians(20.0)):
            n = np.array([a, b, c]) / norm * math.copysign(1.0, c)
            d = d / norm * math.copysign(1.0, c)
            return xyz @ n + d < config.ground_band
        rest = rest.select_by_index(inliers, invert=True)
    # no horizontal plane: the lowest points
    return xyz[:, 2] < np.percentile(xyz[:, 2], 5) + config.ground_band


def _voxelise(p: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (V, 3) of the occupied voxels and the voxel (M,) of each point."""
    keys = np.floor(p / size).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    centroids = np.stack([np.bincount(inverse, weights=p[:, j]) for j in range(3)], axis=1) / counts[:, None]
    return centroids, inverse


def segment_scan(scan: np.ndarray, T_world_lidar: np.ndarray, config: DynamicConfig) -> ScanSegments:
    """Ground removal, voxelisation and DBSCAN clustering of one scan (see the module docstring).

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
    idx = idx[~_ground_mask(xyz[idx], config)]
    if len(idx) == 0:
        empty = np.zeros((0, 3))
        none = np.zeros(0, dtype=np.int64)
        return ScanSegments(empty, none, none, empty, none, 0)
    p_world = transform_points(np.asarray(T_world_lidar, dtype=float), xyz[idx])
    voxels, inverse = _voxelise(p_world, config.voxel_size)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(voxels))
    labels = np.asarray(pcd.cluster_dbscan(config.cluster_eps, int(config.cluster_min_points)), dtype=np.int64)
    n = int(labels.max()) + 1 if len(labels) else 0
    return ScanSegments(p_world, idx, labels[inverse], voxels, labels, n)


@dataclass(frozen=True)
class ClusterMotion:
    """Registration of the clusters of one scan against its neighbours (:func:`cluster_motion`).

    Attributes
    ----------
    neighbours : (K,) indices of the neighbouring scans.
    displacement : (C, K, 3) centroid displacement of each cluster towards each neighbour [m], NaN
        where not registered (cluster skipped or too few target points).
    fitness : (C, K) share of the cluster within ``fit_distance`` after alignment, NaN likewise.
    eligible : (C,) clusters that may be moving (size and extent limits).
    moving : (C,) at least ``min_votes`` neighbours vote moving.
    """

    neighbours: np.ndarray
    displacement: np.ndarray
    fitness: np.ndarray
    eligible: np.ndarray
    moving: np.ndarray


def _subsample(n: int, at_most: int) -> np.ndarray:
    """Indices of an evenly strided subset of ``range(n)`` of at most ``at_most`` elements."""
    return np.arange(n) if n <= at_most else np.linspace(0, n - 1, at_most).round().astype(np.int64)


@dataclass(frozen=True)
class ScanIndex:
    """Look-up structures of one scan's ``points`` for registration (:func:`index_scan`)."""

    tree: cKDTree | None
    covariances: np.ndarray | None  # (P, 3, 3) k-NN covariances (generalized ICP), m^2


def index_scan(seg: ScanSegments, config: DynamicConfig) -> ScanIndex:
    """KD-tree (and, for generalized ICP, the 20-NN covariances) of a scan's non-ground points."""
    import open3d as o3d

    if len(seg.points) == 0:
        return ScanIndex(None, None)
    cov = None
    if config.icp_method == "generalized":
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(seg.points))
        pcd.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(20))
        cov = np.asarray(pcd.covariances)
    return ScanIndex(cKDTree(seg.points), cov)


def _cloud(points: np.ndarray, covariances: np.ndarray | None, config: DynamicConfig):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if covariances is not None:
        pcd.covariances = o3d.utility.Matrix3dVector(covariances)
    elif config.icp_method == "point_to_plane":
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(3 * config.voxel_size, 20))
    return pcd


def cluster_motion(t: int, segments: list[ScanSegments], times: np.ndarray, config: DynamicConfig,
                   indexes: list[ScanIndex] | None = None) -> ClusterMotion:
    """Register every eligible cluster of scan ``t`` against scans ``t-k .. t+k`` (world frame).

    ``indexes``: :func:`index_scan` of every scan (built here when not given).
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    seg = segments[t]
    n = len(segments)
    nb = np.array([s for s in range(t - config.window, t + config.window + 1) if 0 <= s < n and s != t], dtype=np.int64)
    C = seg.n_clusters
    disp = np.full((C, len(nb), 3), np.nan)
    fit = np.full((C, len(nb)), np.nan)
    eligible = np.zeros(C, dtype=bool)
    if C == 0:
        return ClusterMotion(nb, disp, fit, eligible, eligible.copy())
    if indexes is None:
        indexes = [index_scan(sg, config) for sg in segments]
    n_voxels = np.bincount(seg.voxel_cluster[seg.voxel_cluster >= 0], minlength=C)
    order = np.argsort(seg.point_cluster, kind="stable")
    bounds = np.searchsorted(seg.point_cluster[order], np.arange(C + 1))
    criteria = reg.ICPConvergenceCriteria(1e-7, 1e-7, int(config.icp_iterations))
    if config.icp_method == "generalized":
        estimator = reg.TransformationEstimationForGeneralizedICP()
        register = reg.registration_generalized_icp
    else:
        estimator = (reg.TransformationEstimationPointToPlane() if config.icp_method == "point_to_plane"
                     else reg.TransformationEstimationPointToPoint())
        register = reg.registration_icp
    reach = config.icp_max_distance + config.voxel_size
    dt_nb = times[nb] - times[t]
    own_cov = indexes[t].covariances
    # outward from t on each side, each registration starting from the previous one's result
    # (not extrapolated to constant velocity: that pushes static surfaces along their own
    # degenerate directions)
    chains = [np.flatnonzero(nb < t)[::-1], np.flatnonzero(nb > t)]
    for c in range(C):
        members = order[bounds[c]:bounds[c + 1]]
        if n_voxels[c] < config.min_cluster_voxels or len(members) < config.min_cluster_points:
            continue
        members = members[_subsample(len(members), config.icp_max_points)]
        pts = seg.points[members]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        if np.max(hi[:2] - lo[:2]) > config.max_extent:
            continue
        eligible[c] = True
        centroid = pts.mean(axis=0)
        source = _cloud(pts, None if own_cov is None else own_cov[members], config)
        radius = 0.5 * float(np.linalg.norm(hi - lo)) + reach
        for chain in chains:
            prev_d = np.zeros(3)
            for j in chain:
                index = indexes[nb[j]]
                fit[c, j] = 0.0
                if index.tree is None:
                    continue
                near = np.asarray(index.tree.query_ball_point(centroid + prev_d, radius), dtype=np.int64)
                if len(near):
                    tp = segments[nb[j]].points[near]
                    near = near[np.all((tp >= lo + prev_d - reach) & (tp <= hi + prev_d + reach), axis=1)]
                if len(near) < config.min_cluster_points:
                    continue
                near = near[_subsample(len(near), 4 * config.icp_max_points)]
                target = _cloud(segments[nb[j]].points[near],
                                None if index.covariances is None else index.covariances[near], config)
                init = np.eye(4)
                init[:3, 3] = prev_d
                result = register(source, target, config.icp_max_distance, init, estimator, criteria)
                T = np.asarray(result.transformation)
                if not np.all(np.isfinite(T)):
                    continue
                d = T[:3, :3] @ centroid + T[:3, 3] - centroid
                disp[c, j] = d
                fit[c, j] = reg.evaluate_registration(source, target, config.fit_distance, T).fitness
                if fit[c, j] >= config.min_fitness:
                    prev_d = d
    threshold = np.maximum(config.min_displacement, config.min_speed * np.abs(dt_nb))
    with np.errstate(invalid="ignore"):
        # horizontal only: vehicles do not move vertically, and a static object's apparent vertical
        # shift (rings falling at other heights as the range changes) is up to half a ring spacing
        votes = (fit >= config.min_fitness) & (np.linalg.norm(disp[:, :, :2], axis=2) > threshold[None, :])
    moving = eligible & (votes.sum(axis=1) >= config.min_votes)
    return ClusterMotion(nb, disp, fit, eligible, moving)


def _propagate(segments: list[ScanSegments], moving: list[np.ndarray], eligible: list[np.ndarray],
               config: DynamicConfig) -> list[np.ndarray]:
    """Spread ``moving`` to overlapping eligible clusters of adjacent scans, ``propagate_frames`` times."""
    moving = [m.copy() for m in moving]
    for _ in range(int(config.propagate_frames)):
        new = [m.copy() for m in moving]
        for t, seg in enumerate(segments):
            if not np.any(moving[t]):
                continue
            src = seg.voxels[(seg.voxel_cluster >= 0) & moving[t][np.maximum(seg.voxel_cluster, 0)]]
            tree = cKDTree(src)
            for s in (t - 1, t + 1):
                if not 0 <= s < len(segments) or segments[s].n_clusters == 0:
                    continue
                other = segments[s]
                lab = other.voxel_cluster
                ok = lab >= 0
                d, _ = tree.query(other.voxels[ok], distance_upper_bound=config.propagate_distance)
                near = np.bincount(lab[ok], weights=np.isfinite(d), minlength=other.n_clusters)
                size = np.bincount(lab[ok], minlength=other.n_clusters)
                new[s] |= eligible[s] & (near >= config.propagate_overlap * np.maximum(size, 1))
        if all(np.array_equal(a, b) for a, b in zip(new, moving)):
            break
        moving = new
    return moving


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
    N arrays (M_t,) bool, True on moving clusters (never for ground points or points outside
    ``[min_range, max_range]``).
    """
    T_world_lidar = np.asarray(T_world_lidar, dtype=float)
    n = len(scans)
    if T_world_lidar.shape != (n, 4, 4):
        raise ConfigError(f"T_world_lidar has shape {T_world_lidar.shape}, expected ({n}, 4, 4)")
    times = np.arange(n) / config.frame_rate_hz if times is None else np.asarray(times, dtype=float)
    if times.shape != (n,):
        raise ConfigError(f"times has shape {times.shape}, expected ({n},)")
    segments = [segment_scan(s, T, config) for s, T in zip(scans, T_world_lidar)]
    return labels_from_segments(segments, [len(sc) for sc in scans], times, config)


def labels_from_segments(segments: list[ScanSegments], n_points: list[int], times: np.ndarray,
                         config: DynamicConfig, motions: list[ClusterMotion] | None = None) -> list[np.ndarray]:
    """Steps 2 and 3 of :func:`moving_points` on segmented scans: per-point moving masks (M_t,)."""
    if motions is None:
        indexes = [index_scan(sg, config) for sg in segments]
        motions = [cluster_motion(t, segments, times, config, indexes) for t in range(len(segments))]
    moving = _propagate(segments, [m.moving for m in motions], [m.eligible for m in motions], config)
    return [seg.cluster_labels(m, mov) for seg, m, mov in zip(segments, n_points, moving)]
