"""Quasi-static equilibrium of the flesh, on one rank or many.

Solves  R(u) = dPi/du(u) - f = 0  on the free dofs, with displacement prescribed on the
constrained nodes (the skull layer, and for displacement control and playback the driven
control nodes; ``fenics_face.fem.constraints``) and point forces f (N) on chosen nodes, by
Newton's method on the total potential Pi(u) - f.u (``fenics_face.solvers.newton``): inexact
directions (CG preconditioned by the factorization kept from earlier in the solve) with
the full-step rules, or, with ``inexact_directions = False``, plain Newton (every direction
exact, the plain backtracking); with ``nonlinear="snes"`` the same iteration is PETSc's SNES
(newton._SnesSolve). It converges or raises one of the SolverError subclasses,
each saying why; it never returns NaN.
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import InputError
from ..fem.constraints import Constraints
from .newton import NONLINEAR, EnergySearch, Gradient, Newton, NewtonResult, ResidualSearch, TangentDescent, dot, norm


class Equilibrium:
    """The energy problem of one solve: Pi(u) - f.u over the free dofs (newton.EnergyProblem)."""

    def __init__(self, solver: "QuasiStaticSolver", forces: np.ndarray):
        self.model = solver.model
        self.comm = solver.model.comm
        self.constraints = solver.constraints
        self.free = solver.constraints.free
        self.forces = forces
        self.force_norm = norm(self.comm, forces)
        self._solver = solver

    def potential(self, u: np.ndarray) -> float:
        self.model.set_displacement(u)
        return self.model.energy() - dot(self.comm, self.forces, u)

    def gradient(self, u: np.ndarray) -> Gradient:
        """R(u) - f, zero on the held dofs; its scale is the larger of ||f|| and the norm of
        the internal forces (reactions included): both scale with the load, so tiny loads
        are solved as accurately as large ones."""
        self.model.set_displacement(u)
        internal = self.model.internal_force()
        g = internal - self.forces
        g[self.constraints.dofs] = 0.0
        return Gradient(g, max(self.force_norm, norm(self.comm, internal)))

    def tangent(self, u: np.ndarray):
        self.model.set_displacement(u)
        return self._solver.assemble_tangent()


class QuasiStaticSolver:
    """Newton solver for one FleshModel with a fixed set of constrained nodes.

    Parameters
    ----------
    model
        The FleshModel.
    constrained_nodes
        Input node ids with prescribed displacement (zero unless given per solve).
    clamped_nodes
        For P2, the edge nodes between two of these are held too (default: all the
        constrained ones; fenics_face.fem.constraints).
    nonlinear
        The Newton iteration: "hand" (newton.Newton's own, the default) or "snes" (PETSc's
        SNES newtonls with KSP, configured alike; docs/physics.md, "What stays
        hand-written", has the comparison); None: ``default_nonlinear()``.
    """

    def __init__(self, model, constrained_nodes: np.ndarray, clamped_nodes: np.ndarray | None = None,
                 nonlinear: str | None = None):
        self.model = model
        self.nonlinear = default_nonlinear() if nonlinear is None else nonlinear
        if self.nonlinear == "snes" and model.comm.size > 1:
            # distributed, a SNES solve of the block test was seen to hang in a collective
            # (both ranks spinning in SNESSolve): refused until that is understood
            raise InputError("nonlinear", "the SNES path runs on one rank only; under mpirun the "
                                          "hand-written Newton (nonlinear=\"hand\") solves")
        self.constraints = Constraints(model, constrained_nodes, clamped_nodes)
        self.constrained_nodes = self.constraints.nodes
        self.constrained_dofs = self.constraints.dofs
        self.free_mask = self.constraints.free
        self.bcs = self.constraints.bcs
        # One tangent matrix and one factorization object (in the descent) for all
        # solves: the tangent keeps its pattern, so the factorization keeps its ordering.
        self._K = None
        self.newton = Newton(TangentDescent(), EnergySearch(), self.nonlinear)
        self._any_newton = None     # Newton on the residual norm (solve(..., any_equilibrium=True))

    @property
    def inexact_directions(self) -> bool:
        """True (the default): inexact Newton with the full-step rules; False: plain Newton."""
        return self.newton.descent.inexact

    @inexact_directions.setter
    def inexact_directions(self, value: bool) -> None:
        self.newton.descent.inexact = self.newton.search.full_step_rules = bool(value)
        if self._any_newton is not None:
            self._any_newton.descent.inexact = bool(value)

    def _newton_for(self, any_equilibrium: bool) -> Newton:
        if not any_equilibrium:
            return self.newton
        if self._any_newton is None:
            self._any_newton = Newton(TangentDescent(inexact=self.newton.descent.inexact, indefinite=True),
                                      ResidualSearch(), self.nonlinear)
        return self._any_newton

    def assemble_tangent(self):
        """The tangent at the model's current displacement with the constrained rows and
        columns set to identity, in the solver's matrix (made on first use)."""
        if self._K is None:
            self._K = self.constraints.tangent_matrix()
        return self.constraints.assemble_tangent(self._K)

    def solve(self, forces: np.ndarray | None = None, *, u0: np.ndarray | None = None,
              prescribed: np.ndarray | None = None, rtol: float = 1e-10, atol: float = 0.0,
              max_iterations: int = 50, stall_window: int | None = None,
              any_equilibrium: bool = False) -> NewtonResult:
        """Equilibrium for dof-array forces (N) and the displacements (m) of the constrained
        nodes, read from the dof array ``prescribed`` (default zero; its other entries are
        not used: P2 edge nodes held between clamped nodes follow their ends).

        ``u0`` warm-starts Newton (the jump to the prescribed values is spread around the
        constrained nodes: Constraints.start). Converged when ||R_free|| <= rtol *
        scale + atol (N) (Equilibrium.gradient). With no load at all the rest state is
        returned at once. ``stall_window``: give up (NewtonStalled) when the residual has
        not halved over that many iterations (Newton.run). ``any_equilibrium``: Newton on the
        residual norm (newton.ResidualSearch), which also converges to an equilibrium that
        is a saddle of the energy, instead of on the energy, which finds minima only.
        """
        n, comm = self.model.num_dofs, self.model.comm
        f = np.zeros(n) if forces is None else dof_array(comm, forces, n, "forces").copy()
        f[self.constrained_dofs] = 0.0
        u = np.zeros(n) if u0 is None else dof_array(comm, u0, n, "initial displacement u0")
        p = np.zeros(n) if prescribed is None else dof_array(comm, prescribed, n, "prescribed displacement")
        u = self.constraints.start(u, p)
        result = self._newton_for(any_equilibrium).run(Equilibrium(self, f), u, rtol=rtol, atol=atol,
                                                       max_iterations=max_iterations, stall_window=stall_window)
        return result.raise_on_failure()


def default_nonlinear() -> str:
    """The Newton iteration a QuasiStaticSolver uses when its caller does not choose one:
    "hand" (newton.Newton's own), or the environment variable FENICS_FACE_NONLINEAR
    ("hand" or "snes": PETSc's SNES, for measuring one against the other on a whole fit).

    Raises
    ------
    InputError
        If FENICS_FACE_NONLINEAR is set to anything else.
    """
    value = os.environ.get("FENICS_FACE_NONLINEAR", "hand")
    if value not in NONLINEAR:
        raise InputError("FENICS_FACE_NONLINEAR", f"must be one of {', '.join(NONLINEAR)}, got {value!r}")
    return value


def dof_array(comm, values, n: int, what: str) -> np.ndarray:
    """A finite float dof array of length n, or an InputError naming ``what`` (on every
    rank when one rank's part is wrong)."""
    a = np.asarray(values, dtype=np.float64)
    problem = None
    if a.shape != (n,):
        problem = f"expected a dof array of length {n}, got shape {a.shape}"
    elif not np.all(np.isfinite(a)):
        problem = "contains NaN or infinite values"
    if comm.size > 1:
        problem = next((p for p in comm.allgather(problem) if p is not None), None)
    if problem is not None:
        raise InputError(what, problem)
    return a
