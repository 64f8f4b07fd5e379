"""LiDAR odometry: our open3d scan-to-map ICP against KISS-ICP (issue 19, item 5).

Runs, on the shared real samples (and on synthetic presets, which have ground-truth poses):

* ``ours``: :func:`lsq_calib.odometry.estimate_lidar_poses` with the default
  :class:`~lsq_calib.odometry.OdometryConfig`;
* ``kiss``: KISS-ICP 1.3 (``kiss_icp.kiss_icp.KissICP``) with its defaults (max range 100 m, voxel
  1.0 m = max range / 100, adaptive threshold, 20 points per voxel), min range 2.5 m as ours, and
  no de-skew (KITTI's ``.bin`` carries no per-point times; given none, KISS-ICP leaves the scan
  as it is);
* ``kiss+deskew``: the same with per-point times derived from the azimuth by the dataset's
  :class:`~lsq_calib.datasets.base.SweepModel` (:func:`lsq_calib.deskew.sweep_fraction`). KISS-ICP
  de-skews to the time of the scan's *latest* point, so its pose is converted back to the frame's
  time (the forward azimuth, when the cameras fire) with the constant-velocity motion it used;
* ``kiss v0.5 s0.3``: KISS-ICP tuned towards our settings (see :data:`METHODS`), no de-skew;
* ``reference``: the sample's own poses (synthetic presets only), scored like the others: the
  floor of each figure.

Every method is then scored by the same code, from its poses alone, on the scans as stored
(range 2.5-80 m):

* ``path m``: distance travelled by the LiDAR origin; ``rot deg``: largest rotation of a frame
  relative to frame 0; ``acc``: RMS acceleration of the LiDAR origin the poses imply (m/s^2,
  second differences of the positions over the frame times): a car's is below a few m/s^2, so a
  large figure is pose jitter;
* ``RMSE med/max m``: per frame, the scan (0.3 m voxels) placed by its pose against the map of all
  *other* scans (0.1 m voxels) placed by theirs: nearest-neighbour (point-to-point) distances,
  inliers below 0.5 m, RMS of the inliers; median and max over frames; ``inl``: median inlier
  fraction;
* ``crisp mm``: sharpness of the map accumulated into frame 0's LiDAR frame: for 2000 points of
  each scan (0.1 m voxels) within 40 m of frame 0's origin, the 20 nearest points of the *other* scans within
  0.5 m (at least 6), a plane fitted to them (PCA), and the point's distance to that plane; the
  mean over all such points (lower is crisper). ``crisp dsk``: the same after de-skewing every
  scan with the method's own poses (:func:`lsq_calib.deskew.deskew_scan`, as
  :func:`~lsq_calib.deskew.deskewed_sequence` does), where the dataset has a sweep model;
* ``vs ref``: against reference poses, where the sample has them (the synthetic presets; the two
  real samples ship none): the error of the last frame's pose relative to frame 0 (m / deg) and
  the mean frame-to-frame error (mm / deg);
* ``vs ours``: the same two figures against our poses (how far the methods disagree);
* ``s/frame``: median wall time per frame, and the total, of the odometry itself (KISS-ICP uses
  TBB threads, open3d OpenMP: both get the machine's cores).

Run: ``.venv/bin/python benchmarks/odometry_compare.py [--kitti ROOT] [--kitti360 ROOT]
[--synthetic default traffic straight_fast] [--skip-real] [--methods ...]`` (6.2 min on the
2-core machine, with other jobs on it). Without ``kiss-icp`` installed it prints one line and exits 0.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
DEFAULT_KITTI = os.environ.get("LSQ_CALIB_KITTI_SAMPLE", str(SHARED / "kitti_raw_2011_09_26_0060"))
DEFAULT_KITTI360 = os.environ.get("LSQ_CALIB_KITTI360_SAMPLE", str(SHARED / "kitti360_excerpt"))

MIN_RANGE, MAX_RANGE = 2.5, 80.0  # scoring range filter (ours' defaults)
QUERY_VOXEL, MAP_VOXEL, INLIER_M = 0.3, 0.1, 0.5  # RMSE: scan voxel, map voxel, inlier gate
CRISP_POINTS, CRISP_K, CRISP_RADIUS, CRISP_MIN_NN, CRISP_EXTENT = 2000, 20, 0.5, 6, 40.0


@dataclass
class Run:
    method: str
    T: np.ndarray  # (N, 4, 4) T_world_lidar, frame 0 = identity
    seconds: np.ndarray  # (N,) per frame


# --------------------------------------------------------------------------- methods
def run_ours(scans: list[np.ndarray], sweep) -> Run:
    from lsq_calib.odometry import estimate_lidar_poses

    result = estimate_lidar_poses(scans)
    return Run("ours", result.T_world_lidar, result.seconds)


def run_kiss(scans: list[np.ndarray], sweep, deskew: bool = False, voxel_size: float | None = None,
             fixed_threshold: float | None = None) -> Run:
    """KISS-ICP with its defaults; ``deskew``: per-point times from ``sweep`` (azimuth);
    ``voxel_size``: the map's voxel (m; default max range / 100 = 1.0 m); ``fixed_threshold``:
    a fixed kernel scale sigma (m; correspondences up to 3 sigma) instead of the adaptive one."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    from lsq_calib.deskew import sweep_fraction
    from lsq_calib.geometry import se3_exp, se3_log

    config = KISSConfig()
    config.data.min_range = MIN_RANGE
    config.data.deskew = deskew
    config.adaptive_threshold.fixed_threshold = fixed_threshold
    # max range / 100 is what kiss_icp.config.load_config picks when the config names no voxel
    config.mapping.voxel_size = config.data.max_range / 100.0 if voxel_size is None else voxel_size
    odometry = KissICP(config)
    poses, seconds = [], []
    for scan in scans:
        tic = time.perf_counter()
        points = np.ascontiguousarray(scan[:, :3], dtype=np.float64)
        if deskew:
            stamps = sweep_fraction(points, sweep)  # revolutions from the frame's time, [-0.5, 0.5)
            delta = odometry.last_delta.copy()  # the motion KISS-ICP de-skews with
            odometry.register_frame(points, stamps)
            # KISS-ICP moves every point to the latest point's time: its pose is the LiDAR's then.
            # The frame's time (stamp 0) lies (0 - max) / (max - min) frame intervals before it.
            back = (0.0 - stamps.max()) / (stamps.max() - stamps.min())
            poses.append(odometry.last_pose @ se3_exp(back * se3_log(delta)))
        else:
            odometry.register_frame(points, np.array([]))
            poses.append(odometry.last_pose.copy())
        seconds.append(time.perf_counter() - tic)
    T = np.stack(poses)
    T = np.linalg.inv(T[0]) @ T  # frame 0 = world (already, unless de-skew moved it)
    label = ("kiss" + ("+deskew" if deskew else "")
             + ("" if voxel_size is None else f" v{voxel_size:g}")
             + ("" if fixed_threshold is None else f" s{fixed_threshold:g}"))
    return Run(label, T, np.array(seconds))


