"""``lsq-calib eval`` / ``python -m lsq_calib.eval``: the parser and the entry point."""
from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, replace
from datetime import datetime
from pathlib import Path

from ..ablations import ABLATIONS, ablation_help
from ..app import ArgumentParser, command_logging, prepare_out_dir, write_json
from ..errors import ConfigError, InputError, LsqCalibError
from .merge import merge_results, merged_config
from .runner import run_eval
from .specs import EvalConfig, parse_pair
from .sweep import PAPER_SWEEP_LEVELS
from .tables import write_tables

EXIT_CODES_HELP = (
    "exit codes: 0 ok (failed runs are recorded in the tables), 1 no run succeeded or another "
    "lsq_calib error, 2 bad input file or folder, 3 bad option or configuration, 4 degenerate data and "
    "5 diverged only when raised outside a run (inside one they are recorded), 130 interrupted"
)

DATASET_HELP = (
    "dataset to evaluate, repeatable: synthetic[:PRESET] (presets: default, realistic, dynamic, "
    "degenerate_straight, sparse16, traffic, straight_fast), kitti:SEQ (KITTI odometry sequence under --root), "
    "kitti:DIR (a KITTI odometry sequence folder .../sequences/XX), kitti-raw:DRIVE_DIR (--root: optional "
    "calibration folder), kitti360:ROOT (KITTI-360 in its own layout), folder:DIR (generic format); "
    "default: synthetic:default"
)


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``lsq-calib eval`` (usage errors exit with code 3)."""
    p = ArgumentParser(
        prog="lsq-calib eval",
        description=(
            "Evaluation harness: calibrate each dataset from K seeded starts at exact initial errors "
            "(and the axis-aligned start), for each ablation, and write results.csv (one row per run), "
            "summary.md and summary.csv (mean (std) of E_r [degrees] and E_t [metres] per dataset and on "
            "average, median, 90th percentile, run time, fraction converged; the component table of the "
            "ablations). Every dataset needs a ground-truth extrinsic."
        ),
        epilog=EXIT_CODES_HELP,
    )
    p.add_argument("--dataset", action="append", metavar="SPEC", help=DATASET_HELP)
    p.add_argument("--root", type=Path, default=None,
                   help="KITTI odometry root holding sequences/XX for kitti:SEQ (default: $KITTI_ODOMETRY_ROOT), "
                        "or the calibration folder of kitti-raw drives")
    p.add_argument("--camera", default=None, choices=["cam0", "cam1", "cam2", "cam3"],
                   help="camera to calibrate (default: KITTI cam2, KITTI-360 cam0)")
    p.add_argument("--frames", default=None,
                   help="frame selection start:stop:step applied to every dataset, e.g. 0:40:1 (default: all)")
    p.add_argument("--starts", type=int, default=EvalConfig.n_starts, metavar="K",
                   help="seeded random starts per perturbation size")
    p.add_argument("--perturb", action="append", metavar="DEG,M",
                   help="initial error of the random starts: exactly DEG degrees of rotation about a random "
                        "axis and M metres of translation in a random direction from the ground truth; "
                        "repeatable; default: 2,0.2")
    p.add_argument("--noise-sweep", action="store_true",
                   help="the paper's noise sweep: random starts at each of k deg / 0.1 k m, k = 1..9 (instead of "
                        "--perturb); writes the sweep table in summary.md and noise_sweep.png")
    p.add_argument("--axis-aligned", action=argparse.BooleanOptionalAction, default=EvalConfig.axis_aligned,
                   help="also start from the axis-aligned extrinsic (camera axes on the LiDAR's, zero translation)")
    p.add_argument("--seed", type=int, default=EvalConfig.seed,
                   help="seed of the random starts (start k also uses calibration seed + k for pixel sampling)")
    p.add_argument("--ablation", action="append", metavar="NAME",
                   help=f"calibration variant, repeatable, or 'all': {ablation_help()}; default: full")
    p.add_argument("--config", type=Path, default=None,
                   help="YAML/JSON file with sections calibration (the groups of CalibrationConfig), odometry "
                        "(OdometryConfig), synthetic (SyntheticConfig fields, applied to every preset)")
    p.add_argument("--poses", default=EvalConfig.poses, choices=["auto", "odometry"],
                   help="LiDAR poses: the dataset's own, else LiDAR odometry (auto), or always LiDAR odometry; "
                        "odometry is cached in OUT/odometry/")
    p.add_argument("--success", default=f"{EvalConfig.success_rotation_deg:g},{EvalConfig.success_translation_m:g}",
                   metavar="DEG,M",
                   help="a run succeeds when E_r <= DEG degrees and E_t <= M metres (reported beside the solver's "
                        "converged flag)")
    p.add_argument("--merge", action="append", type=Path, metavar="DIR",
                   help="run nothing: write the tables of the runs in these result folders together (repeatable; "
                        "an evaluation split by dataset, level or session), into --out")
    p.add_argument("--out", type=Path, default=None, help="result folder (default: outputs/eval-<time>)")
    p.add_argument("--force", action="store_true",
                   help="allow writing into an existing, non-empty result folder (reuses its odometry cache)")
    p.add_argument("--pictures", action="store_true",
                   help="also write each run's pictures (those of 'lsq-calib run') into "
                        "OUT/pictures/<dataset>_<ablation>_<start>/")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show the log (-vv for debug)")
    return p


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The :class:`EvalConfig` of parsed arguments (``--config`` applied); :class:`ConfigError`
    for bad values, :class:`InputError` for an unreadable config file."""
    from ..config_file import merge_config_file

    ablations = args.ablation or ["full"]
    if "all" in ablations:
        ablations = list(ABLATIONS)
    success = parse_pair(args.success, "--success")
    if args.noise_sweep and args.perturb:
        raise ConfigError("--noise-sweep sets the perturbations itself: leave out --perturb")
    perturbations = (PAPER_SWEEP_LEVELS if args.noise_sweep
                     else tuple(parse_pair(p, "--perturb") for p in (args.perturb or ["2,0.2"])))
    config = EvalConfig(
        datasets=tuple(args.dataset or ["synthetic:default"]),
        root=args.root,
        camera=args.camera,
        frames=args.frames,
        n_starts=args.starts,
        perturbations=perturbations,
        axis_aligned=args.axis_aligned,
        seed=args.seed,
        ablations=tuple(ablations),
        poses=args.poses,
        success_rotation_deg=success[0],
        success_translation_m=success[1],
        out=args.out,
        force=args.force,
        pictures=args.pictures,
    )
    if args.config is not None:
        config = merge_config_file(config, args.config)
    if config.out is None:  # chosen here so that the caller knows where the tables are
        config = replace(config, out=Path("outputs") / f"eval-{datetime.now():%Y%m%d-%H%M%S}")
    return config


