"""Moving-point removal: the free-space test, the moving-cluster detector and their union (issue 16).

On the synthetic presets with moving objects (``traffic``: ego 0.08 m/frame, a 10 m truck
alongside at ~1 m/s that stops and starts, a car ahead at 2.5 m/s, a crossing car; ``dynamic``:
ego 0.8 m/frame, cars at 10 m/s) every scan point within the proxy's range cut (``min_range <
r < max_range``) is compared with the per-point ground-truth labels
(:func:`lsq_calib.datasets.synthetic.load_dynamic_labels`):

* ``free-space``: :func:`lsq_calib.proxy.dynamic_mask` of the scan's points against all scans
  (what the proxy removes today, evaluated per scan point as ``/tmp/exp16/dyn_pr.py`` does);
* ``clusters``: :func:`lsq_calib.dynamic.moving_points` (``DynamicConfig()`` defaults);
* ``union``: either.

Prints precision, recall, false positives and the median time per scan (clusters: segmentation,
indexing, registration and the propagation's share; free-space: one scan's points against all
scans), and how many dynamic points fall inside ``min_range`` (dropped by the range cut anyway).

On the real KITTI sample (no labels; poses from the odometry cache) it prints how many points
the detector calls moving and writes ``docs/dynamic_points_kitti.png``: frame 0's image with its
scan projected by the ground-truth extrinsic, moving points red, static ones cyan.

Run: ``.venv/bin/python benchmarks/dynamic_removal.py [--presets traffic dynamic] [--kitti ROOT]
[--odometry-cache PATH] [--picture PATH] [--skip-kitti]``
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np

from lsq_calib.dynamic import DynamicConfig, cluster_motion, index_scan, labels_from_segments, segment_scan
from lsq_calib.geometry import transform_points
from lsq_calib.proxy import ProxyConfig, dynamic_mask

DEFAULT_KITTI = os.environ.get("LSQ_CALIB_KITTI_SAMPLE", "/work/shared/data/kitti_raw_2011_09_26_0060")
DEFAULT_CACHE = "/tmp/bench_before/odometry/kitti_kitti_raw_2011_09_26_0060_00.npz"
DEFAULT_PICTURE = str(Path(__file__).resolve().parents[1] / "docs" / "dynamic_points_kitti.png")


def detect(scans: list[np.ndarray], T_world_lidar: np.ndarray, times: np.ndarray,
           config: DynamicConfig) -> tuple[list[np.ndarray], list[float]]:
    """:func:`lsq_calib.dynamic.moving_points` step by step, timed: (masks, seconds per scan)."""
    per_scan = np.zeros(len(scans))
    segments = []
    for i, (scan, T) in enumerate(zip(scans, T_world_lidar)):
        t0 = time.perf_counter()
        segments.append(segment_scan(scan, T, config))
        per_scan[i] += time.perf_counter() - t0
    indexes = []
    for i, seg in enumerate(segments):
        t0 = time.perf_counter()
        indexes.append(index_scan(seg, config))
        per_scan[i] += time.perf_counter() - t0
    motions = []
    for t in range(len(segments)):
        t0 = time.perf_counter()
        motions.append(cluster_motion(t, segments, times, config, indexes))
        per_scan[t] += time.perf_counter() - t0
    t0 = time.perf_counter()
    masks = labels_from_segments(segments, [len(s) for s in scans], times, config, motions)
    per_scan += (time.perf_counter() - t0) / len(scans)
    return masks, per_scan.tolist()


def free_space(scans: list[np.ndarray], T_world_lidar: np.ndarray, config: ProxyConfig) -> tuple[list[np.ndarray], list[float]]:
    """The proxy's free-space test per scan point (in range), timed per scan."""
    masks, seconds = [], []
    for i, scan in enumerate(scans):
        t0 = time.perf_counter()
        r = np.linalg.norm(scan[:, :3], axis=1)
        keep = (r > config.min_range) & (r < config.max_range)
        mask = np.zeros(len(scan), dtype=bool)
        mask[keep] = dynamic_mask(transform_points(T_world_lidar[i], scan[keep, :3].astype(float)), scans,
                                  T_world_lidar, config)[0]
        masks.append(mask)
        seconds.append(time.perf_counter() - t0)
    return masks, seconds


def scores(pred: list[np.ndarray], truth: list[np.ndarray], keep: list[np.ndarray]) -> tuple[float, float, int, int, int]:
    tp = fp = fn = 0
    for p, g, k in zip(pred, truth, keep):
        p, g = p[k], g[k]
        tp += int((p & g).sum())
        fp += int((p & ~g).sum())
        fn += int((~p & g).sum())
    return tp / max(tp + fp, 1), tp / max(tp + fn, 1), tp, fp, fn


