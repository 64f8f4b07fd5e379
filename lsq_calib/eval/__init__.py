"""Evaluation harness: seeded calibration runs over datasets and ablations, paper-style tables.

For every dataset of an :class:`EvalConfig` and every ablation, :func:`run_eval` calls
:func:`lsq_calib.calibrate.calibrate` from the same seeded set of initial extrinsics (``K`` starts
per perturbation size, each at an exact rotation / translation error from the ground truth,
plus optionally the axis-aligned start) and records one :class:`RunRecord` per run. It writes
into the result folder:

``results.csv``
    one row per run: errors E_r / E_t (the paper's definitions, :mod:`lsq_calib.metrics`) and
    per-axis errors, initial errors, per-axis sigmas, the 2-sigma check per axis, the solver's
    converged flag, wall time, process peak RSS, warnings, the estimate.
``summary.md``, ``summary.csv``
    the accuracy table in the format of the paper's KITTI table (per dataset and start set:
    mean (std) of E_r [deg] and E_t [m], plus median, 90th percentile, median run time, fraction
    converged, fraction within the success thresholds, fraction within 2 sigma; an "Average" row)
    and, with several ablations, the component table (per dataset and ablation, same columns
    and the runs' verdicts); with several perturbation sizes, the noise sweep table.
``noise_sweep.png``
    with several perturbation sizes (``--noise-sweep``: the paper's nine): E_r and E_t against
    the initial error (:mod:`.sweep`).
``eval_config.json``
    the effective configuration; ``odometry/*.npz``: cached LiDAR odometry of datasets without
    poses (reused when the folder is reused with ``--force``).

Command line: ``python -m lsq_calib.eval --help`` (or ``python -m lsq_calib eval``).

Modules: :mod:`.specs` (dataset specs, :class:`EvalConfig`, the starts), :mod:`.records` (one
run's :class:`RunRecord`), :mod:`.runner` (:func:`run_once`, :func:`run_eval`), :mod:`.tables`
(summaries, markdown and CSV), :mod:`.sweep` (the noise sweep), :mod:`.merge` (the tables of several result folders,
``--merge``), :mod:`.cli` (parser and :func:`main`). The ablations are those of
:mod:`lsq_calib.ablations`, the config file is read by :mod:`lsq_calib.config_file`.
"""
from __future__ import annotations

from ..ablations import ABLATIONS
from ..app import DATASET_KINDS, ODOMETRY_POSE_SOURCE
from .cli import EXIT_CODES_HELP, build_parser, config_from_args, main
from .merge import merge_results, merged_config
from .records import AXES, RunRecord, peak_rss_mib, read_results_csv, record_from_row, within_two_sigma
from .runner import odometry_cache_path, open_spec, progress_line, run_eval, run_once, with_eval_poses
from .specs import DatasetSpec, EvalConfig, Start, initial_extrinsics, parse_dataset_spec, parse_pair, start_group
from .sweep import PAPER_SWEEP_LEVELS, SweepLevel, largest_holding_level, sweep_levels, sweep_markdown, sweep_plot
from .tables import (
    SWITCHES,
    SummaryRow,
    fmt,
    markdown_summary,
    mean_std,
    summarise,
    summary_rows,
    switches,
    write_results_csv,
    write_tables,
)

__all__ = [
    "ABLATIONS", "AXES", "DATASET_KINDS", "EXIT_CODES_HELP", "ODOMETRY_POSE_SOURCE", "PAPER_SWEEP_LEVELS", "SWITCHES",
    "DatasetSpec", "SweepLevel", "largest_holding_level", "sweep_levels", "sweep_markdown", "sweep_plot",
    "EvalConfig", "RunRecord", "Start", "SummaryRow", "build_parser", "config_from_args", "fmt",
    "initial_extrinsics", "main", "markdown_summary", "mean_std", "odometry_cache_path", "open_spec",
    "parse_dataset_spec", "parse_pair", "peak_rss_mib", "progress_line", "run_eval", "run_once", "start_group",
    "summarise", "summary_rows", "switches", "with_eval_poses", "within_two_sigma", "write_results_csv",
    "merge_results", "merged_config", "read_results_csv", "record_from_row",
    "write_tables",
]
