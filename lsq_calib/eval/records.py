"""The outcome of one calibration run of the evaluation: :class:`RunRecord`, one row of ``results.csv``."""
from __future__ import annotations

import csv
import math
import resource
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry import se3_inverse, se3_log

#: the six axes of the per-axis columns: translation, then rotation, camera frame
AXES = ("tx", "ty", "tz", "rx", "ry", "rz")


@dataclass(frozen=True)
class RunRecord:
    """The outcome of one calibration run (one row of ``results.csv``).

    Errors are NaN and flags False for a failed run.

    Attributes
    ----------
    dataset : short name of the dataset (:attr:`DatasetSpec.label`); ``dataset_spec`` the spec as
        given; ``sequence`` the sequence name, ``n_frames`` its length.
    pose_source : where the LiDAR poses came from.
    ablation : name in :data:`lsq_calib.ablations.ABLATIONS`.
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
    wall_time_s : wall time of :func:`~lsq_calib.calibrate.calibrate` (excludes dataset opening
        and odometry).
    peak_rss_mib : peak resident memory of the whole process so far (``getrusage``; it never
        decreases, so it bounds this run's peak from above), MiB.
    n_gaussians : proxy size.
    warnings : the result's warnings.
    verdict, verdict_reasons : the result's status (``calibrated``, ``poorly_constrained``,
        ``failed``; empty when the run raised) and its reasons.
    T_cam_lidar : (16,) the estimate, row-major (NaN for a failed run).
    T_cam_lidar_init : (16,) the start, row-major.
    phase_s : ``(phase, seconds)`` of the run's :attr:`CalibrationResult.timings_s` (empty for a
        failed run); ``results.csv`` columns ``time_<phase>_s``.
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
    verdict: str = ""
    verdict_reasons: tuple[str, ...] = ()
    phase_s: tuple[tuple[str, float], ...] = ()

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
            "calibration_seed": self.calibration_seed, "status": self.status, "verdict": self.verdict,
            "verdict_reasons": " | ".join(self.verdict_reasons), "error": self.error,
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
        row.update({f"time_{phase}_s": seconds for phase, seconds in self.phase_s})
        return row


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split()) if text.strip() else ()


def _parts(text: str) -> tuple[str, ...]:
    return tuple(text.split(" | ")) if text else ()


def record_from_row(row: Mapping[str, str]) -> RunRecord:
    """The :class:`RunRecord` of one ``results.csv`` row (the inverse of :meth:`RunRecord.as_row`).

    Raises
    ------
    KeyError : a column the record needs is missing; ValueError : a cell does not parse.
    """
    def num(key: str) -> float:
        return float(row[key]) if row[key] != "" else math.nan

    def flag(key: str) -> bool | None:
        return None if row[key] == "" else bool(int(row[key]))

    phases = tuple((k[len("time_"):-len("_s")], num(k)) for k in row
                   if k.startswith("time_") and k.endswith("_s") and row[k] != "")
    return RunRecord(
        dataset=row["dataset"], dataset_spec=row["dataset_spec"], sequence=row["sequence"],
        n_frames=int(row["n_frames"]), pose_source=row["pose_source"], ablation=row["ablation"],
        start=row["start"], start_group=row["start_group"], start_index=int(row["start_index"]),
        perturbation_deg=num("perturbation_deg"), perturbation_m=num("perturbation_m"),
        calibration_seed=int(row["calibration_seed"]), status=row["status"], error=row["error"],
        E_r_deg=num("E_r_deg"), E_t_m=num("E_t_m"), E_r_init_deg=num("E_r_init_deg"), E_t_init_m=num("E_t_init_m"),
        rotation_axes_deg=tuple(num(f"err_{a}_deg") for a in ("rx", "ry", "rz")),  # type: ignore[arg-type]
        translation_axes_m=tuple(num(f"err_{a}_m") for a in ("tx", "ty", "tz")),  # type: ignore[arg-type]
        std_translation_m=tuple(num(f"std_{a}_m") for a in ("tx", "ty", "tz")),  # type: ignore[arg-type]
        std_rotation_deg=tuple(num(f"std_{a}_deg") for a in ("rx", "ry", "rz")),  # type: ignore[arg-type]
        within_2sigma=tuple(flag(f"within_2sigma_{a}") for a in AXES),
        converged=bool(int(row["converged"])), success=bool(int(row["success"])),
        wall_time_s=num("wall_time_s"), peak_rss_mib=num("peak_rss_process_mib"), n_gaussians=int(row["n_gaussians"]),
        warnings=_parts(row["warnings"]), T_cam_lidar=_floats(row["T_cam_lidar_row_major"]),
        T_cam_lidar_init=_floats(row["T_cam_lidar_init_row_major"]), verdict=row["verdict"],
        verdict_reasons=_parts(row["verdict_reasons"]), phase_s=phases,
    )


def read_results_csv(path: Path) -> list[RunRecord]:
    """The records of a ``results.csv`` written by :func:`~lsq_calib.eval.tables.write_results_csv`.

    Raises
    ------
    InputError : the file is missing, unreadable, or not a results table (naming the row).
    """
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise InputError(path, f"cannot read the results table ({exc.strerror or exc})") from None
    records = []
    for k, row in enumerate(rows, start=2):  # line 1 is the header
        try:
            records.append(record_from_row(row))
        except KeyError as exc:
            raise InputError(path, f"not a results table of lsq-calib eval: no column {exc}") from None
        except (ValueError, TypeError) as exc:
            raise InputError(path, f"line {k}: a cell does not parse ({exc})") from None
    return records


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

