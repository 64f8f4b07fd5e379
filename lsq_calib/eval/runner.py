"""The evaluation loop: open every dataset, then calibrate it from every start for every ablation."""
from __future__ import annotations

import logging
import math
import re
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from ..app import default_camera, open_sequence, prepare_out_dir, with_odometry_poses, write_json
from ..calibrate import CalibrationResult, calibrate
from ..config import CalibrationConfig
from ..config_file import apply_overrides
from ..datasets.base import Sequence
from ..errors import LsqCalibError
from ..metrics import calibration_error
from ..verdict import StartUncertainty
from .records import RunRecord, peak_rss_mib, within_two_sigma
from .specs import DatasetSpec, EvalConfig, Start, initial_extrinsics, parse_dataset_spec
from .tables import write_results_csv, write_tables

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str], None]

_NAN3 = (math.nan, math.nan, math.nan)


def run_once(sequence: Sequence, spec: DatasetSpec, ablation: str, start: Start, calibration: CalibrationConfig,
             config: EvalConfig, pose_error: str | None = None, pictures_dir: Path | None = None) -> RunRecord:
    """Calibrate ``sequence`` from ``start``; a :class:`LsqCalibError` becomes a failed record.

    With ``pose_error`` (the dataset's LiDAR odometry failed) nothing is run and the record says so.
    With ``pictures_dir`` the run's pictures are written there (:func:`lsq_calib.pipeline.write_pictures`)
    and timed as its ``pictures`` phase.
    """
    T_gt = np.asarray(sequence.T_cam_lidar_gt, float)
    init = calibration_error(start.T_cam_lidar, T_gt)
    dataset = spec.label
    common = dict(dataset=dataset, dataset_spec=spec.text, sequence=sequence.name, n_frames=len(sequence),
                  pose_source=sequence.pose_source, ablation=ablation, start=start.label, start_group=start.group,
                  start_index=start.index,
                  perturbation_deg=start.perturbation_deg, perturbation_m=start.perturbation_m,
                  calibration_seed=calibration.seed, E_r_init_deg=init.rotation_deg, E_t_init_m=init.translation_m,
                  T_cam_lidar_init=tuple(float(v) for v in np.ravel(start.T_cam_lidar)))

    def failed(error: str, wall_time_s: float) -> RunRecord:
        return RunRecord(**common, status="failed", error=error.splitlines()[0] if error else "failed",
                         E_r_deg=math.nan, E_t_m=math.nan, rotation_axes_deg=_NAN3, translation_axes_m=_NAN3,
                         std_translation_m=_NAN3, std_rotation_deg=_NAN3, within_2sigma=(None,) * 6,
                         converged=False, success=False, wall_time_s=wall_time_s, peak_rss_mib=peak_rss_mib(),
                         n_gaussians=0, warnings=(), T_cam_lidar=(math.nan,) * 16)

    if pose_error is not None:
        return failed(pose_error, 0.0)
    t0 = time.perf_counter()
    try:
        stated = (StartUncertainty(start.perturbation_deg, start.perturbation_m)
                  if start.perturbation_deg > 0 and start.perturbation_m > 0 else None)  # NaN: axis-aligned
        result: CalibrationResult = calibrate(sequence, calibration, T_cam_lidar_init=start.T_cam_lidar,
                                              start_uncertainty=stated)
    except LsqCalibError as exc:
        log.info("%s / %s / %s failed: %s: %s", dataset, ablation, start.label, type(exc).__name__, exc)
        return failed(f"{type(exc).__name__}: {exc}", time.perf_counter() - t0)
    wall = time.perf_counter() - t0
    phases = tuple((k, float(v)) for k, v in result.timings_s.items())
    if pictures_dir is not None:
        phases += (("pictures", _write_pictures(sequence, start.T_cam_lidar, result, pictures_dir)),)
    err = calibration_error(result.T_cam_lidar, T_gt)
    std_t = tuple(float(v) for v in result.std_translation_m)
    std_r = tuple(float(v) for v in result.std_rotation_deg)
    return RunRecord(
        **common, status="ok", error="", E_r_deg=err.rotation_deg, E_t_m=err.translation_m,
        rotation_axes_deg=err.rotation_axes_deg, translation_axes_m=err.translation_axes_m,
        std_translation_m=std_t, std_rotation_deg=std_r,  # type: ignore[arg-type]
        within_2sigma=within_two_sigma(result.T_cam_lidar, T_gt, np.array(std_t), np.array(std_r)),
        converged=bool(result.converged),
        success=bool(err.rotation_deg <= config.success_rotation_deg
                     and err.translation_m <= config.success_translation_m),
        wall_time_s=wall, peak_rss_mib=peak_rss_mib(), n_gaussians=int(result.n_gaussians),
        warnings=tuple(result.warnings), T_cam_lidar=tuple(float(v) for v in np.ravel(result.T_cam_lidar)),
        verdict=result.status, verdict_reasons=tuple(result.verdict.reasons),
        phase_s=phases,
    )


def _write_pictures(sequence: Sequence, T_init: np.ndarray, result: CalibrationResult, out_dir: Path) -> float:
    """Write the pictures of ``lsq-calib run`` (its default settings) into ``out_dir``; seconds taken."""
    from ..pipeline import RunConfig, write_pictures

    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    write_pictures(sequence, T_init, result, out_dir, RunConfig(), show_progress=False)
    return time.perf_counter() - t0


