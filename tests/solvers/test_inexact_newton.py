"""Inexact Newton (fenics_face.solvers.newton, as QuasiStaticSolver uses it): preconditioned CG
with a kept factorization.

What is checked, and against what:

* ``preconditioned_cg`` meets its tolerance on the true residual (computed here from the
  assembled matrix), and gives up, saying why, on a negative definite operator, a negative
  definite preconditioner, and a tolerance it cannot reach in its budget;
* a ``Factorization`` is frozen: changing its matrix in place changes nothing until
  ``refactor()``;
* the inexact solver reaches plain Newton's equilibrium within the bound the two
  residuals allow (|du| <= |K^-1| (|R_1| + |R_2|), |K^-1| from the smallest eigenvalue of
  the tangent), with fewer factorizations; a solve's result does not depend on what the
  solver solved before; when CG gives up, the solver refactors and still converges.

Mesh: a 4 x 4 x 2 cm slab of 8 x 8 x 4 hexes (6 tets each), bottom clamped, E = 60 kPa,
nu = 0.4, a 0.4 N point load at the top centre: strains of tens of percent under the load.
The model is on one rank (COMM_SELF; the symmetric block matrix is serial): under mpirun
every rank checks its own copy.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg
from mpi4py import MPI

from box_meshes import make_box_mesh
from fenics_face.fem import compat
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.symmetric_matrix import add_upper_triangle
from fenics_face.solvers.linear_solver import Factorization, preconditioned_cg
from fenics_face.solvers.newton import forcing_term
from fenics_face.solvers.quasi_static import Equilibrium, QuasiStaticSolver

EXTENT = ((0.0, 0.0, 0.0), (0.04, 0.04, 0.02))
EPS = np.finfo(np.float64).eps


@pytest.fixture(scope="module")
def slab():
    points, tets = make_box_mesh(EXTENT, (8, 8, 4))
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4), comm=MPI.COMM_SELF)
    bottom = np.flatnonzero(points[:, 2] < 1e-9)
    top = np.flatnonzero(points[:, 2] > 0.02 - 1e-9)
    centre = top[np.argmin(np.linalg.norm(points[top, :2] - 0.02, axis=1))]
    f = np.zeros(model.num_dofs)
    f[model.node_dofs([centre])] = [0.1, 0.1, -0.4]      # N
    return model, bottom, f


def _tangents(model, bottom, u):
    """(solver, K at rest, K at u) with the solver's constraints (PETSc SBAIJ); K at rest is
    a copy, K at u the solver's own matrix."""
    solver = QuasiStaticSolver(model, bottom)
    model.set_displacement(np.zeros(model.num_dofs))
    K0 = solver.assemble_tangent().duplicate(copy=True)
    model.set_displacement(u)
    K = solver.assemble_tangent()
    return solver, K0, K


def _full_scipy(K):
    """The whole symmetric matrix of an SBAIJ one (which stores its upper triangle)."""
    return compat.petsc_to_scipy(K.convert("aij"))


def _product(A):
    x, y = A.createVecs()

    def apply(v):
        x.getArray()[:] = v
        A.mult(x, y)
        return y.getArray().copy()
    return apply


def _rhs(solver, seed=0):
    b = np.random.default_rng(seed).standard_normal(solver.model.num_dofs)
    b[solver.constrained_dofs] = 0.0
    return b


# ------------------------------------------------------------------ preconditioned_cg

def test_cg_meets_its_tolerance_on_the_true_residual(slab):
    model, bottom, f = slab
    u = QuasiStaticSolver(model, bottom).solve(f).u
    solver, K0, K = _tangents(model, bottom, u)
    b = _rhs(solver)
    tol = 1e-8 * np.linalg.norm(b)
    out = preconditioned_cg(_product(K), b, Factorization(K0), tol, 50)
    assert out.reason == "converged" and out.iterations > 1
    A = _full_scipy(K)
    assert np.linalg.norm(b - A @ out.x) <= tol * (1 + 1e-6)
    # the preconditioner of the same matrix solves it in one iteration
    one = preconditioned_cg(_product(K), b, Factorization(K), tol, 50)
    assert one.iterations == 1 and one.reason == "converged"


