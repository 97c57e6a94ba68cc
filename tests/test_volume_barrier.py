"""The volume barrier (fenics_face.volume_barrier, forms.control.volume_barrier).

On the 2 x 2 x 1 cm box (192 tets): its rows are the formula (J_a - J)^2 / ((J_a - J_f) (J - J_f)) per tet
(P1: J constant per tet, one quadrature point exact), zero above J_a; its Jacobian passes a
Taylor test of order 2; a state at the floor is not admissible; and the forward maps see
it: with a barrier the force map's residual grows by its rows, and its dense Jacobian
(through the adjoint K^-1) is still exact to second order.
"""
from __future__ import annotations

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.model import FleshModel, Material
from fenics_face.tet_geometry import volume_ratios
from fenics_face.volume_barrier import VolumeBarrier
from test_forward_maps import TAYLOR_EPS, assert_taylor_order_two, scene, solver_floor  # noqa: F401


@pytest.fixture
def model(box_mesh):
    points, tets = (np.array(a) for a in box_mesh)
    return FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4))


def squeeze(model, amount):
    """A smooth displacement (dof array, m) that compresses the box towards its top centre."""
    x = model.points
    c = np.array([0.01, 0.01, 0.01])
    d = np.exp(-np.sum((x - c) ** 2, axis=1) / 0.006**2)[:, None] * (c - x)
    return model.to_dofs(amount * d)


def test_rows_are_the_formula_and_zero_above_j_active(model):
    barrier = VolumeBarrier(model, j_active=0.95, j_floor=0.5, weight=2.0, watch_j=1.0)
    u = squeeze(model, 0.3)
    J = volume_ratios(model.points, model.tets, model.to_nodal(u))
    assert J.min() > 0.5 and np.count_nonzero(J < 0.95) >= 4 and np.count_nonzero(J >= 0.95) > 0
    barrier.select([u])
    np.testing.assert_array_equal(barrier.rows, np.flatnonzero(J < 1.0))   # watch_j = 1
    r = barrier.residual(u)
    expected = np.where(J < 0.95, 2.0 * (0.95 - J) ** 2 / (0.45 * (J - 0.5)), 0.0)[barrier.rows]
    np.testing.assert_allclose(r, expected, rtol=1e-12, atol=1e-14)


def test_jacobian_taylor_order_two(model):
    barrier = VolumeBarrier(model, j_active=0.97, j_floor=0.4, weight=1.0, watch_j=1.0)
    u0 = squeeze(model, 0.5)
    barrier.select([u0])
    r0, A = barrier.residual(u0), barrier.jacobian(u0)
    rng = np.random.default_rng(3)
    v = 5e-5 * rng.standard_normal(model.num_dofs)
    # the rows active at u0 stay active along the whole eps range (no kink crossed)
    Jv = A @ v
    rem = []
    for eps in TAYLOR_EPS:
        rem.append(np.linalg.norm(barrier.residual(u0 + eps * v) - r0 - eps * Jv))
    rem = np.array(rem)
    orders = np.log(rem[:-1] / rem[1:]) / np.log(2.0)
    assert orders.min() >= 1.9, (rem, orders)
    wrong = [np.linalg.norm(barrier.residual(u0 + eps * v) - r0 - 1.01 * eps * Jv) for eps in TAYLOR_EPS[-2:]]
    assert np.log(wrong[0] / wrong[1]) / np.log(2.0) < 1.2


def test_a_state_at_the_floor_is_not_admissible(model):
    barrier = VolumeBarrier(model, j_active=0.9, j_floor=0.6, weight=1.0)
    assert barrier.admissible(np.zeros(model.num_dofs))
    u = squeeze(model, 0.9)
    J = volume_ratios(model.points, model.tets, model.to_nodal(u)).min()
    assert J < 0.6 and not barrier.admissible(u)
    # rows are watched where J < watch_j (default 0.8): none at rest
    barrier.select([np.zeros(model.num_dofs)])
    assert barrier.size == 0 and barrier.residual(np.zeros(model.num_dofs)).shape == (0,)


@pytest.mark.parametrize("kw", [dict(j_active=0.3, j_floor=0.3), dict(j_active=1.0, j_floor=0.3),
                                dict(j_active=0.5, j_floor=-0.1), dict(j_active=0.5, j_floor=float("nan"))])
def test_bad_thresholds_are_refused(model, kw):
    with pytest.raises(InputError, match="j_floor"):
        VolumeBarrier(model, weight=1.0, **kw)


def test_force_map_with_the_barrier_taylor_order_two(scene):   # noqa: F811
    problem, top = scene
    problem.barrier = VolumeBarrier(problem.model, j_active=0.995, j_floor=0.5, weight=0.5)
    target = problem.targets["raise"]
    nodes = top[[2, 6, 12, 18, 22]]
    rng = np.random.default_rng(10)
    z0 = 0.12 * (np.tile([0.0, 0.0, -1.0], len(nodes)) + 0.3 * rng.standard_normal(3 * len(nodes)))
    # the rows are fixed before the run, from the start state
    target.u = problem.solver.solve(problem.loads.loads(nodes, problem.force_scale * z0.reshape(-1, 3))).u
    problem.barrier.watch_j = 0.999
    problem.watch_barrier([target.u])
    assert problem.barrier.size > 0
    residual, jacobian, forces_of = problem.force_map(target, nodes)
    r0 = residual(z0)
    J = jacobian(z0)
    assert r0.shape == (problem.obs.size + problem.barrier.size,) and J.shape == (len(r0), 3 * len(nodes))
    assert np.abs(r0[problem.obs.size:]).max() > 0 and np.abs(J[problem.obs.size:]).max() > 0
    floor = solver_floor(problem, target.result, target.forces)
    v = np.abs(z0).mean() * rng.standard_normal(z0.size)
    assert_taylor_order_two(residual, z0, r0, v, J @ v, floor)