def open_spec(spec: DatasetSpec, config: EvalConfig) -> Sequence:
    """The sequence of a spec (:func:`lsq_calib.app.open_sequence`), frame selection and the
    synthetic overrides applied; it must have a ground truth.

    Raises
    ------
    ConfigError : the dataset has no ground-truth extrinsic, too few frames, or a bad frame selection.
    InputError : from the adaptor, naming the file or folder.
    """
    synthetic = None
    if spec.kind == "synthetic":
        from ..datasets.synthetic import PRESETS

        synthetic = apply_overrides(PRESETS[spec.preset or "default"], dict(config.synthetic_overrides), "synthetic")
    return open_sequence(spec.kind, synthetic=synthetic, root=spec.root, seq=spec.seq, path=spec.path,
                         camera=config.camera or default_camera(spec.kind), frames=config.frames,
                         name=f"dataset '{spec.text}'",
                         need_ground_truth=True)


def odometry_cache_path(out_dir: Path, spec: DatasetSpec) -> Path:
    """``OUT/odometry/<dataset label>.npz`` (labels are unique within an evaluation)."""
    return out_dir / "odometry" / (_file_name(spec.label) + ".npz")


def _file_name(text: str) -> str:
    """``text`` with every run of characters other than letters, digits, ``_``, ``.``, ``-`` made one ``_``."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)


def with_eval_poses(sequence: Sequence, config: EvalConfig, cache: Path) -> Sequence:
    """The sequence with LiDAR poses: its own (``poses="auto"``) or LiDAR odometry, cached in
    ``cache`` (reused when it matches the scans and the odometry config)."""
    if sequence.has_poses and config.poses == "auto":
        return sequence
    t0 = time.perf_counter()
    sequence, _ = with_odometry_poses(sequence, cache, config.odometry)
    log.info("%s: LiDAR odometry %.1f s (cache %s)", sequence.name, time.perf_counter() - t0, cache)
    return sequence


def _poses_or_error(sequence: Sequence, spec: DatasetSpec, config: EvalConfig, out_dir: Path,
                    say: ProgressCallback) -> tuple[Sequence, str | None]:
    """The sequence with the poses the evaluation uses, or with the odometry's error (its runs then fail)."""
    if sequence.has_poses and config.poses == "auto":
        return sequence, None
    say(f"{spec.label}: estimating LiDAR poses (odometry, cached in {out_dir / 'odometry'})")
    try:
        return with_eval_poses(sequence, config, odometry_cache_path(out_dir, spec)), None
    except LsqCalibError as exc:  # the other datasets still run
        error = f"LiDAR odometry failed: {type(exc).__name__}: {exc}"
        say(f"{spec.label}: {error}; its runs are recorded as failed")
        return sequence, error


def run_eval(config: EvalConfig, progress: ProgressCallback | None = None) -> list[RunRecord]:
    """Run every dataset x ablation x start and write the result folder (see :mod:`lsq_calib.eval`).

    Every dataset is opened (and checked for a ground truth) before the first run, so a bad spec
    fails at once. ``results.csv`` is rewritten after each run, and the tables are written even
    when the loop is interrupted, for the runs done so far.

    Parameters
    ----------
    config : :class:`EvalConfig`.
    progress : called with one line per run (and one per dataset while poses are estimated).

    Returns
    -------
    list[RunRecord] : in run order (dataset, ablation, start).

    Raises
    ------
    InputError : a dataset cannot be read, or the result folder exists and is not empty
        (without ``force``).
    ConfigError : a bad spec or a dataset without ground truth.

    A run whose calibration raises :class:`LsqCalibError`, or every run of a dataset whose LiDAR
    odometry fails, is recorded as failed (``status``, ``error``) and the loop goes on.
    """
    say = progress or (lambda text: None)
    specs = [parse_dataset_spec(text, config.root) for text in config.datasets]
    sequences = [open_spec(spec, config) for spec in specs]
    out_dir = prepare_out_dir(config.out, "eval", config.force)
    write_json(out_dir / "eval_config.json", asdict(config))
    total = len(specs) * len(config.ablations) * config.starts_per_dataset
    records: list[RunRecord] = []
    try:
        for spec, sequence in zip(specs, sequences):
            sequence, pose_error = _poses_or_error(sequence, spec, config, out_dir, say)
            starts = initial_extrinsics(config, sequence.T_cam_lidar_gt)
            for ablation in config.ablations:
                base = config.ablation_config(ablation)
                for start in starts:
                    calibration = replace(base, seed=base.seed + start.index)
                    pictures_dir = (out_dir / "pictures" / _file_name(f"{spec.label}_{ablation}_{start.label}")
                                    if config.pictures else None)
                    record = run_once(sequence, spec, ablation, start, calibration, config, pose_error,
                                      pictures_dir)
                    records.append(record)
                    write_results_csv(records, out_dir / "results.csv")
                    say(f"[{len(records)}/{total}] {progress_line(record)}")
    finally:
        if records:
            write_tables(records, config, out_dir)
    return records


def progress_line(r: RunRecord) -> str:
    """One line for the terminal about a finished run."""
    head = f"{r.dataset} | {r.ablation} | {r.start}: "
    if not r.ok:
        return head + f"FAILED after {r.wall_time_s:.1f} s ({r.error})"
    return head + (f"E_r {r.E_r_deg:.3f} deg, E_t {r.E_t_m:.3f} m (start {r.E_r_init_deg:.2f} deg, "
                   f"{r.E_t_init_m:.3f} m), {r.wall_time_s:.1f} s, "
                   f"{'converged' if r.converged else 'not converged'}, peak RSS {r.peak_rss_mib / 1024:.2f} GiB")
