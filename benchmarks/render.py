"""Benchmark the splat renderer on the real KITTI sample (30 frames, cam2, 1242x375).

Builds the proxy from all 30 scans (poses from :mod:`lsq_calib.odometry`, cached), renders the
full view of frame 0 and sampled pixels, and prints Gaussian counts, pair counts, median times
(numba kernels and the casadi JIT are warmed up before timing), Jacobian nnz and peak memory.

Run: ``.venv/bin/python benchmarks/render.py [--root PATH] [--voxel 0.1] [--runs 5]``
Profile: ``.venv/bin/python -m pyinstrument benchmarks/render.py --runs 1``
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import time
import tracemalloc
from pathlib import Path

import numpy as np

from lsq_calib.config import MapConfig
from lsq_calib.datasets.kitti import load_kitti_odometry
from lsq_calib.geometry import se3_inverse
from lsq_calib.odometry import cached_lidar_poses
from lsq_calib.proxy import ProxyConfig, build_proxy
from lsq_calib.render import RenderConfig, render

DEFAULT_ROOT = os.environ.get("LSQ_CALIB_KITTI_SAMPLE", str(Path(__file__).resolve().parents[2] / "shared" / "data"
                                                          / "kitti_raw_2011_09_26_0060"))


def median_time(fn, runs: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(runs):
        out = None  # free the previous result first: full-image Jacobians take gigabytes
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=DEFAULT_ROOT)
    ap.add_argument("--voxel", type=float, default=MapConfig().voxel_size_m,
                    help="voxel of the proxy, m (the calibration's calibration.map.voxel_size_m)")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--samples", type=int, default=5000)
    ap.add_argument("--cache", default="out/odometry_kitti_sample.npz")
    args = ap.parse_args()

    print(f"load average at start (2-core machine shared with other jobs): {os.getloadavg()}")
    seq = load_kitti_odometry(args.root, "00")
    Path(args.cache).parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    T_world_lidar = cached_lidar_poses(seq, args.cache).T_world_lidar
    print(f"poses: lsq_calib.odometry (cache {args.cache}), {time.perf_counter() - t0:.1f} s")
    T_cam_lidar = seq.T_cam_lidar_gt
    t0 = time.perf_counter()
    proxy, stats = build_proxy(seq, T_world_lidar, T_cam_lidar, ProxyConfig(voxel_size=args.voxel), return_stats=True)
    print(f"proxy build: {time.perf_counter() - t0:.1f} s; voxel {args.voxel} m: {stats.n_map_points} map voxels, "
          f"{stats.n_dynamic_removed} dynamic removed, {stats.n_gaussians} Gaussians, {stats.n_colored} coloured")

    cam = seq.camera
    T_cam_world = T_cam_lidar @ se3_inverse(T_world_lidar[0])
    config = RenderConfig()

    # warm-up: numba compilation (cached on disk after the first run) and casadi JIT
    t0 = time.perf_counter()
    render(proxy, cam, T_cam_world, None, 0, want_jacobians=True, config=config)
    rng = np.random.default_rng(0)
    pixels = np.column_stack([rng.integers(0, cam.width, args.samples), rng.integers(0, cam.height, args.samples)]).astype(float)
    render(proxy, cam, T_cam_world, pixels, 0, want_jacobians=True, config=config)
    print(f"warm-up (numba load/compile + casadi JIT): {time.perf_counter() - t0:.1f} s")

    for label, cfg in (("default footprint 2.5 sigma", config),
                       ("footprint 3.0 sigma", RenderConfig(footprint_sigma=3.0))):
        render(proxy, cam, T_cam_world, None, 0, config=cfg)
        t_fwd, out = median_time(lambda cfg=cfg: render(proxy, cam, T_cam_world, None, 0, config=cfg), args.runs)
        print(f"full image {cam.width}x{cam.height}, {label}: visible Gaussians {out.n_visible}, pairs {out.n_pairs}, "
              f"pairs composited {out.n_pairs_used}, pixels with alpha > 0.5: {(out.alpha > 0.5).mean():.1%}")
        print(f"  forward: median {t_fwd:.3f} s over {args.runs} runs")
        t_jac, outj = median_time(lambda cfg=cfg: render(proxy, cam, T_cam_world, None, 0, want_jacobians=True, config=cfg),
                                  args.runs)
        nnz = {k: v.nnz for k, v in outj.param_jacobians.items()}
        print(f"  forward + all Jacobians: median {t_jac:.3f} s; nnz {nnz} (total {sum(nnz.values())})")
        del outj
        tracemalloc.start()
        outj = render(proxy, cam, T_cam_world, None, 0, want_jacobians=True, config=cfg)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        del outj
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
        print(f"  peak memory, forward + all Jacobians: tracemalloc {peak / 1024**3:.2f} GiB "
              f"(numpy buffers; numba's own allocations are not traced); process max RSS so far {rss:.2f} GiB")

    # downstream paths at sampled pixels
    R_cam_lidar = np.eye(4)
    R_cam_lidar[:3, :3] = T_cam_lidar[:3, :3]
    T_virtual = R_cam_lidar @ se3_inverse(T_world_lidar[0])
    geo = ("means", "log_scales", "rotations", "opacities")
    t_s, o = median_time(lambda: render(proxy, cam, T_virtual, pixels, None, True, config, blocks=geo,
                                        outputs=("inv_depth",)), args.runs)
    print(f"sampled {args.samples} px, virtual camera, inverse depth + geometry Jacobians: {t_s * 1e3:.1f} ms "
          f"(pairs {o.n_pairs})")
    t_s, o = median_time(lambda: render(proxy, cam, T_cam_world, pixels, 0, True, config,
                                        blocks=("pose", "colors", "exposure"), outputs=("color",)), args.runs)
    print(f"sampled {args.samples} px, true camera, colour + pose/colour/exposure Jacobians: {t_s * 1e3:.1f} ms")
    t_s, _ = median_time(lambda: render(proxy, cam, T_cam_world, pixels, 0, config=config), args.runs)
    print(f"sampled {args.samples} px, forward only: {t_s * 1e3:.1f} ms")
    half = cam.scaled(0.5)
    t_h, o = median_time(lambda: render(proxy, half, T_cam_world, None, 0, True, config), args.runs)
    print(f"half resolution {half.width}x{half.height}, forward + all Jacobians: {t_h:.3f} s (pairs {o.n_pairs})")
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
