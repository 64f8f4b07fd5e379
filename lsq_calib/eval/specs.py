"""What an evaluation runs: dataset specs, the :class:`EvalConfig` and the initial extrinsics."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..ablations import check_ablation, with_ablations
from ..app import DATASET_KINDS
from ..config import CalibrationConfig
from ..errors import ConfigError
from ..metrics import axis_aligned_extrinsic, sample_initial_extrinsics
from ..odometry import OdometryConfig


# ------------------------------------------------------------------------------ datasets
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
        ``kitti-raw:<drive>``, ``kitti360:<root name>``, ``folder:<name>``."""
        if self.kind == "synthetic":
            return f"synthetic:{self.preset}"
        if self.kind == "kitti":
            from_path = not self.text.partition(":")[2].strip().isdigit()
            return f"kitti:{Path(self.root or '').name}/{self.seq}" if from_path else f"kitti:{self.seq}"
        if self.kind == "kitti360":
            return f"kitti360:{Path(self.root or '').name}"
        return f"{self.kind}:{Path(self.path or '').name}"


def parse_dataset_spec(text: str, root: Path | None = None) -> DatasetSpec:
    """Parse ``KIND[:ARG]``.

    ``synthetic[:PRESET]`` (default preset ``default``); ``kitti:SEQ`` (sequence number, with
    ``root``) or ``kitti:DIR`` (a sequence folder ``.../sequences/XX``: root and number from the
    path); ``kitti-raw:DRIVE_DIR`` (``root``: optional calibration folder); ``kitti360:ROOT``;
    ``folder:DIR``.

    Raises
    ------
    ConfigError : unknown kind or preset, or a missing argument.
    """
    from ..datasets.synthetic import PRESETS

    kind, _, arg = text.strip().partition(":")
    arg = arg.strip()
    if kind not in DATASET_KINDS:
        raise ConfigError(f"dataset spec '{text}': unknown kind '{kind}'; use one of "
                          "synthetic[:PRESET], kitti:SEQ (with --root) or kitti:SEQUENCE_DIR, "
                          "kitti-raw:DRIVE_DIR, kitti360:ROOT, folder:DIR")
    if kind == "synthetic":
        preset = arg or "default"
        if preset not in PRESETS:
            raise ConfigError(f"dataset spec '{text}': unknown synthetic preset '{preset}'; "
                              f"choose one of {', '.join(sorted(PRESETS))}")
        return DatasetSpec(text, kind, preset=preset)
    if not arg:
        what = {"kitti": "a sequence number (kitti:05, with --root) or a sequence folder",
                "kitti-raw": "the drive folder (kitti-raw:.../2011_09_26_drive_0060_sync)",
                "kitti360": "the KITTI-360 root (kitti360:ROOT, holding calibration/ and data_2d_raw/)",
                "folder": "the folder (folder:DIR)",
                "rosbag": "the bag (rosbag:BAG, a ROS 1 .bag or a ROS 2 bag folder; topics found by type)"}[kind]
        raise ConfigError(f"dataset spec '{text}' needs {what}")
    if kind == "kitti":
        if arg.isdigit():
            return DatasetSpec(text, kind, seq=arg, root=root)
        seq_dir = Path(arg)
        return DatasetSpec(text, kind, seq=seq_dir.name, root=seq_dir.parent.parent)
    if kind == "kitti360":
        return DatasetSpec(text, kind, root=Path(arg))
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


