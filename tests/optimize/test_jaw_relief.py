"""Relief sites of a torn jaw start (fenics_face.optimize.jaw_relief, Optimizer._jaw_start).

Scene: the default 2 x 2 x 1 cm box, bottom clamped (the cranium); the "mandible" is the
side face x = 0 above the bottom, lifted by the jaw pose (a translation up, no rotation).
The tets of the first column, between the clamped bottom and the lifted mandible, stretch
like the flesh at a mouth corner when the jaw opens: at a lift of 8.5 mm their largest
principal stretch passes 3 (torn), and past 9.5 mm a tet with held corners only (the
clamped bottom and the mandible) is torn past the barrier, which no load can change.

- 8.5 mm: relief sites at the candidate corners of the torn tets bring every tet inside the
  limits, and the relieved state is the equilibrium of the relief loads;
- 12 mm: refused, naming the target and the barrier;
- 8 mm: nothing torn, but tets past the goals (a hair inside a limit, where the barrier's
  residual is unbounded in all but name and stalls a joint fit): relieved to the goals;
- 4 mm: nothing past a goal, no relief;
- the control search adds the relief sites to the searched ones, their loads kept, and the
  fit starts from an admissible state;
- a second target with the same pose (to 1e-9 m) starts from the first's jaw start and its
  relief: the same state and sites as solved alone, in a few Newton iterations; a target
  1 mm apart solves its own;
- the measures' corner gradients (largest stretch, I1_bar, J): Taylor remainders of order 2.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from box_face_problem import box_jaw_problem
from fenics_face.errors import InputError
from fenics_face.fem.tet_geometry import deformation_gradients, largest_stretches, volume_ratios
from fenics_face.optimize.formulation import SOUND
from fenics_face.optimize.jaw_relief import GOAL_TOLERANCE, goals, measure_gradient, offending, violation
from fenics_face.optimize.optimizer import Optimizer
from taylor import TAYLOR_EPS, orders_of


def lifted_jaw(box_mesh, lift_m: float, formulation=SOUND, *, more: dict | None = None):
    """(problem, optimizer, target, candidates) of the box with the mandible lifted ``lift_m``
    (target "lift"); ``more``: name -> lift (m) of further targets."""
    lifts = {"lift": lift_m, **(more or {})}
    poses = {name: SimpleNamespace(rotation=np.eye(3), translation=np.array([0.0, 0.0, h]), teeth_residual_m=0.0)
             for name, h in lifts.items()}

    def lifted(skin):
        return {name: skin + np.array([0.0, 0.0, 0.3 * h]) * (skin[:, :1] < 0.006) for name, h in lifts.items()}

    problem, _, mandible = box_jaw_problem(box_mesh, poses, targets=lifted, formulation=formulation)
    points = problem.model.points
    bottom = np.flatnonzero(points[:, 2] < 1e-9)
    candidates = np.setdiff1d(np.arange(len(points)), np.concatenate([bottom, mandible]))
    opt = Optimizer(problem, candidates, log=lambda line: None)
    return problem, opt, problem.targets["lift"], candidates


def stretch_and_j(problem, u):
    m = problem.model
    nodal = m.to_nodal(u)
    return largest_stretches(m.points, m.tets, nodal).max(), volume_ratios(m.points, m.tets, nodal).min()


def test_a_torn_jaw_start_is_relieved_by_loads_at_candidates(box_mesh):
    problem, opt, t, candidates = lifted_jaw(box_mesh, 0.0085)
    plain = problem.solve_target(t, None, robust=True)
    s_plain, _ = stretch_and_j(problem, plain.u)
    assert s_plain > problem.barrier.stretch_limit            # the jaw alone tears the first column
    assert not problem.barrier.admissible(plain.u)
    start = opt._jaw_start(t)
    assert len(start.sites) > 0 and np.all(np.isin(start.sites, candidates))
    s, j = stretch_and_j(problem, start.u)
    assert s < problem.barrier.stretch_limit and j > problem.barrier.j_floor
    assert problem.barrier.admissible(start.u) and not offending(problem.barrier, start.u, limits=True)
    # the relieved state is the equilibrium of the relief's point loads with the jaw posed:
    # a solve from it stays there (Newton's tolerance), and without them it is torn again
    forces = start.forces(problem)
    assert np.count_nonzero(np.abs(forces) > 0) <= 3 * len(start.sites)
    t.u = start.u
    again = problem.solve_target(t, forces)
    np.testing.assert_allclose(again.u, start.u, rtol=0, atol=1e-9 * np.abs(start.u).max())
    t.u = start.u
    unloaded = problem.solve_target(t, None)
    assert stretch_and_j(problem, unloaded.u)[0] > problem.barrier.stretch_limit


def test_a_jaw_tearing_tets_between_held_nodes_is_refused(box_mesh):
    problem, opt, t, _ = lifted_jaw(box_mesh, 0.012)
    with pytest.raises(InputError) as err:
        opt._jaw_start(t)
    text = str(err.value)
    assert "target lift" in text and "past the tet barrier" in text and "held nodes" in text


def test_an_admissible_jaw_start_past_the_goals_is_relieved_to_them(box_mesh):
    problem, opt, t, candidates = lifted_jaw(box_mesh, 0.008)
    plain = problem.solve_target(t, None, robust=True)
    assert problem.barrier.admissible(plain.u) and not offending(problem.barrier, plain.u, limits=True)
    assert offending(problem.barrier, plain.u)                    # past the goals, inside the limits
    start = opt._jaw_start(t)
    assert len(start.sites) > 0 and np.all(np.isin(start.sites, candidates))
    movable = np.isin(problem.model.tets, candidates).any(axis=1)

    def past(u):        # the movable tets' squared gaps past their goals
        return violation([b for b in offending(problem.barrier, u) if movable[b[0]]])

    # at the goals but for Newton's tolerance: no gap past 1e-4 (stretch, I1_bar or J) is left
    assert past(plain.u) > 1e-2 and past(start.u) < len(offending(problem.barrier, plain.u)) * 1e-8


def test_an_admissible_jaw_start_has_no_relief(box_mesh):
    problem, opt, t, _ = lifted_jaw(box_mesh, 0.004)
    start = opt._jaw_start(t)
    assert len(start.sites) == 0 and len(start.z) == 0
    t.u = None
    plain = problem.solve_target(t, None, robust=True)
    np.testing.assert_array_equal(start.u, plain.u)


def test_the_search_keeps_the_relief_sites_and_starts_admissible(box_mesh):
    problem, opt, t, _ = lifted_jaw(box_mesh, 0.0085, SOUND.replace("test", outer_iterations=1))
    relief = opt._jaw_start(t)
    z_of = opt._control_search()
    assert np.all(np.isin(relief.sites, t.control_nodes))
    budget = opt.control_budget("lift")
    assert budget is None or len(t.control_nodes) <= budget
    # the start's loads: the relief's on its sites plus the search's, scaled or not
    assert problem.barrier.admissible(t.u) and not problem.rejects(t, t.result)
    assert len(z_of["lift"]) >= 3 * len(t.control_nodes)


def test_a_target_with_the_same_pose_starts_from_the_first_ones(box_mesh):
    lift = 0.0085
    problem, opt, alone_target, _ = lifted_jaw(box_mesh, lift + 1e-9)
    alone = opt._jaw_start(alone_target)           # the pose alone: from rest, its own relief
    cost_alone = problem.newton_iterations
    assert len(alone.sites) > 0

    more = {"same": lift + 1e-9, "apart": lift - 1e-3}
    problem, opt, first, _ = lifted_jaw(box_mesh, lift, more=more)
    opt._jaw_start(first)
    before = problem.newton_iterations
    shared = opt._jaw_start(problem.targets["same"])
    assert problem.newton_iterations - before <= 4 < cost_alone
    np.testing.assert_array_equal(shared.sites, alone.sites)

    def farthest(u):        # the largest gap past a goal (the measures' own unit)
        return max(abs(gap) for _, _, gap in offending(problem.barrier, u))

    # as close to the goals as the pose's own relief gets; the relief stops where a round
    # gets no closer, at the goals to GOAL_TOLERANCE (relative), and a 1e-9 m change of the
    # pose moves that end by about 1e-6 of the displacement: the states agree to ten times that
    assert farthest(shared.u) <= farthest(alone.u) + GOAL_TOLERANCE
    np.testing.assert_allclose(shared.u, alone.u, rtol=0, atol=10 * 1e-6 * np.abs(alone.u).max())
    assert problem.barrier.admissible(shared.u)
    # 1 mm apart is another pose: solved from rest, not from the first's equilibrium
    assert opt._same_jaw_pose(problem.targets["apart"]) is None
    # a run resumed after the first target's search solves the first's jaw start again
    # first, as the unstopped run did: the same state, bit for bit
    # (and the searched target keeps the state it was restored with)
    problem, opt, searched, _ = lifted_jaw(box_mesh, lift, more=more)
    searched.u = restored = np.full(problem.model.num_dofs, 1e-4)
    resumed = opt._jaw_start(problem.targets["same"])
    np.testing.assert_array_equal(resumed.u, shared.u)
    np.testing.assert_array_equal(resumed.z, shared.z)
    assert searched.u is restored


@pytest.mark.parametrize("measure", ["s", "i", "j"])
def test_measure_gradients_have_taylor_order_two(measure):
    rng = np.random.default_rng(7)
    X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float) * 0.004
    y0 = X + 0.002 * rng.standard_normal((4, 3))
    rest_inverse = np.linalg.inv((X[1:] - X[0]).T)

    def value(y):
        F = deformation_gradients(X, np.arange(4)[None], y - X)[0]
        if measure == "s":
            return np.linalg.svd(F, compute_uv=False)[0]
        if measure == "i":
            return np.sum(F * F) / np.cbrt(np.linalg.det(F) ** 2)
        return np.linalg.det(F)

    F0 = deformation_gradients(X, np.arange(4)[None], y0 - X)[0]
    assert np.linalg.det(F0) > 0.2
    g = measure_gradient(F0, rest_inverse, measure)
    v = 0.002 * rng.standard_normal((4, 3))
    rem = np.array([abs(value(y0 + e * v) - value(y0) - e * np.sum(g * v)) for e in TAYLOR_EPS])
    assert rem[-1] > 1e3 * np.finfo(float).eps * abs(value(y0))    # above round-off
    assert orders_of(rem).min() >= 1.9, rem


def test_goals_lie_inside_the_limits(box_mesh):
    problem, *_ = lifted_jaw(box_mesh, 0.004)
    b = problem.barrier
    s, i, j = goals(b)
    assert b.stretch_active < s < b.stretch_limit and b.i_active < i < b.i_limit and b.j_floor < j < b.j_active
