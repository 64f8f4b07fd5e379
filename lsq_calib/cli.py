"""Command line: parse arguments, call the pipeline, map known errors to messages and exit codes.

``lsq-calib [options]`` calibrates; ``lsq-calib eval [options]`` runs the evaluation harness
(:func:`lsq_calib.eval.main`); ``lsq-calib convert`` writes a ROS bag out in the folder format
(:mod:`lsq_calib.convert`).

Exit codes: 0 success, 1 other lsq_calib error, 2 bad input file/folder, 3 bad option or
configuration, 4 degenerate data, or a ``poorly_constrained`` result (a direction the data leave
unobserved or poorly constrained, or no covariance at all; the result files are written first),
5 optimisation diverged, 6 a ``failed`` result (:mod:`lsq_calib.verdict`; files written first), 130 interrupted.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from . import __version__
from .app import DATASET_KINDS, ArgumentParser, camera_names, command_logging, default_camera
from .errors import LsqCalibError
from .initial import INIT_HELP

if TYPE_CHECKING:
    from .pipeline import RunConfig

EXIT_CODES_HELP = (
    "exit codes: 0 calibrated, 1 other error, 2 bad input file or folder, 3 bad option, "
    "4 degenerate data, or a poorly_constrained result: an unobserved or poorly constrained "
    "direction, or no covariance (the result files are written first), 5 diverged, "
    "6 a failed result: the run walked off, the edges ended worse than they started, the edge term alone moves the answer away, or the "
    "starts disagree (files written first), "
    "130 interrupted. "
    "The evaluation harness: lsq-calib eval --help; many jobs on Dask: lsq-calib batch --help; "
    "does an extrinsic in service still hold: lsq-calib check --help; "
    "a ROS bag written out in the folder format: lsq-calib convert --help."
)


def build_parser() -> argparse.ArgumentParser:
    from .ablations import ablation_help
    from .datasets.synthetic import PRESETS

    p = ArgumentParser(
        prog="lsq-calib",
        description=(
            "Targetless LiDAR-camera extrinsic calibration (T_cam_lidar) from a driving sequence. "
            "Without --dataset it runs on the embedded synthetic street scene."
        ),
        epilog=EXIT_CODES_HELP,
    )
    p.add_argument("--version", action="version", version=f"lsq_calib {__version__}")
    p.add_argument(
        "--dataset",
        choices=list(DATASET_KINDS),
        default=None,
        help="kind of data: the built-in synthetic scene, KITTI odometry (--root, --seq), "
        "a KITTI raw drive (--path DRIVE_DIR), KITTI-360 (--root R [--drive N]), "
        "the generic folder format (--path DIR), or a ROS 1/ROS 2 bag (--path BAG); default: synthetic",
    )
    p.add_argument("--seq", default="0", help="KITTI odometry sequence number (5 or 05)")
    p.add_argument(
        "--root",
        type=Path,
        default=None,
        help="KITTI odometry root holding sequences/XX (default: $KITTI_ODOMETRY_ROOT), or the KITTI-360 root "
        "holding calibration/, data_2d_raw/, data_3d_raw/",
    )
    p.add_argument("--drive", default=None,
                   help="KITTI-360 drive under --root: folder name (2013_05_28_drive_0000_sync) or number (0); "
                   "may be left out when the root holds one drive")
    p.add_argument("--path", type=Path, default=None, help="folder of a KITTI raw drive or of the generic format, or a ROS bag (.bag file or ROS 2 bag folder)")
    p.add_argument("--frames", default=None, help="frame selection start:stop:step, e.g. 0:40:1 (default: all)")
    p.add_argument("--camera", default=None, type=_camera_list,
                   help="camera to calibrate: KITTI cam2 (default) or cam3; KITTI-360 cam0 (default, left) or cam1; "
                   "several, comma-separated (cam2,cam3), calibrate each around the one LiDAR and compare them "
                   "(OUT/<camera>/ and OUT/rig.json)")
    p.add_argument("--init", default="auto", help=INIT_HELP)
    p.add_argument("--init-uncertainty", default=None, metavar="DEG,M",
                   help="how far the start may be from the truth; a stage that takes the extrinsic farther is "
                   "undone, and a run that needs it at the finest level is failed (default: DEG,M of "
                   "--init perturb:DEG,M; 10,1.5 for the axis-aligned guess; 5,0.5 for a file)")
    p.add_argument("--starts", type=int, default=1, metavar="N",
                   help="run N starts (the given one and N-1 drawn at half the start's uncertainty around it), "
                   "report their spread and return the consensus; starts that disagree fail the result")
    p.add_argument("--synthetic", default="default", choices=sorted(PRESETS),
                   help="preset of the built-in synthetic scene (with --dataset synthetic)")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="YAML/JSON file with sections calibration (the groups of CalibrationConfig: schedule, depth, "
        "image, robust, covariance, map, experimental, and seed), odometry (OdometryConfig), synthetic "
        "(SyntheticConfig); see data/tiny_synthetic.yaml",
    )
    p.add_argument("--ablation", default=None, metavar="NAME[,NAME]",
                   help="comma list of calibration variants (the paper's ablations): " + ablation_help())
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the random initial perturbation (--init perturb:DEG,M) and of the calibration's "
        "pixel sampling (overrides calibration.seed of --config; default 0)",
    )
    p.add_argument("--out", type=Path, default=None, help="result folder (default: outputs/<dataset>-<time>)")
    p.add_argument("--force", action="store_true", help="allow writing into an existing, non-empty result folder")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show the log (-vv for debug)")
    from .convert import add_bag_options

    add_bag_options(p)
    return p


#: camera names --camera takes (one, or several comma-separated)
CAMERA_NAMES = ("cam0", "cam1", "cam2", "cam3")


def _camera_list(text: str) -> str:
    """``--camera`` value: one name of :data:`CAMERA_NAMES` or several, comma-separated, none twice."""
    from .errors import ConfigError

    try:
        names = camera_names(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    bad = [n for n in names if n not in CAMERA_NAMES]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown camera '{bad[0]}' (choose from {', '.join(CAMERA_NAMES)}, "
                                         "or several comma-separated)")
    return ",".join(names)


def _run_eval(argv: list[str]) -> int:
    """``lsq-calib eval ...``: the evaluation harness, imported only when asked for."""
    import importlib

    try:
        eval_module = importlib.import_module("lsq_calib.eval")
    except ModuleNotFoundError as exc:
        if exc.name != "lsq_calib.eval":
            raise
        print("lsq-calib: error: the evaluation harness (lsq_calib.eval) is not installed in this version", file=sys.stderr)
        return 1
    return int(eval_module.main(argv))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``lsq-calib`` and ``python -m lsq_calib``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "eval":
        return _run_eval(argv[1:])
    if argv and argv[0] == "convert":
        from . import convert

        return convert.main(argv[1:])
    if argv and argv[0] == "diag":
        from . import diag

        return diag.main(argv[1:])
    if argv and argv[0] in ("batch", "check"):
        from .fleet import cli as fleet_cli

        return fleet_cli.batch_main(argv[1:]) if argv[0] == "batch" else fleet_cli.check_main(argv[1:])
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) and usage errors (3)
        return int(exc.code or 0)
    # bars on a terminal; elsewhere (a CI log, nohup, a pipe) one plain line per step
    show_progress = sys.stderr.isatty()
    with command_logging(args.verbose, progress_bars=show_progress, progress_lines=not show_progress):
        return _main(args, show_progress)


def run_config_from_args(args: argparse.Namespace) -> RunConfig:
    """The :class:`~lsq_calib.pipeline.RunConfig` of parsed arguments: ``--config``, then
    ``--ablation``, then ``--seed`` applied; :class:`ConfigError` / :class:`InputError` when bad."""
    from dataclasses import replace

    from .ablations import parse_ablations, with_ablations
    from .config_file import merge_config_file
    from .convert import bag_options_from_args
    from .datasets.synthetic import PRESETS
    from .errors import ConfigError
    from .initial import start_uncertainty
    from .pipeline import RunConfig

    if args.starts < 1:
        raise ConfigError(f"--starts must be >= 1, got {args.starts}")
    start_uncertainty(args.init, args.init_uncertainty)  # checked before anything runs
    config = RunConfig(
        synthetic=PRESETS[args.synthetic],
        dataset=args.dataset or "synthetic",
        seq=args.seq,
        root=args.root,
        path=args.path,
        frames=args.frames,
        camera=args.camera or default_camera(args.dataset or "synthetic"),
        drive=args.drive,
        dataset_options=bag_options_from_args(args) if args.dataset == "rosbag" else {},
        init=args.init,
        init_uncertainty=args.init_uncertainty,
        starts=args.starts,
        seed=args.seed,
        out=args.out,
        force=args.force,
    )
    if args.config is not None:
        config = merge_config_file(config, args.config)
    calibration = with_ablations(config.calibration, parse_ablations(args.ablation))
    return replace(config, calibration=replace(calibration, seed=args.seed))


def _main(args: argparse.Namespace, show_progress: bool) -> int:
    """:func:`main` after parsing, inside the command's logging."""
    from .pipeline import run

    if args.dataset is None:
        print(
            f"lsq-calib: no --dataset given: running on the built-in synthetic street scene (preset "
            f"'{args.synthetic}', built once and cached); see --help for KITTI and your own data",
            file=sys.stderr,
        )
    try:
        config = run_config_from_args(args)
        from .multicamera import is_rig, run_cameras

        if is_rig(config):
            rig = run_cameras(config, show_progress=show_progress)
            for camera, summary in zip(rig.cameras, rig.summaries):
                print(f"--- {camera}\n{summary.table()}\n")
            print(rig.table())
            return rig.exit_code
        summary = run(config, show_progress=show_progress)
    except LsqCalibError as exc:
        print(f"lsq-calib: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:  # a file system refusal the checks could not foresee (a full disk, ...)
        from .app import os_error_message
        from .errors import InputError

        print(f"lsq-calib: error: {os_error_message(exc)}", file=sys.stderr)
        return InputError.exit_code
    except KeyboardInterrupt:
        print("lsq-calib: interrupted", file=sys.stderr)
        return 130
    print(summary.table())
    code = summary.result.verdict.exit_code
    if code and summary.problems:
        first, more = summary.problems[0].message, len(summary.problems) - 1
        also = f"; {more} more in result.json" if more else ""
        print(f"lsq-calib: error: {first} (results written to {summary.out_dir}{also})", file=sys.stderr)
    return code
