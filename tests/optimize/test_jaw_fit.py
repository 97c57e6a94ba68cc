"""The jaw in the fit (fenics_face.optimize.jaw_pose, FaceProblem's mandible nodes).

Scene: the default 2 x 2 x 1 cm box, bottom clamped (the cranium); the "mandible" is the
side face x = 0 above the bottom (10 nodes), a constrained node set prescribed at each
target's jaw pose R X + t - X. The pose (about 0.6 mm at the mandible, rotation about the
box corner) moves the skin grid 0.1 mm below the top. Taylor tests (order 2) of the force
map and the material map with that pose as data, and of the force map with the pose an
unknown (six more columns, du/dz = -K_ff^-1 K_fc dp_c/dz). The eps range and its floor are
those of test_forward_maps.py (tests/taylor.py).
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from box_face_problem import box_jaw_problem, load_targets, smooth_log_material, solver_floor
from fenics_face.errors import InputError
from fenics_face.optimize.formulation import PAPER
from fenics_face.optimize.forward_maps import FaceProblem
from fenics_face.optimize.jaw_pose import JawState, left_jacobian, rigid_derivative, rotation_matrix, rotation_vector
from fenics_face.solvers.quasi_static import QuasiStaticSolver
from taylor import TAYLOR_EPS, assert_taylor_order_two

POSE = SimpleNamespace(rotation=rotation_matrix([0.01, -0.03, 0.005]), translation=np.array([3e-4, -1e-4, 2e-4]),
                       teeth_residual_m=1e-5)


def jaw_problem(box_mesh, *, fit_jaw_pose=False, poses=None):
    """(problem, top nodes sorted by y then x, mandible nodes) on the box with a jaw, both
    targets at POSE unless ``poses`` says otherwise (box_face_problem.box_jaw_problem)."""
    poses = {"raise": POSE, "shear": POSE} if poses is None else poses
    return box_jaw_problem(box_mesh, poses, fit_jaw_pose=fit_jaw_pose)


# ----------------------------------------------------------------------------- rotations


def test_rotation_vector_round_trip_and_left_jacobian():
    rng = np.random.default_rng(3)
    for r in [np.zeros(3), 1e-9 * rng.standard_normal(3), 0.3 * rng.standard_normal(3), np.array([0, 0, 3.0])]:
        R = rotation_matrix(r)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(rotation_vector(R), r, atol=1e-12)
    # d(R X)/dr by central differences: the rigid derivative's rotation columns
    r = np.array([0.2, -0.5, 0.3])
    X = rng.standard_normal((4, 3))
    jaw = JawState(r, np.zeros(3))
    columns = rigid_derivative(X, jaw)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        fd = (X @ rotation_matrix(r + e).T - X @ rotation_matrix(r - e).T) / 2e-6
        np.testing.assert_allclose(columns[k], fd, rtol=0, atol=1e-9)
    np.testing.assert_allclose(left_jacobian(np.zeros(3)), np.eye(3))


def test_prescribed_mandible_displacement_is_the_rigid_motion(box_mesh):
    problem, _, mandible = jaw_problem(box_mesh)
    t = problem.targets["raise"]
    result = problem.solve_target(t, None)
    X = problem.model.points[mandible]
    u = problem.model.to_nodal(result.u)[mandible]
    np.testing.assert_allclose(u, X @ POSE.rotation.T + POSE.translation - X, rtol=0, atol=1e-15)
    # the skin moved by the jaw alone
    assert np.abs(problem.skin_positions(result.u) - problem.obs.sampler.rest_positions).max() > 1e-4
    # the ramp (from rest, in load steps) reaches the same equilibrium
    ramped = problem._solve_by_load_steps(problem.solver, None, None, t.jaw)
    np.testing.assert_allclose(ramped.u, result.u, rtol=0, atol=1e-12)


def test_mandible_must_be_constrained(box_mesh):
    problem, _, mandible = jaw_problem(box_mesh)
    bottom = np.flatnonzero(problem.model.points[:, 2] < 1e-9)
    with pytest.raises(InputError, match="mandible"):
        FaceProblem(problem.model, QuasiStaticSolver(problem.model, bottom), problem.obs,
                    {"a": problem.targets["raise"].positions}, optimized_tets=problem.optimized_tets,
                    mandible_nodes=mandible)


# ----------------------------------------------------------------------------- the pose as data


def test_force_map_taylor_order_two_with_jaw_pose(box_mesh):
    problem, top, _ = jaw_problem(box_mesh)
    target = problem.targets["raise"]
    nodes = top[[2, 6, 12, 18, 22]]
    residual, jacobian, forces_of = problem.force_map(target, nodes)
    rng = np.random.default_rng(10)
    z0 = 0.12 * (np.tile([0.0, 0.0, 1.0], len(nodes)) + 0.3 * rng.standard_normal(3 * len(nodes)))
    r0 = residual(z0)
    J = jacobian(z0)
    floor = solver_floor(problem, target.result, target.forces)
    v = np.abs(z0).mean() * rng.standard_normal(z0.size)
    assert_taylor_order_two(residual, z0, r0, v, J @ v, floor)


def test_material_map_taylor_order_two_with_jaw_pose(box_mesh):
    problem, top, _ = jaw_problem(box_mesh)
    load_targets(problem, top)
    residual, jacobian = problem.material_map()
    p0 = smooth_log_material(problem)
    r0 = residual(p0)
    J = jacobian(p0)
    q = 0.5 * np.random.default_rng(21).standard_normal(len(p0))
    floor = max(solver_floor(problem, t.result, t.forces) for t in problem.targets.values())
    assert_taylor_order_two(residual, p0, r0, q, J.matvec(q), floor)


# ----------------------------------------------------------------------------- a fitted pose


def test_fitted_jaw_pose_taylor_order_two(box_mesh):
    problem, top, _ = jaw_problem(box_mesh, fit_jaw_pose=True)
    target = problem.targets["raise"]
    nodes = top[[2, 6, 12, 18, 22]]
    residual, jacobian, forces_of = problem.force_map(target, nodes)
    rng = np.random.default_rng(11)
    zf = 0.12 * (np.tile([0.0, 0.0, 1.0], len(nodes)) + 0.3 * rng.standard_normal(3 * len(nodes)))
    z0 = np.r_[zf, problem.jaw_unknowns(target)]
    assert 0.1 < np.abs(z0[-6:]).max() < 2.0      # the scaled pose is of order one
    r0 = residual(z0)
    J = jacobian(z0)
    assert J.shape == (problem.residual_size, len(z0))
    floor = solver_floor(problem, target.result, target.forces)
    # the pose's columns alone, then every unknown together
    v = np.zeros_like(z0)
    v[-6:] = 0.5 * rng.standard_normal(6)
    assert_taylor_order_two(residual, z0, r0, v, J @ v, floor)
    w = np.abs(z0).mean() * rng.standard_normal(z0.size)
    assert_taylor_order_two(residual, z0, r0, w, J @ w, floor)
    # the accepted point's pose is the target's
    residual(z0 + 0.1 * v)
    jacobian(z0 + 0.1 * v)
    np.testing.assert_allclose(problem.jaw_unknowns(target), (z0 + 0.1 * v)[-6:], rtol=1e-14, atol=1e-14)
    assert TAYLOR_EPS[0] == 0.1


@pytest.mark.parametrize("preset", ["paper_forces", "sound_joint"])
def test_optimizer_recovers_a_fitted_jaw_pose(box_mesh, preset):
    """A target made by the jaw pose alone, fitted from the identity pose with the pose unknown
    (the paper's force LM; the sound preset's joint fit of held kernel sites and materials):
    the pose comes back. Candidates: the top nodes, the mandible's among them left out."""
    from fenics_face.optimize.formulation import SOUND
    from fenics_face.optimize.optimizer import Optimizer
    from small_fit import small_fit

    formulation = small_fit(optimize_materials=False, outer_iterations=2) if preset == "paper_forces" else \
        SOUND.replace(outer_iterations=3, force_threshold_n=0.002, search_batch=5, control_radius_m=0.006)
    problem, top, mandible = jaw_problem(box_mesh)
    sculpt = problem.skin_positions(problem.solve_target(problem.targets["raise"], None).u)
    fit = FaceProblem(problem.model, problem.solver, problem.obs, {"jaw": sculpt},
                      optimized_tets=problem.optimized_tets, formulation=formulation,
                      mandible_nodes=mandible, fit_jaw_pose=True)
    assert np.array_equal(fit.targets["jaw"].jaw.rotation_vector, np.zeros(3))
    candidates = np.zeros(problem.model.num_nodes, dtype=bool)
    candidates[top] = True
    assert np.any(candidates[mandible])
    outcome = Optimizer(fit, candidates, log=lambda line: None).run().targets["jaw"]
    # measured: max error 1.3e-7 cm (paper) / 8.7e-7 cm (sound), pose within 1e-4 rad and 1e-6 m
    assert outcome.max_error_cm < 1e-4
    np.testing.assert_allclose(outcome.jaw.rotation_vector, [0.01, -0.03, 0.005], rtol=0, atol=3e-4)
    np.testing.assert_allclose(outcome.jaw.translation, POSE.translation, rtol=0, atol=3e-6)
    assert outcome.jaw.teeth_residual_m is None and outcome.jaw.fitted


