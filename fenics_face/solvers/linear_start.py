"""The start of a Newton solve whose held dofs jump: the linear response of the free dofs.

When the prescribed values of the held dofs change between two solves (the jaw turning a
step: its mandible nodes move), the start that moves the held nodes alone tears the tets
between them and the free nodes, and Newton's first iterates spend themselves undoing it.
The first-order prediction instead moves the free dofs with them: one Newton step of the
problem's potential from the last state u with the held dofs' jump d taken as linear,

    y = s + delta,   K_ff(u) delta_f = -(g_f(u) + (K(u) d)_f),   d = s - u,

with s the plain start (the held dofs at their new values, ``Constraints.start``), g the
gradient and K the tangent of the potential without constraints (``tangent_product``); the
factored K_ff is the problem's constrained tangent. At an equilibrium of the same load,
g_f(u) = 0 and this is du_f = -K_ff^-1 K_fc d_c; otherwise it also takes up the imbalance
at u (a dynamics step's inertia). The residual at y is of second order in the jump where
that at s is of first order.

The quasi-static solve (``quasi_static.QuasiStaticSolver.linear_start``) and the dynamics
step (``playback.dynamics.FleshDynamics.collision_free_start``) both start from it, each
with its own rule for keeping it (the residual against the plain start's; the step
potential, and the continuous collision check of moving obstacles).
"""
from __future__ import annotations

from typing import Protocol

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ..fem.constraints import Constraints
from .linear_solver import Factorization
from .newton import EnergyProblem, norm


class LinearStartProblem(EnergyProblem, Protocol):
    """An energy problem (``newton.EnergyProblem``) that can predict a start for a jump
    of its held dofs: its constraints, and the product of its unconstrained tangent.

    Attributes
    ----------
    constraints
        The held dofs (``fem.constraints.Constraints``).
    """

    constraints: Constraints

    def tangent_product(self, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """K(u) d (N): the tangent of the potential at u without constraints (every term,
        the held rows and columns included) times the dof array d (m)."""


def linear_start(problem: LinearStartProblem, u: np.ndarray, start: np.ndarray) -> np.ndarray | None:
    """The first-order prediction of the solution when the held dofs jump from their values
    in u to those in ``start`` (module docstring).

    Parameters
    ----------
    problem : LinearStartProblem
        The problem of the solve (its tangent is assembled and factored once).
    u : numpy.ndarray
        The last state (dof array, m): a valid one (no inverted tet).
    start : numpy.ndarray
        The plain start from u (``problem.constraints.start(u, target)``: the held dofs at
        their new values; dof array, m).

    Returns
    -------
    numpy.ndarray or None
        The predicted start (dof array, m; the held dofs those of ``start``), or None when
        the held dofs do not move, the tangent cannot be factored or the prediction is not
        finite (the same on every rank). It may invert tets or cross a surface: the caller
        decides whether to keep it.
    """
    comm = problem.comm
    d = start - u
    if norm(comm, d) == 0.0:
        return None
    g = problem.gradient(u).g
    K = problem.tangent(u)
    rhs = g + problem.tangent_product(u, d)
    rhs[~problem.free] = 0.0
    try:
        factorization = Factorization(K, copy=False)
    except PETSc.Error:
        return None
    try:
        delta = -factorization.solve(rhs)
    finally:
        factorization.destroy()
    delta[~problem.free] = 0.0
    y = start + delta
    finite = bool(np.all(np.isfinite(y)))
    if comm.size > 1:
        finite = comm.allreduce(finite, op=MPI.LAND)
    return y if finite else None
