"""The tet barriers (fenics_face.optimize.tet_barrier, forms.control.crush_barrier / tear_barrier).

On the 2 x 2 x 1 cm box (192 tets): the rows are their formulas per tet (P1: F constant
per tet, one quadrature point exact), zero outside their active ranges; the Jacobian passes
a Taylor test of order 2; a state at the floor (crushed) or at the limit (torn) is not
admissible; and the forward maps see them: with barriers the force map's residual grows by
their rows, and its dense Jacobian (through the adjoint K^-1) stays exact to second order.
"""
from __future__ import annotations

import numpy as np
import pytest

from box_face_problem import solver_floor
from fenics_face.errors import InputError
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.tet_geometry import (
    deformation_gradients,
    isochoric_stretch,
    largest_stretches,
    stretch_invariant,
    volume_ratios,
)
from fenics_face.optimize.tet_barrier import TetBarrier
from taylor import TAYLOR_EPS, assert_taylor_order_two

LOOSE = dict(stretch_active=2.0, stretch_limit=3.0)       # tear rows that stay zero in the crush tests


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


def shear(model, amount):
    """A displacement (dof array, m) that shears the top of the box sideways, most at its centre."""
    x = model.points
    bump = np.exp(-np.sum((x[:, :2] - 0.01) ** 2, axis=1) / 0.005**2) * (x[:, 2] / 0.01) ** 2
    return model.to_dofs(amount * np.column_stack([bump, 0.5 * bump, 0 * bump]))


def test_geometry_measures():
    rng = np.random.default_rng(0)
    P = rng.standard_normal((4, 3))
    T = np.array([[0, 1, 2, 3]])
    if np.linalg.det(P[1:] - P[0]) < 0:
        T = T[:, [0, 2, 1, 3]]
    F = np.array([[1.2, 0.3, 0.0], [0.0, 0.9, 0.1], [0.05, 0.0, 1.1]])
    u = (P - P[0]) @ F.T - (P - P[0])
    np.testing.assert_allclose(deformation_gradients(P, T, u)[0], F, rtol=1e-12, atol=1e-14)
    J = np.linalg.det(F)
    np.testing.assert_allclose(volume_ratios(P, T, u), [J], rtol=1e-12)
    np.testing.assert_allclose(isochoric_stretch(P, T, u), [np.sum(F * F) / J ** (2 / 3)], rtol=1e-12)
    np.testing.assert_allclose(largest_stretches(P, T, u), [np.linalg.svd(F)[1][0]], rtol=1e-12)
    lam = 2.5       # a volume-keeping uniaxial stretch: diag(lam, 1/sqrt(lam), 1/sqrt(lam))
    Fu = np.diag([lam, lam ** -0.5, lam ** -0.5])
    assert np.sum(Fu * Fu) == pytest.approx(stretch_invariant(lam), rel=1e-14)


def test_crush_rows_are_the_formula_and_zero_above_j_active(model):
    barrier = TetBarrier(model, weight=2.0, j_active=0.95, j_floor=0.5, watch_j=1.0, **LOOSE)
    u = squeeze(model, 0.3)
    J = volume_ratios(model.points, model.tets, model.to_nodal(u))
    assert J.min() > 0.5 and np.count_nonzero(J < 0.95) >= 4 and np.count_nonzero(J >= 0.95) > 0
    barrier.select([u])
    np.testing.assert_array_equal(barrier.rows[0], np.flatnonzero(J < 1.0))   # watch_j = 1
    r = barrier.residual(u)[: len(barrier.rows[0])]
    expected = np.where(J < 0.95, 2.0 * (0.95 - J) ** 2 / (0.45 * (J - 0.5)), 0.0)[barrier.rows[0]]
    np.testing.assert_allclose(r, expected, rtol=1e-12, atol=1e-14)


