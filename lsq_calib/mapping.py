"""Accumulating LiDAR scans into a world-frame map (the geometric foundation of the proxy)."""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .geometry import transform_points


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Voxel-grid downsample (open3d: centroid per occupied voxel); (N, 3) -> (M, 3), metres."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=float)))
    return np.asarray(pcd.voxel_down_sample(float(voxel_size)).points)


def accumulate_scans(
    scans: Iterable[np.ndarray],
    T_world_lidar: np.ndarray,
    voxel_size: float | None = None,
    min_range: float = 2.5,
    max_range: float = 80.0,
) -> np.ndarray:
    """World-frame map ``P_global = U_t T_world_lidar[t] P_t``.

    Parameters
    ----------
    scans : per-frame (M_t, >=3) points in the LiDAR frame, metres.
    T_world_lidar : (N, 4, 4) LiDAR poses, one per scan.
    voxel_size : if given, downsample each scan and the union to this voxel size (m).
    min_range, max_range : keep points whose range from the sensor lies in between (m); the
        lower bound removes returns from the ego vehicle.

    Returns
    -------
    (K, 3) world points, metres.
    """
    chunks = []
    for scan, T in zip(scans, T_world_lidar):
        xyz = np.asarray(scan, dtype=float)[:, :3]
        r = np.linalg.norm(xyz, axis=1)
        xyz = xyz[(r > min_range) & (r < max_range)]
        if voxel_size:
            xyz = voxel_downsample(xyz, voxel_size)
        chunks.append(transform_points(T, xyz))
    world = np.concatenate(chunks, axis=0) if chunks else np.zeros((0, 3))
    if voxel_size and len(world):
        world = voxel_downsample(world, voxel_size)
    return world


def surface_thickness(points: np.ndarray, neighbours: int = 16) -> float:
    """Median local thickness of a map (m): ``sqrt`` of the smallest eigenvalue of each point's
    k-nearest-neighbour covariance, the spread across the surface through the point.

    A map of noise-free returns under exact poses is a few micrometres thick; one scan of a real
    LiDAR (HDL-64E on the KITTI sample) already about 2 cm; blur from pose errors adds to it.

    Parameters
    ----------
    points : (K, 3) map points (e.g. voxel centroids), m.
    neighbours : k of the neighbourhoods.
    """
    import open3d as o3d

    points = np.asarray(points, dtype=float)
    if len(points) <= neighbours:
        return float("nan")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(knn=int(neighbours)))
    smallest = np.linalg.eigvalsh(np.asarray(pcd.covariances))[:, 0]
    return float(np.median(np.sqrt(np.clip(smallest, 0.0, None))))
