"""Is the reported covariance honest? Short calibrations on Monte-Carlo draws of the synthetic
street, their true errors against their sigmas.

Each run is the covariance honesty test's (``tests/test_calibrate_covariance.py``): full
resolution alone, 10 frames, one round of 15 LM iterations, a seeded 0.5 deg / 5 cm start. Two
kinds of draw:

- ``--draws noise`` (the test's): pixel and LiDAR range noise redrawn over the one default
  scene. The runs then share that scene's model misfit and its bias, so an axis's RMS error is
  one sample of it;
- ``--draws scene``: each run on its own scene (``SyntheticConfig.seed``: layout, textures,
  exposures and noise), so the misfit the sandwich covariance describes is redrawn too.

It prints per run the error and the sigmas (cm, deg), then per axis (tx ty tz rx ry rz) the
fraction of runs within 2 sigma, the median sigma over the RMS error, and the mean and spread of
error / sigma (a mean away from 0 is a bias the runs share).

Run (about 1 min per run alone on 2 cores, 45 MB of images per draw in a temporary folder)::

    .venv/bin/python benchmarks/covariance_draws.py --draws scene --runs 20 [--step-extension 4]
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
from dataclasses import replace

import numpy as np

import lsq_calib.schedule as schedule
from lsq_calib.calibrate import CalibrationConfig, calibrate
from lsq_calib.config import ScheduleConfig
from lsq_calib.datasets.synthetic import PRESETS, load_synthetic
from lsq_calib.geometry import se3_inverse, se3_log
from lsq_calib.metrics import sample_initial_extrinsics

SHORT = CalibrationConfig(schedule=ScheduleConfig(pyramid_scales=(1.0,), max_rounds=1, image_iterations=15, max_frames=10))
NOISE = dict(pixel_noise_sigma=2.0, lidar_range_noise_m=0.02)
DISPLAY = np.array([100.0, 100.0, 100.0, 180.0 / np.pi, 180.0 / np.pi, 180.0 / np.pi])  # cm, deg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", choices=("noise", "scene"), default="scene")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--step-extension", type=float, default=schedule.IMAGE_STEP_EXTENSION,
                    help="the image stages' SolverOptions.max_step_extension (default: the schedule's)")
    args = ap.parse_args()
    schedule.IMAGE_STEP_EXTENSION = args.step_extension
    print(f"{args.runs} runs on {args.draws} draws, image step extension {args.step_extension:g}")
    errors, sigmas = [], []
    for k in range(args.runs):
        draw = replace(PRESETS["default"], **NOISE, **({"noise_seed": k + 1} if args.draws == "noise" else {"seed": k + 1}))
        folder = tempfile.mkdtemp(prefix="lsq_calib_draw_")
        try:
            seq = load_synthetic(draw, cache_dir=folder)
            T0 = sample_initial_extrinsics(seq.T_cam_lidar_gt, 0.5, 0.05, args.runs, seed=123)[k]
            res = calibrate(seq, replace(SHORT, seed=k), T0)
        finally:
            shutil.rmtree(folder)
        errors.append(se3_log(seq.T_cam_lidar_gt @ se3_inverse(res.T_cam_lidar)))
        sigmas.append(np.sqrt(np.diag(res.covariance)))
        print(f"run {k + 1:2d} {res.verdict.status.value}: error {np.round(errors[-1] * DISPLAY, 3)} "
              f"sigma {np.round(sigmas[-1] * DISPLAY, 3)} (cm, deg)", flush=True)
    E, S = np.array(errors), np.array(sigmas)
    z = E / S
    print("\naxis                      tx     ty     tz     rx     ry     rz")
    rows = (("within 2 sigma", np.mean(np.abs(z) <= 2.0, axis=0)),
            ("median sigma / RMS error", np.median(S, axis=0) / np.sqrt(np.mean(E**2, axis=0))),
            ("mean error / sigma", z.mean(axis=0)),
            ("spread of error / sigma", z.std(axis=0)))
    for label, values in rows:
        print(f"{label:24s} " + " ".join(f"{v:6.2f}" for v in values))


if __name__ == "__main__":
    main()
