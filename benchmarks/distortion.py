"""Distorted images on real data: the shared KITTI sample re-distorted through its camera's own
lens (``D_02`` of the raw calibration), calibrated next to the rectified original.

KITTI's raw ``calib_cam_to_cam.txt`` gives camera 2's radial-tangential coefficients ``D_02``.
The script builds two datasets in the folder format from the sample's first ``--frames`` frames (all 30 by default),
sharing the scans (linked), the LiDAR-odometry poses (``poses.txt``) and the ground truth:

- ``rectified/``: the sample's rectified images and ``K = P2[:, :3]``;
- ``distorted/``: each image resampled through a ``plumb_bob`` lens with ``D_02`` and the
  rectified ``K`` with its focal lengths scaled until every recorded pixel sees inside the
  rectified view (so no pixel is blank); its ``intrinsics.yaml`` carries the distortion, which
  the reader undoes when it loads the images (:mod:`lsq_calib.lens`).

It prints the lens, the pinhole the reader undistorts to, the resampling error of the round
trip (grey levels and edge positions against the rectified image, in the undistorted pinhole's
view), and then the harness (:func:`lsq_calib.eval.run_eval`) runs both datasets from the same
seeded 2 deg / 0.2 m starts: E_r, E_t, status and time side by side.

Run (about 4 min per run on 2 cores)::

    .venv/bin/python benchmarks/distortion.py --starts 1 --out out/benchmark_distortion
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
from pathlib import Path

import cv2
import numpy as np

from lsq_calib.app import command_logging
from lsq_calib.camera import Camera
from lsq_calib.datasets.io import read_key_value_file, require_matrix, write_poses_txt
from lsq_calib.datasets.registry import open_dataset
from lsq_calib.eval import EvalConfig, run_eval
from lsq_calib.lens import Lens, distort_image, lens_to_dict, lens_within, undistort_image
from lsq_calib.odometry import OdometryConfig, cached_lidar_poses

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
DEFAULT_KITTI = os.environ.get("LSQ_CALIB_KITTI_SAMPLE", str(SHARED / "kitti_raw_2011_09_26_0060"))


def kitti_lens(sample: Path, camera: Camera) -> Lens:
    """``D_02`` on the rectified ``camera``, zoomed until every recorded pixel sees inside its view."""
    calib = sample / "raw_calib" / "calib_cam_to_cam.txt"
    D = require_matrix(read_key_value_file(calib), "D_02", (5,), calib)
    return lens_within(camera, "plumb_bob", D)


def edge_shift_px(a: np.ndarray, b: np.ndarray) -> float:
    """Median distance (px) from each Canny edge pixel of ``a`` to the nearest one of ``b``."""
    ea = cv2.Canny(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), 40, 120) > 0
    eb = cv2.Canny(cv2.cvtColor(b, cv2.COLOR_RGB2GRAY), 40, 120) > 0
    dist = cv2.distanceTransform((~eb).astype(np.uint8), cv2.DIST_L2, 5)
    return float(np.median(dist[ea]))


def build(sample: Path, out: Path, frames: int) -> tuple[Path, Path]:
    """The two folder datasets (module docstring); returns their paths."""
    seq = open_dataset("kitti", root=str(sample), seq=0, frames=f"0:{frames}")
    odo = cached_lidar_poses(seq, out / "odometry" / "kitti.npz", OdometryConfig())
    cam = seq.camera
    lens = kitti_lens(sample, cam)
    pinhole = lens.undistorted_camera()
    print(f"rectified camera: fx {cam.fx:.2f}, {cam.width}x{cam.height}; lens: plumb_bob D_02 "
          f"{[round(d, 6) for d in lens.coefficients]}, fx {lens.fx:.2f} (rectified x {lens.fx / cam.fx:.4f}); "
          f"undistorted to fx {pinhole.fx:.2f}")
    gt = np.asarray(seq.T_cam_lidar_gt)
    folders = (out / "rectified", out / "distorted")
    mae, shift = [], []
    for folder, intrinsics in zip(folders, ({"width": cam.width, "height": cam.height, "fx": cam.fx, "fy": cam.fy,
                                             "cx": cam.cx, "cy": cam.cy}, lens_to_dict(lens))):
        if folder.exists():
            shutil.rmtree(folder)
        (folder / "images").mkdir(parents=True)
        (folder / "scans").mkdir()
        import yaml

        (folder / "intrinsics.yaml").write_text(yaml.safe_dump(intrinsics, sort_keys=False))
        (folder / "extrinsic_gt.yaml").write_text(yaml.safe_dump({"T_cam_lidar": gt.tolist()}))
        write_poses_txt(folder / "poses.txt", odo.T_world_lidar)
        np.savetxt(folder / "timestamps.txt", seq.timestamps, fmt="%.6f")
        for i in range(len(seq)):
            rgb = seq.image(i)
            if folder.name == "distorted":
                rgb = distort_image(lens, rgb, cam)
                back = undistort_image(lens, rgb)
                # the rectified image seen by the undistorted pinhole: the reference of the round trip
                rays = pinhole.unproject(pinhole.pixel_grid(), np.ones(pinhole.width * pinhole.height))
                uv, _ = cam.project(rays)
                uv = uv.astype(np.float32).reshape(pinhole.height, pinhole.width, 2)
                ref = cv2.remap(seq.image(i), uv[..., 0], uv[..., 1], cv2.INTER_LINEAR)
                mae.append(float(np.mean(np.abs(back.astype(float) - ref))))
                shift.append(edge_shift_px(back, ref))
            cv2.imwrite(str(folder / "images" / f"{i:06d}.png"), rgb[:, :, ::-1])
            os.symlink(Path(seq.scan_paths[i]).resolve(), folder / "scans" / f"{i:06d}.bin")
    print(f"round trip (distort, then undistort as the reader does) against the rectified image in the "
          f"undistorted pinhole's view: mean |grey difference| median {statistics.median(mae):.2f} of 255, "
          f"Canny edge shift median {statistics.median(shift):.2f} px ({len(mae)} frames)")
    return folders


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti", type=Path, default=Path(DEFAULT_KITTI), help="the KITTI sample folder")
    ap.add_argument("--frames", type=int, default=30, help="frames used (from 0; default 30, all)")
    ap.add_argument("--starts", type=int, default=1, help="seeded 2 deg / 0.2 m starts (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the starts")
    ap.add_argument("--out", type=Path, default=Path("out/benchmark_distortion"), help="result folder (overwritten)")
    args = ap.parse_args(argv)
    if not (args.kitti / "raw_calib" / "calib_cam_to_cam.txt").is_file():
        print(f"distortion benchmark: no KITTI sample with raw_calib/ at {args.kitti}; nothing to do")
        return 0
    with command_logging(0):
        folders = build(args.kitti, args.out, args.frames)
        records = {}
        for folder in folders:
            config = EvalConfig(datasets=(f"folder:{folder}",), n_starts=args.starts, perturbations=((2.0, 0.2),),
                                axis_aligned=False, seed=args.seed, ablations=("full",),
                                out=args.out / f"eval_{folder.name}", force=True)
            records[folder.name] = run_eval(config, progress=lambda text: print(text, flush=True))
    print(f"\n{'images':<10} {'start':<20} {'E_r deg':>8} {'E_t m':>7} {'time s':>7}  status")
    for name, runs in records.items():
        for r in runs:
            if not r.ok:
                print(f"{name:<10} {r.start:<20} FAILED: {r.error}")
                continue
            print(f"{name:<10} {r.start:<20} {r.E_r_deg:8.3f} {r.E_t_m:7.3f} {r.wall_time_s:7.1f}  {r.verdict}")
    return 0 if all(r.ok for runs in records.values() for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
