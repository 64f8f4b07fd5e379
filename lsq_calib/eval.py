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
    and, with several ablations, the component table (one row per ablation, same columns).
``eval_config.json``
    the effective configuration; ``odometry/*.npz``: cached LiDAR odometry of datasets without
    poses (reused when the folder is reused with ``--force``).

Command line: ``python -m lsq_calib.eval --help`` (or ``python -m lsq_calib eval``).
"""
from __future__ import annotations

import argparse
import csv
import logging
import math
import re
import resource
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .calibrate import CalibrationConfig, CalibrationResult, calibrate
from .datasets.base import Sequence
from .errors import ConfigError, LsqCalibError
from .geometry import se3_inverse, se3_log
from .metrics import axis_aligned_extrinsic, calibration_error, sample_initial_extrinsics
from .odometry import OdometryConfig, cached_lidar_poses

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str], None]

#: Ablation name -> switches of :class:`CalibrationConfig` it turns off (on top of the base config).
#: ``base`` is the paper's "Base" row (no gradient decoupling, no dense depth anchoring).
ABLATIONS: dict[str, dict[str, bool]] = {
    "full": {},
    "base": {"gradient_decoupling": False, "dense_depth": False},
    "no-decoupling": {"gradient_decoupling": False},
    "no-dense-depth": {"dense_depth": False},
    "no-soft-mask": {"soft_mask": False},
    "no-reprojection": {"reprojection": False},
    "no-edges": {"edge_alignment": False},
}

DATASET_KINDS = ("synthetic", "kitti", "kitti-raw", "folder")

AXES = ("tx", "ty", "tz", "rx", "ry", "rz")

ODOMETRY_POSE_SOURCE = "lidar odometry (scan-to-map point-to-plane ICP)"

EXIT_CODES_HELP = (
    "exit codes: 0 ok (failed runs are recorded in the tables), 1 no run succeeded or another "
    "lsq_calib error, 2 bad input file or folder, 3 bad option or configuration, 4 degenerate data and "
    "5 diverged only when raised outside a run (inside one they are recorded), 130 interrupted"
)


# ------------------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class DatasetSpec:
    """A parsed ``--dataset`` value.

    Attributes
    ----------
    text : the spec as given (``"synthetic:default"``, ``"kitti:05"``, ``"kitti-raw:DIR"``).
    kind : a kind of :mod:`lsq_calib.datasets.registry` (``synthetic``, ``kitti``, ...).
    preset : synthetic preset name (``synthetic`` only).
    seq : KITTI odometry sequence (``kitti`` only).
    root : KITTI odometry root (``kitti``), or calibration folder (``kitti-raw``); may be ``None``.
    path : drive or folder (``kitti-raw``, ``folder``).
    """

    text: str
    kind: str
    preset: str | None = None
    seq: str | None = None
    root: Path | None = None
    path: Path | None = None

    @property
    def label(self) -> str:
        """Short name for the tables: ``synthetic:default``, ``kitti:05``, ``kitti:<root name>/00``,
        ``kitti-raw:<drive>``, ``folder:<name>``."""
        if self.kind == "synthetic":
            return f"synthetic:{self.preset}"
        if self.kind == "kitti":
            from_path = not self.text.partition(":")[2].strip().isdigit()
            return f"kitti:{Path(self.root or '').name}/{self.seq}" if from_path else f"kitti:{self.seq}"
        return f"{self.kind}:{Path(self.path or '').name}"


def parse_dataset_spec(text: str, root: Path | None = None) -> DatasetSpec:
    """Parse ``KIND[:ARG]``.

    ``synthetic[:PRESET]`` (default preset ``default``); ``kitti:SEQ`` (sequence number, with
    ``root``) or ``kitti:DIR`` (a sequence folder ``.../sequences/XX``: root and number from the
    path); ``kitti-raw:DRIVE_DIR`` (``root``: optional calibration folder); ``folder:DIR``.

    Raises
    ------
    ConfigError : unknown kind or preset, or a missing argument.
    """
    from .datasets.synthetic import PRESETS

    kind, _, arg = text.strip().partition(":")
    arg = arg.strip()
    if kind not in DATASET_KINDS:
        raise ConfigError(f"dataset spec '{text}': unknown kind '{kind}'; use one of "
                          "synthetic[:PRESET], kitti:SEQ (with --root) or kitti:SEQUENCE_DIR, "
                          "kitti-raw:DRIVE_DIR, folder:DIR")
    if kind == "synthetic":
        preset = arg or "default"
        if preset not in PRESETS:
            raise ConfigError(f"dataset spec '{text}': unknown synthetic preset '{preset}'; "
                              f"choose one of {', '.join(sorted(PRESETS))}")
        return DatasetSpec(text, kind, preset=preset)
    if not arg:
        what = {"kitti": "a sequence number (kitti:05, with --root) or a sequence folder",
                "kitti-raw": "the drive folder (kitti-raw:.../2011_09_26_drive_0060_sync)",
                "folder": "the folder (folder:DIR)"}[kind]
        raise ConfigError(f"dataset spec '{text}' needs {what}")
    if kind == "kitti":
        if arg.isdigit():
            return DatasetSpec(text, kind, seq=arg, root=root)
        seq_dir = Path(arg)
        return DatasetSpec(text, kind, seq=seq_dir.name, root=seq_dir.parent.parent)
    return DatasetSpec(text, kind, root=root if kind == "kitti-raw" else None, path=Path(arg))


def parse_pair(text: str, option: str) -> tuple[float, float]:
    """``"DEG,M"`` -> ``(deg, m)``, both finite and >= 0; :class:`ConfigError` otherwise."""
    try:
        deg_text, m_text = text.split(",")
        pair = (float(deg_text), float(m_text))
    except ValueError:
        raise ConfigError(f"{option} '{text}' must look like DEG,M (degrees, metres), e.g. 2,0.2") from None
    if not all(math.isfinite(v) and v >= 0 for v in pair):
        raise ConfigError(f"{option} '{text}': both numbers must be finite and >= 0")
    return pair


@dataclass(frozen=True)
class EvalConfig:
    """What an evaluation runs; written to ``eval_config.json`` in the result folder.

    Attributes
    ----------
    datasets : dataset specs (:func:`parse_dataset_spec`), e.g. ``("synthetic:default", "kitti:05")``.
    root : KITTI odometry root for ``kitti:SEQ`` specs (default ``$KITTI_ODOMETRY_ROOT``), or the
        calibration folder of ``kitti-raw`` specs.
    camera : KITTI camera (``"cam2"``).
    frames : frame selection ``"start:stop:step"`` applied to every dataset (``None``: all).
    n_starts : K, seeded random starts per perturbation size.
    perturbations : ``(degrees, metres)`` exact initial errors of the random starts.
    axis_aligned : also run from the axis-aligned start (camera axes on the LiDAR's, zero
        translation: the paper's protocol).
    seed : seed of the random starts (the same starts for every ablation); the calibration seed
        of start ``k`` is ``calibration.seed + k``.
    ablations : names of :data:`ABLATIONS`, applied on top of ``calibration``.
    calibration : the base calibration settings.
    synthetic_overrides : ``(field, value)`` pairs applied to every synthetic preset.
    odometry : settings of the LiDAR odometry for datasets without poses.
    poses : ``"auto"`` (the dataset's poses, LiDAR odometry when it has none) or ``"odometry"``
        (always LiDAR odometry).
    success_rotation_deg, success_translation_m : a run "succeeds" when E_r and E_t are both at or
        below these (reported next to the solver's own converged flag).
    out : result folder (``None``: ``outputs/eval-<time>``, chosen by :func:`run_eval`).
    force : allow writing into an existing, non-empty result folder.
    """

    datasets: tuple[str, ...] = ("synthetic:default",)
    root: Path | None = None
    camera: str = "cam2"
    frames: str | None = None
    n_starts: int = 5
    perturbations: tuple[tuple[float, float], ...] = ((2.0, 0.2),)
    axis_aligned: bool = True
    seed: int = 0
    ablations: tuple[str, ...] = ("full",)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    synthetic_overrides: tuple[tuple[str, Any], ...] = ()
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    poses: str = "auto"
    success_rotation_deg: float = 0.5
    success_translation_m: float = 0.1
    out: Path | None = None
    force: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "datasets", tuple(self.datasets))
        object.__setattr__(self, "ablations", tuple(self.ablations))
        object.__setattr__(self, "perturbations", tuple((float(d), float(m)) for d, m in self.perturbations))
        object.__setattr__(self, "synthetic_overrides",
                           tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in self.synthetic_overrides))
        if not self.datasets:
            raise ConfigError("no dataset to evaluate: give at least one --dataset")
        unknown = [a for a in self.ablations if a not in ABLATIONS]
        if unknown or not self.ablations:
            raise ConfigError(f"unknown ablation(s) {', '.join(unknown) or '(none given)'}; "
                              f"choose from {', '.join(ABLATIONS)}")
        if len(set(self.ablations)) != len(self.ablations):
            raise ConfigError(f"ablations listed twice: {', '.join(self.ablations)}")
        if self.n_starts < 0:
            raise ConfigError(f"n_starts must be >= 0, got {self.n_starts}")
        if any(not (math.isfinite(d) and math.isfinite(m) and d >= 0 and m >= 0) for d, m in self.perturbations):
            raise ConfigError(f"perturbations must be finite (deg, m) >= 0, got {self.perturbations}")
        if self.n_starts * len(self.perturbations) + int(self.axis_aligned) == 0:
            raise ConfigError("no initial extrinsic to start from: n_starts and perturbations give none "
                              "and the axis-aligned start is off")
        if self.poses not in ("auto", "odometry"):
            raise ConfigError(f"poses must be 'auto' or 'odometry', got '{self.poses}'")
        if not (self.success_rotation_deg > 0 and self.success_translation_m > 0):
            raise ConfigError("success thresholds must be positive (degrees, metres)")
        labels = [parse_dataset_spec(text, self.root).label for text in self.datasets]
        if len(set(labels)) != len(labels):
            raise ConfigError(f"datasets listed twice: {', '.join(labels)}")

    def with_config_file(self, path: str | Path) -> "EvalConfig":
        """This config with a ``--config`` file's sections applied (:mod:`lsq_calib.config_file`):
        ``calibration`` (with ``proxy`` and ``render`` either nested in it or as their own
        sections), ``odometry`` and ``synthetic`` (applied to every synthetic preset)."""
        from .config_file import apply_overrides, read_config_file
        from .datasets.synthetic import PRESETS

        sections = read_config_file(path)
        calibration_section = dict(sections.get("calibration", {}))
        nested = {name: calibration_section.pop(name) for name in ("proxy", "render")
                  if isinstance(calibration_section.get(name), dict)}
        calibration = apply_overrides(self.calibration, calibration_section, "calibration")
        for name in ("proxy", "render"):
            overrides = {**nested.get(name, {}), **sections.get(name, {})}
            if overrides:
                section = apply_overrides(getattr(calibration, name), overrides, name)
                calibration = replace(calibration, **{name: section})
        out = replace(self, calibration=calibration)
        if "odometry" in sections:
            out = replace(out, odometry=apply_overrides(self.odometry, sections["odometry"], "odometry"))
        if "synthetic" in sections:
            merged = {**dict(self.synthetic_overrides), **sections["synthetic"]}
            apply_overrides(PRESETS["default"], merged, "synthetic")  # unknown fields fail now, not later
            out = replace(out, synthetic_overrides=tuple(merged.items()))
        return out

    def ablation_config(self, name: str) -> CalibrationConfig:
        """The calibration settings of ablation ``name``."""
        return replace(self.calibration, **ABLATIONS[name])


# ------------------------------------------------------------------------------ starts
@dataclass(frozen=True)
class Start:
    """One initial extrinsic of the evaluation.

    Attributes
    ----------
    label : ``"2 deg / 0.2 m #3"`` or ``"axis-aligned"``.
    group : the start set it belongs to (``"2 deg / 0.2 m"``, ``"axis-aligned"``): a table row.
    index : position in the start list (also offsets the calibration seed).
    perturbation_deg, perturbation_m : requested initial error (NaN for the axis-aligned start).
    T_cam_lidar : (4, 4) the start.
    """

    label: str
    group: str
    index: int
    perturbation_deg: float
    perturbation_m: float
    T_cam_lidar: np.ndarray


def start_group(deg: float, m: float) -> str:
    return f"{deg:g} deg / {m:g} m"


def initial_extrinsics(config: EvalConfig, T_cam_lidar_gt: np.ndarray) -> list[Start]:
    """The starts of one dataset: ``n_starts`` per perturbation (seeded by ``config.seed``, so
    every ablation and every perturbation size uses the same random directions), then the
    axis-aligned start when asked for."""
    starts: list[Start] = []
    for deg, m in config.perturbations:
        group = start_group(deg, m)
        for k, T in enumerate(sample_initial_extrinsics(T_cam_lidar_gt, deg, m, config.n_starts, config.seed)):
            starts.append(Start(f"{group} #{k + 1}", group, len(starts), deg, m, T))
    if config.axis_aligned:
        starts.append(Start("axis-aligned", "axis-aligned", len(starts), math.nan, math.nan, axis_aligned_extrinsic()))
    return starts


# ------------------------------------------------------------------------------ one run
@dataclass(frozen=True)
class RunRecord:
    """The outcome of one calibration run (one row of ``results.csv``).

    Errors are NaN and flags False for a failed run.

    Attributes
    ----------
    dataset : short name of the dataset (:attr:`DatasetSpec.label`); ``dataset_spec`` the spec as
        given; ``sequence`` the sequence name, ``n_frames`` its length.
    pose_source : where the LiDAR poses came from.
    ablation : name in :data:`ABLATIONS`.
    start, start_group, start_index, perturbation_deg, perturbation_m : see :class:`Start`.
    calibration_seed : pixel-sampling seed of this run.
    status : ``"ok"`` or ``"failed"``; ``error``: ``"DegenerateError: ..."`` for a failed run.
    E_r_deg, E_t_m : final errors (paper's definitions), degrees and metres.
    E_r_init_deg, E_t_init_m : errors of the start.
    rotation_axes_deg, translation_axes_m : (3,) per-axis final errors (camera x, y, z), see
        :class:`lsq_calib.metrics.CalibrationError`.
    std_translation_m, std_rotation_deg : (3,) the result's per-axis sigmas (NaN: no covariance).
    within_2sigma : (6,) per axis ``tx, ty, tz, rx, ry, rz``: is the true tangent error
        ``log(T_gt inv(T_est))`` within 2 sigma? ``None`` where the sigma is not finite.
    converged : the result's own flag (the extrinsic update fell below the tolerance).
    success : E_r <= ``success_rotation_deg`` and E_t <= ``success_translation_m``.
    wall_time_s : wall time of :func:`calibrate` (excludes dataset opening and odometry).
    peak_rss_mib : peak resident memory of the whole process so far (``getrusage``; it never
        decreases, so it bounds this run's peak from above), MiB.
    n_gaussians : proxy size.
    warnings : the result's warnings.
    T_cam_lidar : (16,) the estimate, row-major (NaN for a failed run).
    T_cam_lidar_init : (16,) the start, row-major.
    """

    dataset: str
    dataset_spec: str
    sequence: str
    n_frames: int
    pose_source: str
    ablation: str
    start: str
    start_group: str
    start_index: int
    perturbation_deg: float
    perturbation_m: float
    calibration_seed: int
    status: str
    error: str
    E_r_deg: float
    E_t_m: float
    E_r_init_deg: float
    E_t_init_m: float
    rotation_axes_deg: tuple[float, float, float]
    translation_axes_m: tuple[float, float, float]
    std_translation_m: tuple[float, float, float]
    std_rotation_deg: tuple[float, float, float]
    within_2sigma: tuple[bool | None, ...]
    converged: bool
    success: bool
    wall_time_s: float
    peak_rss_mib: float
    n_gaussians: int
    warnings: tuple[str, ...]
    T_cam_lidar: tuple[float, ...]
    T_cam_lidar_init: tuple[float, ...]

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def within_2sigma_all(self) -> bool | None:
        """All six axes within 2 sigma; ``None`` when any sigma is missing."""
        if any(w is None for w in self.within_2sigma):
            return None
        return all(self.within_2sigma)

    def as_row(self) -> dict[str, Any]:
        """Flat mapping for ``results.csv`` (booleans as 1/0, missing as empty)."""
        def flag(v: bool | None) -> int | str:
            return "" if v is None else int(v)

        row: dict[str, Any] = {
            "dataset": self.dataset, "dataset_spec": self.dataset_spec, "sequence": self.sequence,
            "n_frames": self.n_frames,
            "pose_source": self.pose_source, "ablation": self.ablation, "start": self.start,
            "start_group": self.start_group, "start_index": self.start_index,
            "perturbation_deg": self.perturbation_deg, "perturbation_m": self.perturbation_m,
            "calibration_seed": self.calibration_seed, "status": self.status, "error": self.error,
            "E_r_deg": self.E_r_deg, "E_t_m": self.E_t_m,
            "E_r_init_deg": self.E_r_init_deg, "E_t_init_m": self.E_t_init_m,
        }
        row.update({f"err_{a}_deg": v for a, v in zip(("rx", "ry", "rz"), self.rotation_axes_deg)})
        row.update({f"err_{a}_m": v for a, v in zip(("tx", "ty", "tz"), self.translation_axes_m)})
        row.update({f"std_{a}_m": v for a, v in zip(("tx", "ty", "tz"), self.std_translation_m)})
        row.update({f"std_{a}_deg": v for a, v in zip(("rx", "ry", "rz"), self.std_rotation_deg)})
        row.update({f"within_2sigma_{a}": flag(v) for a, v in zip(AXES, self.within_2sigma)})
        row["within_2sigma_all"] = flag(self.within_2sigma_all)
        row.update({
            "converged": int(self.converged), "success": int(self.success),
            "wall_time_s": self.wall_time_s, "peak_rss_process_mib": self.peak_rss_mib,
            "n_gaussians": self.n_gaussians, "n_warnings": len(self.warnings),
            "warnings": " | ".join(self.warnings),
            "T_cam_lidar_row_major": " ".join(f"{v:.9g}" for v in self.T_cam_lidar),
            "T_cam_lidar_init_row_major": " ".join(f"{v:.9g}" for v in self.T_cam_lidar_init),
        })
        return row


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def within_two_sigma(T_cam_lidar_est: np.ndarray, T_cam_lidar_gt: np.ndarray, std_translation_m: np.ndarray,
                     std_rotation_deg: np.ndarray) -> tuple[bool | None, ...]:
    """Per axis ``tx, ty, tz, rx, ry, rz``: is the true error within 2 sigma?

    The error is the tangent vector of the result's covariance convention,
    ``xi = log(T_gt @ inv(T_est)) = [rho (m), phi (rad)]`` (left perturbation, camera frame),
    so that it is compared with sigmas of the same coordinates. ``None`` where a sigma is not
    finite (no covariance).
    """
    xi = se3_log(np.asarray(T_cam_lidar_gt, float) @ se3_inverse(np.asarray(T_cam_lidar_est, float)))
    err = np.r_[np.abs(xi[:3]), np.degrees(np.abs(xi[3:]))]
    std = np.r_[np.asarray(std_translation_m, float), np.asarray(std_rotation_deg, float)]
    return tuple(None if not np.isfinite(s) else bool(e <= 2.0 * s) for e, s in zip(err, std))


def _nan3() -> tuple[float, float, float]:
    return (math.nan, math.nan, math.nan)


def run_once(sequence: Sequence, spec: DatasetSpec, ablation: str, start: Start, calibration: CalibrationConfig,
             config: EvalConfig, pose_error: str | None = None) -> RunRecord:
    """Calibrate ``sequence`` from ``start``; a :class:`LsqCalibError` becomes a failed record.

    With ``pose_error`` (the dataset's LiDAR odometry failed) nothing is run and the record says so.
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
                         E_r_deg=math.nan, E_t_m=math.nan, rotation_axes_deg=_nan3(), translation_axes_m=_nan3(),
                         std_translation_m=_nan3(), std_rotation_deg=_nan3(), within_2sigma=(None,) * 6,
                         converged=False, success=False, wall_time_s=wall_time_s, peak_rss_mib=peak_rss_mib(),
                         n_gaussians=0, warnings=(), T_cam_lidar=(math.nan,) * 16)

    if pose_error is not None:
        return failed(pose_error, 0.0)
    t0 = time.perf_counter()
    try:
        result: CalibrationResult = calibrate(sequence, calibration, T_cam_lidar_init=start.T_cam_lidar)
    except LsqCalibError as exc:
        log.info("%s / %s / %s failed: %s: %s", dataset, ablation, start.label, type(exc).__name__, exc)
        return failed(f"{type(exc).__name__}: {exc}", time.perf_counter() - t0)
    wall = time.perf_counter() - t0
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
    )


# ------------------------------------------------------------------------------ datasets
def open_eval_dataset(spec: DatasetSpec, config: EvalConfig) -> Sequence:
    """The sequence of a spec, frame selection applied; it must have a ground truth.

    Raises
    ------
    ConfigError : the dataset has no ground-truth extrinsic, or a bad frame selection.
    InputError : from the adaptor, naming the file or folder.
    """
    if spec.kind == "synthetic":
        from .config_file import apply_overrides
        from .datasets.synthetic import PRESETS, load_synthetic

        synthetic = apply_overrides(PRESETS[spec.preset or "default"], dict(config.synthetic_overrides), "synthetic")
        sequence = load_synthetic(synthetic, frames=config.frames)
    else:
        from .datasets.registry import open_dataset

        sequence = open_dataset(spec.kind, root=spec.root, seq=spec.seq, camera=config.camera,
                                frames=config.frames, path=spec.path)
    if sequence.T_cam_lidar_gt is None:
        raise ConfigError(f"dataset '{spec.text}' ({sequence.name}) has no ground-truth extrinsic: "
                          "the evaluation measures errors against one")
    if len(sequence) < 2:
        raise ConfigError(f"dataset '{spec.text}': calibration needs at least 2 frames, "
                          f"the selection has {len(sequence)}")
    return sequence


def odometry_cache_path(out_dir: Path, spec: DatasetSpec) -> Path:
    """``OUT/odometry/<dataset label>.npz`` (labels are unique within an evaluation)."""
    return out_dir / "odometry" / (re.sub(r"[^A-Za-z0-9_.-]+", "_", spec.label) + ".npz")


def with_eval_poses(sequence: Sequence, config: EvalConfig, cache: Path) -> Sequence:
    """The sequence with LiDAR poses: its own (``poses="auto"``) or LiDAR odometry, cached in
    ``cache`` (reused when it matches the scans and the odometry config)."""
    if sequence.has_poses and config.poses == "auto":
        return sequence
    cache.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    odo = cached_lidar_poses(sequence, cache, config.odometry)
    log.info("%s: LiDAR odometry %.1f s (cache %s)", sequence.name, time.perf_counter() - t0, cache)
    return sequence.with_poses(odo.T_world_lidar, ODOMETRY_POSE_SOURCE)


# ------------------------------------------------------------------------------ the loop
def run_eval(config: EvalConfig, progress: ProgressCallback | None = None) -> list[RunRecord]:
    """Run every dataset x ablation x start and write the result folder (see the module docstring).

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
    from .pipeline import prepare_out_dir, write_json

    say = progress or (lambda text: None)
    specs = [parse_dataset_spec(text, config.root) for text in config.datasets]
    sequences = [open_eval_dataset(spec, config) for spec in specs]
    out_dir = prepare_out_dir(config.out, "eval", config.force)
    write_json(out_dir / "eval_config.json", asdict(config))
    n_starts = config.n_starts * len(config.perturbations) + int(config.axis_aligned)
    total = len(specs) * len(config.ablations) * n_starts
    records: list[RunRecord] = []
    try:
        for spec, sequence in zip(specs, sequences):
            pose_error = None
            if not sequence.has_poses or config.poses == "odometry":
                say(f"{spec.label}: estimating LiDAR poses (odometry, cached in {out_dir / 'odometry'})")
                try:
                    sequence = with_eval_poses(sequence, config, odometry_cache_path(out_dir, spec))
                except LsqCalibError as exc:  # the other datasets still run
                    pose_error = f"LiDAR odometry failed: {type(exc).__name__}: {exc}"
                    say(f"{spec.label}: {pose_error}; its runs are recorded as failed")
            starts = initial_extrinsics(config, sequence.T_cam_lidar_gt)
            for ablation in config.ablations:
                base = config.ablation_config(ablation)
                for start in starts:
                    calibration = replace(base, seed=base.seed + start.index)
                    record = run_once(sequence, spec, ablation, start, calibration, config, pose_error)
                    records.append(record)
                    write_results_csv(records, out_dir / "results.csv")
                    say(f"[{len(records)}/{total}] {progress_line(record)}")
    finally:
        if records:
            write_tables(records, config, out_dir)
    return records


def progress_line(r: RunRecord) -> str:
    head = f"{r.dataset} | {r.ablation} | {r.start}: "
    if not r.ok:
        return head + f"FAILED after {r.wall_time_s:.1f} s ({r.error})"
    return head + (f"E_r {r.E_r_deg:.3f} deg, E_t {r.E_t_m:.3f} m (start {r.E_r_init_deg:.2f} deg, "
                   f"{r.E_t_init_m:.3f} m), {r.wall_time_s:.1f} s, "
                   f"{'converged' if r.converged else 'not converged'}, peak RSS {r.peak_rss_mib / 1024:.2f} GiB")


# ------------------------------------------------------------------------------ tables
@dataclass(frozen=True)
class SummaryRow:
    """Statistics of a group of runs (one table row; one row of ``summary.csv``).

    Error statistics are over the runs that produced a result (``n_ok``); the fractions are over
    all runs (``n_runs``), a failed run counting as neither converged nor successful;
    ``within_2sigma_fraction`` is over the ``n_with_sigma`` runs with finite sigmas. ``std`` is
    the sample standard deviation (ddof 1; NaN for a single run), ``p90`` the 90th percentile
    (linear interpolation).
    """

    table: str
    dataset: str
    start: str
    ablation: str
    gradient_decoupling: bool
    dense_depth: bool
    soft_mask: bool
    reprojection: bool
    n_runs: int
    n_ok: int
    n_failed: int
    E_r_mean_deg: float
    E_r_std_deg: float
    E_r_median_deg: float
    E_r_p90_deg: float
    E_t_mean_m: float
    E_t_std_m: float
    E_t_median_m: float
    E_t_p90_m: float
    time_median_s: float
    converged_fraction: float
    success_fraction: float
    n_with_sigma: int
    within_2sigma_fraction: float

    def as_row(self) -> dict[str, Any]:
        row = asdict(self)
        for key in ("gradient_decoupling", "dense_depth", "soft_mask", "reprojection"):
            row[key] = int(row[key])
        return row


def _stats(values: list[float]) -> tuple[float, float, float, float]:
    """mean, sample std (ddof 1), median, 90th percentile; NaN where undefined."""
    if not values:
        return (math.nan,) * 4
    v = np.asarray(values, float)
    std = float(np.std(v, ddof=1)) if len(v) > 1 else math.nan
    return float(np.mean(v)), std, float(np.median(v)), float(np.percentile(v, 90))


def summarise(records: list[RunRecord], table: str, dataset: str, start: str, ablation: str,
              calibration: CalibrationConfig) -> SummaryRow:
    """One :class:`SummaryRow` over ``records``."""
    ok = [r for r in records if r.ok]
    with_sigma = [r.within_2sigma_all for r in ok if r.within_2sigma_all is not None]
    n = len(records)
    return SummaryRow(
        table, dataset, start, ablation, calibration.gradient_decoupling, calibration.dense_depth,
        calibration.soft_mask, calibration.reprojection, n, len(ok), n - len(ok),
        *_stats([r.E_r_deg for r in ok]), *_stats([r.E_t_m for r in ok]),
        float(np.median([r.wall_time_s for r in ok])) if ok else math.nan,
        sum(r.converged for r in records) / n if n else math.nan,
        sum(r.success for r in records) / n if n else math.nan,
        len(with_sigma), sum(with_sigma) / len(with_sigma) if with_sigma else math.nan,
    )


def _ordered(values: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(values))


def summary_rows(records: list[RunRecord], config: EvalConfig) -> list[SummaryRow]:
    """The accuracy table (first ablation run: per dataset and start set, then "Average" over all
    its runs) and, with several ablations, the component table (per ablation, over all datasets
    and starts)."""
    rows: list[SummaryRow] = []
    ablations = [a for a in config.ablations if any(r.ablation == a for r in records)]
    if not ablations:
        return rows
    main = ablations[0]
    main_cfg = config.ablation_config(main)
    main_records = [r for r in records if r.ablation == main]
    for dataset in _ordered(r.dataset for r in main_records):
        of_dataset = [r for r in main_records if r.dataset == dataset]
        for group in _ordered(r.start_group for r in of_dataset):
            rows.append(summarise([r for r in of_dataset if r.start_group == group], "accuracy", dataset, group,
                                  main, main_cfg))
    rows.append(summarise(main_records, "accuracy", "Average", "all", main, main_cfg))
    if len(ablations) > 1:
        for ablation in ablations:
            rows.append(summarise([r for r in records if r.ablation == ablation], "components", "all", "all",
                                  ablation, config.ablation_config(ablation)))
    return rows


def fmt(value: float, digits: int = 3) -> str:
    """A number for the tables; ``-`` for NaN."""
    return "-" if not math.isfinite(value) else f"{value:.{digits}f}"


def mean_std(mean: float, std: float, digits: int = 3) -> str:
    """``"0.123 (0.045)"`` as in the paper's tables (``(-)`` when the std is undefined)."""
    return f"{fmt(mean, digits)} ({fmt(std, digits)})"


def _fraction(value: float, n: int) -> str:
    return "-" if not math.isfinite(value) else f"{value:.0%} of {n}"


_STAT_HEADER = ("E_r [deg] mean (std)", "E_t [m] mean (std)", "E_r median", "E_r p90", "E_t median", "E_t p90",
                "time median [s]", "converged", "success", "within 2 sigma", "failed")


def _stat_cells(row: SummaryRow) -> list[str]:
    return [mean_std(row.E_r_mean_deg, row.E_r_std_deg), mean_std(row.E_t_mean_m, row.E_t_std_m),
            fmt(row.E_r_median_deg), fmt(row.E_r_p90_deg), fmt(row.E_t_median_m), fmt(row.E_t_p90_m),
            fmt(row.time_median_s, 1), _fraction(row.converged_fraction, row.n_runs),
            _fraction(row.success_fraction, row.n_runs), _fraction(row.within_2sigma_fraction, row.n_with_sigma),
            str(row.n_failed)]


def _md_table(header: Iterable[str], body: list[list[str]]) -> list[str]:
    header = list(header)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return lines + ["| " + " | ".join(cells) + " |" for cells in body]


def markdown_summary(rows: list[SummaryRow], records: list[RunRecord], config: EvalConfig) -> str:
    """``summary.md``: the tables and the definitions of their columns."""
    accuracy = [r for r in rows if r.table == "accuracy"]
    components = [r for r in rows if r.table == "components"]
    lines: list[str] = []
    if accuracy:
        lines += [f"## Calibration accuracy (ablation: {accuracy[0].ablation})", ""]
        body = [[("**Average**" if r.dataset == "Average" else r.dataset), r.start, str(r.n_runs), *_stat_cells(r)]
                for r in accuracy]
        lines += _md_table(("Dataset", "Start", "Runs", *_STAT_HEADER), body) + [""]
    if components:
        lines += ["## Components (all datasets and starts)", ""]
        body = []
        for r in components:
            vsm = ("x" if r.soft_mask else "") if r.dense_depth else "n/a"  # the soft mask needs dense depth
            body.append([r.ablation, "x" if r.gradient_decoupling else "", "x" if r.dense_depth else "", vsm,
                         "x" if r.reprojection else "", str(r.n_runs), *_stat_cells(r)])
        lines += _md_table(("Ablation", "GD", "DDA", "VSM", "Reproj.", "Runs", *_STAT_HEADER), body) + [""]
    pose_sources = _ordered(f"{r.dataset}: {r.pose_source}" for r in records)
    peak = max((r.peak_rss_mib for r in records), default=math.nan)
    lines += [
        "Errors as in the paper: E_r the geodesic rotation angle (degrees), E_t the translation distance (metres) "
        "against the ground truth. mean (std) and the percentiles are over the runs that returned a result "
        "(std: sample standard deviation, ddof 1; p90: 90th percentile, linear interpolation); a failed run "
        "is counted under 'failed' and as neither converged nor successful. The Average row pools every run "
        "of the table.",
        f"converged: the solver's own flag (the extrinsic update fell below its tolerance); success: "
        f"E_r <= {config.success_rotation_deg:g} deg and E_t <= {config.success_translation_m:g} m; "
        "within 2 sigma: the true error lies within twice the reported standard deviation on all six axes "
        "(tangent error log(T_gt inv(T_est)), over the runs that have a covariance).",
        f"Starts: {config.n_starts} seeded random start(s) (seed {config.seed}) per perturbation "
        f"({', '.join(start_group(d, m) for d, m in config.perturbations) or 'none'}), exact initial errors"
        + (", plus the axis-aligned start" if config.axis_aligned else "") + "; the same starts for every ablation.",
        "time: wall time of calibrate() per run, without dataset opening and LiDAR odometry. "
        f"Peak resident memory of the whole process: {fmt(peak / 1024, 2)} GiB.",
        "Poses: " + "; ".join(pose_sources) + ".",
    ]
    return "\n".join(lines) + "\n"


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})


def write_results_csv(records: list[RunRecord], path: Path) -> None:
    """``results.csv``: one row per run (floats written exactly, ``repr``)."""
    if records:
        _write_csv(path, [r.as_row() for r in records])


def write_tables(records: list[RunRecord], config: EvalConfig, out_dir: Path) -> list[SummaryRow]:
    """Write ``results.csv``, ``summary.csv`` and ``summary.md`` into ``out_dir``."""
    write_results_csv(records, out_dir / "results.csv")
    rows = summary_rows(records, config)
    if rows:
        _write_csv(out_dir / "summary.csv", [r.as_row() for r in rows])
    (out_dir / "summary.md").write_text(markdown_summary(rows, records, config))
    return rows


# ------------------------------------------------------------------------------ command line
class _HelpFormatter(argparse.HelpFormatter):
    """Shows a default only where it says something (not None/False) and the help does not."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        quiet = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if "default" not in text and not quiet and action.option_strings:
            text += " (default: %(default)s)"
        return text


class _Parser(argparse.ArgumentParser):
    """Usage errors are bad options: exit code 3 with a one-line message, like the main CLI's errors."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        print(f"lsq-calib eval: error: {message}", file=sys.stderr)
        raise SystemExit(3)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="lsq-calib eval",
        description=(
            "Evaluation harness: calibrate each dataset from K seeded starts at exact initial errors "
            "(and the axis-aligned start), for each ablation, and write results.csv (one row per run), "
            "summary.md and summary.csv (mean (std) of E_r [degrees] and E_t [metres] per dataset and on "
            "average, median, 90th percentile, run time, fraction converged; the component table of the "
            "ablations). Every dataset needs a ground-truth extrinsic."
        ),
        epilog=EXIT_CODES_HELP,
        formatter_class=_HelpFormatter,
    )
    p.add_argument("--dataset", action="append", metavar="SPEC",
                   help="dataset to evaluate, repeatable: synthetic[:PRESET] (presets: default, realistic, "
                        "dynamic, degenerate_straight, sparse16), kitti:SEQ (KITTI odometry sequence under --root), "
                        "kitti:DIR (a KITTI odometry sequence folder .../sequences/XX), kitti-raw:DRIVE_DIR "
                        "(--root: optional calibration folder), folder:DIR (generic format); "
                        "default: synthetic:default")
    p.add_argument("--root", type=Path, default=None,
                   help="KITTI odometry root holding sequences/XX for kitti:SEQ (default: $KITTI_ODOMETRY_ROOT), "
                        "or the calibration folder of kitti-raw drives")
    p.add_argument("--camera", default="cam2", choices=["cam2", "cam3"], help="KITTI camera to calibrate")
    p.add_argument("--frames", default=None,
                   help="frame selection start:stop:step applied to every dataset, e.g. 0:40:1 (default: all)")
    p.add_argument("--starts", type=int, default=EvalConfig.n_starts, metavar="K",
                   help="seeded random starts per perturbation size")
    p.add_argument("--perturb", action="append", metavar="DEG,M",
                   help="initial error of the random starts: exactly DEG degrees of rotation about a random "
                        "axis and M metres of translation in a random direction from the ground truth; "
                        "repeatable; default: 2,0.2")
    p.add_argument("--axis-aligned", action=argparse.BooleanOptionalAction, default=EvalConfig.axis_aligned,
                   help="also start from the axis-aligned extrinsic (camera axes on the LiDAR's, zero translation)")
    p.add_argument("--seed", type=int, default=EvalConfig.seed,
                   help="seed of the random starts (start k also uses calibration seed + k for pixel sampling)")
    p.add_argument("--ablation", action="append", metavar="NAME",
                   help=f"calibration variant, repeatable, or 'all': {', '.join(ABLATIONS)} "
                        "(full: every term with gradient decoupling; base: no decoupling and no dense depth, "
                        "the paper's Base; no-decoupling: one joint LM; no-dense-depth; no-soft-mask: dense "
                        "depth without the volumetric soft mask; no-reprojection; no-edges: no edge alignment); "
                        "default: full")
    p.add_argument("--config", type=Path, default=None,
                   help="YAML/JSON file with sections calibration (CalibrationConfig fields), proxy, render, "
                        "odometry, synthetic (fields of those settings; synthetic applies to every preset)")
    p.add_argument("--poses", default=EvalConfig.poses, choices=["auto", "odometry"],
                   help="LiDAR poses: the dataset's own, else LiDAR odometry (auto), or always LiDAR odometry; "
                        "odometry is cached in OUT/odometry/")
    p.add_argument("--success", default=f"{EvalConfig.success_rotation_deg:g},{EvalConfig.success_translation_m:g}",
                   metavar="DEG,M",
                   help="a run succeeds when E_r <= DEG degrees and E_t <= M metres (reported beside the solver's "
                        "converged flag)")
    p.add_argument("--out", type=Path, default=None, help="result folder (default: outputs/eval-<time>)")
    p.add_argument("--force", action="store_true",
                   help="allow writing into an existing, non-empty result folder (reuses its odometry cache)")
    p.add_argument("-v", "--verbose", action="count", default=None, help="show the log (-vv for debug)")
    return p


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The :class:`EvalConfig` of parsed arguments (``--config`` applied); :class:`ConfigError`
    for bad values, :class:`InputError` for an unreadable config file."""
    ablations = args.ablation or ["full"]
    if "all" in ablations:
        ablations = list(ABLATIONS)
    success = parse_pair(args.success, "--success")
    config = EvalConfig(
        datasets=tuple(args.dataset or ["synthetic:default"]),
        root=args.root,
        camera=args.camera,
        frames=args.frames,
        n_starts=args.starts,
        perturbations=tuple(parse_pair(p, "--perturb") for p in (args.perturb or ["2,0.2"])),
        axis_aligned=args.axis_aligned,
        seed=args.seed,
        ablations=tuple(ablations),
        poses=args.poses,
        success_rotation_deg=success[0],
        success_translation_m=success[1],
        out=args.out,
        force=args.force,
    )
    if args.config is not None:
        config = config.with_config_file(args.config)
    if config.out is None:  # chosen here so that the caller knows where the tables are
        config = replace(config, out=Path("outputs") / f"eval-{datetime.now():%Y%m%d-%H%M%S}")
    return config


def main(argv: list[str] | None = None) -> int:
    """``python -m lsq_calib.eval`` / ``lsq-calib eval``; returns the exit code."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) and usage errors (3)
        return int(exc.code or 0)
    warnings.filterwarnings("ignore", message="The TBB threading layer requires")
    verbose = args.verbose or 0
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        config = config_from_args(args)
        records = run_eval(config, progress=lambda text: print(f"lsq-calib eval: {text}", file=sys.stderr, flush=True))
    except LsqCalibError as exc:
        print(f"lsq-calib eval: error: {exc}".splitlines()[0], file=sys.stderr)
        return exc.exit_code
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


if __name__ == "__main__":
    raise SystemExit(main())
