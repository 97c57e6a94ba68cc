"""A contact energy as one term of an energy problem (``newton.EnergyProblem``): its energy,
gradient, exact Hessian in the tangent, and the collision-free step that caps every line
search. The quasi-static solve (``quasi_static.Equilibrium``) and the dynamics step add it
the same way.

The contact is any object with

* ``energy(u) -> float`` (J),
* ``gradient(u) -> ndarray`` (N, a dof array),
* ``hessian(u) -> scipy.sparse`` (N/m, n_dofs x n_dofs; None for no pair),
* ``collision_free_step(u, du) -> float`` in [0, 1]: the straight path from u to
  u + alpha du crosses no surface,
* optionally ``restart()``: a solve starts, forget what was kept for the solves before
  (``SurfaceContact`` keeps its broad phase while the vertices stay near it),

as ``fem.surface_contact.SurfaceContact`` has (the IPC barrier of the embedded skin).

The Hessian couples dofs that no tet joins (a vertex of the upper lip against a face of the
lower one), so the tangent matrix's pattern is the tet graph united with the couplings of
the Hessian at hand, and of it alone (``ContactTerm.matrix``): when the active pairs change,
the matrix is made again (a few ms) and the factorization of the new matrix analyses its
pattern anew (``newton.TangentDescent`` makes a new ``Factorization`` for a new matrix).
The pattern orders the factorization, and so its round-off: a pattern that kept every
coupling seen before (as this term's first version did) made a solve's result depend on the
solves before it, of other targets too. In the ICT rig, jawLeft's jaw-only state had
smallest J 0.659 on its own and -0.052 after five other targets' control searches (docs/
contact.md). The rows and columns of the held dofs are left out of the Hessian (they are
identity in the tangent).

One rank only: SurfaceContact's embedding has a column per dof of one rank.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np
import scipy.sparse
from petsc4py import PETSc

from ..errors import InputError
from ..fem.constraints import Constraints
from ..fem.symmetric_matrix import add_upper_triangle, block_pattern, same_pattern, union_pattern

#: The message of a contact solve under mpirun.
ONE_RANK = ("contact runs on one rank only (the skin's embedding has a column per dof of one rank); "
            "run this scene without mpirun")


class Contact(Protocol):
    """What a contact term needs of a contact (module docstring)."""

    def energy(self, u: np.ndarray) -> float:
        """The contact energy (J)."""

    def gradient(self, u: np.ndarray) -> np.ndarray:
        """Its gradient (N), a dof array."""

    def hessian(self, u: np.ndarray, projection: str = "none") -> scipy.sparse.spmatrix | None:
        """Its exact Hessian (N/m) on the dofs (``projection`` "clamp": each pair's part made
        positive semi-definite, for Newton directions only), or None when nothing is in contact."""

    def collision_free_step(self, u: np.ndarray, du: np.ndarray) -> float:
        """A step in [0, 1] whose straight path from u crosses no surface."""


@dataclass
class ContactStats:
    """What a ContactTerm spent, over its life.

    Attributes
    ----------
    pattern_builds
        Times the tangent matrix was made for a new pattern (the active pairs changed).
    pattern_seconds
        Wall time (s) of those builds (the new factorization's analysis is the descent's).
    hessians, hessian_seconds
        Contact Hessians evaluated (B^T H B, restricted to the free dofs) and their time (s).
    steps, step_seconds
        Collision-free steps (CCD) computed and their time (s).
    """

    pattern_builds: int = 0
    pattern_seconds: float = 0.0
    hessians: int = 0
    hessian_seconds: float = 0.0
    steps: int = 0
    step_seconds: float = 0.0


class ContactTerm:
    """A contact's energy, gradient, Hessian and step cap for one set of constraints, and
    the tangent matrix whose pattern holds them (module docstring).

    Parameters
    ----------
    contact : Contact
        The contact (e.g. ``fem.surface_contact.SurfaceContact``).
    constraints : Constraints
        The held dofs of the problem the term is added to.

    Raises
    ------
    InputError
        On several ranks (contact runs on one).
    """

    def __init__(self, contact: Contact, constraints: Constraints):
        if constraints.model.comm.size > 1:
            raise InputError("contact", ONE_RANK)
        self.contact = contact
        self.constraints = constraints
        self._free = constraints.free
        self._num_blocks = constraints.model.num_dofs // 3
        self._tet_graph = constraints.model.block_graph
        self._pattern = self._tet_graph                  # the tet graph and the last Hessian's couplings
        self._matrix: PETSc.Mat | None = None
        self._covered: tuple[np.ndarray, np.ndarray] | None = None   # (indptr, indices) of a Hessian inside it
        self.stats = ContactStats()

    def restart(self) -> None:
        """A new solve starts: the contact forgets what it kept of the solves before (its
        ``restart``, when it has one: ``SurfaceContact.restart``)."""
        restart = getattr(self.contact, "restart", None)
        if restart is not None:
            restart()

    def energy(self, u: np.ndarray) -> float:
        """The contact energy at u (J)."""
        return float(self.contact.energy(u))

    def gradient(self, u: np.ndarray) -> np.ndarray:
        """The contact's gradient at u (N), a dof array (held dofs included: reactions)."""
        return np.asarray(self.contact.gradient(u), dtype=np.float64)

    def hessian(self, u: np.ndarray, projection: str = "none") -> scipy.sparse.csr_matrix:
        """The contact Hessian at u (N/m), zero in the held rows and columns: exact, or with
        ``projection`` ("clamp") each pair's part made positive semi-definite (``Contact``)."""
        t0 = time.perf_counter()
        n = len(self._free)
        H = self.contact.hessian(u) if projection == "none" else self.contact.hessian(u, projection)
        H = scipy.sparse.csr_matrix((n, n)) if H is None else scipy.sparse.csr_matrix(H, copy=True)
        rows = np.repeat(np.arange(n), np.diff(H.indptr))
        H.data[~(self._free[rows] & self._free[H.indices])] = 0.0
        H.eliminate_zeros()
        self.stats.hessians += 1
        self.stats.hessian_seconds += time.perf_counter() - t0
        return H

    def max_step(self, u: np.ndarray, du: np.ndarray) -> float:
        """The longest step in [0, 1] along du from u whose path crosses no surface (the
        contact's collision-free step), for the line search (``newton.EnergySearch``)."""
        t0 = time.perf_counter()
        alpha = float(self.contact.collision_free_step(u, du))
        self.stats.steps += 1
        self.stats.step_seconds += time.perf_counter() - t0
        return min(1.0, max(0.0, alpha)) if np.isfinite(alpha) else 0.0

    def matrix(self, H: scipy.sparse.csr_matrix) -> PETSc.Mat:
        """The constrained tangent matrix whose pattern is the tet graph and ``H``'s
        couplings, nothing else: the last one made if its pattern is that, else a new one
        (module docstring: the pattern depends on the state alone, not on earlier solves)."""
        covered = self._covered
        if (self._matrix is not None and covered is not None and np.array_equal(covered[0], H.indptr)
                and np.array_equal(covered[1], H.indices)):
            return self._matrix          # the same Hessian pattern as the last
        pattern = union_pattern(self._tet_graph, block_pattern(H, 3, self._num_blocks))
        if self._matrix is None or not same_pattern(pattern, self._pattern):
            t0 = time.perf_counter()
            self._pattern = pattern
            self._matrix = self.constraints.tangent_matrix(pattern)
            self.stats.pattern_builds += 1
            self.stats.pattern_seconds += time.perf_counter() - t0
        self._covered = (H.indptr.copy(), H.indices.copy())
        return self._matrix

    def tangent(self, u: np.ndarray, assemble: Callable[[PETSc.Mat], PETSc.Mat],
                hessian: scipy.sparse.csr_matrix | None = None, projection: str = "none") -> PETSc.Mat:
        """The problem's tangent at u plus the contact Hessian, in this term's matrix.

        Parameters
        ----------
        u : numpy.ndarray
            The displacement (m), a dof array; the model must be set to it (``assemble``
            reads the model).
        assemble : callable
            Assembles the rest of the tangent into the matrix it is given (zeroing it first,
            held rows and columns identity) and returns it, e.g.
            ``constraints.assemble_tangent``; whatever it adds must lie in the tet graph.
        hessian : scipy.sparse.csr_matrix, optional
            The contact Hessian at u from ``hessian(u)``, if already evaluated.
        projection : str
            "none" (the exact Hessian) or "clamp" (``hessian``).

        Returns
        -------
        petsc4py.PETSc.Mat
            The tangent (N/m), held rows and columns identity; a new matrix when the
            pattern grew.
        """
        H = self.hessian(u, projection) if hessian is None else hessian
        A = assemble(self.matrix(H))
        if H.nnz:
            add_upper_triangle(A, H, checked=False)
        return A


