"""A kept sparse factorization (MUMPS through PETSc) to apply K^-1 to many right-hand sides.

The optimizer differentiates the equilibrium through K(u*)^-1 many times per iteration;
a `Factorization` factors once and then costs one forward/back substitution per product.
MUMPS' symmetric factorization (LDL^T, PETSc "cholesky") is used: the tangent is
symmetric, and it need not be positive definite away from the rest state.
"""
from __future__ import annotations

import numpy as np
from petsc4py import PETSc


class Factorization:
    """Owns a copy of a symmetric PETSc matrix and its MUMPS LDL^T factorization."""

    def __init__(self, A: PETSc.Mat, *, copy: bool = True):
        self.A = A.duplicate(copy=True) if copy else A
        self.A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        self.ksp = PETSc.KSP().create(self.A.getComm())
        self.ksp.setOperators(self.A)
        self.ksp.setType("preonly")
        pc = self.ksp.getPC()
        pc.setType("cholesky")
        pc.setFactorSolverType("mumps")
        self.ksp.setUp()
        self._x, self._b = self.A.createVecs()
        self.solves = 0

    def refactor(self) -> None:
        """Refactor after the matrix values changed in place (same sparsity pattern)."""
        self.ksp.setOperators(self.A)
        self.ksp.setUp()

    def inertia_negative(self) -> int:
        """Number of negative pivots (0 for a positive definite matrix)."""
        F = self.ksp.getPC().getFactorMatrix()
        return int(F.getMumpsInfog(12))

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """x = A^-1 rhs for a NumPy vector (or the columns of a 2-D array)."""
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
        """X = A^-1 R for a dense (n, k) NumPy array, all columns in one MUMPS call."""
        rhs = np.asarray(rhs, dtype=np.float64)
        n, k = rhs.shape
        if k == 0:
            return np.zeros((n, 0))
        comm = self.A.getComm()
        B = PETSc.Mat().createDense((n, k), comm=comm)
        B.setUp()
        B.getDenseArray()[:] = rhs
        B.assemble()
        X = PETSc.Mat().createDense((n, k), comm=comm)
        X.setUp()
        X.assemble()
        self.ksp.getPC().getFactorMatrix().matSolve(B, X)
        out = X.getDenseArray().copy()
        B.destroy()
        X.destroy()
        self.solves += k
        return out

    def destroy(self) -> None:
        self.ksp.destroy()
        self.A.destroy()
