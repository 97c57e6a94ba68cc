"""A kept sparse factorization (MUMPS through PETSc) to apply K^-1 to many right-hand sides,
and conjugate gradients preconditioned by one.

The optimizer differentiates the equilibrium through K(u*)^-1 many times per iteration;
a `Factorization` factors once and then costs one forward/back substitution per product.
MUMPS' symmetric factorization (LDL^T, PETSc "cholesky") is used: the tangent is
symmetric, and it need not be positive definite away from the rest state.

A factorization changes only when ``refactor()`` is called: changing the matrix's values
in place does not refactor it behind the caller's back (PETSc would, on the next solve).
So the factorization of an earlier tangent can precondition conjugate gradients on the
current one (``preconditioned_cg``), which the Newton solver uses between refactorizations.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from petsc4py import PETSc


class Factorization:
    """Owns (a copy of, with ``copy``) a symmetric PETSc matrix and its MUMPS LDL^T
    factorization; on one rank or distributed. The KSP has the options prefix
    ``fenics_face_``, so PETSc options such as ``-fenics_face_mat_mumps_icntl_14 80`` (in
    PETSC_OPTIONS) reach MUMPS."""

    OPTIONS_PREFIX = "fenics_face_"

    def __init__(self, A: PETSc.Mat, *, copy: bool = True):
        self._owns_matrix = copy
        self.A = A.duplicate(copy=True) if copy else A
        self.A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        self.ksp = PETSc.KSP().create(self.A.getComm())
        self.ksp.setOperators(self.A)
        self.ksp.setType("preonly")
        pc = self.ksp.getPC()
        pc.setType("cholesky")
        pc.setFactorSolverType("mumps")
        self.ksp.setOptionsPrefix(self.OPTIONS_PREFIX)
        self.ksp.setFromOptions()
        self.ksp.setUp()
        pc.setReusePreconditioner(True)   # frozen until refactor()
        self._x, self._b = self.A.createVecs()
        self.solves = 0

    def refactor(self) -> None:
        """Refactor after the matrix values changed in place (same sparsity pattern)."""
        pc = self.ksp.getPC()
        pc.setReusePreconditioner(False)
        self.ksp.setOperators(self.A)
        self.ksp.setUp()
        pc.setReusePreconditioner(True)

    def negative_pivots(self) -> int:
        """The number of negative eigenvalues of A (Sylvester's inertia of its LDL^T
        factorization, MUMPS INFOG(12); the same on every rank): 0 for a stable equilibrium's
        tangent, > 0 for a saddle."""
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
            raise RuntimeError(f"MUMPS solve failed (PETSc reason {reason})")
        self.solves += 1
        return self._x.getArray().copy()

    def solve_many(self, rhs: np.ndarray) -> np.ndarray:
        """X = A^-1 R for a dense (n, k) NumPy array of this rank's rows, all columns in one
        MUMPS call."""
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