#: name -> method(scans, sweep model) -> Run. ``kiss v0.5 s0.3``: KISS-ICP tuned towards ours (0.5 m
#: voxels, a fixed kernel scale of 0.3 m: correspondences up to 0.9 m), the best of the four
#: variants tried on the synthetic presets (voxel 1.0 / 0.5 m x sigma 0.5 / 0.3 / 0.2 m).
METHODS: dict[str, Callable[..., Run]] = {
    "ours": run_ours,
    "kiss": run_kiss,
    "kiss+deskew": lambda scans, sweep: run_kiss(scans, sweep, deskew=True),
    "kiss v0.5 s0.3": lambda scans, sweep: run_kiss(scans, sweep, voxel_size=0.5, fixed_threshold=0.3),
}


# --------------------------------------------------------------------------- scoring
def _range_filter(scan: np.ndarray) -> np.ndarray:
    p = np.asarray(scan[:, :3], dtype=float)
    r = np.linalg.norm(p, axis=1)
    return p[(r > MIN_RANGE) & (r < MAX_RANGE)]


def _voxel(points: np.ndarray, size: float) -> np.ndarray:
    from lsq_calib.odometry import _downsample

    return _downsample(points, size)


def scoring_points(scans: list[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(map points, query points) of each scan (LiDAR frame): range-filtered, in 0.1 m and 0.3 m
    voxels. They do not depend on the poses: computed once per sample."""
    filtered = [_range_filter(s) for s in scans]
    return [_voxel(f, MAP_VOXEL) for f in filtered], [_voxel(f, QUERY_VOXEL) for f in filtered]


def registration_rmse(map_points: list[np.ndarray], query_points: list[np.ndarray],
                      T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rmse (N,), inlier fraction (N,)): each scan's query points against the map points of all
    the other scans, every scan placed by its pose."""
    from scipy.spatial import cKDTree

    from lsq_calib.geometry import transform_points

    maps = [cKDTree(transform_points(T[i], m)) for i, m in enumerate(map_points)]
    rmse, inliers = np.empty(len(maps)), np.empty(len(maps))
    for i, s in enumerate(query_points):
        q = transform_points(T[i], s)
        d = np.min([maps[j].query(q, distance_upper_bound=INLIER_M, workers=-1)[0]
                    for j in range(len(maps)) if j != i], axis=0)
        near = d < INLIER_M
        rmse[i] = float(np.sqrt(np.mean(d[near] ** 2))) if near.any() else np.nan
        inliers[i] = float(near.mean())
    return rmse, inliers


def crispness(map_points: list[np.ndarray], T: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """(mean distance (m) of a point to the plane fitted to its neighbours from the other scans,
    fraction of sampled points that had enough neighbours) of the map points (LiDAR frames)
    placed by the poses ``T``; see the module docstring."""
    from scipy.spatial import cKDTree

    from lsq_calib.geometry import transform_points

    rng = np.random.default_rng(seed)
    world = [transform_points(T[i], m) for i, m in enumerate(map_points)]
    trees = [cKDTree(w) for w in world]
    dist_all, n_sampled = [], 0
    for i, w in enumerate(world):
        cand = np.flatnonzero(np.linalg.norm(w, axis=1) < CRISP_EXTENT)
        q = w[rng.choice(cand, size=min(CRISP_POINTS, len(cand)), replace=False)]
        n_sampled += len(q)
        others = [j for j in range(len(world)) if j != i]
        d = np.empty((len(q), len(others) * CRISP_K))
        nb = np.empty((len(q), len(others) * CRISP_K, 3))
        for k, j in enumerate(others):
            dj, ij = trees[j].query(q, k=CRISP_K, distance_upper_bound=CRISP_RADIUS, workers=-1)
            found = np.isfinite(dj)
            d[:, k * CRISP_K:(k + 1) * CRISP_K] = dj
            nb[:, k * CRISP_K:(k + 1) * CRISP_K] = np.where(found[..., None], world[j][np.minimum(ij, len(world[j]) - 1)], 0)
        order = np.argpartition(d, CRISP_K - 1, axis=1)[:, :CRISP_K]  # the K nearest (inf: none)
        d = np.take_along_axis(d, order, axis=1)
        nb = np.take_along_axis(nb, order[..., None], axis=1)
        w8 = np.isfinite(d).astype(float)
        n = w8.sum(axis=1)
        ok = n >= CRISP_MIN_NN
        w8, nb, qq, n = w8[ok], nb[ok], q[ok], n[ok]
        mean = (w8[..., None] * nb).sum(axis=1) / n[:, None]
        c = (nb - mean[:, None, :]) * w8[..., None]
        cov = np.einsum("qki,qkj->qij", c, c) / n[:, None, None]
        normal = np.linalg.eigh(cov)[1][:, :, 0]
        dist_all.append(np.abs(np.einsum("qi,qi->q", qq - mean, normal)))
    dist = np.concatenate(dist_all)
    return float(dist.mean()), len(dist) / max(n_sampled, 1)


def pose_errors(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float, float, float]:
    """(last frame's error relative to frame 0: m, deg; mean frame-to-frame error: m, deg)."""
    from lsq_calib.geometry import rotation_angle_deg, se3_inverse

    rel = lambda X, i: se3_inverse(X[0]) @ X[i]  # noqa: E731
    E = se3_inverse(rel(T_ref, -1)) @ rel(T, -1)
    steps = [se3_inverse(se3_inverse(T_ref[i - 1]) @ T_ref[i]) @ (se3_inverse(T[i - 1]) @ T[i])
             for i in range(1, len(T))]
    return (float(np.linalg.norm(E[:3, 3])), float(rotation_angle_deg(E[:3, :3])),
            float(np.mean([np.linalg.norm(S[:3, 3]) for S in steps])),
            float(np.mean([rotation_angle_deg(S[:3, :3]) for S in steps])))


def rms_acceleration(T: np.ndarray, times: np.ndarray) -> float:
    """RMS acceleration (m/s^2) of the LiDAR origin from second differences of the positions."""
    p, t = T[:, :3, 3], np.asarray(times, dtype=float)
    if len(p) < 3:
        return float("nan")
    v = np.diff(p, axis=0) / np.diff(t)[:, None]
    a = np.diff(v, axis=0) / (0.5 * (t[2:] - t[:-2]))[:, None]
    return float(np.sqrt(np.mean(np.sum(a**2, axis=1))))


def path_and_rotation(T: np.ndarray) -> tuple[float, float]:
    from lsq_calib.geometry import rotation_angle_deg

    path = float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum())
    return path, float(np.max(rotation_angle_deg(T[:, :3, :3])))


# --------------------------------------------------------------------------- table
def _load(sequence) -> list[np.ndarray]:
    return [sequence.scan(i) for i in range(len(sequence))]


def compare(name: str, sequence, methods: list[tuple[str, Callable[..., Run]]]) -> list[str]:
    from lsq_calib.deskew import deskew_scan, sweep_motion

    scans = _load(sequence)
    map_points, query_points = scoring_points(scans)
    runs = []
    for label, fn in methods:
        if label == "kiss+deskew" and sequence.sweep is None:
            continue  # no per-point times to give it (the synthetic scans are cast at one instant)
        try:
            runs.append(fn(scans, sequence.sweep))
        except Exception as exc:  # a method that fails is a result too
            print(f"{name}: {label} FAILED: {type(exc).__name__}: {exc}")
    if sequence.has_poses:  # the reference scored the same way: the floor of each figure
        runs.append(Run("reference", np.linalg.inv(sequence.T_world_lidar[0]) @ sequence.T_world_lidar,
                        np.full(len(sequence), np.nan)))
    ours = next((r for r in runs if r.method == "ours"), None)
    rows = []
    for r in runs:
        path, rot = path_and_rotation(r.T)
        rmse, inl = registration_rmse(map_points, query_points, r.T)
        crisp, _ = crispness(map_points, r.T)
        if sequence.sweep is not None:
            motions = [sweep_motion(r.T, i) for i in range(len(r.T))]
            crisp_dsk = crispness([deskew_scan(p, m, sequence.sweep) for p, m in zip(map_points, motions)], r.T)[0]
            crisp_dsk_s = f"{1e3 * crisp_dsk:9.1f}"
        else:
            crisp_dsk_s = f"{'-':>9}"
        if sequence.has_poses:
            T_ref = np.linalg.inv(sequence.T_world_lidar[0]) @ sequence.T_world_lidar
            e = pose_errors(r.T, T_ref)
            ref = f"{e[0]:.3f}/{e[1]:.2f}; {1e3 * e[2]:.1f}/{e[3]:.3f}"
        else:
            ref = "n/a"
        if ours is not None and r is not ours:
            e = pose_errors(r.T, ours.T)
            vs = f"{e[0]:.3f}/{e[1]:.2f}; {1e3 * e[2]:.1f}/{e[3]:.3f}"
        else:
            vs = "-"
        rows.append(
            f"{name:<17} {r.method:<14} {len(r.T):3d} {path:7.2f} {rot:7.2f} "
            f"{rms_acceleration(r.T, sequence.timestamps):5.2f} {np.nanmedian(rmse):7.3f}"
            f"/{np.nanmax(rmse):5.3f} {np.nanmedian(inl):5.3f} {1e3 * crisp:8.1f} {crisp_dsk_s} {ref:>22} {vs:>22} "
            f"{np.median(r.seconds):7.3f} {np.sum(r.seconds):7.1f}"
        )
        print(rows[-1], flush=True)
    return rows


HEADER = (f"{'sample':<17} {'method':<14} {'N':>3} {'path m':>7} {'rot deg':>7} {'acc':>5} {'RMSE med/max m':>13} {'inl':>5} "
          f"{'crisp mm':>8} {'crisp dsk':>9} {'vs ref (m/deg; mm/deg)':>22} {'vs ours (m/deg; mm/deg)':>22} "
          f"{'s/frame':>7} {'total s':>7}")


def main(argv: list[str] | None = None) -> int:
    try:
        import kiss_icp  # noqa: F401
    except ImportError:
        print("odometry_compare: kiss-icp is not installed (pip install kiss-icp==1.3.0): nothing to compare")
        return 0
    from lsq_calib.datasets.registry import open_dataset

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kitti", default=DEFAULT_KITTI, help="the shared KITTI sample (odometry layout)")
    ap.add_argument("--kitti360", default=DEFAULT_KITTI360, help="the shared KITTI-360 excerpt")
    ap.add_argument("--synthetic", nargs="*", default=["default", "traffic", "straight_fast"],
                    help="synthetic presets (ground-truth poses; built once into the synthetic cache)")
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=list(METHODS))
    args = ap.parse_args(argv)

    methods = [(m, METHODS[m]) for m in args.methods]
    samples = []
    if not args.skip_real:
        samples.append(("kitti", lambda: open_dataset("kitti", root=args.kitti, seq=0)))
        samples.append(("kitti360", lambda: open_dataset("kitti360", root=args.kitti360, camera="cam0")))
    for preset in args.synthetic:
        samples.append((f"syn:{preset}", lambda p=preset: _synthetic(p)))
    print(HEADER, flush=True)
    for name, opener in samples:
        compare(name, opener(), methods)
    return 0


def _synthetic(preset: str):
    from lsq_calib.datasets.synthetic import PRESETS, load_synthetic

    return load_synthetic(PRESETS[preset])


if __name__ == "__main__":
    sys.exit(main())