def synthetic_table(presets: list[str]) -> None:
    from lsq_calib.datasets.synthetic import PRESETS, load_dynamic_labels, load_synthetic

    proxy_config = ProxyConfig()
    config = DynamicConfig(min_range=proxy_config.min_range, max_range=proxy_config.max_range)
    rows = []
    for preset in presets:
        seq = load_synthetic(PRESETS[preset])
        scans = [seq.scan(i) for i in range(len(seq))]
        T = seq.T_world_lidar
        times = np.asarray(seq.timestamps, dtype=float) - float(seq.timestamps[0])
        truth = [load_dynamic_labels(seq, i) for i in range(len(seq))]
        ranges = [np.linalg.norm(s[:, :3], axis=1) for s in scans]
        keep = [(r > proxy_config.min_range) & (r < proxy_config.max_range) for r in ranges]
        inside = sum(int((g & (r <= proxy_config.min_range)).sum()) for g, r in zip(truth, ranges))
        n_dyn = sum(int(g[k].sum()) for g, k in zip(truth, keep))
        n_static = sum(int((~g[k]).sum()) for g, k in zip(truth, keep))
        print(f"{preset}: {len(seq)} scans, {n_dyn} dynamic and {n_static} static points in range; "
              f"{inside} dynamic points inside min_range {proxy_config.min_range} m (dropped by the range cut)",
              flush=True)
        fs, fs_s = free_space(scans, T, proxy_config)
        cl, cl_s = detect(scans, T, times, config)
        union = [a | b for a, b in zip(fs, cl)]
        for name, pred, secs in (("free-space", fs, fs_s), ("clusters", cl, cl_s),
                                 ("union", union, [a + b for a, b in zip(fs_s, cl_s)])):
            rows.append((preset, name, *scores(pred, truth, keep), statistics.median(secs)))
    print()
    print(f"{'preset':8s} {'method':11s} {'precision':>9s} {'recall':>7s} {'TP':>8s} {'FP':>7s} {'FN':>7s} {'s/scan':>7s}")
    for preset, name, p, r, tp, fp, fn, s in rows:
        print(f"{preset:8s} {name:11s} {p:9.3f} {r:7.3f} {tp:8d} {fp:7d} {fn:7d} {s:7.2f}")


def draw(image: np.ndarray, uv: np.ndarray, colour: tuple[int, int, int], radius: int) -> None:
    """Paint discs of ``radius`` px at ``uv`` (in place)."""
    h, w = image.shape[:2]
    du, dv = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    disc = du * du + dv * dv <= radius * radius
    u = (np.rint(uv[:, 0]).astype(np.int64)[:, None] + du[disc][None, :]).ravel()
    v = (np.rint(uv[:, 1]).astype(np.int64)[:, None] + dv[disc][None, :]).ravel()
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    image[v[ok], u[ok]] = colour


def kitti(root: Path, cache: Path, picture: Path) -> None:
    from lsq_calib.app import open_sequence
    from lsq_calib.odometry import OdometryConfig, cached_lidar_poses
    from lsq_calib.viz import label_image, save_png

    seq = open_sequence("kitti", root=root, seq="00")
    odo = cached_lidar_poses(seq, cache, OdometryConfig())
    seq = seq.with_poses(odo.T_world_lidar, "odometry")
    scans = [seq.scan(i) for i in range(len(seq))]
    times = np.asarray(seq.timestamps, dtype=float) - float(seq.timestamps[0])
    proxy_config = ProxyConfig()
    config = DynamicConfig(min_range=proxy_config.min_range, max_range=proxy_config.max_range)
    masks, secs = detect(scans, seq.T_world_lidar, times, config)
    n_range = sum(int(((np.linalg.norm(s[:, :3], axis=1) > config.min_range)
                       & (np.linalg.norm(s[:, :3], axis=1) < config.max_range)).sum()) for s in scans)
    n_moving = sum(int(m.sum()) for m in masks)
    print(f"\nKITTI {root.name}: {len(scans)} scans, {n_range} points in range, {n_moving} called moving "
          f"({100.0 * n_moving / max(n_range, 1):.1f} %), median {statistics.median(secs):.2f} s/scan")
    print("  per scan:", " ".join(str(int(m.sum())) for m in masks))

    image = np.array(seq.image(0), dtype=np.uint8, copy=True)
    p_cam = transform_points(seq.T_cam_lidar_gt, scans[0][:, :3].astype(float))
    visible, uv, _ = seq.camera.visible(p_cam)
    idx = np.flatnonzero(visible)
    moving = masks[0][idx]
    draw(image, uv[~moving], (0, 255, 255), 1)
    draw(image, uv[moving], (255, 0, 0), 2)
    text = (f"KITTI frame 0, scan by the ground-truth extrinsic: red = moving clusters "
            f"({int(moving.sum())} of {len(idx)} points in view), cyan = static")
    print(f"  frame 0: {int(moving.sum())} of {len(idx)} points in the image called moving; picture {save_png(picture, label_image(image, text))}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="*", default=["traffic", "dynamic"])
    ap.add_argument("--kitti", default=DEFAULT_KITTI, help="the KITTI sample (holds sequences/00)")
    ap.add_argument("--odometry-cache", default=DEFAULT_CACHE)
    ap.add_argument("--picture", default=DEFAULT_PICTURE)
    ap.add_argument("--skip-kitti", action="store_true")
    args = ap.parse_args()
    print(f"load average at start (2-core machine shared with other jobs): {os.getloadavg()}")
    if args.presets:
        synthetic_table(args.presets)
    if not args.skip_kitti:
        kitti(Path(args.kitti), Path(args.odometry_cache), Path(args.picture))


if __name__ == "__main__":
    main()
