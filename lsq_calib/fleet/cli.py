"""``lsq-calib batch MANIFEST`` and ``lsq-calib check --extrinsic FILE``: parse, call, report, exit code."""
from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from ..app import ArgumentParser, command_logging
from ..errors import ConfigError, InputError, LsqCalibError

BATCH_EXIT_HELP = ("exit codes: 0 every job calibrated, 4 some poorly_constrained (none failed), 6 some failed or "
                   "raised an error (recorded in fleet.csv; the other jobs still ran), 2 bad manifest or result "
                   "folder, 3 bad option, 130 interrupted (the table holds the jobs done so far)")
CHECK_EXIT_HELP = ("exit codes: 0 consistent, 7 drifted, 4 cannot tell (a poorly constrained or failed short fit, "
                   "or too little data; check.json says why), 2 bad input, 3 bad option, 130 interrupted")
#: options of ``lsq-calib`` that ``check`` shares (their help and defaults come from its parser)
DATASET_OPTIONS = ("dataset", "seq", "root", "drive", "path", "frames", "camera", "synthetic", "config", "seed",
                   "force", "verbose")


def build_batch_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="lsq-calib batch", epilog=BATCH_EXIT_HELP, description=(
        "Calibrate every job of a manifest (YAML or CSV, one row per job: dataset spec, frames, camera, config, init, "
        "reference, vehicle, date; see docs/fleet.md) on Dask, each into OUT/jobs/<name>/, and write OUT/fleet.csv, "
        "OUT/fleet.md and, with vehicle and date columns, OUT/fleet_extrinsics.png. Run it again to resume: "
        "finished jobs are skipped."))
    p.add_argument("manifest", type=Path, help="the manifest (.yaml, .yml or .csv)")
    p.add_argument("--out", type=Path, default=None, help="batch folder (default: outputs/batch-<manifest name>)")
    p.add_argument("--workers", type=int, default=1,
                   help="worker processes of the local Dask cluster, one job each at a time (about 2 cores and 2 GiB "
                   "per job)")
    p.add_argument("--memory-per-worker", default=None, metavar="SIZE",
                   help="memory limit of each local worker, e.g. 3GiB (default: Dask's share of the machine)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on an existing Dask cluster (tcp://host:8786) instead of a local one; its workers need "
                   "lsq_calib installed and the data and --out at the same paths")
    p.add_argument("--force", action="store_true",
                   help="write into job folders that are not this batch's finished jobs (finished ones are still skipped)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show the log (-vv for debug)")
    return p


def _command(prog: str, parser: argparse.ArgumentParser, argv: list[str], body: Callable[[argparse.Namespace], int],
             interrupted: str) -> int:
    """Parse ``argv``, run ``body`` inside the command's logging, map known errors to one line and an exit code."""
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) and usage errors (3)
        return int(exc.code or 0)
    with command_logging(args.verbose):
        try:
            return body(args)
        except LsqCalibError as exc:
            print(f"{prog}: error: {str(exc).splitlines()[0]}", file=sys.stderr)
            return exc.exit_code
        except OSError as exc:  # a file system refusal the checks could not foresee
            from ..app import os_error_message

            print(f"{prog}: error: {os_error_message(exc)}", file=sys.stderr)
            return InputError.exit_code
        except KeyboardInterrupt:
            print(f"{prog}: interrupted{interrupted}", file=sys.stderr)
            return 130


def batch_main(argv: list[str]) -> int:
    """``lsq-calib batch``; returns the exit code."""
    return _command("lsq-calib batch", build_batch_parser(), argv, _batch,
                    " (fleet.csv holds the jobs done so far; run again to resume)")


