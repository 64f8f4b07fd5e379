"""Several starts, one answer: run :func:`~lsq_calib.calibrate.calibrate` from perturbed starts,
measure their spread and take the consensus.

The starts are the given one and ``n - 1`` draws at half the start's stated uncertainty around
it. The truth lies within the stated uncertainty of the given start, so within 1.5 times it of
a draw: each draw runs with that uncertainty (:func:`draw_uncertainty`), or its stage guard
would undo the very move back to the truth. The consensus is the
medoid: the result whose summed distance to the others is least. Runs that end farther apart
than :data:`lsq_calib.verdict.AGREE_DEG` / ``AGREE_M`` disagree, and the consensus is then
``failed``: the data do not single out one extrinsic from where the user said the start lies.
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from .calibrate import CalibrationResult, calibrate
from .config import CalibrationConfig
from .datasets.base import Sequence
from .errors import ConfigError
from .findings import Finding, FindingKind
from .metrics import calibration_error, perturb_extrinsic
from .verdict import AGREE_DEG, AGREE_M, DEFAULT_START_UNCERTAINTY, StartUncertainty, judge

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Spread:
    """How far apart the runs ended.

    Attributes
    ----------
    rotation_deg, translation_m : (n, n) pairwise distances of the results, deg and m.
    consensus : index of the consensus (medoid) run.
    """

    rotation_deg: np.ndarray
    translation_m: np.ndarray
    consensus: int

    @property
    def max_rotation_deg(self) -> float:
        return float(self.rotation_deg.max())

    @property
    def max_translation_m(self) -> float:
        return float(self.translation_m.max())

    @property
    def agree(self) -> bool:
        return self.max_rotation_deg <= AGREE_DEG and self.max_translation_m <= AGREE_M


def start_extrinsics(T_init: np.ndarray, n: int, start: StartUncertainty, seed: int) -> list[np.ndarray]:
    """The given start and ``n - 1`` seeded draws at half its stated uncertainty around it, (4, 4) each."""
    rng = np.random.default_rng([seed, 0x5A5A])
    return [np.asarray(T_init, float)] + [
        perturb_extrinsic(T_init, 0.5 * start.rotation_deg, 0.5 * start.translation_m, rng) for _ in range(n - 1)]


def draw_uncertainty(start: StartUncertainty) -> StartUncertainty:
    """The uncertainty of a draw of :func:`start_extrinsics`: the start's plus the draw's own offset."""
    return StartUncertainty(1.5 * start.rotation_deg, 1.5 * start.translation_m)


def spread(results: list[CalibrationResult]) -> Spread:
    """Pairwise distances of the results' extrinsics and the medoid."""
    n = len(results)
    rot, trans = np.zeros((n, n)), np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            d = calibration_error(results[i].T_cam_lidar, results[j].T_cam_lidar)
            rot[i, j] = rot[j, i] = d.rotation_deg
            trans[i, j] = trans[j, i] = d.translation_m
    # medoid in units of the agreement thresholds, so that degrees and metres weigh alike
    consensus = int(np.argmin((rot / AGREE_DEG + trans / AGREE_M).sum(axis=1)))
    return Spread(rot, trans, consensus)


def calibrate_starts(sequence: Sequence, config: CalibrationConfig, T_cam_lidar_init: np.ndarray, n_starts: int,
                     start_uncertainty: StartUncertainty | None = None,
                     progress: Callable[[str], None] | None = None) -> tuple[CalibrationResult, list[CalibrationResult]]:
    """(consensus result, every run) of ``n_starts`` calibrations; the consensus carries the
    spread in its verdict's checks and is ``failed`` when the runs disagree."""
    if not (isinstance(n_starts, int) and n_starts >= 1):
        raise ConfigError(f"--starts must be an integer >= 1, got {n_starts!r}")
    start = start_uncertainty or DEFAULT_START_UNCERTAINTY
    first = calibrate(sequence, _one_start(config), T_cam_lidar_init, _labelled(progress, 1, n_starts, "start"),
                      start_uncertainty=start)
    runs = [first] + drawn_runs(sequence, config, T_cam_lidar_init, n_starts, start, progress)
    return consensus(runs), runs


def drawn_runs(sequence: Sequence, config: CalibrationConfig, T_cam_lidar_init: np.ndarray, n_starts: int,
               start: StartUncertainty, progress: Callable[[str], None] | None = None,
               label: str = "start") -> list[CalibrationResult]:
    """The runs from draws 2..``n_starts`` of :func:`start_extrinsics` (calibration seed
    ``config.seed + k`` for draw k + 1, uncertainty :func:`draw_uncertainty`), the far-move
    check off in each (these runs are that check)."""
    one_start = _one_start(config)
    runs = []
    for k, T0 in enumerate(start_extrinsics(T_cam_lidar_init, n_starts, start, config.seed)[1:], start=1):
        log.info("%s %d of %d", label, k + 1, n_starts)
        runs.append(calibrate(sequence, replace(one_start, seed=config.seed + k), T0,
                              _labelled(progress, k + 1, n_starts, label), start_uncertainty=draw_uncertainty(start)))
    return runs


def _one_start(config: CalibrationConfig) -> CalibrationConfig:
    """``config`` with the far-move check off: a run of a multi-start set is itself the check."""
    return replace(config, schedule=replace(config.schedule, far_move_starts=1))


def _labelled(progress: Callable[[str], None] | None, k: int, n: int, label: str) -> Callable[[str], None] | None:
    """``progress`` with ``"<label> k/n: "`` before each text."""
    return None if progress is None else (lambda text: progress(f"{label} {k}/{n}: {text}"))


def consensus(runs: list[CalibrationResult], answer: int | None = None) -> CalibrationResult:
    """Run ``answer`` of ``runs`` (default: the medoid), carrying their spread in its verdict's
    checks (``multistart``: the spread, each run's status and its distance from the returned
    one, deg and m); ``failed`` (:attr:`~lsq_calib.findings.FindingKind.STARTS_DISAGREE`) when
    they disagree. A run that failed its own checks counts with the extrinsic it returned."""
    n_starts = len(runs)
    if n_starts == 1:
        return runs[0]
    s = spread(runs)
    chosen = s.consensus if answer is None else answer
    best = runs[chosen]
    figures = {"starts": n_starts, "spread_deg": s.max_rotation_deg, "spread_m": s.max_translation_m,
               "consensus": chosen, "statuses": [r.verdict.status.value for r in runs],
               "apart_deg": s.rotation_deg[chosen].tolist(), "apart_m": s.translation_m[chosen].tolist()}
    findings = list(best.findings)
    if not s.agree:
        findings.append(Finding(
            FindingKind.STARTS_DISAGREE,
            f"the {n_starts} starts ended up to {s.max_rotation_deg:.2f} deg / {s.max_translation_m:.3f} m apart "
            f"(agreement needs {AGREE_DEG:g} deg / {AGREE_M:g} m): the data do not single out one extrinsic",
            figures))
    verdict = judge(findings, {**best.verdict.checks, "multistart": figures})
    return replace(best, findings=tuple(findings), verdict=verdict)
