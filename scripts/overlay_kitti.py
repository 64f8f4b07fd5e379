#!/usr/bin/env python
"""Project one frame's LiDAR scan of the shared KITTI sample on its image with the ground truth.

Usage::

    python scripts/overlay_kitti.py [SAMPLE_ROOT] [--frame 0] [--out out/overlay_kitti_frame0.png]

``SAMPLE_ROOT`` (the folder holding ``sequences/00``) defaults to ``$LSQ_CALIB_KITTI_SAMPLE``.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lsq_calib.datasets.kitti import load_kitti_odometry  # noqa: E402
from lsq_calib.errors import LsqCalibError  # noqa: E402
from lsq_calib.viz import overlay_points, project_scan, save_png  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sample", nargs="?", default=os.environ.get("LSQ_CALIB_KITTI_SAMPLE"),
                        help="KITTI sample root (default: $LSQ_CALIB_KITTI_SAMPLE)")
    parser.add_argument("--seq", default="00", help="sequence (default 00)")
    parser.add_argument("--frame", type=int, default=0, help="frame index (default 0)")
    parser.add_argument("--max-depth", type=float, default=50.0, help="depth (m) of the far colour")
    parser.add_argument("--out", type=Path, default=None, help="PNG to write (default out/overlay_kitti_frame<N>.png)")
    args = parser.parse_args(argv)
    if not args.sample:
        parser.error("give the sample root or set LSQ_CALIB_KITTI_SAMPLE")
    out = args.out or Path("out") / f"overlay_kitti_frame{args.frame}.png"
    try:
        seq = load_kitti_odometry(args.sample, args.seq)
        uv, depth = project_scan(seq.camera, seq.T_cam_lidar_gt, seq.scan(args.frame))
        save_png(out, overlay_points(seq.image(args.frame), uv, depth, max_depth=args.max_depth))
    except (LsqCalibError, IndexError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(uv)} points drawn, depth {depth.min():.1f}..{depth.max():.1f} m -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
