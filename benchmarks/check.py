"""Benchmark ``check`` (the drift check of issue 21) against a full calibration of the same data.

Per dataset, on the same sequence and poses: ``check`` from the true extrinsic (expected
``consistent``) and from the truth moved by exactly 0.5 deg / 5 cm (expected ``drifted``, with the
true change within 2 sigma on every axis), then one full :func:`lsq_calib.calibrate.calibrate`
from a start exactly 2 deg / 0.2 m off (the protocol of ``benchmarks/calibrate.py``). Prints
each check's verdict, Mahalanobis distance, change against the true change in sigmas and wall
time, the full calibration's wall time, and the ratio (issue 21: at most a quarter on the
shared KITTI sample). The LiDAR odometry of data without poses runs once, before, and is
reported apart (a check of a drive without poses needs it too).

Run (the full calibration takes minutes; the checks well under one each)::

    .venv/bin/python benchmarks/check.py                       # synthetic default, and KITTI when
                                                               # $LSQ_CALIB_KITTI_SAMPLE is set
    .venv/bin/python benchmarks/check.py --dataset synthetic --synthetic degenerate_straight
    .venv/bin/python benchmarks/check.py --full-time 193       # ratio against a known full time
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from lsq_calib.app import command_logging
from lsq_calib.calibrate import calibrate
from lsq_calib.config import CalibrationConfig
from lsq_calib.config_file import merge_config_file
from lsq_calib.datasets.base import Sequence
from lsq_calib.errors import LsqCalibError
from lsq_calib.eval import EvalConfig, open_spec, parse_dataset_spec, with_eval_poses
from lsq_calib.fleet import CheckConfig, CheckResult, check
from lsq_calib.geometry import se3_inverse, se3_log
from lsq_calib.metrics import perturb_extrinsic
from lsq_calib.verdict import StartUncertainty

#: issue 21: a check takes at most this share of a full calibration's time on the KITTI sample
MAX_TIME_RATIO = 0.25
#: the drift of the "moved" case and the start of the full calibration, deg and m
DRIFT, FULL_START = (0.5, 0.05), (2.0, 0.2)


def describe(label: str, result: CheckResult, T_true: np.ndarray) -> str:
    """One line about a check: verdict, statistic, the error of the recovered change in sigmas."""
    line = f"  check, {label:<26} {result.verdict:<12} {result.time_s:6.1f} s  "
    if result.change is None:
        return line + f"({result.reasons[0]})"
    true_change = se3_log(T_true @ se3_inverse(result.T_cam_lidar_in_service))
    sigma = np.sqrt(np.diag(result.covariance))
    z = (result.change.xi - true_change) / sigma
    return line + (f"Mahalanobis {result.change.sigmas:6.2f} (threshold {result.threshold_sigmas:.2f}); change "
                   f"{result.change.rotation_deg:.3f} deg / {100 * result.change.translation_m:.2f} cm; "
                   f"recovered within {np.nanmax(np.abs(z)):.2f} sigma; {result.reasons[0][:80]}")


def benchmark(label: str, sequence: Sequence, calibration: CalibrationConfig, full_time: float | None,
              check_config: CheckConfig) -> float:
    """Checks and the full calibration of one sequence; returns the time ratio."""
    T_gt = sequence.T_cam_lidar_gt
    assert T_gt is not None
    print(f"\n{label}: {len(sequence)} frames, camera {sequence.camera.width}x{sequence.camera.height}, "
          f"poses: {sequence.pose_source}", flush=True)
    moved = perturb_extrinsic(T_gt, *DRIFT, np.random.default_rng(1))
    times = []
    for case, T_service in (("true extrinsic", T_gt), (f"moved {DRIFT[0]:g} deg / {100 * DRIFT[1]:g} cm", moved)):
        result = check(sequence, T_service, check_config, calibration)
        times.append(result.time_s)
        print(describe(case, result, T_gt), flush=True)
    if full_time is None:
        T_start = perturb_extrinsic(T_gt, *FULL_START, np.random.default_rng(0))
        t0 = time.perf_counter()
        full = calibrate(sequence, calibration, T_start, start_uncertainty=StartUncertainty(*FULL_START))
        full_time = time.perf_counter() - t0
        print(f"  full calibration from {FULL_START[0]:g} deg / {FULL_START[1]:g} m: {full.status}, "
              f"E_r {full.error.rotation_deg if full.error else float('nan'):.3f} deg, "
              f"{full_time:.1f} s", flush=True)
    else:
        print(f"  full calibration: {full_time:.1f} s (given)")
    ratio = max(times) / full_time
    print(f"  slowest check / full calibration = {max(times):.1f} / {full_time:.1f} s = {ratio:.3f} "
          f"(issue 21 on the KITTI sample: <= {MAX_TIME_RATIO}: {'met' if ratio <= MAX_TIME_RATIO else 'NOT met'})")
    return ratio


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", choices=["synthetic", "kitti", "both"], default="both",
                    help="the synthetic scene, the KITTI sample (skipped when not found), or both")
    ap.add_argument("--synthetic", default="default", help="synthetic preset")
    ap.add_argument("--kitti", default=os.environ.get("LSQ_CALIB_KITTI_SAMPLE"),
                    help="the KITTI sample folder holding sequences/00 (default: $LSQ_CALIB_KITTI_SAMPLE)")
    ap.add_argument("--config", type=Path, default=None, help="--config file (calibration, odometry, synthetic)")
    ap.add_argument("--check-frames", type=int, default=CheckConfig().frames, help="frames of each check")
    ap.add_argument("--full-time", type=float, default=None,
                    help="use this full-calibration time (s) instead of running one")
    ap.add_argument("--out", type=Path, default=Path("out/benchmark_check"), help="odometry cache folder")
    ap.add_argument("-v", "--verbose", action="store_true", help="show the log")
    args = ap.parse_args(argv)
    specs = []
    if args.dataset in ("synthetic", "both"):
        specs.append(f"synthetic:{args.synthetic}")
    if args.dataset in ("kitti", "both"):
        if args.kitti:
            specs.append(f"kitti:{Path(args.kitti) / 'sequences' / '00'}")
        else:
            print("KITTI sample not configured: set LSQ_CALIB_KITTI_SAMPLE or pass --kitti", file=sys.stderr)
    print(f"load average at start (shared machine): {os.getloadavg()}")
    with command_logging(1 if args.verbose else 0):
        try:
            config = EvalConfig(datasets=tuple(specs) or ("synthetic:default",), out=args.out, force=True)
            if args.config is not None:
                config = merge_config_file(config, args.config)
            for text in specs:
                spec = parse_dataset_spec(text)
                sequence = open_spec(spec, config)
                t0 = time.perf_counter()
                sequence = with_eval_poses(sequence, replace(config, poses="auto"),
                                           args.out / "odometry" / f"{spec.label.replace('/', '_')}.npz")
                if time.perf_counter() - t0 > 1.0:
                    print(f"{spec.label}: LiDAR odometry {time.perf_counter() - t0:.1f} s (not counted in either time)")
                benchmark(spec.label, sequence, config.calibration, args.full_time,
                          CheckConfig(frames=args.check_frames))
        except LsqCalibError as exc:
            print(f"benchmark: error: {exc}", file=sys.stderr)
            return exc.exit_code
    print(f"\nload average at end: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
