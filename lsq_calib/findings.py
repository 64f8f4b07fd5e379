"""Typed findings of a calibration: what the user must know about a result, with its data.

A :class:`Finding` has a :class:`FindingKind`, a one-line message for people and a mapping of
the figures behind it. The verdict (:mod:`lsq_calib.verdict`) reads kinds, never text.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any


class FindingKind(str, Enum):
    """What a finding is about."""

    #: a direction of the extrinsic that the scene geometry and motion leave unobserved
    #: (:mod:`lsq_calib.observability`); data: fractions, directions, sigma without the slide
    UNOBSERVED_DIRECTION = "unobserved_direction"
    #: the covariance has a direction with a large standard deviation (:mod:`lsq_calib.covariance`)
    POORLY_CONSTRAINED = "poorly_constrained"
    #: the covariance could not be determined; data: reason
    NO_COVARIANCE = "no_covariance"
    #: the edge term was switched off for too little support; data: cells, minimum
    EDGE_TERM_OFF = "edge_term_off"
    #: the last level ended by its round cap; data: last-round move (deg, m), tolerances
    NOT_CONVERGED = "not_converged"
    #: a stage of a coarse level took the extrinsic beyond the start's stated uncertainty and
    #: was undone; data: stage, level, round, move from the start (deg, m), the uncertainty
    STAGE_UNDONE = "stage_undone"
    #: the same at the finest level: the image terms pull the extrinsic off (the result fails)
    WALKED_OFF = "walked_off"
    #: the LiDAR-to-image edge distance ended worse than it started; data: both distances, px
    EDGES_WORSE = "edges_worse"
    #: the edge term alone moves the answer beyond the agreement thresholds; data: the move
    TERMS_DISAGREE = "terms_disagree"
    #: runs from several starts ended apart; data: spread (deg, m), the agreement thresholds
    STARTS_DISAGREE = "starts_disagree"
    #: the last level ended by its round cap while its last round still moved the extrinsic
    #: farther than the answer's own covariance allows (the result fails); data: the move (deg,
    #: m), its Mahalanobis length, the limit
    STILL_MOVING = "still_moving"


#: kinds that make a result poorly constrained (:mod:`lsq_calib.verdict`); an undetermined
#: covariance is one: nothing then shows that any direction is constrained
FLAGGING_KINDS: frozenset[FindingKind] = frozenset({FindingKind.UNOBSERVED_DIRECTION, FindingKind.POORLY_CONSTRAINED,
                                                   FindingKind.NO_COVARIANCE})

@dataclass(frozen=True)
class Finding:
    """One finding: its kind, a message for people, and the figures behind it."""

    kind: FindingKind
    message: str
    data: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind.value, "message": self.message, "data": self.data}


def flagging(findings: Iterable[Finding]) -> list[Finding]:
    """The findings that flag a result (in order)."""
    return [f for f in findings if f.kind in FLAGGING_KINDS]