# ------------------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class EvalConfig:
    """What an evaluation runs; written to ``eval_config.json`` in the result folder.

    Attributes
    ----------
    datasets : dataset specs (:func:`parse_dataset_spec`), e.g. ``("synthetic:default", "kitti:05")``.
    root : KITTI odometry root for ``kitti:SEQ`` specs (default ``$KITTI_ODOMETRY_ROOT``), or the
        calibration folder of ``kitti-raw`` specs.
    camera : camera to calibrate (``None``: the kind's default, :func:`lsq_calib.app.default_camera`).
    frames : frame selection ``"start:stop:step"`` applied to every dataset (``None``: all).
    n_starts : K, seeded random starts per perturbation size.
    perturbations : ``(degrees, metres)`` exact initial errors of the random starts.
    axis_aligned : also run from the axis-aligned start (camera axes on the LiDAR's, zero
        translation: the paper's protocol).
    seed : seed of the random starts (the same starts for every ablation); the calibration seed
        of start ``k`` is ``calibration.seed + k``.
    ablations : names of :data:`lsq_calib.ablations.ABLATIONS`, applied on top of ``calibration``.
    calibration : the base calibration settings.
    synthetic_overrides : ``(field, value)`` pairs applied to every synthetic preset.
    odometry : settings of the LiDAR odometry for datasets without poses.
    poses : ``"auto"`` (the dataset's poses, LiDAR odometry when it has none) or ``"odometry"``
        (always LiDAR odometry).
    success_rotation_deg, success_translation_m : a run "succeeds" when E_r and E_t are both at or
        below these (reported next to the solver's own converged flag).
    out : result folder (``None``: ``outputs/eval-<time>``, chosen by :func:`~lsq_calib.eval.run_eval`).
    force : allow writing into an existing, non-empty result folder.
    pictures : also write each run's pictures, those of ``lsq-calib run`` (overlays before and after,
        edge views, proxy render, convergence plot, coloured cloud), into
        ``OUT/pictures/<dataset>_<ablation>_<start>/``; their time is the run's ``pictures`` phase
        (not part of its run time).
    """

    datasets: tuple[str, ...] = ("synthetic:default",)
    root: Path | None = None
    camera: str | None = None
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
    pictures: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "datasets", tuple(self.datasets))
        object.__setattr__(self, "ablations", tuple(self.ablations))
        object.__setattr__(self, "perturbations", tuple((float(d), float(m)) for d, m in self.perturbations))
        object.__setattr__(self, "synthetic_overrides",
                           tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in self.synthetic_overrides))
        if not self.datasets:
            raise ConfigError("no dataset to evaluate: give at least one --dataset")
        if not self.ablations:
            raise ConfigError("no ablation to run: give at least one --ablation")
        for name in self.ablations:
            check_ablation(name)
        if len(set(self.ablations)) != len(self.ablations):
            raise ConfigError(f"ablations listed twice: {', '.join(self.ablations)}")
        self._check_starts()
        if self.poses not in ("auto", "odometry"):
            raise ConfigError(f"poses must be 'auto' or 'odometry', got '{self.poses}'")
        if not (self.success_rotation_deg > 0 and self.success_translation_m > 0):
            raise ConfigError("success thresholds must be positive (degrees, metres)")
        labels = [parse_dataset_spec(text, self.root).label for text in self.datasets]
        if len(set(labels)) != len(labels):
            raise ConfigError(f"datasets listed twice: {', '.join(labels)}")

    def _check_starts(self) -> None:
        if self.n_starts < 0:
            raise ConfigError(f"n_starts must be >= 0, got {self.n_starts}")
        if any(not (math.isfinite(d) and math.isfinite(m) and d >= 0 and m >= 0) for d, m in self.perturbations):
            raise ConfigError(f"perturbations must be finite (deg, m) >= 0, got {self.perturbations}")
        if self.starts_per_dataset == 0:
            raise ConfigError("no initial extrinsic to start from: n_starts and perturbations give none "
                              "and the axis-aligned start is off")

    @property
    def starts_per_dataset(self) -> int:
        """Starts of one dataset (random ones and the axis-aligned one)."""
        return self.n_starts * len(self.perturbations) + int(self.axis_aligned)

    def ablation_config(self, name: str) -> CalibrationConfig:
        """The calibration settings of ablation ``name`` (:func:`lsq_calib.ablations.with_ablations`)."""
        return with_ablations(self.calibration, (name,))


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
    """The name of a start set: ``"2 deg / 0.2 m"``."""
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
