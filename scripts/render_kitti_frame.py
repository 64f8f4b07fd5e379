"""Render frame 0 of the real KITTI sample from the Gaussian proxy and save pictures to look at.

Writes (into --out, default ``out/``):

* ``render_kitti_frame0_color.png``: real image (top) above the rendered colour (bottom);
* ``render_kitti_frame0_depth.png``: alpha-normalised rendered depth, colourised (turbo, near =
  red, 0-40 m), black where alpha < 0.5, above the alpha mask (white = opaque).

Run: ``.venv/bin/python scripts/render_kitti_frame.py [--root PATH] [--frame 0]``
"""
from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

import cv2
import numpy as np

from lsq_calib.datasets.kitti import load_kitti_odometry
from lsq_calib.geometry import se3_inverse
from lsq_calib.odometry import cached_lidar_poses
from lsq_calib.proxy import ProxyConfig, build_proxy
from lsq_calib.render import RenderConfig, render
from lsq_calib.viz import depth_colours

DEFAULT_ROOT = os.environ.get("LSQ_CALIB_KITTI_SAMPLE", str(Path(__file__).resolve().parents[2] / "shared" / "data"
                                                          / "kitti_raw_2011_09_26_0060"))


def colourise_depth(depth: np.ndarray, valid: np.ndarray, max_depth: float = 40.0) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) BGR in the colours of the LiDAR overlays, black where not valid."""
    bgr = depth_colours(depth.ravel(), max_depth)[:, ::-1].reshape(*depth.shape, 3).copy()
    bgr[~valid] = 0
    return bgr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=DEFAULT_ROOT)
    ap.add_argument("--frame", type=int, default=0)
    ap.add_argument("--out", default="out")
    ap.add_argument("--voxel", type=float, default=ProxyConfig().voxel_size)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    seq = load_kitti_odometry(args.root, "00")
    T_world_lidar = cached_lidar_poses(seq, out_dir / "odometry_kitti_sample.npz").T_world_lidar
    T_cam_lidar = seq.T_cam_lidar_gt
    proxy = build_proxy(seq, T_world_lidar, T_cam_lidar, ProxyConfig(voxel_size=args.voxel))
    cam = seq.camera
    T_cam_world = T_cam_lidar @ se3_inverse(T_world_lidar[args.frame])
    out = render(proxy, cam, T_cam_world, None, args.frame, config=RenderConfig())
    H, W = cam.height, cam.width
    real = cv2.cvtColor(seq.image(args.frame), cv2.COLOR_RGB2BGR)
    colour = np.clip(out.color.reshape(H, W, 3) * 255.0, 0, 255).astype(np.uint8)
    alpha = out.alpha.reshape(H, W)
    depth = (out.depth / np.maximum(out.alpha, 1e-9)).reshape(H, W)
    cv2.imwrite(str(out_dir / f"render_kitti_frame{args.frame}_color.png"),
                cv2.cvtColor(np.vstack([cv2.cvtColor(real, cv2.COLOR_BGR2RGB), colour]), cv2.COLOR_RGB2BGR))
    alpha_img = cv2.cvtColor((np.clip(alpha, 0, 1) * 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    cv2.imwrite(str(out_dir / f"render_kitti_frame{args.frame}_depth.png"),
                np.vstack([colourise_depth(depth, alpha > 0.5), alpha_img]))
    logging.info("frame %d: %d Gaussians, %d visible, %d pairs, %.1f %% pixels with alpha > 0.5; wrote %s",
                 args.frame, proxy.n_gaussians, out.n_visible, out.n_pairs, 100 * (alpha > 0.5).mean(), out_dir)


if __name__ == "__main__":
    main()