def test_cg_gives_up_and_says_why(slab):
    model, bottom, _ = slab
    solver, K0, K = _tangents(model, bottom, np.zeros(model.num_dofs))
    b = _rhs(solver)
    tol = 1e-10 * np.linalg.norm(b)
    pos = Factorization(K0)
    neg_apply = _product(K)
    negative = preconditioned_cg(lambda v: -neg_apply(v), b, pos, tol, 50)
    assert negative.x is None and negative.reason == "negative curvature"
    Kneg = K0.duplicate(copy=True)
    Kneg.scale(-1.0)
    indefinite = preconditioned_cg(_product(K), b, Factorization(Kneg), tol, 50)
    assert indefinite.x is None and indefinite.reason == "indefinite preconditioner"
    # a budget of one iteration cannot meet 1e-10 with a preconditioner of another matrix
    model.set_displacement(QuasiStaticSolver(model, bottom).solve(slab[2]).u)
    Ku = solver.assemble_tangent()
    slow = preconditioned_cg(_product(Ku), b, pos, tol, 1)
    assert slow.x is None and slow.reason == "too slow" and slow.iterations == 1


def test_factorization_is_frozen_until_refactor(slab):
    model, bottom, _ = slab
    solver, K0, _ = _tangents(model, bottom, np.zeros(model.num_dofs))
    fact = Factorization(K0, copy=False)
    b = _rhs(solver)
    x = fact.solve(b)
    K0.scale(2.0)                     # the matrix changes in place ...
    np.testing.assert_array_equal(fact.solve(b), x)    # ... the factorization does not
    fact.refactor()
    # the refactored solve is x / 2 up to round-off amplified by the condition number
    cond = np.linalg.cond(_full_scipy(K0).toarray())
    assert np.linalg.norm(fact.solve(b) - x / 2.0) <= 10.0 * cond * EPS * np.linalg.norm(x / 2.0)


def test_forcing_term():
    assert forcing_term(0.1, 1.0, 0.5) == pytest.approx(0.01)
    assert forcing_term(0.9, 1.0, 0.5) == 0.5          # capped at eta_max
    assert forcing_term(1.0, 0.0, 0.5) == 0.5          # no previous residual


# ------------------------------------------------------------------ the Newton solver

def test_inexact_newton_reaches_plain_newtons_equilibrium(slab):
    model, bottom, f = slab
    inexact = QuasiStaticSolver(model, bottom).solve(f)
    plain_solver = QuasiStaticSolver(model, bottom)
    plain_solver.inexact_directions = False
    plain = plain_solver.solve(f)
    assert plain.factorizations == plain.iterations and plain.cg_iterations == 0
    assert inexact.cg_iterations > 0 and inexact.factorizations < plain.factorizations
    # both residuals are within tolerance: the displacements differ by at most
    # |K^-1| (|R_inexact| + |R_plain|) to first order (x2 for the nonlinearity)
    model.set_displacement(plain.u)
    K = _full_scipy(plain_solver.assemble_tangent()).tocsc()
    lam_min = scipy.sparse.linalg.eigsh(K, k=1, sigma=0.0, which="LM", return_eigenvectors=False)[0]
    assert lam_min > 0.0
    bound = 2.0 * (inexact.residual_history[-1] + plain.residual_history[-1]) / lam_min
    assert np.linalg.norm(inexact.u - plain.u) <= bound
    assert bound < 1e-6 * np.linalg.norm(plain.u)      # and the bound is a tight one


def test_a_solve_does_not_depend_on_what_the_solver_solved_before(slab):
    model, bottom, f = slab
    used = QuasiStaticSolver(model, bottom)
    used.solve(0.5 * f)
    again = used.solve(f)
    fresh = QuasiStaticSolver(model, bottom).solve(f)
    np.testing.assert_array_equal(again.u, fresh.u)
    assert again.residual_history == fresh.residual_history


