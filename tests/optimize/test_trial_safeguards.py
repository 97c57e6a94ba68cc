"""The optimizer's trial-point safeguards: tet volume ratios and edge lengths, the control-
step trust region, the material step limit, the collapse floor, and their bad input."""
from __future__ import annotations

import numpy as np
import pytest

from fenics_face.errors import InputError, SolverError
from fenics_face.fem.tet_geometry import shortest_edges, volume_ratios
from fenics_face.optimize.formulation import SOUND
from fenics_face.optimize.optimizer import Optimizer
from fenics_face.solvers.newton import NewtonResult
from slab_scene import make_problem, make_slab_scene
from small_fit import small_fit

# two tets sharing the face (1, 2, 3); node 4 is farther out, so its edges are longer
POINTS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
TETS = np.array([[0, 1, 2, 3], [1, 3, 2, 4]])


def test_volume_ratio_of_a_linear_map_is_its_determinant():
    A = np.array([[1.2, 0.1, 0.0], [0.0, 0.9, 0.3], [0.2, 0.0, 0.7]])
    u = POINTS @ A.T - POINTS + np.array([0.3, -1.0, 2.0])   # plus a translation
    # det A from two 3x3 determinants: exact up to a few ulps of O(1) numbers
    np.testing.assert_allclose(volume_ratios(POINTS, TETS, u), np.linalg.det(A), rtol=1e-12)


def test_volume_ratio_is_negative_for_an_inverted_tet():
    u = np.zeros_like(POINTS)
    u[3, 2] = -2.0          # node 3 through the face (0, 1, 2): z = 1 -> -1
    J = volume_ratios(POINTS, TETS, u)
    assert J[0] == pytest.approx(-1.0, rel=1e-12)


def test_shortest_edges_per_node():
    h = shortest_edges(POINTS, TETS)
    # tet 0 has unit edges at the origin; tet 1's shortest edge is sqrt(2) (1-3, 2-3, 1-2)
    np.testing.assert_allclose(h, [1.0, 1.0, 1.0, 1.0, np.sqrt(2.0)], rtol=1e-15)


@pytest.fixture(scope="module")
def slab():
    scene = make_slab_scene()
    problem, candidates = make_problem(scene)
    return scene, problem, candidates


def _optimizer(slab, **settings):
    scene, problem, candidates = slab
    return Optimizer(problem.with_formulation(small_fit(control_mode="displacement", **settings)), candidates,
                     log=lambda s: None)


def test_control_step_is_scaled_to_the_trust_region(slab):
    opt = _optimizer(slab, control_step_limit=0.5)
    target = opt.p.targets["T"]
    nodes = slab[0].true_nodes
    target.control_nodes = nodes
    filt = opt._control_step_filter(target)
    limit = 0.5 * opt.p.node_lengths(nodes) / opt.p.length_scale    # per node, scaled units
    x = np.zeros(3 * len(nodes))
    small = np.repeat(0.25 * limit, 3) / np.sqrt(3.0)                 # a quarter of the limit on every node
    assert np.array_equal(filt(x, small), small)
    big = 8.0 * small                                                 # twice the limit
    out = filt(x, big)
    ratio = np.linalg.norm(out.reshape(-1, 3), axis=1) / limit
    # scaled as a whole: the same direction, the longest node move exactly at the limit
    np.testing.assert_allclose(out, big / 2.0, rtol=1e-12)
    assert ratio.max() == pytest.approx(1.0, rel=1e-12)


def test_material_step_keeps_its_direction_and_the_bound(slab):
    opt = _optimizer(slab, material_step_limit=0.5, material_bound=2.0)
    filt = opt.p.materials.step_filter(opt.s.safeguards.material_step_limit)
    step = np.array([2.0, -1.0, 0.25, 0.0])
    np.testing.assert_allclose(filt(np.zeros(4), step), step / 4.0, rtol=1e-15)
    # then clipped to log(2) ~ 0.693 from x = 0.6
    np.testing.assert_allclose(filt(np.full(4, 0.6), step)[0], np.log(2.0) - 0.6, rtol=1e-12)
    opt_off = _optimizer(slab, material_bound=2.0)
    np.testing.assert_allclose(opt_off.p.materials.step_filter(None)(np.zeros(4), step),
                               np.clip(step, -np.log(2.0), np.log(2.0)), rtol=1e-15)


def _trial(u):
    """A trial equilibrium as the optimizer's maps hand it to FaceProblem.rejects."""
    return NewtonResult(u=u, status="converged", message="", iterations=0, residual_history=[], wall_seconds=0.0)


