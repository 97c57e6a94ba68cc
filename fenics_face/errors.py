"""The errors fenics-face raises on purpose.

Every error a user can provoke with bad input or a hard case is one of these, with a
message that names the file (or setting) and the problem. The command line prints the
message and exits non-zero; it never shows a traceback for these.
"""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path


class FenicsFaceError(Exception):
    """Base class: an error with a message meant for the user."""


class InputError(FenicsFaceError):
    """Bad input: a file, a setting or an array that cannot be used.

    The message is one line, ``"{source}: {problem}"``.

    Parameters
    ----------
    source : str or pathlib.Path
        Where the input came from: a path, or a setting such as
        ``scene.toml: [flesh] thickness_m``.
    problem : str
        What is wrong with it.
    """

    def __init__(self, source: str | Path, problem: str):
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")


class SolverError(FenicsFaceError):
    """A solve did not reach its tolerance.

    Parameters
    ----------
    message : str
        What happened, for the user (the iteration, the residual reached, the tolerance).
    history : sequence of float, optional
        The residual norms seen (N), first to last; kept as the list ``history``.
    """

    def __init__(self, message: str, history: Iterable[float] | None = None):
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
