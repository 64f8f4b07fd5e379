"""The verdict on a calibration: ``calibrated``, ``poorly_constrained`` or ``failed``, with reasons.

A result is ``failed`` when the data show it is not to be trusted:

* **walked off**: a stage took the extrinsic farther from the start than the start's stated
  uncertainty allows (the stage is undone, :func:`beyond_start`); a correct answer lies within
  that distance of the start, up to its own error (:data:`ESTIMATE_SLACK_DEG`, ``_M``);
* **edges worse**: the LiDAR depth edges lie farther from the image edges at the end than at the
  start (:func:`lsq_calib.features.edge_distance_px`; measured on the KITTI sample: 6.2-7.9 px at
  2 deg / 0.2 m starts, 5.4 px at the truth, 5.2 px at every converged result; a 0.1 deg move
  changes it by up to 0.3 px, so :data:`EDGE_WORSE_SLACK_PX` is below any meaningful move);
* **terms disagree**: the edge term alone moves the answer farther than :data:`AGREE_DEG` /
  :data:`AGREE_M` (:func:`lsq_calib.calibrate.edge_cross_check`: on the KITTI sample it moves
  converged answers 0.07-0.12 deg / 0.7-1.2 cm; on the KITTI-360 excerpt, whose hedge gives
  image edges everywhere, 0.29 deg / 0.20 m from an answer 0.33 deg / 0.12 m off, and 0.50 deg /
  0.19 m from the truth: one of the two terms is biased there and the joint answer is not to be
  trusted);
* **starts disagree**: runs from several starts ended farther apart than :data:`AGREE_DEG` /
  :data:`AGREE_M` (:mod:`lsq_calib.multistart`): the user's ``--starts``, or the two more starts
  that check an answer lying beyond one basin from its start (:func:`beyond_basin`; a wrong
  minimum passes every single-run check above);
* **still moving**: the last level ended by its round cap and its last round moved the extrinsic
  more than :data:`STILL_MOVING_SIGMAS` of the answer's own sigmas (Mahalanobis length): the
  covariance describes the spread about a minimum the run has not reached (:func:`still_moving`).

Otherwise it is ``poorly_constrained`` when a finding flags a direction, or the covariance could
not be determined at all (:data:`lsq_calib.findings.FLAGGING_KINDS`; e.g. the rendered
photometric term, whose colours seen by few sampled pixels leave the information singular), else
``calibrated``.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from .errors import ConfigError
from .findings import Finding, FindingKind, flagging

#: a correct answer's own error (deg, m) on top of the start's stated uncertainty
ESTIMATE_SLACK_DEG, ESTIMATE_SLACK_M = 0.5, 0.05
#: typical depth of the structures whose edges a street scene's image holds, m
EDGE_DEPTH_M = 10.0
#: the end's edge distance may exceed the start's by this much before the run counts as worse, px
EDGE_WORSE_SLACK_PX = 0.05
#: runs from different starts agree when every pair is within these, deg and m
AGREE_DEG, AGREE_M = 0.5, 0.1
#: the edge term alone may move the answer this many of its own sigmas (Mahalanobis) before the
#: two image terms count as disagreeing
DISAGREE_SIGMAS = 3.0

#: the last round of a run that ended by its round cap may move the extrinsic this many of the
#: answer's own sigmas (Mahalanobis length) before the answer counts as unsettled. A run that
#: converges linearly, each round's move a fraction q of the one before, still has about
#: q / (1 - q) of its last move to go: at q = 0.5 as much again, so a last move beyond 2 sigma
#: leaves the minimum it is heading for outside the answer's 2 sigma region.
STILL_MOVING_SIGMAS = 2.0

#: one LM basin on real data, deg and m: on the KITTI sample every start 2 deg / 0.2 m and
#: 3 deg / 0.3 m off converged, while from 5 deg / 0.5 m two of three settled in wrong minima
#: (8.7 deg / 0.83 m and 5.5 deg / 0.79 m off) that every single-run check accepted
BASIN_DEG, BASIN_M = 3.0, 0.3

#: exit codes of the CLI per status (failed results still write their files first)
EXIT_CODES = {"calibrated": 0, "poorly_constrained": 4, "failed": 6}


class Status(str, Enum):
    """The verdict on a result."""

    CALIBRATED = "calibrated"
    POORLY_CONSTRAINED = "poorly_constrained"
    FAILED = "failed"


@dataclass(frozen=True)
class StartUncertainty:
    """How far the start may be from the truth: the user's statement about the initial extrinsic.

    Attributes
    ----------
    rotation_deg : largest rotation error of the start, deg.
    translation_m : largest translation error of the start, m.
    """

    rotation_deg: float
    translation_m: float

    def __post_init__(self) -> None:
        for name in ("rotation_deg", "translation_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"start uncertainty {name} must be a number > 0, got {value!r}")


#: the start's uncertainty when nobody states it: a camera within 10 deg and 1.5 m of an
#: axis-aligned guess at the LiDAR origin covers the rigs we know (KITTI 0.3 m, KITTI-360 0.9 m)
DEFAULT_START_UNCERTAINTY = StartUncertainty(10.0, 1.5)


def beyond_start(moved_deg: float, moved_m: float, start: StartUncertainty, rotation_only: bool = False) -> bool:
    """Whether an extrinsic ``moved_deg`` / ``moved_m`` from the start lies beyond what the start allows.

    A stage that may only turn the camera (``rotation_only``, the coarse edges-only levels) also
    turns to make up for the start's translation error: at a depth of :data:`EDGE_DEPTH_M` a
    translation of ``t`` looks like a turn of ``atan(t / depth)``, which its bound includes
    (measured on the KITTI sample from 2 deg / 0.2 m starts: turns of 1.3-3.2 deg that bring
    the rotation from 2.0 to 1.2-1.8 deg; bound 3.6 deg).
    """
    allowed_deg = turn_allowed_deg(start) if rotation_only else start.rotation_deg + ESTIMATE_SLACK_DEG
    return moved_deg > allowed_deg or moved_m > start.translation_m + ESTIMATE_SLACK_M


def beyond_basin(moved_deg: float, moved_m: float) -> bool:
    """Whether an answer ``moved_deg`` / ``moved_m`` from its start lies beyond one LM basin
    (:data:`BASIN_DEG`, :data:`BASIN_M`, plus the estimate's own slack): the run then crossed
    ground where other minima lie, and only runs from other starts can tell whether it found
    the right one."""
    return moved_deg > BASIN_DEG + ESTIMATE_SLACK_DEG or moved_m > BASIN_M + ESTIMATE_SLACK_M


def turn_allowed_deg(start: StartUncertainty) -> float:
    """How far a rotation-only stage may turn the start, degrees: its rotation uncertainty (plus
    the estimate's own slack) and the turn its translation uncertainty looks like at
    :data:`EDGE_DEPTH_M`."""
    return start.rotation_deg + ESTIMATE_SLACK_DEG + math.degrees(math.atan(start.translation_m / EDGE_DEPTH_M))


@dataclass(frozen=True)
class Verdict:
    """The status of a result and why.

    Attributes
    ----------
    status : :class:`Status`.
    reasons : one line per reason (empty when calibrated).
    checks : the figures behind the verdict (edge distances px, move from the start deg / m,
        the start's uncertainty, undone stages, spread of the starts).
    """

    status: Status
    reasons: tuple[str, ...] = ()
    checks: dict[str, Any] = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.status.value]

    def as_dict(self) -> dict[str, Any]:
        return {"status": self.status.value, "reasons": list(self.reasons), "checks": self.checks}


#: finding kinds that make a result failed
FAILING_KINDS = frozenset({FindingKind.WALKED_OFF, FindingKind.EDGES_WORSE, FindingKind.TERMS_DISAGREE,
                           FindingKind.STARTS_DISAGREE, FindingKind.STILL_MOVING})


def judge(findings: Iterable[Finding], checks: dict[str, Any]) -> Verdict:
    """The verdict of a result from its findings (failing kinds first, then flagging ones)."""
    findings = list(findings)
    failing = [f.message for f in findings if f.kind in FAILING_KINDS]
    if failing:
        return Verdict(Status.FAILED, tuple(failing), checks)
    flagged = [f.message for f in flagging(findings)]
    if flagged:
        return Verdict(Status.POORLY_CONSTRAINED, tuple(flagged), checks)
    return Verdict(Status.CALIBRATED, (), checks)


def edges_worse(edge_init_px: float, edge_final_px: float) -> Finding | None:
    """The EDGES_WORSE finding when the edge distance ended worse than it started, else ``None``."""
    if not (edge_final_px > edge_init_px + EDGE_WORSE_SLACK_PX):  # NaN (no edges in view) never fails
        return None
    return Finding(FindingKind.EDGES_WORSE,
                   f"the LiDAR depth edges lie farther from the image edges at the end than at the start "
                   f"({edge_init_px:.2f} -> {edge_final_px:.2f} px): the image terms pulled the extrinsic away",
                   {"edge_init_px": edge_init_px, "edge_final_px": edge_final_px})


def still_moving(moved_deg: float, moved_m: float, sigmas: float, max_rounds: int) -> Finding | None:
    """The STILL_MOVING finding when the last round of a level that ended by its round cap
    (``max_rounds``) moved the extrinsic ``moved_deg`` / ``moved_m``, a Mahalanobis length
    ``sigmas`` under the answer's covariance, beyond :data:`STILL_MOVING_SIGMAS`, else ``None``.
    ``None`` too for one-round levels (their only round is the whole move from the level's
    start, not a measure of convergence) and for an undetermined covariance (``sigmas`` not
    finite: that is its own finding)."""
    if max_rounds < 2 or not math.isfinite(sigmas) or sigmas <= STILL_MOVING_SIGMAS:
        return None
    return Finding(FindingKind.STILL_MOVING,
                   f"the last of {max_rounds} rounds still moved the extrinsic {moved_deg:.3f} deg / "
                   f"{100 * moved_m:.1f} cm, {sigmas:.1f} of the answer's own sigmas (limit {STILL_MOVING_SIGMAS:g}): "
                   "the run has not settled and the answer's covariance does not describe it (raise "
                   "schedule.max_rounds, or try another start)",
                   {"moved_deg": moved_deg, "moved_m": moved_m, "sigmas": sigmas, "max_rounds": max_rounds,
                    "limit_sigmas": STILL_MOVING_SIGMAS})


def terms_disagree(moved_deg: float, moved_m: float, sigmas: float = float("inf"), message: str = ""
                   ) -> Finding | None:
    """The TERMS_DISAGREE finding when the edge term alone moves the answer beyond the agreement
    thresholds and by more than :data:`DISAGREE_SIGMAS` of the answer's own covariance
    (``sigmas``, the Mahalanobis length of the move; a move along a direction the covariance
    already calls unconstrained is that, not a disagreement), else ``None``."""
    if (moved_deg <= AGREE_DEG and moved_m <= AGREE_M) or sigmas <= DISAGREE_SIGMAS:
        return None
    return Finding(FindingKind.TERMS_DISAGREE,
                   f"the edge term alone moves the answer {moved_deg:.2f} deg / {moved_m:.3f} m (agreement needs "
                   f"{AGREE_DEG:g} deg / {AGREE_M:g} m): edge alignment and photo-consistency disagree here, so one of "
                   "them is biased (dense texture, moving objects) and the answer is not to be trusted",
                   {"moved_deg": moved_deg, "moved_m": moved_m, "sigmas": sigmas, "solver": message,
                    "agree_deg": AGREE_DEG, "agree_m": AGREE_M})
