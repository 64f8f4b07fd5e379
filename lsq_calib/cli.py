"""Command line: parse arguments, call the pipeline, map known errors to messages and exit codes.

``lsq-calib [options]`` calibrates; ``lsq-calib eval [options]`` runs the evaluation harness
(:func:`lsq_calib.eval.main`).

Exit codes: 0 success, 1 other lsq_calib error, 2 bad input file/folder, 3 bad option or
configuration, 4 degenerate data or a poorly constrained direction (result files written),
5 optimisation diverged, 130 interrupted.
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import warnings
from pathlib import Path

from . import __version__
from .errors import DegenerateError, LsqCalibError
from .initial import INIT_HELP

EXIT_CODES_HELP = (
    "exit codes: 0 ok, 1 other error, 2 bad input file or folder, 3 bad option, "
    "4 degenerate data or a poorly constrained direction (the result files are written first), "
    "5 diverged, 130 interrupted. "
    "The evaluation harness: lsq-calib eval --help."
)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows defaults, except where the help text already says it or there is none to show."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, False, 0, argparse.SUPPRESS):
            return text
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lsq-calib",
        description=(
            "Targetless LiDAR-camera extrinsic calibration (T_cam_lidar) from a driving sequence. "
            "Without --dataset it runs on the embedded synthetic street scene."
        ),
        epilog=EXIT_CODES_HELP,
        formatter_class=_HelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"lsq_calib {__version__}")
    p.add_argument(
        "--dataset",
        choices=["synthetic", "kitti", "kitti-raw", "folder"],
        default=None,
        help="kind of data: the built-in synthetic scene, KITTI odometry (--root, --seq), "
        "a KITTI raw drive (--path DRIVE_DIR), or the generic folder format (--path DIR); "
        "default: synthetic",
    )
    p.add_argument("--seq", default="0", help="KITTI odometry sequence number (5 or 05)")
    p.add_argument(
        "--root",
        type=Path,
        default=None,
        help="KITTI odometry root holding sequences/XX (default: $KITTI_ODOMETRY_ROOT)",
    )
    p.add_argument("--path", type=Path, default=None, help="folder of a KITTI raw drive or of the generic format")
    p.add_argument("--frames", default=None, help="frame selection start:stop:step, e.g. 0:40:1 (default: all)")
    p.add_argument("--camera", default="cam2", choices=["cam2", "cam3"], help="KITTI camera to calibrate")
    p.add_argument("--init", default="auto", help=INIT_HELP)
    p.add_argument(
        "--synthetic",
        default="default",
        choices=sorted(__import__("lsq_calib.datasets.synthetic", fromlist=["PRESETS"]).PRESETS),
        help="preset of the built-in synthetic scene (with --dataset synthetic)",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="YAML/JSON file with sections calibration, proxy, render, odometry, synthetic (fields of "
        "CalibrationConfig, ProxyConfig, RenderConfig, OdometryConfig, SyntheticConfig; "
        "see data/tiny_synthetic.yaml)",
    )
    from .pipeline import ABLATION_HELP

    p.add_argument("--ablation", default=None, metavar="NAME[,NAME]", help=ABLATION_HELP)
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
    return p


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
    args = build_parser().parse_args(argv)
    package_logger = logging.getLogger("lsq_calib")
    previous_level = package_logger.level
    try:
        return _main(args)
    finally:
        package_logger.setLevel(previous_level)  # in-process callers (tests, notebooks) keep their logging


def _main(args: argparse.Namespace) -> int:
    """:func:`main` after parsing (the package logger's level is restored by the caller)."""
    # numba falls back from an old TBB to OpenMP and says so on every run: not the user's concern
    warnings.filterwarnings("ignore", message="The TBB threading layer requires")
    level = logging.WARNING if args.verbose == 0 else logging.INFO if args.verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr, force=True)
    if args.verbose == 0:
        # warnings of the library (poorly constrained directions, ...) reach the user via the
        # summary and result.json; the log itself is for -v
        logging.getLogger("lsq_calib").setLevel(logging.ERROR)
    else:
        logging.getLogger("lsq_calib").setLevel(level)
    from dataclasses import replace

    from .datasets.synthetic import PRESETS
    from .pipeline import RunConfig, run

    if args.dataset is None:
        print(
            f"lsq-calib: no --dataset given: running on the built-in synthetic street scene (preset "
            f"'{args.synthetic}', built once and cached); see --help for KITTI and your own data",
            file=sys.stderr,
        )
    config = RunConfig(
        synthetic=PRESETS[args.synthetic],
        dataset=args.dataset or "synthetic",
        seq=args.seq,
        root=args.root,
        path=args.path,
        frames=args.frames,
        camera=args.camera,
        init=args.init,
        seed=args.seed,
        out=args.out,
        force=args.force,
    )
    try:
        if args.config is not None:
            config = config.with_config_file(args.config)
        config = config.with_ablation(args.ablation)
        config = replace(config, calibration=replace(config.calibration, seed=args.seed))
        show_progress = sys.stderr.isatty() or args.verbose > 0
        redirect: contextlib.AbstractContextManager = contextlib.nullcontext()
        if show_progress and args.verbose > 0:
            from tqdm.contrib.logging import logging_redirect_tqdm

            redirect = logging_redirect_tqdm()  # log lines above the progress bars, not through them
        with redirect:
            summary = run(config, show_progress=show_progress)
    except LsqCalibError as exc:
        print(f"lsq-calib: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("lsq-calib: interrupted", file=sys.stderr)
        return 130
    print(summary.table())
    if summary.problem is not None:
        print(f"lsq-calib: error: {summary.problem} (results written to {summary.out_dir})", file=sys.stderr)
        return DegenerateError.exit_code
    return 0
