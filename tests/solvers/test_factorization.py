"""The kept factorization (fenics_face.solvers.linear_solver.Factorization): CHOLMOD's
Cholesky for positive definite tangents on one rank, MUMPS' LDL^T otherwise.

What is checked, and against what:

* both solve a constrained tangent to a backward error of the order of n eps (n the
  number of dofs): |A x - b| <= n eps |A| |x| with A assembled here (Frobenius norm), one
  column or many;
* "auto" picks CHOLMOD on a positive definite matrix and MUMPS for one that is not; there
  the inertia (negative_pivots) is the count of the dense matrix's eigenvalues below the
  shift;
* a refactorization follows the matrix across the two, both ways;
* CHOLMOD forced on an indefinite matrix is an error, and an unknown solver a ValueError.

Mesh: the slab of test_inexact_newton (4 x 4 x 2 cm, 1,215 dofs, bottom clamped, E = 60 kPa,
nu = 0.4), its tangent at rest, shifted to make it indefinite. The model is on one rank
(COMM_SELF): under mpirun every rank checks its own copy.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse
from mpi4py import MPI
from petsc4py import PETSc

from box_meshes import make_box_mesh
from fenics_face.fem import compat
from fenics_face.fem.model import FleshModel, Material
from fenics_face.solvers.linear_solver import Factorization, cholmod_available
from fenics_face.solvers.quasi_static import QuasiStaticSolver

EPS = np.finfo(np.float64).eps
SERIAL_CHOICE = "cholmod" if cholmod_available() else "mumps"


@pytest.fixture(scope="module")
def tangent():
    """(the constrained tangent at rest, PETSc SBAIJ; the same as a dense array)."""
    points, tets = make_box_mesh(((0.0, 0.0, 0.0), (0.04, 0.04, 0.02)), (8, 8, 4))
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4), comm=MPI.COMM_SELF)
    solver = QuasiStaticSolver(model, np.flatnonzero(points[:, 2] < 1e-9))
    K = solver.assemble_tangent().duplicate(copy=True)
    dense = compat.petsc_to_scipy(K.convert("aij", PETSc.Mat())).toarray()
    return K, dense


def _shifted(K, sigma):
    A = K.duplicate(copy=True)
    A.shift(-sigma)
    return A


def _assert_backward_stable(dense, x, b):
    n = dense.shape[0]
    bound = n * EPS * np.linalg.norm(dense) * np.linalg.norm(x, axis=0)
    assert np.all(np.linalg.norm(dense @ x - b, axis=0) <= bound)


@pytest.mark.parametrize("solver", ["auto", "mumps", "cholmod"])
def test_solves_to_round_off(tangent, solver):
    K, dense = tangent
    if solver == "cholmod" and not cholmod_available():
        pytest.fail("this PETSc has no CHOLMOD (SuiteSparse); Debian's python3-dolfinx-real has it")
    fact = Factorization(K, solver=solver)
    assert fact.method == (SERIAL_CHOICE if solver == "auto" else solver)
    assert fact.negative_pivots() == 0
    rng = np.random.default_rng(0)
    b = rng.standard_normal(dense.shape[0])
    _assert_backward_stable(dense, fact.solve(b), b)
    B = rng.standard_normal((dense.shape[0], 3))
    X = fact.solve_many(B)
    _assert_backward_stable(dense, X, B)
    np.testing.assert_allclose(X[:, 0], fact.solve(B[:, 0]), rtol=0,
                               atol=1e3 * EPS * np.abs(X[:, 0]).max())


def test_indefinite_matrix_falls_back_to_ldlt_and_counts_its_negative_eigenvalues(tangent):
    K, dense = tangent
    eigenvalues = np.linalg.eigvalsh(dense)
    # between the 3rd and 4th eigenvalues of the free dofs (the clamped ones have identity
    # rows: eigenvalue 1, below the shift too); the gap keeps the count clear of round-off
    free = eigenvalues[np.abs(eigenvalues - 1.0) > 1e-9]
    sigma = 0.5 * (free[2] + free[3])
    assert free[3] - free[2] > 0.1 * sigma
    negative = int(np.sum(eigenvalues < sigma))
    A = _shifted(K, sigma)
    fact = Factorization(A, copy=False)
    assert fact.method == "mumps" and fact.negative_pivots() == negative
    shifted = dense - sigma * np.eye(len(dense))
    b = np.random.default_rng(1).standard_normal(len(dense))
    x = fact.solve(b)
    # LDL^T of an indefinite matrix: backward stable up to its growth, far below 1e3
    assert np.linalg.norm(shifted @ x - b) <= 1e3 * len(dense) * EPS * np.linalg.norm(shifted) * np.linalg.norm(x)
    # the same matrix made positive definite again, in place: back to the preferred Cholesky
    A.shift(sigma)
    fact.refactor()
    assert fact.method == SERIAL_CHOICE and fact.negative_pivots() == 0
    _assert_backward_stable(dense, fact.solve(b), b)
    # and indefinite once more
    A.shift(-sigma)
    fact.refactor()
    assert fact.method == "mumps" and fact.negative_pivots() == negative


def test_forced_cholesky_of_an_indefinite_matrix_and_unknown_solvers_are_errors(tangent):
    K, dense = tangent
    A = _shifted(K, 2.0 * np.linalg.eigvalsh(dense)[0] + 1.0)
    if cholmod_available():
        with pytest.raises(PETSc.Error):
            Factorization(A, solver="cholmod")
    with pytest.raises(ValueError, match="solver must be one of"):
        Factorization(K, solver="lu")


def test_small_sparse_indefinite_matrix_is_not_taken_for_positive_definite():
    """CHOLMOD would factor a matrix this sparse by its simplicial LDL^T, which does not stop
    at a negative pivot: the factorization asks for the supernodal LL^T, which does."""
    n = 40
    diagonal = np.full(n, 2.0)
    diagonal[::4] = -2.0                      # a tridiagonal matrix with negative eigenvalues
    M = scipy.sparse.diags([diagonal, -0.5 * np.ones(n - 1), -0.5 * np.ones(n - 1)], [0, 1, -1], format="csr")
    A = PETSc.Mat().createAIJ(size=M.shape, csr=(M.indptr.astype(PETSc.IntType),
                                                 M.indices.astype(PETSc.IntType), M.data),
                              comm=MPI.COMM_SELF)
    A.assemble()
    fact = Factorization(A)
    assert fact.method == "mumps"
    assert fact.negative_pivots() == int(np.sum(np.linalg.eigvalsh(M.toarray()) < 0.0)) > 0


def test_refactorization_follows_new_values(tangent):
    """A refactorization after the values changed in place solves the new matrix (not the
    old one: CHOLMOD's AIJ copy of the block matrix is updated, its analysis kept), and a
    preferred Cholesky whose matrix turned indefinite hands over to LDL^T."""
    K, dense = tangent
    A = K.duplicate(copy=True)
    fact = Factorization(A, copy=False)
    assert fact.method == SERIAL_CHOICE
    b = np.random.default_rng(2).standard_normal(len(dense))
    for scale, shift in ((2.0, 0.0), (0.5, 0.25 * np.linalg.eigvalsh(dense)[0])):
        A.scale(scale)
        A.shift(shift)
        dense = scale * dense + shift * np.eye(len(dense))
        fact.refactor()
        assert fact.method == SERIAL_CHOICE
        _assert_backward_stable(dense, fact.solve(b), b)
    A.shift(-2.0 * np.linalg.eigvalsh(dense)[-1])       # negative definite: not for Cholesky
    fact.refactor()
    assert fact.method == "mumps" and fact.negative_pivots() == len(dense)


def _resident_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 1e6


@pytest.mark.skipif(not cholmod_available(), reason=(
    "this PETSc has no CHOLMOD (SuiteSparse): the failed-factor leak it checks is CHOLMOD's own "
    "(Debian's PETSc has it, so CI runs it)"))
def test_failed_cholesky_attempts_do_not_keep_memory():
    """Each refactorization of an indefinite matrix tries CHOLMOD first, fails and falls back
    to LDL^T; the failed factor must be freed. Without the PC reset, 200 tries at 20,000 dofs
    kept about 850 MB; with it about 110 MB still stay (PETSc's supernodal CHOLMOD path keeps
    some of a failed factor even so: docs/results.md), so the bound is a third of the former."""
    n = 20000
    diagonal = np.full(n, 4.0)
    diagonal[:10] = -4.0
    M = scipy.sparse.diags([diagonal, -np.ones(n - 1), -np.ones(n - 1)], [0, 1, -1], format="csr")
    A = PETSc.Mat().createAIJ(size=M.shape, csr=(M.indptr.astype(PETSc.IntType),
                                                 M.indices.astype(PETSc.IntType), M.data), comm=MPI.COMM_SELF)
    A.assemble()
    fact = Factorization(A)
    for _ in range(20):          # warm up the allocators
        fact.refactor()
    before = _resident_mb()
    for _ in range(200):
        fact.refactor()
    assert fact.method == "mumps"
    assert _resident_mb() - before < 300.0