def test_collapse_floor_rejects_only_a_worse_collapse(slab):
    scene, problem, _ = slab
    target = problem.targets["T"]
    n = problem.model.num_dofs
    target.u = np.zeros(n)
    crush = np.zeros((len(scene.points), 3))
    t0 = problem.model.tets[0]
    # move one corner of tet 0 onto the centroid of the other three: J = 0 there
    crush[t0[0]] = scene.points[t0[1:]].mean(axis=0) - scene.points[t0[0]]
    u_crushed = problem.model.to_dofs(crush)
    problem.min_volume_ratio = None
    assert not problem.rejects(target, _trial(u_crushed))
    problem.min_volume_ratio = 0.1
    assert problem.rejects(target, _trial(u_crushed))
    assert not problem.rejects(target, _trial(0.5 * u_crushed))       # J ~ 0.5 stays above the floor
    # a state already below the floor may be kept or improved, not worsened
    target.u = u_crushed.copy()
    assert not problem.rejects(target, _trial(0.9 * u_crushed))
    assert problem.rejects(target, _trial(1.1 * u_crushed))
    target.u = None
    problem.min_volume_ratio = None


def _squeezed_equilibrium(slab, squeeze):
    """A state u squeezed to (1 - squeeze) of the slab's height and sheared, the equilibrium
    of the dead loads f = R_int(u): a saddle of the energy (it would buckle) at 0.4, a
    minimum at 0.05."""
    scene, problem, _ = slab
    model = problem.model
    nodal = np.zeros_like(scene.points)
    nodal[:, 2] = -squeeze * scene.points[:, 2]
    nodal[:, 0] = 0.3 * squeeze * scene.points[:, 2]
    u = model.to_dofs(nodal)
    model.set_displacement(u)
    forces = model.internal_force()
    result = problem.solver.solve(forces, u0=u)
    assert result.iterations == 0          # u is that load's equilibrium already
    return result, forces


def test_stable_only_rejects_a_state_unstable_with_its_sites_held(slab):
    scene, problem, _ = slab
    target = problem.targets["T"]
    target.control_nodes = scene.true_nodes
    saddle, _ = _squeezed_equilibrium(slab, 0.4)
    stable, _ = _squeezed_equilibrium(slab, 0.05)
    assert saddle.factorization().negative_pivots() > 0
    assert stable.factorization().negative_pivots() == 0
    assert problem.held_negative_pivots(target.control_nodes, saddle.u) > 0       # holding 5 top nodes does not keep it
    problem.stable_only = True
    try:
        assert problem.rejects(target, saddle)
        assert not problem.rejects(target, stable)
    finally:
        problem.stable_only = False
    assert not problem.rejects(target, saddle)
    target.control_nodes = None
    problem.model.set_displacement(np.zeros(problem.model.num_dofs))


def test_residual_newton_returns_to_a_saddle_that_energy_newton_leaves(slab):
    """Started off the saddle equilibrium along its unstable mode, Newton on the residual
    norm converges back to it (to the solve tolerance), with inexact and with plain
    directions; plain Newton on the energy, whose every step must lower the energy, ends
    elsewhere or fails."""
    _, problem, _ = slab
    saddle, forces = _squeezed_equilibrium(slab, 0.4)
    model = problem.model
    model.set_displacement(saddle.u)
    free = np.flatnonzero(problem.solver.free_mask)
    K = model.tangent_scipy()[free][:, free].toarray()
    values, vectors = np.linalg.eigh(K)
    assert values[0] < 0.0
    mode = np.zeros(model.num_dofs)
    mode[free] = vectors[:, 0] / np.abs(vectors[:, 0]).max()
    # away from the saddle along its most unstable mode, by 1 % of the largest displacement
    start = saddle.u + 1e-2 * np.abs(saddle.u).max() * mode
    scale = np.abs(saddle.u).max()
    solver = problem.solver
    try:
        for inexact in (True, False):
            solver.inexact_directions = inexact
            back = solver.solve(forces, u0=start, any_equilibrium=True)
            # the solve's tolerance (1e-10 of the force scale) bounds the distance to the saddle
            assert np.abs(back.u - saddle.u).max() < 1e-6 * scale
        try:
            away = solver.solve(forces, u0=start, max_iterations=50)
            assert np.abs(away.u - saddle.u).max() > 1e-3 * scale
        except SolverError:
            pass
    finally:
        solver.inexact_directions = True
        problem.model.set_displacement(np.zeros(problem.model.num_dofs))


@pytest.mark.parametrize("name, bad", [("control_step_limit", 0.0), ("control_step_limit", float("nan")),
                                       ("material_step_limit", -1.0), ("min_volume_ratio", 1.0),
                                       ("min_volume_ratio", True)])
def test_bad_safeguard_settings_name_the_setting(name, bad):
    with pytest.raises(InputError, match=rf"scene.toml: \[optimization\] {name}"):
        SOUND.replace("scene.toml: [optimization]", **{name: bad})


def test_recovery_with_every_safeguard_on(slab):
    """The safeguards shorten steps but do not stop LM reaching an exactly reachable target."""
    scene = make_slab_scene()
    problem, candidates = make_problem(scene, formulation=small_fit(
        force_threshold_n=0.01, outer_iterations=4, control_mode="displacement", control_step_limit=0.5,
        material_step_limit=1.0, min_volume_ratio=0.05))
    out = Optimizer(problem, candidates, log=lambda s: None).run().targets["T"]
    # the bar of test_optimization's recovery run (10 um mean, ~1 % of the 1 mm-scale motion)
    assert out.mean_error_cm < 1e-3
    assert out.max_error_cm < 1e-2