def main(argv: list[str] | None = None) -> int:
    """``python -m lsq_calib.eval`` / ``lsq-calib eval``; returns the exit code."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) and usage errors (3)
        return int(exc.code or 0)
    with command_logging(args.verbose):
        return _main(args)


def _main(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(args)
        if args.merge:
            records = merge_results(args.merge)
            config = merged_config(records, config)
            out_dir = prepare_out_dir(config.out, "eval", config.force)
            write_json(out_dir / "eval_config.json", {**asdict(config), "merged_from": [str(d) for d in args.merge]})
            write_tables(records, config, out_dir)
        else:
            records = run_eval(config, progress=lambda text: print(f"lsq-calib eval: {text}", file=sys.stderr,
                                                                   flush=True))
    except LsqCalibError as exc:
        print(f"lsq-calib eval: error: {exc}".splitlines()[0], file=sys.stderr)
        return exc.exit_code
    except OSError as exc:  # a file system refusal the checks could not foresee
        from ..app import os_error_message

        print(f"lsq-calib eval: error: {os_error_message(exc)}", file=sys.stderr)
        return InputError.exit_code
    except KeyboardInterrupt:
        print("lsq-calib eval: interrupted (the tables hold the runs done so far)", file=sys.stderr)
        return 130
    summary = Path(config.out) / "summary.md"
    if summary.is_file():
        print(summary.read_text(), end="")
        print(f"results: {summary.parent}")
    if not any(r.ok for r in records):
        print(f"lsq-calib eval: error: all {len(records)} runs failed (see {Path(config.out) / 'results.csv'})",
              file=sys.stderr)
        return 1
    return 0