def test_tear_rows_are_the_formula(model):
    barrier = TetBarrier(model, weight=1.5, j_active=0.5, j_floor=0.3, stretch_active=1.05, stretch_limit=2.0,
                         watch_stretch=1.0001)
    u = shear(model, 0.001)
    I = isochoric_stretch(model.points, model.tets, model.to_nodal(u))
    ia, il = stretch_invariant(1.05), stretch_invariant(2.0)
    assert np.count_nonzero(I > ia) >= 4 and I.max() < il
    barrier.select([u])
    torn = barrier.rows[1]
    assert len(torn) and len(barrier.rows[0]) == 0           # J stays above watch_j = 0.8 here
    r = barrier.residual(u)
    expected = np.where(I > ia, 1.5 * (I - ia) ** 2 / ((il - ia) * (il - I)), 0.0)[torn]
    np.testing.assert_allclose(r, expected, rtol=1e-11, atol=1e-14)


@pytest.mark.parametrize("kind", ["crush", "tear"])
def test_jacobian_taylor_order_two(model, kind):
    if kind == "crush":
        barrier = TetBarrier(model, weight=1.0, j_active=0.97, j_floor=0.4, watch_j=1.0, **LOOSE)
        u0 = squeeze(model, 0.5)
    else:
        barrier = TetBarrier(model, weight=1.0, j_active=0.5, j_floor=0.3, stretch_active=1.02,
                             stretch_limit=1.6, watch_stretch=1.0001)
        u0 = shear(model, 0.001)
    barrier.select([u0])
    assert barrier.size > 0
    r0, A = barrier.residual(u0), barrier.jacobian(u0)
    assert np.abs(r0).max() > 0
    rng = np.random.default_rng(3)
    v = 5e-5 * rng.standard_normal(model.num_dofs)
    Jv = A @ v
    rem = np.array([np.linalg.norm(barrier.residual(u0 + eps * v) - r0 - eps * Jv) for eps in TAYLOR_EPS])
    orders = np.log(rem[:-1] / rem[1:]) / np.log(2.0)
    assert orders.min() >= 1.9, (rem, orders)
    wrong = [np.linalg.norm(barrier.residual(u0 + eps * v) - r0 - 1.01 * eps * Jv) for eps in TAYLOR_EPS[-2:]]
    assert np.log(wrong[0] / wrong[1]) / np.log(2.0) < 1.2


def test_states_at_the_floor_or_the_limit_are_not_admissible(model):
    barrier = TetBarrier(model, weight=1.0, j_active=0.9, j_floor=0.6, stretch_active=1.05, stretch_limit=1.3)
    assert barrier.admissible(np.zeros(model.num_dofs))
    crushed = squeeze(model, 0.9)
    assert volume_ratios(model.points, model.tets, model.to_nodal(crushed)).min() < 0.6
    assert not barrier.admissible(crushed)
    torn = shear(model, 0.002)
    assert isochoric_stretch(model.points, model.tets, model.to_nodal(torn)).max() > stretch_invariant(1.3)
    assert volume_ratios(model.points, model.tets, model.to_nodal(torn)).min() > 0.6
    assert not barrier.admissible(torn)
    # rows are watched where J < 0.8 or the stretch > 1.6 (the defaults): none at rest
    barrier.select([np.zeros(model.num_dofs)])
    assert barrier.size == 0 and barrier.residual(np.zeros(model.num_dofs)).shape == (0,)


@pytest.mark.parametrize("kw", [dict(j_active=0.3, j_floor=0.3), dict(j_active=1.0, j_floor=0.3),
                                dict(j_active=0.5, j_floor=-0.1), dict(j_active=0.5, j_floor=float("nan")),
                                dict(stretch_active=1.0), dict(stretch_active=3.0, stretch_limit=2.0),
                                dict(stretch_limit=float("inf"))])
def test_bad_thresholds_are_refused(model, kw):
    args = dict(weight=1.0, j_active=0.5, j_floor=0.3, **LOOSE)
    args.update(kw)
    with pytest.raises(InputError, match="tet barrier"):
        TetBarrier(model, **args)


