"""Typed findings of a calibration: what the user must know about a result, with its data.

A :class:`Finding` has a :class:`FindingKind`, a one-line message for people and a mapping of
the figures behind it. The CLI maps kinds to exit codes (:func:`exit_code`); nothing matches text.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Iterable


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


#: kinds that make a result unfit to use as it is: the CLI ends with :data:`FLAGGED_EXIT_CODE`
FLAGGING_KINDS: frozenset[FindingKind] = frozenset({FindingKind.UNOBSERVED_DIRECTION, FindingKind.POORLY_CONSTRAINED})

#: exit code of a run whose result files are written but whose result is flagged
FLAGGED_EXIT_CODE = 4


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


def exit_code(findings: Iterable[Finding]) -> int:
    """The CLI's exit code for a finished run with these findings (0 when nothing flags it)."""
    return FLAGGED_EXIT_CODE if flagging(findings) else 0
