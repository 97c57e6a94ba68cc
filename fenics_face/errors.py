"""The errors fenics-face raises on purpose.

Every error a user can provoke with bad input or a hard case is one of these, with a
message that names the file (or setting) and the problem. The command line prints the
message and exits non-zero; it never shows a traceback for these.
"""
from __future__ import annotations

from pathlib import Path


class FenicsFaceError(Exception):
    """Base class: an error with a message meant for the user."""


class InputError(FenicsFaceError):
    """Bad input: a file, a setting or an array that cannot be used.

    ``source`` names where the input came from (a path, or a setting such as
    ``scene.toml: [flesh] thickness_m``); ``problem`` says what is wrong with it.
    """

    def __init__(self, source: str | Path, problem: str):
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")


class SolverError(FenicsFaceError):
    """A solve did not reach its tolerance. ``history`` holds the residual norms seen."""

    def __init__(self, message: str, history=None):
        self.history = list(history or [])
        super().__init__(message)


class NewtonDiverged(SolverError):
    """The residual grew without bound or became non-finite."""


class LineSearchFailed(SolverError):
    """No step along the Newton direction lowered the energy."""


class MaxIterationsReached(SolverError):
    """The iteration cap was hit before the residual reached its tolerance."""


class NewtonStalled(SolverError):
    """The residual stopped falling (a solve asked to give up early when it does)."""