def _batch(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .batch import ERROR, JobRecord, calibrate_many
    from .manifest import read_manifest

    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    jobs = read_manifest(args.manifest)
    out = args.out or Path("outputs") / f"batch-{args.manifest.stem}"
    bar = tqdm(total=len(jobs), desc="jobs", unit="job", disable=None)

    def progress(done: int, total: int, record: JobRecord) -> None:
        bar.update(1)
        bar.set_postfix_str(f"{record.name}: {record.status}" + (" (resumed)" if record.resumed else ""))
        if record.status == ERROR:
            tqdm.write(f"lsq-calib batch: {record.name}: error: {record.message}", file=sys.stderr)

    client = None
    quiet = logging.getLogger("distributed"), logging.getLogger("distributed").level
    if args.verbose < 2:  # the cluster's own INFO lines (workers starting, closing) are not the user's concern
        quiet[0].setLevel(logging.WARNING)
    try:
        if args.scheduler:
            from distributed import Client

            client = Client(args.scheduler)
        records = calibrate_many(jobs, client, out=out, workers=args.workers,
                                 memory_per_worker=args.memory_per_worker, force=args.force, progress=progress)
    finally:
        bar.close()
        if client is not None:
            client.close()
        quiet[0].setLevel(quiet[1])
    print((Path(out) / "fleet.md").read_text(), end="")
    print(f"results: {out}")
    statuses = {r.status for r in records}
    if statuses & {ERROR, "failed"}:
        return 6
    return 4 if "poorly_constrained" in statuses else 0


def build_check_parser() -> argparse.ArgumentParser:
    from ..cli import build_parser

    p = ArgumentParser(prog="lsq-calib check", epilog=CHECK_EXIT_HELP, description=(
        "Does the extrinsic in service still hold for this drive? A short local fit from it (finest level only, a "
        "few frames) measures the change, with its covariance and Mahalanobis distance, and says consistent, "
        "drifted or cannot tell. Writes OUT/check.json."))
    p.add_argument("--extrinsic", type=Path, required=True,
                   help="the extrinsic in service, T_cam_lidar: a 4x4 matrix file (JSON/YAML nested list or 16 "
                   "numbers, a mapping with key T_cam_lidar such as a result.json's, or text)")
    p.add_argument("--check-frames", type=int, default=6, metavar="N", help="frames the fit uses, spread over the drive")
    p.add_argument("--drift-limit", default="2,0.2", metavar="DEG,M",
                   help="largest drift the check measures; beyond it the fit is undone and the check cannot tell")
    p.add_argument("--tolerance", default="0.2,0.02", metavar="DEG,M",
                   help="smallest change that counts as a drift, degrees and metres")
    p.add_argument("--out", type=Path, default=None,
                   help="folder of check.json (and the odometry cache) (default: outputs/check-<time>)")
    for action in build_parser()._actions:  # the dataset options, exactly as lsq-calib has them
        if action.dest in DATASET_OPTIONS:
            p._add_action(action)
    return p


def check_main(argv: list[str]) -> int:
    """``lsq-calib check``; returns the exit code."""
    return _command("lsq-calib check", build_check_parser(), argv, _check, "")


def _check(args: argparse.Namespace) -> int:
    from ..app import open_sequence, prepare_out_dir, with_odometry_poses, write_json
    from ..cli import run_config_from_args
    from ..eval.specs import parse_pair
    from ..initial import read_transform_file
    from ..verdict import StartUncertainty
    from .drift import CheckConfig, check

    T_service = read_transform_file(args.extrinsic)
    limit = parse_pair(args.drift_limit, "--drift-limit")
    tolerance = parse_pair(args.tolerance, "--tolerance")
    config = CheckConfig(frames=args.check_frames, drift_limit=StartUncertainty(*limit),
                         tolerance_deg=tolerance[0], tolerance_m=tolerance[1])
    run = run_config_from_args(argparse.Namespace(**vars(args), init="auto", init_uncertainty=None, starts=1,
                                                  ablation=None))
    sequence = open_sequence(run.dataset, synthetic=run.synthetic, root=run.root, seq=run.seq, path=run.path,
                             camera=run.camera, frames=run.frames, drive=run.drive)
    out = prepare_out_dir(run.out, "check", run.force)
    if not sequence.has_poses:
        sequence, _ = with_odometry_poses(sequence, out / "lidar_odometry.npz", run.odometry)
    result = check(sequence, T_service, config, run.calibration)
    write_json(out / "check.json", {**result.as_dict(), "extrinsic_file": str(args.extrinsic),
                                    "dataset": sequence.name, "pose_source": sequence.pose_source})
    print(result.table(results=str(out / "check.json")))
    return result.exit_code
