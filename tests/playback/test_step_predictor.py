"""The start of a dynamics step: the linear response of the free nodes to the jaw's move.

References used:

* ``FleshDynamics.predicted_start`` is one Newton step of the step potential from the last
  state with the held dofs' jump taken as linear, so the step's residual at the predicted
  start is of second order in the jump (halving the jaw's move quarters it), while at the
  start that moves the held nodes alone it is of first order (halving halves it);
* on the synthetic mouth, from rest (no velocity to extrapolate), a substep that opens the
  jaw takes fewer Newton iterations from the predicted start than from the plain one.
"""
from __future__ import annotations

import numpy as np
import pytest
from jaw_scene import jaw_scene

from fenics_face.playback.dynamics import FleshDynamics, StepPotential
from fenics_face.playback.jaw_blend import rigid_displacement, rotation_matrix

H_S = 1.0 / 96


@pytest.fixture(scope="module")
def mouth():
    return jaw_scene()


def _step_problem(dyn, held, u):
    constraints = dyn.constraints(held)
    _, y0, quads, _ = dyn._scheme_terms("backward_euler", H_S, np.zeros_like(u), constraints.vertex_dofs)
    return StepPotential(dyn, constraints, quads, np.zeros_like(u)), y0


def _jaw_target(model, mandible, angle_rad):
    """The mandible's displacement (dof array, m) after a rotation about x through the hinge."""
    from jaw_scene import HINGE
    R = rotation_matrix(np.array([angle_rad, 0.0, 0.0]))
    target = np.zeros(model.num_dofs)
    target[model.node_dofs(mandible)] = rigid_displacement(model.points[mandible], R, HINGE - R @ HINGE).reshape(-1)
    return target


def test_predicted_start_residual_is_second_order_in_the_jaw_move(mouth):
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    dyn = FleshDynamics(model, sampler=sampler, skin_triangles=tris)      # no contact: a smooth potential
    held = np.union1d(fixed, mandible)
    u = np.zeros(model.num_dofs)
    problem, y0 = _step_problem(dyn, held, u)
    predicted, plain = [], []
    for angle in (4e-3, 2e-3, 1e-3):
        target = _jaw_target(model, mandible, angle)
        y = dyn.predicted_start(problem, u, target)
        assert y is not None and np.array_equal(y[problem.constraints.vertex_dofs],
                                                target[problem.constraints.vertex_dofs])
        predicted.append(np.linalg.norm(problem.gradient(y).g))
        plain.append(np.linalg.norm(problem.gradient(problem.constraints.start(y0, target)).g))
    p, q = np.array(predicted), np.array(plain)
    assert np.all(p[1:] / p[:-1] < 0.3) and np.all(p[1:] / p[:-1] > 0.2)     # ratio 1/4: second order
    assert np.all(q[1:] / q[:-1] > 0.45)                                         # ratio 1/2: first order
    assert p[-1] < 1e-2 * q[-1]


def test_predicted_start_saves_newton_iterations_from_rest(mouth):
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    held = np.union1d(fixed, mandible)
    target = _jaw_target(model, mandible, -0.02)        # the front drops ~1.2 mm in one substep
    iterations = {}
    for name in ("predicted", "plain"):
        dyn = FleshDynamics(model, sampler=sampler, skin_triangles=tris, contact=contact)
        if name == "plain":
            dyn.predicted_start = lambda *a, **k: None
        iterations[name] = dyn.step(H_S, target, held).iterations
    assert iterations["predicted"] < iterations["plain"]
