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

With a ``contact`` (``fenics_face.fem.surface_contact.SurfaceContact``, or anything with
its energy / gradient / hessian / collision_free_step) the potential is Pi(u) - f.u +
E_c(u): the residual gets the contact forces, the tangent the exact contact Hessian (in a
matrix whose pattern grows as pairs appear: ``contact_term``), and every line search starts
from the collision-free step, so no iterate passes through a surface. A contact solve must
start intersection-free; it runs on one rank, with the hand-written Newton. Without one
every operation is as without contact support.
"""
from __future__ import annotations

import os

import numpy as np
import scipy.sparse
from mpi4py import MPI

from ..errors import InputError, SolverError
from ..fem.constraints import Constraints
from ..fem.tet_geometry import volume_ratios
from .contact_term import ONE_RANK, ContactTerm, ProjectedTangent
from .linear_start import linear_start as linear_response
from .newton import NONLINEAR, EnergySearch, Gradient, Newton, NewtonResult, ResidualSearch, TangentDescent, dot, norm


class Equilibrium:
    """The energy problem of one solve: Pi(u) - f.u (+ the contact energy) over the free
    dofs (newton.EnergyProblem)."""

    def __init__(self, solver: "QuasiStaticSolver", forces: np.ndarray):
        self.model = solver.model
        self.comm = solver.model.comm
        self.constraints = solver.constraints
        self.free = solver.constraints.free
        self.forces = forces
        self.force_norm = norm(self.comm, forces)
        self._solver = solver
        #: The solver's contact term when it has a contact (else None), kept for this solve.
        self.contact: ContactTerm | None = solver.contact_term
        if self.contact is not None:
            self.contact.restart()      # (this solve's contact sums: its own iterates' alone)
        #: newton.max_step: the collision-free step with a contact, else no cap.
        self.max_step = None if self.contact is None else self.contact.max_step
        #: newton's projected_tangent: with a contact only (``contact_term.ProjectedTangent``).
        self.projected_tangent = None if self.contact is None else ProjectedTangent(self.tangent, self.contact)
        self._frozen_hessian: tuple[np.ndarray, object] | None = None

    def potential(self, u: np.ndarray) -> float:
        self.model.set_displacement(u)
        if self.contact is None:
            return self.model.energy() - dot(self.comm, self.forces, u)
        return self.model.energy() + self.contact.energy(u) - dot(self.comm, self.forces, u)

    def gradient(self, u: np.ndarray) -> Gradient:
        """R(u) - f, zero on the held dofs; its scale is the larger of ||f|| and the norm of
        the internal forces (reactions included; with contact, the larger of the flesh's
        and the contact's): both scale with the load, so tiny loads are solved as
        accurately as large ones."""
        self.model.set_displacement(u)
        internal = self.model.internal_force()
        if self.contact is None:
            g = internal - self.forces
            g[self.constraints.dofs] = 0.0
            return Gradient(g, max(self.force_norm, norm(self.comm, internal)))
        contact = self.contact.gradient(u)
        g = internal + contact - self.forces
        g[self.constraints.dofs] = 0.0
        return Gradient(g, max(self.force_norm, norm(self.comm, internal), norm(self.comm, contact)))

    def tangent(self, u: np.ndarray, projection: str = "none"):
        """The tangent at u, held rows and columns identity; with a contact its Hessian,
        exact or ``projection``-ed (``contact_term.ProjectedTangent``)."""
        self.model.set_displacement(u)
        if self.contact is None:
            return self._solver.assemble_tangent()
        if projection != "none":
            return self.contact.tangent(u, self.constraints.assemble_tangent, projection=projection)
        frozen = self._frozen_hessian
        H = frozen[1] if frozen is not None and np.array_equal(frozen[0], u) else None
        return self.contact.tangent(u, self.constraints.assemble_tangent, H)

    def tangent_product(self, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """K(u) d (N): the tangent without constraints (``QuasiStaticSolver.full_tangent``)
        times the dof array d (m), for ``solvers.linear_start``."""
        return self._solver.full_tangent(u) @ self.model.global_dofs(d)

    def freeze_contact(self, u: np.ndarray) -> None:
        """Keep the contact Hessian at u for later tangents at u (the result's
        factorization for the adjoint), so that a contact changed after the solve (an
        obstacle posed for another target) does not change this solve's tangent."""
        if self.contact is not None:
            self._frozen_hessian = (np.array(u, copy=True), self.contact.hessian(u))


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
    contact
        A contact energy added to every solve (module docstring; ``contact_term.Contact``:
        energy, gradient, hessian, collision_free_step), or None; settable as
        ``solver.contact``.

    Raises
    ------
    InputError
        A contact on several ranks or with the SNES iteration; the SNES iteration on
        several ranks; a constrained node outside the mesh.
    """

    def __init__(self, model, constrained_nodes: np.ndarray, clamped_nodes: np.ndarray | None = None,
                 nonlinear: str | None = None, contact=None):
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
        self._contact_term: ContactTerm | None = None
        self.contact = contact

    @property
    def contact(self):
        """The contact energy added to every solve (None: none)."""
        return None if self._contact_term is None else self._contact_term.contact

    @contact.setter
    def contact(self, value) -> None:
        if value is None:
            self._contact_term = None
            return
        if self.model.comm.size > 1:
            raise InputError("contact", ONE_RANK)
        if self.nonlinear != "hand":
            raise InputError("contact", "a contact solve needs the hand-written Newton (nonlinear=\"hand\"): "
                                        "SNES's line search does not take the collision-free step")
        if self._contact_term is None or self._contact_term.contact is not value:
            self._contact_term = ContactTerm(value, self.constraints)

    @property
    def contact_term(self) -> ContactTerm | None:
        """The contact as a term of the solves (its tangent matrix and statistics), or None."""
        return self._contact_term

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
        columns set to identity, in the solver's matrix (made on first use); with a
        contact, its exact Hessian added (in the contact term's matrix)."""
        if self._contact_term is not None:
            return self._contact_term.tangent(self.model.displacement(), self.constraints.assemble_tangent)
        if self._K is None:
            self._K = self.constraints.tangent_matrix()
        return self.constraints.assemble_tangent(self._K)

    def solve(self, forces: np.ndarray | None = None, *, u0: np.ndarray | None = None,
              prescribed: np.ndarray | None = None, rtol: float = 1e-10, atol: float = 0.0,
              max_iterations: int = 50, stall_window: int | None = None,
              any_equilibrium: bool = False, linear_start: bool = False) -> NewtonResult:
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
        ``linear_start``: the jump of the held values is spread over the free dofs by the
        tangent at u0 (``linear_start``), for a u0 that is the equilibrium of the load before;
        Newton starts there if its residual is below the plain start's.
        """
        n, comm = self.model.num_dofs, self.model.comm
        f = np.zeros(n) if forces is None else dof_array(comm, forces, n, "forces").copy()
        f[self.constrained_dofs] = 0.0
        u = np.zeros(n) if u0 is None else dof_array(comm, u0, n, "initial displacement u0")
        p = np.zeros(n) if prescribed is None else dof_array(comm, prescribed, n, "prescribed displacement")
        start = self.constraints.start(u, p)
        problem = Equilibrium(self, f)
        if problem.contact is not None:
            check_contact_start(problem.contact.contact, u, start)
        if linear_start:
            start = self.linear_start(problem, u, start)
        result = self._newton_for(any_equilibrium).run(problem, start, rtol=rtol, atol=atol,
                                                       max_iterations=max_iterations, stall_window=stall_window)
        result.raise_on_failure()
        problem.freeze_contact(result.u)
        return result

    def full_tangent(self, u: np.ndarray) -> scipy.sparse.csr_matrix:
        """The tangent (N/m) of the potential at u without constraints, the contact's
        Hessian included: this rank's dof rows, a column per global dof (the products of
        ``Equilibrium.tangent_product``, the sensitivities of ``optimize.forward_maps``).

        Parameters
        ----------
        u : numpy.ndarray
            The displacement (dof array, m).

        Returns
        -------
        scipy.sparse.csr_matrix
        """
        self.model.set_displacement(u)
        K = self.model.tangent_scipy()
        H = None if self.contact is None else self.contact.hessian(u)
        if H is not None:
            K = (K + H).tocsr()
        return K

    def linear_start(self, problem: Equilibrium, u: np.ndarray, start: np.ndarray) -> np.ndarray:
        """The start of a solve from the equilibrium u whose held values jump to those of
        ``start`` (``Constraints.start``): the free dofs take the tangent's linear response
        to the jump (``solvers.linear_start``), the first-order prediction of the next
        equilibrium of a load path (the jaw turning a step: its mandible nodes move, and
        the flesh between them and the free nodes follows at once instead of being torn at
        the first Newton iterate). With a contact the prediction is taken from ``start``
        (whose path from u the caller has checked) towards the predicted state, all the
        way if the path crosses no surface, else half of the collision-free part of it.
        Kept if it inverts no tet (J > 0 in every tet; the energy's inversion extension
        would not tell) and its residual is below the plain start's, which Newton would
        start from otherwise.

        Parameters
        ----------
        problem : Equilibrium
            The solve's problem.
        u : numpy.ndarray
            The equilibrium the solve starts from (dof array, m).
        start : numpy.ndarray
            The plain start, the held dofs at their new values (dof array, m).

        Returns
        -------
        numpy.ndarray
            The start (dof array, m): ``start`` itself when the prediction is not kept.
        """
        predicted = linear_response(problem, u, start)
        if predicted is None:
            return start
        if self._contact_term is not None:
            alpha = self._contact_term.max_step(start, predicted - start)
            # where the path meets a surface, half of the free part: a pair stopped by the
            # collision-free step is at a tenth of its gap, where the barrier's forces are huge
            predicted = start + (1.0 if alpha >= 1.0 else 0.5 * alpha) * (predicted - start)
        comm = self.model.comm
        nodal = self.model.to_nodal(predicted)
        smallest = float(volume_ratios(self.model.points, self.model.tets, nodal).min(initial=np.inf))
        if comm.allreduce(smallest, op=MPI.MIN) <= 0.0:
            return start       # an inverted tet (the energy's inversion extension keeps it finite)
        self.model.set_displacement(predicted)
        if not np.isfinite(self.model.energy()):      # (the same on every rank)
            return start
        if norm(comm, problem.gradient(predicted).g) < norm(comm, problem.gradient(start).g):
            return predicted
        return start


def check_contact_start(contact, u: np.ndarray, start: np.ndarray) -> None:
    """Raise unless a contact solve can start at ``start``, reached from ``u`` by moving the
    held nodes: the straight path from u to start crosses no surface (the contact's
    collision-free step is 1), and, when the contact can tell (``has_intersections``), u is
    intersection-free.

    Parameters
    ----------
    contact
        The contact (``contact_term.Contact``).
    u, start
        The caller's start and the start with the held nodes at their prescribed values
        (dof arrays, m).

    Raises
    ------
    SolverError
        When the start passes through a surface.
    """
    has_intersections = getattr(contact, "has_intersections", None)
    if has_intersections is not None and has_intersections(u):
        raise SolverError("the start of the contact solve has a surface through another; a contact solve "
                          "must start intersection-free")
    if not np.array_equal(u, start):
        alpha = contact.collision_free_step(u, start - u)
        if not alpha >= 1.0:
            raise SolverError(f"the prescribed displacement of the held nodes carries a surface into another "
                              f"(collision-free over {alpha:.3g} of it): apply it in smaller load steps")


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
