"""The forward maps' test problem on the default box (test helper): a FaceProblem with a
5 x 5 skin grid, two targets, and the checks' floors.

The 2 x 2 x 1 cm box (75 nodes, 192 tets), bottom clamped, E = 60 kPa, nu = 0.4; the skin
a 5 x 5 grid at height ``skin_z``, observed with normal_weight_m = 0.002 so that the normals
block of obs and of its Jacobian is used; targets "raise" (a bump) and "shear".
"""
from __future__ import annotations

import numpy as np

from box_meshes import BOX_EXTENT, grid_surface
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.optimize.formulation import PAPER
from fenics_face.optimize.forward_maps import FaceProblem
from fenics_face.optimize.observations import SkinObservation
from fenics_face.solvers.quasi_static import QuasiStaticSolver

TOP_Z = BOX_EXTENT[1][2]
NORMAL_WEIGHT_M = 0.002


def box_face_problem(box_mesh, skin_z: float):
    """(problem, top nodes sorted by x, y): a fresh model / solver / FaceProblem on the box
    mesh with the skin grid at height ``skin_z`` (m)."""
    points, tets = (np.array(a) for a in box_mesh)
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4))
    bottom = np.flatnonzero(points[:, 2] < 1e-9)
    solver = QuasiStaticSolver(model, bottom)
    skin, tris = grid_surface(5, 5, skin_z)
    obs = SkinObservation(build_sampling_operator(model, skin), tris, NORMAL_WEIGHT_M)
    bump = 1e-3 * np.sin(np.pi * skin[:, 0] / 0.02) * np.sin(np.pi * skin[:, 1] / 0.02)
    targets = {
        "raise": skin + np.column_stack([0 * bump, 0 * bump, bump]),
        "shear": skin + np.array([5e-4, -2e-4, -3e-4]),
    }
    centroids = points[tets].mean(axis=1)
    problem = FaceProblem(model, solver, obs, targets, optimized_tets=centroids[:, 2] > 0.003, formulation=PAPER)
    top = np.flatnonzero(points[:, 2] > TOP_Z - 1e-9)
    top = top[np.lexsort(points[top, :2].T)]
    return problem, top


def box_jaw_problem(box_mesh, poses: dict, *, targets=None, formulation=PAPER, fit_jaw_pose: bool = False):
    """(problem, top nodes sorted by y then x, mandible nodes) on the box with a jaw: the
    bottom clamped (the cranium), the side face x = 0 above it the mandible, posed per
    target by ``poses`` (name -> pose with rotation, translation, teeth_residual_m).
    ``targets``: skin grid (m) -> {name: target positions}; default "raise" (a 1 mm bump)
    and "shear" (a uniform shift)."""
    points, tets = (np.array(a) for a in box_mesh)
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4))
    bottom = np.flatnonzero(points[:, 2] < 1e-9)
    mandible = np.flatnonzero((points[:, 0] < 1e-9) & (points[:, 2] > 1e-9))
    solver = QuasiStaticSolver(model, np.concatenate([bottom, mandible]))
    skin, tris = grid_surface(5, 5, TOP_Z - 1e-4)
    obs = SkinObservation(build_sampling_operator(model, skin), tris, NORMAL_WEIGHT_M)
    if targets is None:
        bump = 1e-3 * np.sin(np.pi * skin[:, 0] / 0.02) * np.sin(np.pi * skin[:, 1] / 0.02)
        made = {"raise": skin + np.column_stack([0 * bump, 0 * bump, bump]),
                "shear": skin + np.array([5e-4, -2e-4, -3e-4])}
    else:
        made = targets(skin)
    centroids = points[tets].mean(axis=1)
    problem = FaceProblem(model, solver, obs, made, optimized_tets=centroids[:, 2] > 0.003, formulation=formulation,
                          mandible_nodes=mandible, jaw_poses=poses, fit_jaw_pose=fit_jaw_pose)
    top = np.flatnonzero(points[:, 2] > TOP_Z - 1e-9)
    top = top[np.lexsort(points[top, :2].T)]
    return problem, top, mandible


def max_strain(model, u):
    """Largest |grad u| entry over the tets (P1: constant per tet)."""
    X = model.points[model.tets]
    U = model.to_nodal(u)[model.tets]
    G = np.linalg.solve(X[:, 1:] - X[:, :1], U[:, 1:] - U[:, :1])
    return float(np.abs(G).max())


def solver_floor(problem, result, forces):
    """||residual_scale * D K^-1 R_final||: the observation error Newton's tolerance leaves."""
    model = problem.model
    model.set_displacement(result.u)
    r = model.internal_force() - forces
    r[problem.solver.constrained_dofs] = 0.0
    du = result.factorization().solve(r)
    return float(np.linalg.norm(problem.residual_scale * (problem.obs.jacobian(result.u) @ du)))


def held_floor(problem, nodes, result):
    """The observation error Newton's tolerance leaves in a held solve (as solver_floor)."""
    model = problem.model
    model.set_displacement(result.u)
    r = model.internal_force()
    r[problem.held_solver(nodes).constrained_dofs] = 0.0
    du = result.factorization().solve(r)
    return float(np.linalg.norm(problem.residual_scale * (problem.obs.jacobian(result.u) @ du)))


def pushed_start(problem, nodes, rng):
    """(forces f, their equilibrium, its control displacements z0 in length scales): the
    control nodes pushed by forces of about 0.12 force scales (a few % strain), mostly up."""
    dofs = problem.control_dofs(nodes)
    f = np.zeros(problem.model.num_dofs)
    f[dofs] = problem.force_scale * 0.12 * (np.tile([0.0, 0.0, 1.0], len(nodes))
                                            + 0.3 * rng.standard_normal(3 * len(nodes)))
    pushed = problem.solver.solve(f, rtol=1e-12)
    return f, pushed, pushed.u[dofs] / problem.length_scale


def smooth_log_material(problem):
    """p0: smooth, O(0.2) perturbations of log mu and log lambda on the optimized tets."""
    model = problem.model
    c = model.points[model.tets[problem.optimized_tets]].mean(axis=1)
    k = 2 * np.pi / 0.02
    log_mu = 0.25 * np.sin(k * c[:, 0]) * np.cos(k * c[:, 1]) + 0.1 * c[:, 2] / 0.01
    log_lam = -0.2 * np.cos(k * c[:, 0] + 0.5) + 0.15 * np.sin(k * c[:, 1])
    return np.concatenate([log_mu, log_lam])


def load_targets(problem, top):
    """Forces of a few % strain on 7 top nodes, one direction per target (N)."""
    rng = np.random.default_rng(20)
    for target, direction in zip(problem.targets.values(), ([0.0, 0.0, 1.0], [1.0, -0.5, -0.5])):
        nodes = top[[2, 6, 8, 12, 16, 18, 22]]
        f = np.zeros(problem.model.num_dofs)
        f[problem.control_dofs(nodes)] = 0.035 * (np.tile(direction, len(nodes))
                                                  + 0.3 * rng.standard_normal(3 * len(nodes)))
        target.forces = f
