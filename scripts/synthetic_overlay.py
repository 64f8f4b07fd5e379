#!/usr/bin/env python
"""Look at a synthetic sequence: frame image and its LiDAR points projected with the true extrinsic.

Writes ``<out>/synthetic_overlay_frame<i>.png`` (points coloured by depth over the image) and
``<out>/synthetic_image_frame<i>.png`` (the raw image), and prints how long the dataset took to
build (or that it came from the cache).

Usage::

    .venv/bin/python scripts/synthetic_overlay.py [--out out] [--frame 0] [--preset default]
        [--cache-dir DIR] [--fresh] [--frames-to-build N] [--scale S]

``--fresh`` builds into a new temporary cache folder, so the printed time is a cold build.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lsq_calib.datasets.synthetic import PRESETS, default_synthetic_dataset, load_synthetic  # noqa: E402
from lsq_calib.viz import overlay_points, project_scan, save_png  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out"), help="output folder (default: out)")
    parser.add_argument("--frame", type=int, default=0, help="frame to draw (default: 0)")
    parser.add_argument("--preset", default="default", choices=sorted(PRESETS), help="synthetic config preset")
    parser.add_argument("--cache-dir", type=Path, default=None, help="dataset cache folder (default: user cache)")
    parser.add_argument("--fresh", action="store_true", help="build into a new temporary cache (times a cold build)")
    parser.add_argument("--n-frames", type=int, default=None, help="override the preset's frame count")
    parser.add_argument("--scale", type=float, default=None, help="override the preset's image scale")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    config = PRESETS[args.preset]
    if args.n_frames is not None:
        config = replace(config, n_frames=args.n_frames)
    if args.scale is not None:
        config = replace(config, image_scale=args.scale)
    cache_dir = Path(tempfile.mkdtemp(prefix="lsq_calib_synthetic_")) if args.fresh else args.cache_dir

    t0, c0 = time.perf_counter(), time.process_time()
    root = default_synthetic_dataset(cache_dir, config)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"dataset {root} ready in {seconds:.1f} s wall, {cpu:.1f} s CPU, load average {load:.1f} on "
          f"{os.cpu_count()} cores ({config.n_frames} frames, scale {config.image_scale}, {config.lidar_beams} beams, "
          f"azimuth step {config.lidar_azimuth_step_deg} deg)")

    seq = load_synthetic(config, cache_dir=cache_dir)
    i = args.frame
    image = seq.image(i)
    scan = seq.scan(i)
    uv, depth = project_scan(seq.camera, seq.T_cam_lidar_gt, scan)
    overlay = overlay_points(image, uv, depth, max_depth=40.0, radius=0 if seq.camera.width < 800 else 1)
    out_overlay = save_png(args.out / f"synthetic_overlay_frame{i}.png", overlay)
    out_image = save_png(args.out / f"synthetic_image_frame{i}.png", image)
    print(f"frame {i}: {len(scan)} points, {len(uv)} in view (depth {np.min(depth):.1f}..{np.max(depth):.1f} m)")
    print(f"wrote {out_overlay} and {out_image}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