def test_force_map_with_the_barrier_taylor_order_two(scene):   # noqa: F811
    problem, top = scene
    problem.barrier = TetBarrier(problem.model, weight=0.5, j_active=0.995, j_floor=0.5, stretch_active=1.001,
                                 stretch_limit=2.0, watch_j=0.999, watch_stretch=1.0001)
    target = problem.targets["raise"]
    nodes = top[[2, 6, 12, 18, 22]]
    rng = np.random.default_rng(10)
    z0 = 0.12 * (np.tile([0.0, 0.0, -1.0], len(nodes)) + 0.3 * rng.standard_normal(3 * len(nodes)))
    # the rows are fixed before the run, from the start state
    target.u = problem.solver.solve(problem.loads.loads(nodes, problem.force_scale * z0.reshape(-1, 3))).u
    problem.watch_barrier([target.u])
    assert len(problem.barrier.rows[0]) > 0 and len(problem.barrier.rows[1]) > 0
    residual, jacobian, forces_of = problem.force_map(target, nodes)
    r0 = residual(z0)
    J = jacobian(z0)
    assert r0.shape == (problem.obs.size + problem.barrier.size,) and J.shape == (len(r0), 3 * len(nodes))
    assert np.abs(r0[problem.obs.size:]).max() > 0 and np.abs(J[problem.obs.size:]).max() > 0
    floor = solver_floor(problem, target.result, target.forces)
    v = np.abs(z0).mean() * rng.standard_normal(z0.size)
    assert_taylor_order_two(residual, z0, r0, v, J @ v, floor)


def test_a_jaw_pose_that_alone_tears_is_refused_with_its_figures(model):
    """``optimizer.refuse_torn_jaw``: a jaw-only state past the tear limit is an InputError
    naming the target, its jaw angle, the count of tets past the barrier and the worst tet's
    place (cm); an admissible one passes."""
    from types import SimpleNamespace

    from fenics_face.optimize.jaw_pose import JawState
    from fenics_face.optimize.optimizer import refuse_torn_jaw

    barrier = TetBarrier(model, weight=1.0, j_active=0.9, j_floor=0.6, stretch_active=1.05, stretch_limit=1.3)
    problem = SimpleNamespace(barrier=barrier, model=model)
    target = SimpleNamespace(name="jawOpen", jaw=JawState(np.array([np.radians(18.0), 0.0, 0.0]), np.zeros(3)))
    everywhere = np.arange(len(model.points))       # every node a candidate: none held
    refuse_torn_jaw(problem, target, np.zeros(model.num_dofs), everywhere)
    torn = shear(model, 0.002)
    nodal = model.to_nodal(torn)
    past = (isochoric_stretch(model.points, model.tets, nodal) >= barrier.i_limit) \
        | (largest_stretches(model.points, model.tets, nodal) >= barrier.stretch_limit)
    count = int(np.count_nonzero(past))
    with pytest.raises(InputError) as info:
        refuse_torn_jaw(problem, target, torn, everywhere)
    message = str(info.value)
    assert "target jawOpen" in message and "18.0 deg" in message and f"takes {count} tets" in message
    assert " cm), 0 of them between held nodes only" in message and count > 0
    with pytest.raises(InputError) as info:                  # no candidate: every one held
        refuse_torn_jaw(problem, target, torn, np.zeros(0, dtype=np.int64))
    assert f"{count} of them between held nodes only" in str(info.value)


def test_a_tet_stretched_past_the_limit_while_growing_is_not_admissible(model):
    """A stretch of 3.1 along x with the other directions kept (J = 3.1) has I1_bar 5.5,
    far below the tear limit's 9.67: only the largest-stretch check sees it torn (2.9 is not)."""
    barrier = TetBarrier(model, weight=1.0, j_active=0.5, j_floor=0.3, stretch_active=2.0, stretch_limit=3.0)
    for factor, ok in ((2.9, True), (3.1, False)):
        nodal = model.points * np.array([factor - 1.0, 0.0, 0.0])
        u = model.to_dofs(nodal)
        J, stretch = barrier.measures(u)
        assert J.min() > barrier.j_active and stretch.max() < 0.6 * barrier.i_limit   # far from both limits
        assert barrier.admissible(u) is ok
