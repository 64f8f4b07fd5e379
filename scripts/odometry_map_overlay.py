#!/usr/bin/env python
"""Check LiDAR odometry on real data by eye: project the accumulated map into frame 0's image.

Runs :func:`lsq_calib.odometry.cached_lidar_poses` on a KITTI-odometry-layout sequence (default:
the shared 30-frame sample), accumulates the scans into a world map with the estimated poses,
optionally keeps only voxels seen in several scans (moving cars leave trails seen by few),
and projects the map into the image of frame 0 with the ground-truth extrinsic from
``calib.txt`` (``T_cam2_velo = [I | inv(K2) P2[:, 3]] @ Tr``), z-buffered and coloured by depth.
With good poses the map looks like a denser single scan: edges of the bridge, poles and signs
stay sharp. Bad poses double or smear them.

Writes, under ``--out``:

* ``odometry_map_frame0.png``: the accumulated (static) map with the estimated poses;
* ``odometry_single_scan_frame0.png``: scan 0 alone, the reference for sharpness;
* ``odometry_map_no_motion_frame0.png``: the same map with every pose the identity, which shows
  what missing or wrong poses look like;
* ``odometry_crops_frame0.png``: enlarged crops of the three, stacked for comparison;
* ``odometry_map_bev.png``: a top view of the non-ground map (poles should be dots, walls lines);
* the odometry cache ``odometry_poses.npz`` and the effective ``odometry_config.json``.

Prints per-frame fitness and inlier RMSE, their median and max, the path length and the time
per frame.

Usage::

    .venv/bin/python scripts/odometry_map_overlay.py [--sample DIR] [--out DIR] [--frames N]
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lsq_calib.camera import Camera  # noqa: E402
from lsq_calib.datasets.kitti import load_kitti_odometry  # noqa: E402
from lsq_calib.errors import LsqCalibError  # noqa: E402
from lsq_calib.geometry import se3_inverse, transform_points  # noqa: E402
from lsq_calib.mapping import accumulate_scans  # noqa: E402
from lsq_calib.odometry import OdometryConfig, OdometryResult, cached_lidar_poses, estimate_lidar_poses  # noqa: E402

DEFAULT_SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_raw_2011_09_26_0060"


def static_points(
    scans: list[np.ndarray], T_world_lidar: np.ndarray, p_world: np.ndarray, voxel_size: float, min_scans: int
) -> np.ndarray:
    """Points of ``p_world`` (K, 3) whose ``voxel_size`` voxel is hit by at least ``min_scans`` scans."""
    keys_per_scan = []
    for scan, T in zip(scans, T_world_lidar):
        xyz = scan[:, :3].astype(float)
        r = np.linalg.norm(xyz, axis=1)
        xyz = xyz[(r > 2.5) & (r < 80.0)]
        keys_per_scan.append(np.unique(np.floor(transform_points(T, xyz) / voxel_size).astype(np.int64), axis=0))
    keys, counts = np.unique(np.concatenate(keys_per_scan), axis=0, return_counts=True)
    static = keys[counts >= min_scans]
    map_keys = np.floor(p_world / voxel_size).astype(np.int64)
    # Row membership via a structured view of the int64 triples.
    as_rows = lambda a: np.ascontiguousarray(a).view([("x", np.int64), ("y", np.int64), ("z", np.int64)]).ravel()
    return p_world[np.isin(as_rows(map_keys), as_rows(static))]


def free_space_votes(
    scans: list[np.ndarray],
    T_world_lidar: np.ndarray,
    p_world: np.ndarray,
    margin: float = 0.5,
    relative_margin: float = 0.03,
    azimuth_bins: int = 2048,
    elevation_step_deg: float = 0.42,
) -> np.ndarray:
    """(K,) number of scans whose rays pass through each map point (K, 3): evidence of motion.

    Every scan becomes a spherical range image (nearest return per azimuth x elevation cell;
    the cells match the HDL-64E beam spacing). A map point votes "free" for a scan when that
    scan measured, in the point's cell, a return clearly behind it: the laser went through the
    place where the point was, so it was a moving object there. Taking the nearest return per
    cell keeps the test conservative at object edges.
    """
    votes = np.zeros(len(p_world), dtype=np.int32)
    el_min = np.radians(-26.0)
    n_el = int(np.ceil(np.radians(30.0) / np.radians(elevation_step_deg)))

    def cells(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r = np.linalg.norm(p, axis=1)
        az = np.arctan2(p[:, 1], p[:, 0])
        el = np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1, 1))
        ai = (np.floor((az + np.pi) / (2 * np.pi) * azimuth_bins).astype(np.int64)) % azimuth_bins
        ei = np.floor((el - el_min) / np.radians(elevation_step_deg)).astype(np.int64)
        return r, ai, ei

    for scan, T in zip(scans, T_world_lidar):
        xyz = scan[:, :3].astype(float)
        r, ai, ei = cells(xyz)
        ok = (r > 2.5) & (ei >= 0) & (ei < n_el)
        image = np.full(n_el * azimuth_bins, np.inf)
        np.minimum.at(image, ei[ok] * azimuth_bins + ai[ok], r[ok])
        rq, aq, eq = cells(transform_points(se3_inverse(T), p_world))
        inside = (eq >= 0) & (eq < n_el)
        measured = np.full(len(p_world), np.inf)
        measured[inside] = image[eq[inside] * azimuth_bins + aq[inside]]
        seen = np.isfinite(measured)
        votes[seen] += rq[seen] < measured[seen] * (1.0 - relative_margin) - margin
    return votes


def ground_mask(p_world: np.ndarray, distance: float = 0.2) -> np.ndarray:
    """(K,) bool: points of the dominant plane (RANSAC, open3d), taken as the road surface.

    The road never moves, and grazing rays make the free-space test unreliable on it.
    """
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p_world))
    _, inliers = pcd.segment_plane(distance_threshold=distance, ransac_n=3, num_iterations=500)
    mask = np.zeros(len(p_world), dtype=bool)
    mask[np.asarray(inliers, dtype=np.int64)] = True
    return mask


def render_depth_overlay(
    image_rgb: np.ndarray, camera: Camera, p_cam: np.ndarray, splat: int = 2, max_depth: float = 50.0
) -> np.ndarray:
    """Points (N, 3) in the camera frame drawn on a dimmed image, nearest point per pixel, coloured by depth.

    Each point covers a ``splat x splat`` pixel square; the z-buffer keeps the nearest point of
    every pixel. Colour: jet on log depth from 2 m (red) to ``max_depth`` (blue).
    """
    import cv2

    _, uv, depth = camera.visible(p_cam, min_depth=0.5)
    pix = np.round(uv).astype(np.int64)
    offsets = np.array([(du, dv) for du in range(splat) for dv in range(splat)]) - (splat - 1) // 2
    pix = (pix[:, None, :] + offsets[None]).reshape(-1, 2)
    depth = np.repeat(depth, len(offsets))
    ok = (pix[:, 0] >= 0) & (pix[:, 0] < camera.width) & (pix[:, 1] >= 0) & (pix[:, 1] < camera.height)
    pix, depth = pix[ok], depth[ok]
    flat = pix[:, 1] * camera.width + pix[:, 0]
    order = np.lexsort((depth, flat))
    flat, depth = flat[order], depth[order]
    first = np.unique(flat, return_index=True)[1]  # nearest point of each pixel
    flat, depth = flat[first], depth[first]
    t = np.clip(np.log(depth / 2.0) / np.log(max_depth / 2.0), 0.0, 1.0)
    colours = cv2.applyColorMap((255 * (1.0 - t)).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)
    out = (0.45 * image_rgb).astype(np.uint8).reshape(-1, 3)
    out[flat] = colours[:, ::-1]  # BGR -> RGB
    return out.reshape(image_rgb.shape)


def render_bird_eye(p_world: np.ndarray, T_world_lidar: np.ndarray, extent: float = 40.0, resolution: float = 0.05) -> np.ndarray:
    """Top view (x forward up, y left to the left) of the non-ground map around the path, (H, W, 3) RGB.

    Each pixel shows the highest point above it, coloured by height; the trajectory is drawn
    in white. Doubled walls or poles here mean inconsistent poses.
    """
    import cv2

    centre = T_world_lidar[:, :3, 3].mean(axis=0)
    q = p_world - centre
    keep = (np.abs(q[:, 0]) < extent) & (np.abs(q[:, 1]) < extent) & (q[:, 2] > -1.3) & (q[:, 2] < 3.0)
    q = q[keep]
    n = int(2 * extent / resolution)
    row = ((extent - q[:, 0]) / resolution).astype(np.int64).clip(0, n - 1)
    col = ((extent - q[:, 1]) / resolution).astype(np.int64).clip(0, n - 1)
    height = np.full(n * n, -np.inf)
    np.maximum.at(height, row * n + col, q[:, 2])
    seen = np.isfinite(height)
    t = np.zeros(n * n)
    t[seen] = np.clip((height[seen] + 1.3) / 4.3, 0, 1)
    out = cv2.applyColorMap((255 * t).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS).reshape(-1, 3)[:, ::-1].copy()
    out[~seen] = 0
    out = out.reshape(n, n, 3)
    path = T_world_lidar[:, :3, 3] - centre
    for x, y in path[:, :2]:
        cv2.circle(out, (int((extent - y) / resolution), int((extent - x) / resolution)), 2, (255, 255, 255), -1)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sample", type=Path, default=Path(os.environ.get("LSQ_CALIB_KITTI_SAMPLE", DEFAULT_SAMPLE)))
    parser.add_argument("--out", type=Path, default=Path("out"))
    parser.add_argument("--frames", type=int, default=None, help="use the first N frames (default all)")
    parser.add_argument("--map-voxel", type=float, default=0.05, help="voxel size of the drawn map (m)")
    parser.add_argument("--static-voxel", type=float, default=0.3, help="voxel size of the seen-by-k-scans test (m)")
    parser.add_argument("--min-scans", type=int, default=3, help="keep map voxels seen in at least this many scans (1: all)")
    parser.add_argument("--free-votes", type=int, default=2, help="drop non-ground points seen through by this many scans (0: off)")
    parser.add_argument("--no-cache", action="store_true", help="always recompute the odometry")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    try:
        seq = load_kitti_odometry(args.sample, 0, camera="cam2", frames=slice(0, args.frames))
        if seq.has_poses:
            logging.info("%s has poses (%s); ignoring them: this script checks the odometry", seq.name, seq.pose_source)
        config = OdometryConfig()
        args.out.mkdir(parents=True, exist_ok=True)
        tic = time.perf_counter()
        if args.no_cache:
            result: OdometryResult = estimate_lidar_poses([seq.scan(i) for i in range(len(seq))], config)
        else:
            result = cached_lidar_poses(seq, args.out / "odometry_poses.npz", config)
        wall = time.perf_counter() - tic
    except LsqCalibError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code

    print(f"{'frame':>5} {'fitness':>8} {'rmse_m':>7} {'cond':>9} {'step_m':>7} {'s':>5}")
    steps = np.r_[0.0, np.linalg.norm(np.diff(result.T_world_lidar[:, :3, 3], axis=0), axis=1)]
    for i in range(len(result)):
        print(
            f"{i:5d} {result.fitness[i]:8.3f} {result.inlier_rmse[i]:7.3f} "
            f"{result.conditioning[i]:9.2e} {steps[i]:7.3f} {result.seconds[i]:5.2f}"
        )
    print(
        f"fitness: median {np.nanmedian(result.fitness):.3f}, min {np.nanmin(result.fitness):.3f}, "
        f"max {np.nanmax(result.fitness):.3f}"
    )
    print(f"inlier RMSE: median {np.nanmedian(result.inlier_rmse):.3f} m, max {np.nanmax(result.inlier_rmse):.3f} m")
    print(f"path length: {result.path_length:.2f} m over {len(result)} frames")
    print(
        f"time per frame: mean {np.mean(result.seconds):.2f} s, median {np.median(result.seconds):.2f} s, "
        f"max {np.max(result.seconds):.2f} s (when the poses were computed); this run {wall:.1f} s incl. cache and IO"
    )
    (args.out / "odometry_config.json").write_text(json.dumps(asdict(config), indent=2) + "\n")

    scans = [seq.scan(i) for i in range(len(seq))]
    T_world_lidar = result.T_world_lidar
    p_world = accumulate_scans(scans, T_world_lidar, voxel_size=args.map_voxel)
    if args.min_scans > 1:
        n_all = len(p_world)
        p_world = static_points(scans, T_world_lidar, p_world, args.static_voxel, args.min_scans)
        print(f"static map: kept {len(p_world)} of {n_all} points (voxels seen in >= {args.min_scans} scans)")
    if args.free_votes > 0:
        n_all = len(p_world)
        votes = free_space_votes(scans, T_world_lidar, p_world)
        p_world = p_world[ground_mask(p_world) | (votes < args.free_votes)]
        print(f"free-space carving: kept {len(p_world)} of {n_all} points (seen through by < {args.free_votes} scans)")
    p_still = accumulate_scans(scans, np.tile(np.eye(4), (len(scans), 1, 1)), voxel_size=args.map_voxel)

    # T_cam_world = T_cam_lidar @ inv(T_world_lidar[0])
    T_cam_world = seq.T_cam_lidar_gt @ se3_inverse(T_world_lidar[0])
    image = seq.image(0)
    views = {
        "odometry_map_frame0.png": render_depth_overlay(image, seq.camera, transform_points(T_cam_world, p_world)),
        "odometry_single_scan_frame0.png": render_depth_overlay(
            image, seq.camera, transform_points(seq.T_cam_lidar_gt, accumulate_scans(scans[:1], T_world_lidar[:1]))
        ),
        "odometry_map_no_motion_frame0.png": render_depth_overlay(
            image, seq.camera, transform_points(seq.T_cam_lidar_gt, p_still)
        ),
    }
    import cv2

    for name, rgb in views.items():
        cv2.imwrite(str(args.out / name), rgb[:, :, ::-1])
        print(f"wrote {args.out / name}")
    bev = render_bird_eye(p_world, T_world_lidar)
    cv2.imwrite(str(args.out / "odometry_map_bev.png"), bev[:, :, ::-1])
    print(f"wrote {args.out / 'odometry_map_bev.png'} (top view, 5 cm/pixel, colour = height)")
    # Enlarged crops of the image centre (bridge, poles, signs), one row per view.
    h, w = image.shape[:2]
    crops = [cv2.resize(v[:, w // 4 : 3 * w // 4], None, fx=1.5, fy=1.5, interpolation=cv2.INTER_NEAREST) for v in views.values()]
    cv2.imwrite(str(args.out / "odometry_crops_frame0.png"), np.vstack(crops)[:, :, ::-1])
    print(f"wrote {args.out / 'odometry_crops_frame0.png'} (rows: map, single scan, map without motion)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
