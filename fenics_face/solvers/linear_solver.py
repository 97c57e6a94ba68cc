"""A kept sparse factorization (CHOLMOD or MUMPS through PETSc) to apply K^-1 to many
right-hand sides, and conjugate gradients preconditioned by one.

The optimizer differentiates the equilibrium through K(u*)^-1 many times per iteration;
a `Factorization` factors once and then costs one forward/back substitution per product.
The tangent is symmetric, and it need not be positive definite away from the rest state.
Two symmetric factorizations are used, chosen per factorization (``solver="auto"``):

* on one rank, CHOLMOD's supernodal Cholesky LL^T (SuiteSparse, in Debian's PETSc): it
  applies to positive definite matrices only, which every stable equilibrium's tangent is,
  and its back-substitution of one right-hand side runs at matrix-vector speed, where
  MUMPS solves it with matrix-matrix kernels;
* MUMPS' LDL^T (PETSc "cholesky" with MUMPS), for a matrix CHOLMOD finds not positive
  definite (it then counts the negative eigenvalues, its inertia), and on several ranks.

``solver="mumps"`` or ``"cholmod"`` forces one (CHOLMOD on a matrix that is not positive
definite is then an error). A factorization changes only when ``refactor()`` is called:
changing the matrix's values in place does not refactor it behind the caller's back
(PETSc would, on the next solve). So the factorization of an earlier tangent can
precondition conjugate gradients on the current one (``preconditioned_cg``), which the
Newton solver uses between refactorizations.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from petsc4py import PETSc

from .blas_threads import openmp_dynamic_teams

SOLVERS = ("auto", "cholmod", "mumps")


def cholmod_available() -> bool:
    """Whether this PETSc has CHOLMOD (it is built with SuiteSparse)."""
    return bool(PETSc.Sys.hasExternalPackage("suitesparse"))


def configure_cholesky(ksp: PETSc.KSP, method: str, prefix: str) -> None:
    """Make ``ksp``'s preconditioner the symmetric factorization ``method`` ("cholmod" or
    "mumps", module docstring), with the options prefix ``prefix``, and read the PETSc
    options; the KSP type is the caller's (preonly for a direct solve, cg for an inexact one).

    Parameters
    ----------
    ksp
        The KSP to configure (its operators may be set before or after).
    method
        The factor package, "cholmod" or "mumps".
    prefix
        Its PETSc options prefix (e.g. ``fenics_face_``).
    """
    pc = ksp.getPC()
    pc.setType("cholesky")
    pc.setFactorSolverType(method)
    ksp.setOptionsPrefix(prefix)
    if method == "cholmod":
        openmp_dynamic_teams()     # its fixed OpenMP teams, on few cores (blas_threads)
        options = PETSc.Options(prefix)
        # supernodal always: its LL^T stops at a matrix that is not positive definite,
        # where the simplicial LDL^T CHOLMOD picks for small matrices would not
        options["mat_cholmod_factor"] = "SUPERNODAL"
        if not options.hasName("mat_cholmod_print"):
            options["mat_cholmod_print"] = 0    # "not positive definite" is an answer here
    ksp.setFromOptions()


def default_method(comm_size: int) -> str:
    """The factorization ``solver="auto"`` starts with: CHOLMOD on one rank where this PETSc
    has it, MUMPS otherwise."""
    return "cholmod" if comm_size == 1 and cholmod_available() else "mumps"


class Factorization:
    """Owns (a copy of, with ``copy``) a symmetric PETSc matrix and its symmetric
    factorization (``solver``: see the module docstring); on one rank or distributed. The
    KSP has the options prefix ``fenics_face_``, so PETSc options such as
    ``-fenics_face_mat_mumps_icntl_14 80`` (in PETSC_OPTIONS) reach MUMPS. ``method`` is
    the factorization in use, "cholmod" or "mumps"."""

    OPTIONS_PREFIX = "fenics_face_"

    def __init__(self, A: PETSc.Mat, *, copy: bool = True, solver: str = "auto"):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        self._owns_matrix = copy
        self.A = A.duplicate(copy=True) if copy else A
        self.A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        serial = self.A.getComm().getSize() == 1
        self._fallback = solver == "auto"      # CHOLMOD, else MUMPS
        if solver == "auto":
            solver = default_method(self.A.getComm().getSize())
        if solver == "cholmod" and not serial:
            raise ValueError("CHOLMOD factors on one rank only; use solver='mumps' on several")
        self._preferred = solver
        self._aij: PETSc.Mat | None = None     # CHOLMOD's copy of a block-symmetric (SBAIJ) A
        self.ksp: PETSc.KSP | None = None
        self.method = ""
        self._factor(self._preferred)
        self._x, self._b = self.A.createVecs()
        self.solves = 0

    def _operator(self, method: str) -> PETSc.Mat:
        """The matrix the factorization reads: CHOLMOD takes AIJ (not block SBAIJ) input, a
        copy of A kept with A's current values (and its pattern, so that a refactorization
        reuses CHOLMOD's symbolic analysis)."""
        if method != "cholmod" or self.A.getType() not in ("seqsbaij", "mpisbaij"):
            return self.A
        fresh = self.A.convert("aij", PETSc.Mat())
        if self._aij is None:
            self._aij = fresh
        else:     # (a conversion into the existing matrix kept its old values, PETSc 3.18)
            fresh.copy(self._aij, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
            fresh.destroy()
        return self._aij

    def _factor(self, method: str) -> None:
        """Factor with ``method``; a CHOLMOD factorization that fails (not positive
        definite) is replaced by MUMPS' LDL^T when the solver is "auto"."""
        if self.ksp is not None:
            self.ksp.getPC().reset()     # (a destroy alone keeps a failed CHOLMOD factor's memory)
            self.ksp.destroy()
        ksp = PETSc.KSP().create(self.A.getComm())
        ksp.setOperators(self._operator(method))
        ksp.setType("preonly")
        pc = ksp.getPC()
        configure_cholesky(ksp, method, self.OPTIONS_PREFIX)
        try:
            ksp.setUp()
        except PETSc.Error:
            # PETSc's CHOLMOD interface frees a failed (not positive definite) factorization
            # only on a reset of its PC: without it, about 2 MB per try at 20,000 dofs, GBs
            # over a solve whose tangents stay indefinite
            pc.reset()
            ksp.destroy()
            if method == "cholmod" and self._fallback:
                self.ksp = None
                self._factor("mumps")
                return
            raise
        pc.setReusePreconditioner(True)   # frozen until refactor()
        self.ksp, self.method = ksp, pc.getFactorSolverType()

    def refactor(self) -> None:
        """Refactor after the matrix values changed in place (same sparsity pattern)."""
        if self.method != self._preferred:
            # a new KSP: after a fallback the new values may suit the preferred factorization again
            self._factor(self._preferred)
            return
        pc = self.ksp.getPC()
        pc.setReusePreconditioner(False)
        self.ksp.setOperators(self._operator(self.method))   # the same pattern: numeric only
        try:
            self.ksp.setUp()
        except PETSc.Error:
            if not (self.method == "cholmod" and self._fallback):
                raise
            self._factor("mumps")
            return
        pc.setReusePreconditioner(True)

    def negative_pivots(self) -> int:
        """The number of negative eigenvalues of A: 0 when CHOLMOD factored it (it is
        positive definite), else Sylvester's inertia of MUMPS' LDL^T (INFOG(12); the same on
        every rank). 0 for a stable equilibrium's tangent, > 0 for a saddle."""
        if self.method == "cholmod":
            return 0
        return int(self.ksp.getPC().getFactorMatrix().getMumpsInfog(12))

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """x = A^-1 rhs for a NumPy vector of this rank's rows (or the columns of a 2-D array)."""
        rhs = np.asarray(rhs, dtype=np.float64)
        if rhs.ndim == 2:
            return np.column_stack([self.solve(c) for c in rhs.T])
        self._b.getArray()[:] = rhs
        self.ksp.solve(self._b, self._x)
        reason = self.ksp.getConvergedReason()
        if reason < 0:
            raise RuntimeError(f"{self.method} solve failed (PETSc reason {reason})")
        self.solves += 1
        return self._x.getArray().copy()

    def solve_many(self, rhs: np.ndarray) -> np.ndarray:
        """X = A^-1 R for a dense (n, k) NumPy array of this rank's rows, all columns in one
        call of the factorization."""
        rhs = np.asarray(rhs, dtype=np.float64)
        n, k = rhs.shape
        if k == 0:
            return np.zeros((n, 0))
        comm = self.A.getComm()
        sizes = ((n, PETSc.DECIDE), (PETSc.DECIDE, k))
        B = PETSc.Mat().createDense(sizes, comm=comm)
        B.setUp()
        B.getDenseArray()[:] = rhs
        B.assemble()
        X = PETSc.Mat().createDense(sizes, comm=comm)
        X.setUp()
        X.assemble()
        self.ksp.getPC().getFactorMatrix().matSolve(B, X)
        out = X.getDenseArray().copy()
        B.destroy()
        X.destroy()
        self.solves += k
        return out

    def destroy(self) -> None:
        """Free the factorization (and the matrix, if it is this object's copy)."""
        self.ksp.destroy()
        if self._aij is not None:
            self._aij.destroy()
        if self._owns_matrix:
            self.A.destroy()


@dataclass
class CGOutcome:
    """Result of preconditioned_cg: ``x`` is None when it gave up, and ``reason`` says why."""

    x: np.ndarray | None
    iterations: int
    reason: str       # "converged", "negative curvature", "indefinite preconditioner", "too slow"


def preconditioned_cg(apply: Callable[[np.ndarray], np.ndarray], b: np.ndarray,
                      preconditioner: Factorization, tol: float, max_iterations: int,
                      dot: Callable[[np.ndarray, np.ndarray], float] = np.dot) -> CGOutcome:
    """Solve A x = b to ||b - A x|| <= tol (absolute, in b's units) by conjugate gradients
    from x = 0, preconditioned by ``preconditioner`` (the factorization of a nearby matrix).

    ``apply(v)`` is A v, for A symmetric. CG needs A and the preconditioner positive
    definite; it gives up (``x`` None) when a search direction has non-positive curvature
    (A is not), when the preconditioned residual has a non-positive inner product (the
    preconditioner is not), on a non-finite value, or when it has not converged after
    ``max_iterations`` products, or will not by then at the rate its residual has fallen
    so far (checked from the third iteration on). Every iterate of CG from zero on a
    positive definite A is a descent direction for the quadratic x.Ax/2 - b.x.
    ``dot(a, b)`` is the inner product of two vectors (over all ranks, for distributed ones).
    """
    x = np.zeros_like(b)
    res = b.copy()
    r0 = math.sqrt(dot(res, res))
    if r0 <= tol:
        return CGOutcome(x, 0, "converged")
    z = preconditioner.solve(res)
    rz = float(dot(res, z))
    if not (rz > 0.0 and math.isfinite(rz)):
        return CGOutcome(None, 0, "indefinite preconditioner")
    p = z
    for i in range(1, max_iterations + 1):
        Ap = apply(p)
        pAp = float(dot(p, Ap))
        if not (pAp > 0.0 and math.isfinite(pAp)):
            return CGOutcome(None, i, "negative curvature")
        alpha = rz / pAp
        x += alpha * p
        res -= alpha * Ap
        rn = math.sqrt(dot(res, res))
        if rn <= tol:
            return CGOutcome(x, i, "converged")
        if i >= 3:
            rate = (rn / r0) ** (1.0 / i)
            if rate >= 1.0 or math.log(tol / r0) / math.log(rate) > max_iterations:
                return CGOutcome(None, i, "too slow")
        z = preconditioner.solve(res)
        rz_new = float(dot(res, z))
        if not (rz_new > 0.0 and math.isfinite(rz_new)):
            return CGOutcome(None, i, "indefinite preconditioner")
        p = z + (rz_new / rz) * p
        rz = rz_new
    return CGOutcome(None, max_iterations, "too slow")
