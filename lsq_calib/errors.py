"""Exception types the library raises for problems a user can fix.

The CLI maps each to a one-line message and an exit code; the library never prints or exits.
"""
from __future__ import annotations

from pathlib import Path


class LsqCalibError(Exception):
    """Base class of every error `lsq_calib` raises on purpose."""

    exit_code: int = 1


class InputError(LsqCalibError):
    """A file or folder the user gave is missing, unreadable or malformed.

    The message always names the path and the problem: ``"<path>: <problem>"``.
    """

    exit_code = 2

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class ConfigError(LsqCalibError):
    """A configuration value or command-line option is invalid."""

    exit_code = 3


class DegenerateError(LsqCalibError):
    """The data cannot constrain the problem (too few points, no motion, ...)."""

    exit_code = 4


class DivergedError(LsqCalibError):
    """An optimisation diverged or produced non-finite values."""

    exit_code = 5
