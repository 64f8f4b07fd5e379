"""Benchmark calibrate() on the synthetic default scene and the real KITTI sample (issue 5 targets).

Runs the evaluation harness (:func:`lsq_calib.eval.run_eval`, one loop for both) from 5 seeded
starts at exactly 2 deg / 0.2 m from the ground truth plus the axis-aligned start, with the
default :class:`~lsq_calib.config.CalibrationConfig`. The KITTI sample (30 real frames, no
poses) gets its LiDAR poses from :mod:`lsq_calib.odometry`, cached in ``OUT/odometry/``. Prints
per run E_r, E_t, the per-axis sigmas, wall time and peak memory, then the medians over the runs
of each dataset next to the targets of issue 5, then the harness's summary table.

Run (minutes per run at full size; the KITTI part takes the longest)::

    .venv/bin/python benchmarks/calibrate.py                      # both datasets, 6 starts each
    .venv/bin/python benchmarks/calibrate.py --quick --dataset synthetic   # 1 start

The sample is found at ``$LSQ_CALIB_KITTI_SAMPLE`` or ``../shared/data/kitti_raw_2011_09_26_0060``.
The result folder (``--out``, default ``out/benchmark_calibrate``) is overwritten; its tables
(``results.csv``, ``summary.md``, ``summary.csv``) are those of ``python -m lsq_calib.eval``.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from lsq_calib.app import command_logging
from lsq_calib.config_file import merge_config_file
from lsq_calib.errors import LsqCalibError
from lsq_calib.eval import EvalConfig, RunRecord, fmt, run_eval, summarise

DEFAULT_SAMPLE = os.environ.get(
    "LSQ_CALIB_KITTI_SAMPLE", str(Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_raw_2011_09_26_0060")
)

#: Issue 5: every synthetic run within 0.1 deg / 0.02 m (the regression test from 10 starts);
#: on the real sample at most 5 minutes per run and medians of at most 0.2 deg / 0.05 m
#: (the paper: 0.188 deg / 0.044 m on KITTI, with a GPU, in about 15 minutes).
SYNTHETIC_MAX_E_R_DEG, SYNTHETIC_MAX_E_T_M = 0.1, 0.02
KITTI_MAX_TIME_S, KITTI_MEDIAN_E_R_DEG, KITTI_MEDIAN_E_T_M = 300.0, 0.2, 0.05


def verdict(ok: bool) -> str:
    return "met" if ok else "NOT met"


def print_runs(records: list[RunRecord]) -> None:
    """One line per run: errors, sigmas, time, memory."""
    print(f"{'dataset':<22} {'start':<20} {'E_r deg':>8} {'E_t m':>7} {'sigma t (x,y,z) mm':>20} "
          f"{'sigma r (x,y,z) deg':>21} {'time s':>7} {'RSS GiB':>7}  converged  status")
    for r in records:
        if not r.ok:
            print(f"{r.dataset:<22} {r.start:<20} FAILED after {r.wall_time_s:.1f} s: {r.error}")
            continue
        sig_t = ",".join(fmt(1e3 * s, 1) for s in r.std_translation_m)
        sig_r = ",".join(fmt(s, 3) for s in r.std_rotation_deg)
        print(f"{r.dataset:<22} {r.start:<20} {r.E_r_deg:8.3f} {r.E_t_m:7.3f} {sig_t:>20} {sig_r:>21} "
              f"{r.wall_time_s:7.1f} {r.peak_rss_mib / 1024:7.2f}  {'yes' if r.converged else 'no':<9}  {r.verdict}"
              + (f" ({r.verdict_reasons[0][:90]})" if r.verdict_reasons and r.verdict != "calibrated" else ""))
    print("(RSS: peak resident memory of the whole process so far, getrusage)")


def print_medians_and_targets(records: list[RunRecord], config: EvalConfig) -> None:
    """Medians over the runs of each dataset and the issue 5 targets they are held against."""
    for dataset in dict.fromkeys(r.dataset for r in records):
        runs = [r for r in records if r.dataset == dataset]
        ok = [r for r in runs if r.ok]
        row = summarise(runs, "benchmark", dataset, "all", "full", config.calibration)
        print(f"\n{dataset}: {row.n_ok} of {row.n_runs} runs returned a result; "
              f"median E_r {fmt(row.E_r_median_deg)} deg, "
              f"median E_t {fmt(row.E_t_median_m)} m, median time {fmt(row.time_median_s, 1)} s, "
              f"max time {fmt(max((r.wall_time_s for r in ok), default=float('nan')), 1)} s, "
              f"peak RSS {fmt(max(r.peak_rss_mib for r in runs) / 1024, 2)} GiB; poses: {runs[0].pose_source}")
        if dataset.startswith("synthetic"):
            every = bool(ok) and len(ok) == len(runs) and all(
                r.E_r_deg <= SYNTHETIC_MAX_E_R_DEG and r.E_t_m <= SYNTHETIC_MAX_E_T_M for r in ok)
            worst_r = max((r.E_r_deg for r in ok), default=float("nan"))
            worst_t = max((r.E_t_m for r in ok), default=float("nan"))
            print(f"  target (issue 5): every run within {SYNTHETIC_MAX_E_R_DEG} deg and {SYNTHETIC_MAX_E_T_M} m: "
                  f"{verdict(every)} (worst {fmt(worst_r)} deg, {fmt(worst_t)} m)")
        else:
            slowest = max((r.wall_time_s for r in runs), default=float("nan"))
            print(f"  target (issue 5): at most {KITTI_MAX_TIME_S:.0f} s per run: "
                  f"{verdict(slowest <= KITTI_MAX_TIME_S)} "
                  f"(slowest {slowest:.1f} s, on this 2-core machine; load average now {os.getloadavg()[0]:.1f})")
            print(f"  target (issue 5): median E_r <= {KITTI_MEDIAN_E_R_DEG} deg: "
                  f"{verdict(bool(ok) and row.E_r_median_deg <= KITTI_MEDIAN_E_R_DEG)}; median E_t <= "
                  f"{KITTI_MEDIAN_E_T_M} m: {verdict(bool(ok) and row.E_t_median_m <= KITTI_MEDIAN_E_T_M)} "
                  "(paper: 0.188 deg / 0.044 m on KITTI, GPU, about 15 min)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", choices=["synthetic", "kitti", "both"], default="both",
                    help="synthetic default scene, the real KITTI sample, or both")
    ap.add_argument("--quick", action="store_true", help="one seeded start per dataset (no axis-aligned start)")
    ap.add_argument("--kitti", default=DEFAULT_SAMPLE, help="the KITTI sample folder (holds sequences/00)")
    ap.add_argument("--config", type=Path, default=None,
                    help="--config file of the harness (calibration, odometry, synthetic sections)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    ap.add_argument("--out", type=Path, default=Path("out/benchmark_calibrate"), help="result folder (overwritten)")
    ap.add_argument("-v", "--verbose", action="store_true", help="show the calibration log")
    args = ap.parse_args(argv)
    with command_logging(1 if args.verbose else 0):
        return run_benchmark(args)


def run_benchmark(args: argparse.Namespace) -> int:
    """The benchmark of parsed arguments; returns the exit code."""
    datasets = []
    if args.dataset in ("synthetic", "both"):
        datasets.append("synthetic:default")
    if args.dataset in ("kitti", "both"):
        datasets.append(f"kitti:{Path(args.kitti) / 'sequences' / '00'}")
    config = EvalConfig(datasets=tuple(datasets), n_starts=1 if args.quick else 5, perturbations=((2.0, 0.2),),
                        axis_aligned=not args.quick, seed=args.seed, ablations=("full",), out=args.out, force=True)
    try:
        if args.config is not None:
            config = merge_config_file(config, args.config)
    except LsqCalibError as exc:
        print(f"benchmark: error: {exc}", file=sys.stderr)
        return exc.exit_code
    print(f"load average at start (2-core machine shared with other jobs): {os.getloadavg()}")
    print(f"datasets: {', '.join(datasets)}; {config.n_starts} start(s) at 2 deg / 0.2 m"
          + (" + axis-aligned" if config.axis_aligned else "") + f"; results in {args.out}")
    try:
        records = run_eval(config, progress=lambda text: print(text, flush=True))
    except LsqCalibError as exc:
        print(f"benchmark: error: {exc}", file=sys.stderr)
        return exc.exit_code
    print()
    print_runs(records)
    print_medians_and_targets(records, config)
    print()
    print((args.out / "summary.md").read_text(), end="")
    print(f"load average at end: {os.getloadavg()}")
    return 0 if any(r.ok for r in records) else 1


if __name__ == "__main__":
    raise SystemExit(main())
