"""The linear-response start of a solve whose held dofs jump (``solvers.linear_start``), for
both problems that use it: the quasi-static equilibrium and the dynamics step potential.

References used:

* ``linear_start`` is one Newton step of the problem's potential from the last state with
  the held dofs' jump taken as linear, so the residual at the predicted start is of second
  order in the jump (halving the jaw's move quarters it), while at the start that moves the
  held nodes alone it is of first order (halving halves it); this holds for any problem
  whose ``tangent_product`` is the derivative of its gradient;
* ``tangent_product`` is that derivative: the gradient's Taylor remainder with it is of
  second order (``taylor.assert_taylor_order_two``), on the free rows (the held rows of the
  gradient are zero);
* on the synthetic mouth (``jaw_scene``), from rest (no velocity to extrapolate), a
  dynamics substep that opens the jaw takes fewer Newton iterations from the predicted
  start than from the plain one.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from jaw_scene import HINGE, jaw_scene

import fenics_face.playback.dynamics as dynamics
from fenics_face.playback.dynamics import FleshDynamics, StepPotential
from fenics_face.playback.jaw_blend import rigid_displacement, rotation_matrix
from fenics_face.solvers.linear_start import linear_start
from fenics_face.solvers.quasi_static import Equilibrium, QuasiStaticSolver
from taylor import assert_taylor_order_two

H_S = 1.0 / 96
PROBLEMS = ("quasi_static", "dynamics")


@pytest.fixture(scope="module")
def mouth():
    return jaw_scene()


def _problem(kind, mouth, u, h=H_S):
    """The energy problem ``kind`` on the mouth without contact (a smooth potential), the
    cranium and the mandible held, and the start whose free dofs it compares with: the
    dynamics step's (of h seconds) inertial start (at rest: u), the quasi-static solve's u."""
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    held = np.union1d(fixed, mandible)
    if kind == "quasi_static":
        return Equilibrium(QuasiStaticSolver(model, held), np.zeros(model.num_dofs)), u
    dyn = FleshDynamics(model, sampler=sampler, skin_triangles=tris)
    constraints = dyn.constraints(held)
    _, y0, quads, _ = dyn._scheme_terms("backward_euler", h, np.zeros_like(u), constraints.vertex_dofs)
    return StepPotential(dyn, constraints, quads, np.zeros_like(u)), y0


def _jaw_target(model, mandible, angle_rad):
    """The mandible's displacement (dof array, m) after a rotation about x through the hinge."""
    R = rotation_matrix(np.array([angle_rad, 0.0, 0.0]))
    target = np.zeros(model.num_dofs)
    target[model.node_dofs(mandible)] = rigid_displacement(model.points[mandible], R, HINGE - R @ HINGE).reshape(-1)
    return target


@pytest.mark.parametrize("kind", PROBLEMS)
def test_linear_start_residual_is_second_order_in_the_jaw_move(mouth, kind):
    model, mandible = mouth[0], mouth[4]
    u = np.zeros(model.num_dofs)              # the rest state: an equilibrium of both problems
    problem, y0 = _problem(kind, mouth, u)
    held = problem.constraints.vertex_dofs
    predicted, plain = [], []
    for angle in (4e-3, 2e-3, 1e-3):
        target = _jaw_target(model, mandible, angle)
        y = linear_start(problem, u, problem.constraints.start(u, target))
        assert y is not None and np.array_equal(y[held], target[held])
        predicted.append(np.linalg.norm(problem.gradient(y).g))
        plain.append(np.linalg.norm(problem.gradient(problem.constraints.start(y0, target)).g))
    p, q = np.array(predicted), np.array(plain)
    assert np.all(p[1:] / p[:-1] < 0.3) and np.all(p[1:] / p[:-1] > 0.2)     # ratio 1/4: second order
    assert np.all(q[1:] / q[:-1] > 0.45)                                         # ratio 1/2: first order
    assert p[-1] < 1e-2 * q[-1]
    assert linear_start(problem, u, problem.constraints.start(u, u)) is None     # no jump, no prediction


@pytest.mark.parametrize("kind", PROBLEMS)
def test_tangent_product_is_the_derivative_of_the_gradient(mouth, kind):
    model, mandible = mouth[0], mouth[4]
    # (a step short enough that the inertia term M / h^2 weighs as much as the stiffness:
    # at a frame's substep it is 1e-4 of it, below what the remainder's order can see)
    problem, _ = _problem(kind, mouth, np.zeros(model.num_dofs), h=1e-4)
    rng = np.random.default_rng(3)
    u = 1e-4 * rng.standard_normal(model.num_dofs)       # a deformed state (m), no tet inverted
    v = 1e-4 * rng.standard_normal(model.num_dofs)
    v[problem.constraints.vertex_dofs] += _jaw_target(model, mandible, 2e-2)[problem.constraints.vertex_dofs]
    free = problem.free

    def gradient(x):
        return problem.gradient(x).g[free]

    assert_taylor_order_two(gradient, u, gradient(u), v, problem.tangent_product(u, v)[free], floor=1e-12)


def test_quasi_static_solve_keeps_the_linear_start_when_it_is_better(mouth):
    model, fixed, mandible = mouth[0], mouth[3], mouth[4]
    solver = QuasiStaticSolver(model, np.union1d(fixed, mandible))
    u = np.zeros(model.num_dofs)
    target = _jaw_target(model, mandible, 2e-2)
    # (atol: the free nodes of a jaw rotation from rest carry forces near round-off of the
    # reactions, which a relative tolerance alone does not reach)
    iterations = {flag: solver.solve(u0=u, prescribed=target, atol=1e-9, linear_start=flag).iterations
                  for flag in (True, False)}
    assert iterations[True] < iterations[False]


def test_dynamics_linear_start_saves_newton_iterations_from_rest(mouth, monkeypatch):
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    held = np.union1d(fixed, mandible)
    target = _jaw_target(model, mandible, -0.02)        # the front drops ~1.2 mm in one substep
    iterations = {}
    for name in ("predicted", "plain"):
        dyn = FleshDynamics(model, sampler=sampler, skin_triangles=tris, contact=contact)
        if name == "plain":
            monkeypatch.setattr(dynamics, "PREDICTOR_JUMP", math.inf)
        iterations[name] = dyn.step(H_S, target, held).iterations
    assert iterations["predicted"] < iterations["plain"]