def test_fitted_jaw_pose_needs_free_or_kernel_sites(box_mesh):
    from fenics_face.optimize.optimizer import Optimizer

    problem, top, mandible = jaw_problem(box_mesh, fit_jaw_pose=True)
    held = problem.with_formulation(PAPER.replace(control_mode="displacement"))
    with pytest.raises(InputError, match="fitted jaw pose"):
        Optimizer(held, top, log=lambda line: None)


def test_joint_map_with_fitted_jaw_poses_taylor_order_two_and_adjoint(box_mesh):
    """The joint fit (material_map(with_forces=True)) with both targets' poses unknown, one
    target's kernel sites held: x = [a, d, pose (raise); a, pose (shear); p]."""
    from fenics_face.optimize.control_loads import ControlLoads
    from taylor import assert_adjoint

    problem, top, _ = jaw_problem(box_mesh, fit_jaw_pose=True)
    problem.loads = ControlLoads(problem.model, problem.solver.constrained_dofs, 0.006)
    problem.reaction_weight = 0.7
    nodes = top[[6, 12, 18]]
    dofs = problem.control_dofs(nodes)
    rng = np.random.default_rng(43)
    zs = []
    for t, direction in zip(problem.targets.values(), ([0.0, 0.0, 1.0], [1.0, -0.5, -0.5])):
        t.control_nodes = nodes
        zs.append(0.3 * (np.tile(direction, len(nodes)) + 0.3 * rng.standard_normal(3 * len(nodes))))
    held = problem.targets["raise"]
    pushed = problem.solve_target(held, problem.loads.loads(nodes, problem.force_scale * zs[0].reshape(-1, 3)))
    held.held, held.u = True, pushed.u
    d0 = pushed.u[dofs] / problem.length_scale + 0.05 * rng.standard_normal(len(dofs))
    zs[0] = np.concatenate([zs[0], d0, problem.jaw_unknowns(held)])
    zs[1] = np.concatenate([zs[1], problem.jaw_unknowns(problem.targets["shear"])])
    residual, jacobian = problem.material_map(with_forces=True)
    x0 = np.concatenate(zs + [smooth_log_material(problem)])
    r0 = residual(x0)
    J = jacobian(x0)
    m_obs = problem.obs.size
    assert J.shape == (2 * m_obs + len(dofs), len(x0))
    assert_adjoint(J, 44)
    # the poses' columns alone (the first target's, then the second's), then everything
    n_z = sum(len(z) for z in zs)
    floors = []
    for t in problem.targets.values():
        model = problem.model
        model.set_displacement(t.u)
        left = model.internal_force() - t.forces
        left[(problem.held_solver(nodes) if t.held else problem.solver).constrained_dofs] = 0.0
        du = t.result.factorization().solve(left)
        floors.append(float(np.linalg.norm(problem.residual_scale * (problem.obs.jacobian(t.u) @ du))))
    floor = max(floors)
    first = len(zs[0])
    for where in (slice(first - 6, first), slice(n_z - 6, n_z)):
        v = np.zeros_like(x0)
        v[where] = 0.5 * rng.standard_normal(6)
        Jv = J.matvec(v)
        assert np.abs(Jv).max() > 0
        assert_taylor_order_two(residual, x0, r0, v, Jv, floor)
    v = np.concatenate([0.1 * rng.standard_normal(n_z), 0.2 * rng.standard_normal(len(x0) - n_z)])
    assert_taylor_order_two(residual, x0, r0, v, J.matvec(v), floor)
    # the accepted point's poses are the targets'
    np.testing.assert_allclose(problem.jaw_unknowns(held), x0[first - 6:first], rtol=0, atol=1e-15)