class ProjectedTangent:
    """A contact problem's tangent with the contact's Hessian projected pair by pair to
    positive semi-definite (IPC's Newton matrix): ``newton.EnergyProblem``'s optional
    ``projected_tangent``, the matrix of Newton's directions away from the solution
    (``newton.Newton.EXACT_NEAR``) in the quasi-static solve. The dynamics step keeps the
    exact one: with it projected the shipped lips playback's frame 7 took 16 substeps, not 3.

    The barrier's exact Hessian is indefinite where the skin slides along a surface; at the
    lips scene's mouth corners its negative part cancelled the flesh's stiffness along one
    direction (13.1 against -12.4 N/m for a unit vector over about 50 nodes), so that exact
    directions grew to metres at a residual of a few mN and the solve stalled. The
    equilibrium is one of the same, exact, residual; the problem's ``tangent``, a result's
    factorization and the adjoint keep the exact Hessian.

    Parameters
    ----------
    tangent : callable
        ``tangent(u, projection)``: the problem's tangent at u with the contact Hessian
        projected as ``projection`` says ("clamp").
    term : ContactTerm
        The problem's contact term (whether a pair is in range).
    """

    def __init__(self, tangent: Callable, term: ContactTerm):
        self._tangent, self._term = tangent, term

    def __call__(self, u: np.ndarray) -> PETSc.Mat:
        return self._tangent(u, "clamp")

    def differs(self, u: np.ndarray) -> bool:
        """False when no pair is in range at u (the projection is then the exact tangent)."""
        active = getattr(self._term.contact, "num_active", None)
        return True if active is None else active(u) > 0