def test_when_cg_gives_up_the_solver_refactors_and_converges(slab):
    model, bottom, f = slab
    default = QuasiStaticSolver(model, bottom).solve(f)
    strict = QuasiStaticSolver(model, bottom)
    strict.newton.descent.max_cg_iterations = 1
    res = strict.solve(f)
    assert res.factorizations > default.factorizations
    scale = np.linalg.norm(f)
    assert res.residual_history[-1] <= 1e-10 * max(scale, np.linalg.norm(model.internal_force()))
    np.testing.assert_allclose(res.u, default.u, rtol=0.0, atol=1e-6 * np.abs(default.u).max())


def test_an_overshooting_full_step_is_pulled_back_to_the_energy_minimum(slab):
    """The first Newton step of a point load from rest passes the Armijo test but ends
    past the energy minimum along its direction; the cubic refinement lands near it.
    (Three times the slab's load: about 1.2 N at one node.)"""
    model, bottom, f = slab
    f = 3.0 * f
    solver = QuasiStaticSolver(model, bottom)
    problem = Equilibrium(solver, f)
    search = solver.newton.search
    u0 = np.zeros(model.num_dofs)
    g0 = problem.gradient(u0)
    solver.newton.descent.start()
    du = solver.newton.descent(problem, u0, g0.g, np.linalg.norm(g0.g), None, 0.0, in_stride=False)

    def phi(a):
        return problem.potential(u0 + a * du)

    def slope(a):
        return float(problem.gradient(u0 + a * du).g @ du)

    assert phi(1.0) < phi(0.0) + 1e-4 * slope(0.0)          # the full step passes Armijo ...
    assert slope(1.0) > search.OVERSHOOT_SLOPE * abs(slope(0.0))    # ... but overshoots
    step = search.refine_overshoot(problem, u0, du, slope(0.0), phi(0.0), u0 + du, phi(1.0))
    point, phi_point = step.u, step.potential
    a = float(np.dot(point, du) / np.dot(du, du))
    np.testing.assert_allclose(point, a * du, rtol=0.0, atol=1e-15 * np.abs(du).max())
    assert 0.1 <= a <= 0.9 and step.gradient is None and step.full
    assert phi_point < phi(1.0)
    assert phi_point == pytest.approx(phi(a), rel=1e3 * EPS)   # a recovered by projection
    # near the minimum along du: the slope there is a small fraction of the initial one
    assert abs(slope(a)) < 0.25 * abs(slope(0.0))
    # and a step that does not overshoot is left alone (its gradient is handed on)
    small = 0.05 * du
    kept = search.refine_overshoot(problem, u0, small, slope(0.0) * 0.05, phi(0.0), u0 + small, phi(0.05))
    np.testing.assert_array_equal(kept.u, u0 + small)
    np.testing.assert_allclose(kept.gradient.g, problem.gradient(u0 + small).g, rtol=0, atol=0)


def test_add_upper_triangle_adds_a_symmetric_matrix(slab):
    model, bottom, _ = slab
    solver = QuasiStaticSolver(model, bottom)
    model.set_displacement(np.zeros(model.num_dofs))
    Y = solver.assemble_tangent().duplicate(copy=True)
    reference = _product(solver.assemble_tangent())
    free = ~np.isin(np.arange(model.num_dofs), solver.constrained_dofs)
    P = scipy.sparse.diags(free.astype(float))
    X = (P @ (0.37 * model.tangent_scipy()) @ P).tocsr()      # symmetric, inside Y's pattern
    add_upper_triangle(Y, X)
    v = _rhs(solver, seed=4)
    np.testing.assert_allclose(_product(Y)(v), reference(v) + X @ v, rtol=0.0,
                               atol=1e3 * EPS * np.abs(reference(v)).max())

    # an entry outside Y's pattern (two nodes of no common tet) is an error, not lost
    far = scipy.sparse.csr_matrix(([1.0, 1.0], ([int(np.flatnonzero(free)[0]), int(np.flatnonzero(free)[-1])],
                                                [int(np.flatnonzero(free)[-1]), int(np.flatnonzero(free)[0])])),
                                  shape=X.shape)
    with pytest.raises(ValueError, match="outside the pattern"):
        add_upper_triangle(Y, far)
