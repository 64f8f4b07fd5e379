"""Does a calibration in service still hold for this drive? :func:`check`.

The extrinsic in service is the start of a short local fit: the finest pyramid level only, at
most :attr:`CheckConfig.max_rounds` rounds, on at most :attr:`CheckConfig.frames` frames spread
over the drive (the proxy is built from those frames only), with the start's stated uncertainty
set to :attr:`CheckConfig.drift_limit`. The in-service extrinsic enters as the start and as the
bound of that basin guard, not as a prior residual: a prior would pull the fit towards it and
the change would no longer be the data's own estimate, which the test below needs.

The change ``xi = log(T_fit inv(T_in_service))`` (``[rho (m), phi (rad)]``, left perturbation,
camera frame) has, to first order, the fit's covariance ``C``; its Mahalanobis distance
``d = sqrt(xi^T C^-1 xi)`` follows a chi distribution with 6 degrees of freedom when nothing
moved. The verdict:

* ``cannot tell``: the fit raised (too little data), or its own verdict is ``failed`` (it walked
  off beyond the drift limit, the edges ended worse, the terms disagree) or
  ``poorly_constrained`` (a direction the drive does not observe), or it has no covariance; the
  reasons say which;
* ``drifted``: ``d`` exceeds the ``1 - significance`` quantile (4.74 for 0.001) **and** the change
  exceeds the tolerance in rotation or in translation (a statistically clear change smaller
  than what matters, or than the model's own bias, is not a drift);
* ``consistent``: otherwise.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..calibrate import CalibrationResult, ProgressCallback, calibrate
from ..config import CalibrationConfig
from ..datasets.base import Sequence
from ..errors import ConfigError, DegenerateError, DivergedError
from ..findings import flagging
from ..verdict import StartUncertainty
from .change import Change, change_between

log = logging.getLogger(__name__)

CONSISTENT, DRIFTED, CANNOT_TELL = "consistent", "drifted", "cannot tell"
#: exit codes of ``lsq-calib check`` per verdict
EXIT_CODES = {CONSISTENT: 0, DRIFTED: 7, CANNOT_TELL: 4}


@dataclass(frozen=True)
class CheckConfig:
    """Settings of :func:`check` (the calibration's own settings come separately).

    Attributes
    ----------
    frames : at most this many frames, every ``ceil(N / frames)``-th of the drive.
    max_rounds : geometry / image rounds of the one level.
    drift_limit : how far the in-service extrinsic may be from the truth: a stage that moves
        farther is undone and the check cannot tell (recalibrate instead).
    significance : false-alarm rate of the test on a drive where nothing moved.
    tolerance_deg, tolerance_m : smallest change that counts as a drift.
    """

    frames: int = 6
    max_rounds: int = 2
    drift_limit: StartUncertainty = field(default_factory=lambda: StartUncertainty(2.0, 0.2))
    significance: float = 1e-3
    tolerance_deg: float = 0.2
    tolerance_m: float = 0.02

    def __post_init__(self) -> None:
        if not (isinstance(self.frames, int) and self.frames >= 2):
            raise ConfigError(f"check frames must be an integer >= 2, got {self.frames!r}")
        if not (isinstance(self.max_rounds, int) and self.max_rounds >= 1):
            raise ConfigError(f"check max_rounds must be an integer >= 1, got {self.max_rounds!r}")
        if not (0 < self.significance < 1):
            raise ConfigError(f"check significance must be in (0, 1), got {self.significance!r}")
        if not (self.tolerance_deg >= 0 and self.tolerance_m >= 0):
            raise ConfigError("check tolerances must be >= 0 (deg, m)")

    @property
    def threshold_sigmas(self) -> float:
        """The Mahalanobis distance beyond which the change is significant."""
        from scipy.stats import chi2

        return float(math.sqrt(chi2.ppf(1.0 - self.significance, 6)))


def check_calibration_config(calibration: CalibrationConfig, config: CheckConfig, n_frames: int) -> CalibrationConfig:
    """The short schedule: the finest level of ``calibration`` only, ``config.max_rounds`` rounds
    at most, every selected frame a keyframe, no grid start and no extra starts after a far move
    (the check fits locally around the extrinsic in service; a far move is its finding)."""
    s = calibration.schedule
    return replace(calibration, schedule=replace(s, pyramid_scales=(max(s.pyramid_scales),),
                                                 max_rounds=min(s.max_rounds, config.max_rounds),
                                                 max_frames=max(2, n_frames), coarse_search_step_deg=0.0,
                                                 far_move_starts=1))


def check_frames(sequence: Sequence, config: CheckConfig) -> Sequence:
    """Every ``ceil(N / frames)``-th frame of the sequence."""
    n = len(sequence)
    return sequence.select(slice(0, n, max(1, math.ceil(n / config.frames))))


@dataclass(frozen=True)
class CheckResult:
    """What :func:`check` returns.

    Attributes
    ----------
    verdict : ``"consistent"``, ``"drifted"`` or ``"cannot tell"``; ``reasons`` one line each.
    T_cam_lidar_in_service : (4, 4) the extrinsic checked.
    T_cam_lidar : (4, 4) the short fit's estimate (the in-service one when the fit raised).
    change : the fit against the in-service extrinsic (``None`` when the fit raised);
        ``change.sigmas`` is the test statistic.
    covariance : (6, 6) covariance of the change, over ``xi = [rho (m), phi (rad)]``.
    threshold_sigmas : the Mahalanobis distance of :attr:`CheckConfig.significance`.
    frame_ids : frames the check used.
    time_s : wall time of the fit, s.
    calibration : the short fit's result (``None`` when it raised); ``error`` what it raised.
    config : the check's settings.
    """

    verdict: str
    reasons: tuple[str, ...]
    T_cam_lidar_in_service: np.ndarray
    T_cam_lidar: np.ndarray
    change: Change | None
    covariance: np.ndarray
    threshold_sigmas: float
    frame_ids: tuple[int, ...]
    time_s: float
    config: CheckConfig
    error: str = ""
    calibration: CalibrationResult | None = field(default=None, repr=False)

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.verdict]

    @property
    def mahalanobis(self) -> float:
        return math.nan if self.change is None else self.change.sigmas

    def as_dict(self) -> dict[str, Any]:
        """The content of ``check.json`` (the short fit's own ``result.json`` content under ``fit``)."""
        from ..report import COVARIANCE_ORDER, result_dict

        c = self.change
        std = np.sqrt(np.clip(np.diag(self.covariance), 0, None))
        return {
            "verdict": self.verdict, "reasons": list(self.reasons),
            "mahalanobis_sigmas": self.mahalanobis, "threshold_sigmas": self.threshold_sigmas,
            "change": None if c is None else {
                "xi": c.xi, "order": COVARIANCE_ORDER, "rotation_deg": c.rotation_deg, "translation_m": c.translation_m,
                "translation_m_xyz": c.xi[:3], "rotation_deg_xyz": np.degrees(c.xi[3:]),
                "std_translation_m": std[:3], "std_rotation_deg": np.degrees(std[3:])},
            "covariance": self.covariance,
            "T_cam_lidar_in_service": self.T_cam_lidar_in_service, "T_cam_lidar_fit": self.T_cam_lidar,
            "frame_ids": list(self.frame_ids), "time_s": self.time_s, "error": self.error,
            "config": {"frames": self.config.frames, "max_rounds": self.config.max_rounds,
                       "drift_limit_deg": self.config.drift_limit.rotation_deg,
                       "drift_limit_m": self.config.drift_limit.translation_m,
                       "significance": self.config.significance, "tolerance_deg": self.config.tolerance_deg,
                       "tolerance_m": self.config.tolerance_m},
            "fit": None if self.calibration is None else result_dict(self.calibration),
        }

    def table(self, results: str | None = None) -> str:
        """The summary for the terminal (``results``: where ``check.json`` went)."""
        rows = [("verdict", self.verdict + "".join(f"; {r}" for r in self.reasons[:1])
                 + (f" (+{len(self.reasons) - 1} more)" if len(self.reasons) > 1 else ""))]
        c = self.change
        if c is not None:
            std = np.sqrt(np.clip(np.diag(self.covariance), 0, None))
            rows += [("change", f"{c.rotation_deg:.3f} deg / {100 * c.translation_m:.2f} cm, "
                                f"{c.sigmas:.2f} sigma (Mahalanobis; threshold {self.threshold_sigmas:.2f})"),
                     ("change per axis", "t [cm] " + " ".join(f"{100 * v:+.2f}" for v in c.xi[:3]) + "   rot [deg] "
                      + " ".join(f"{v:+.3f}" for v in np.degrees(c.xi[3:])) + "  (camera x, y, z)"),
                     ("1-sigma", "t [cm] " + " ".join(f"{100 * v:.2f}" for v in std[:3]) + "   rot [deg] "
                      + " ".join(f"{v:.3f}" for v in np.degrees(std[3:])))]
        rows += [("frames", f"{len(self.frame_ids)}: {', '.join(str(i) for i in self.frame_ids)}"),
                 ("time", f"{self.time_s:.1f} s")] + ([("results", results)] if results else [])
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)


#: how the reasons of ``cannot tell`` introduce the fit's own reasons, per fit status
_FIT_STATUS_TEXT = {"failed": "the short fit failed", "poorly_constrained": "the drive leaves a direction poorly constrained"}


def judge_change(change: Change, covariance: np.ndarray, fit_status: str, fit_reasons: tuple[str, ...],
                 config: CheckConfig, fit_flags: tuple[str, ...] = ()) -> tuple[str, tuple[str, ...]]:
    """The verdict and its reasons from the fit's status and the change (see the module docstring).

    ``fit_reasons`` are the fit's verdict reasons; ``fit_flags`` the messages of its flagging
    findings (poorly constrained directions), named too when the fit failed for another reason.
    """
    if fit_status != "calibrated":
        reasons = [f"{_FIT_STATUS_TEXT.get(fit_status, fit_status)}: {r}" for r in fit_reasons]
        reasons += [f"{_FIT_STATUS_TEXT['poorly_constrained']}: {m}" for m in fit_flags if m not in fit_reasons]
        return CANNOT_TELL, tuple(reasons) or (f"the short fit is {fit_status}",)
    if not np.all(np.isfinite(covariance)) or not math.isfinite(change.sigmas):
        return CANNOT_TELL, ("the short fit has no usable covariance: the change cannot be tested",)
    threshold = config.threshold_sigmas
    size = f"{change.rotation_deg:.3f} deg / {100 * change.translation_m:.2f} cm"
    test = f"{change.sigmas:.2f} sigma (threshold {threshold:.2f}, false-alarm rate {config.significance:g})"
    beyond = change.rotation_deg > config.tolerance_deg or change.translation_m > config.tolerance_m
    tolerance = f"tolerance {config.tolerance_deg:g} deg / {100 * config.tolerance_m:g} cm"
    if change.sigmas > threshold and beyond:
        return DRIFTED, (f"the extrinsic moved {size}: {test}, beyond the {tolerance}",)
    if change.sigmas > threshold:
        return CONSISTENT, (f"a change of {size} is significant ({test}) but within the {tolerance}",)
    return CONSISTENT, (f"the change of {size} is within the noise: {test}",)


def check(sequence: Sequence, T_cam_lidar: np.ndarray, config: CheckConfig = CheckConfig(),
          calibration: CalibrationConfig = CalibrationConfig(), progress: ProgressCallback | None = None
          ) -> CheckResult:
    """Whether ``T_cam_lidar`` (the extrinsic in service) still holds for ``sequence``.

    Parameters
    ----------
    sequence : the drive, with LiDAR poses (:func:`lsq_calib.odometry.estimate_lidar_poses` first
        for data without poses); :func:`check_frames` picks the frames.
    T_cam_lidar : (4, 4) the extrinsic in service.
    config : :class:`CheckConfig`.
    calibration : the calibration settings the short schedule is cut from
        (:func:`check_calibration_config`).
    progress : called with a short text before each stage.

    Returns
    -------
    :class:`CheckResult`; a fit that raises :class:`DegenerateError` or :class:`DivergedError`
    gives ``cannot tell`` with that error as its reason.

    Raises
    ------
    ConfigError : no poses, a distorted camera, a bad ``T_cam_lidar``.
    """
    T_service = np.asarray(T_cam_lidar, float)
    if T_service.shape != (4, 4) or not np.all(np.isfinite(T_service)):
        raise ConfigError(f"the extrinsic in service must be a finite 4x4 matrix, got shape {T_service.shape}")
    if not sequence.has_poses:
        raise ConfigError(f"{sequence.name} has no LiDAR poses: estimate them first (lsq_calib.odometry)")
    frames = check_frames(sequence, config)
    short = check_calibration_config(calibration, config, len(frames))
    ids = tuple(int(i) for i in np.asarray(frames.frame_ids))
    log.info("check on %d frames (%s): finest level %g, at most %d rounds", len(frames), ids,
             short.schedule.pyramid_scales[0], short.schedule.max_rounds)
    t0 = time.perf_counter()
    try:
        result = calibrate(frames, short, T_service, progress, start_uncertainty=config.drift_limit)
    except (DegenerateError, DivergedError) as exc:
        error = f"{type(exc).__name__}: {exc}"
        return CheckResult(CANNOT_TELL, (f"the short fit could not run: {error}",), T_service, T_service, None,
                           np.full((6, 6), math.nan), config.threshold_sigmas, ids, time.perf_counter() - t0, config,
                           error=error)
    wall = time.perf_counter() - t0
    change = change_between(result.T_cam_lidar, T_service, result.covariance)
    flags = tuple(f.message for f in flagging(result.findings))
    verdict, reasons = judge_change(change, result.covariance, result.status, result.verdict.reasons, config, flags)
    log.info("check: %s (%.2f sigma; %s)", verdict, change.sigmas, "; ".join(reasons))
    return CheckResult(verdict, reasons, T_service, result.T_cam_lidar, change, np.asarray(result.covariance, float),
                       config.threshold_sigmas, ids, wall, config, calibration=result)
