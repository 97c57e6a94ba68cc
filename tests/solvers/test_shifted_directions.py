"""Newton's shifted directions on an indefinite tangent (newton.TangentDescent._shifted).

References used:

* the double well Phi(u) = sum_i (u_i^4 / 4 - u_i^2 / 2) (J, u in m) has the tangent
  diag(3 u_i^2 - 1), negative for |u_i| < 1/sqrt(3): from |u_i| <= 3e-4 a shift above 1
  is needed (K + s I = (s - 1) I), its direction u / (s - 1) grows the iterate about tenfold,
  so four shifted directions come before the iterates leave that band, and Newton ends at
  a minimum, |u_i| = 1, where the tangent is 2 I;
* after a shifted direction the next search for a shift starts at a tenth of the last one
  (Nocedal and Wright, Algorithm 3.3, remembered), so a solve whose tangent stays
  indefinite for several iterations factors fewer times than one that starts every search
  at 1e-3 of the mean diagonal, and also ends at a minimum (which of the wells a dof
  falls into may differ: the shifted steps differ).
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from fenics_face.solvers.newton import EnergySearch, Gradient, Newton, TangentDescent

N = 12


class DoubleWell:
    """The double well on N dofs, one rank, its tangent in one diagonal PETSc matrix."""

    def __init__(self):
        self.comm = MPI.COMM_SELF
        self.free = np.ones(N, dtype=bool)
        self.K = PETSc.Mat().createAIJ((N, N), nnz=1, comm=PETSc.COMM_SELF)
        for i in range(N):
            self.K.setValue(i, i, 1.0)
        self.K.assemble()

    def potential(self, u):
        return float(np.sum(u ** 4 / 4 - u ** 2 / 2))

    def gradient(self, u):
        return Gradient(u ** 3 - u, float(np.linalg.norm(u ** 3)) + float(np.linalg.norm(u)))

    def tangent(self, u):
        self.K.zeroEntries()
        for i, d in enumerate(3 * u ** 2 - 1):
            self.K.setValue(i, i, d)
        self.K.assemble()
        return self.K


class Forgetful(TangentDescent):
    """Every search for a shift from the start (no memory)."""

    def _shifted(self, problem, K, g):
        self._shift = None
        return super()._shifted(problem, K, g)


def _solve(descent):
    """Newton on the double well; its PETSc objects destroyed here, not left to the garbage
    collector."""
    u0 = np.linspace(1e-4, 3e-4, N) * np.where(np.arange(N) % 2, 1.0, -1.0)
    problem = DoubleWell()
    try:
        result = Newton(descent, EnergySearch(full_step_rules=False)).run(problem, u0, rtol=1e-12,
                                                                          max_iterations=200)
    finally:
        if descent._fact is not None:
            descent._fact.destroy()
            descent._fact = None
        problem.K.destroy()
    result._problem = None
    return result


def test_a_remembered_shift_factors_less_and_reaches_a_minimum():
    remembered, forgetful = _solve(TangentDescent(inexact=False)), _solve(Forgetful(inexact=False))
    for result in (remembered, forgetful):
        assert result.converged
        np.testing.assert_allclose(np.abs(result.u), 1.0, rtol=1e-9)
    # the factorizations beyond one per iteration are the shifts' searches: from 1e-3 of the
    # mean diagonal four tries (s = 1e-3, 0.011, 0.111, 1.111), from the memory two
    extra = [r.factorizations - r.iterations for r in (forgetful, remembered)]
    assert extra[0] >= 12 and extra[1] <= extra[0] - 6
