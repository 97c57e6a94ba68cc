"""The optimizer's forward maps and control search on the model distributed over COMM_WORLD
against the same problem on one rank (COMM_SELF).

CI runs this file under ``mpirun -n 2 python -m pytest`` (and serially, where both sides
are the same code on one rank). The problem: a 4 x 4 x 2 cm slab in shuffled node and tet
order, clamped bottom, a 7 x 7 skin grid just below the top observed with normals, two
targets. The maps' residuals and Jacobians live in the spaces of the skin, the control
sites and the materials, which do not depend on how the mesh is split, so they are
compared entry by entry: the force map (with point loads, and with kernel loads and the
tet barriers' rows) and the displacement map (residual, dense Jacobian), the material map
with one free and one held target (residual, J v, J^T w), and the control search (the
nodes it picks and their forces); and the whole optimization of the command-line tests'
shell scene ends with the same control nodes and errors. Both sides take the same
Newton paths with the same forms, so they agree to round-off; 1e-10 relative leaves room
for the conditioning of the tangent without hiding a numbering error (which gives O(1)).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from box_meshes import grid_surface, shuffled_box_mesh
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.optimize.control_loads import ControlLoads
from fenics_face.optimize.formulation import PAPER
from fenics_face.optimize.forward_maps import FaceProblem
from fenics_face.optimize.observations import SkinObservation
from fenics_face.optimize.optimizer import Optimizer
from fenics_face.optimize.tet_barrier import TetBarrier
from fenics_face.pipeline import setup_face
from fenics_face.scene.scene_file import load_scene
from fenics_face.solvers.quasi_static import QuasiStaticSolver
from shell_scenes import make_scene

COMM = MPI.COMM_WORLD
TOLERANCE = 1e-10
EXTENT = ((0.0, 0.0, 0.0), (0.04, 0.04, 0.02))
TOP_Z = EXTENT[1][2]


def slab(seed: int = 11):
    rng = np.random.default_rng(seed)
    points, tets = shuffled_box_mesh(EXTENT, (6, 6, 4), rng)
    skin, tris = grid_surface(7, 7, TOP_Z - 1e-4, lo=(0.004, 0.004), hi=(0.036, 0.036))
    bump = 1.5e-3 * np.sin(np.pi * skin[:, 0] / 0.04) * np.sin(np.pi * skin[:, 1] / 0.04)
    targets = {"raise": skin + np.column_stack([0 * bump, 0 * bump, bump]),
               "shear": skin + np.array([6e-4, -3e-4, -2e-4])}
    top = np.flatnonzero(points[:, 2] > TOP_Z - 1e-9)
    top = top[np.lexsort(points[top, :2].T)]
    return points, tets, skin, tris, targets, top


def face_problem(comm, data):
    points, tets, skin, tris, targets, _ = data
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4), comm=comm)
    solver = QuasiStaticSolver(model, np.flatnonzero(points[:, 2] < 1e-9))
    obs = SkinObservation(build_sampling_operator(model, skin), tris, 0.002)
    centroids = points[tets].mean(axis=1)
    return FaceProblem(model, solver, obs, targets, optimized_tets=centroids[:, 2] > 0.006, formulation=PAPER)


@pytest.fixture
def pair():
    data = slab()
    return face_problem(COMM, data), face_problem(MPI.COMM_SELF, data), data


def _rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def _pushed(problem, nodes, seed=3):
    """The equilibrium of forces of a few % strain on ``nodes`` (input ids), as a dof array."""
    rng = np.random.default_rng(seed)
    nodal = np.zeros((problem.model.num_nodes, 3))
    nodal[nodes] = problem.force_scale * 0.1 * (np.array([0.0, 0.0, 1.0]) + 0.3 * rng.standard_normal((len(nodes), 3)))
    return problem.solver.solve(problem.model.to_dofs(nodal), rtol=1e-12)


def test_the_problem_is_split(pair):
    dist, serial, _ = pair
    assert COMM.allreduce(dist.model.num_dofs) == serial.model.num_dofs
    assert COMM.size == 1 or dist.model.num_dofs < serial.model.num_dofs
    np.testing.assert_array_equal(dist.rest_obs, serial.rest_obs)


def test_force_map_agrees(pair):
    dist, serial, data = pair
    nodes = data[-1][[8, 17, 24, 31, 40]]
    z = 0.1 * (np.tile([0.0, 0.0, 1.0], len(nodes)) + 0.3 * np.random.default_rng(5).standard_normal(3 * len(nodes)))
    out = []
    for problem in (dist, serial):
        residual, jacobian, _ = problem.force_map(problem.targets["raise"], nodes)
        out.append((residual(z), jacobian(z)))
    (r_d, J_d), (r_s, J_s) = out
    assert np.abs(r_s).max() > 1e-2 and np.abs(J_s).max() > 1e-2
    assert _rel(r_d, r_s) <= TOLERANCE
    assert _rel(J_d, J_s) <= TOLERANCE


def test_force_map_with_kernel_loads_and_tet_barriers_agrees(pair):
    dist, serial, data = pair
    nodes = data[-1][[8, 17, 24, 31, 40]]
    z = 0.3 * (np.tile([0.0, 0.0, 1.0], len(nodes)) + 0.3 * np.random.default_rng(6).standard_normal(3 * len(nodes)))
    out = []
    for problem in (dist, serial):
        problem.loads = ControlLoads(problem.model, problem.solver.constrained_dofs, 0.008)
        problem.barrier = TetBarrier(problem.model, weight=0.1, j_active=0.999, j_floor=0.3, stretch_active=1.001,
                                     stretch_limit=3.0, watch_j=0.9999, watch_stretch=1.0001)
        target = problem.targets["raise"]
        residual, jacobian, forces_of = problem.force_map(target, nodes)
        problem.watch_barrier([problem.solve_target(target, forces_of(z), robust=True).u])
        out.append((problem.barrier.size, residual(z), jacobian(z)))
    (size_d, r_d, J_d), (size_s, r_s, J_s) = out
    assert size_d == size_s > 10
    assert np.abs(r_s[-size_s:]).max() > 0.0             # the barrier rows are in the residual
    assert _rel(r_d, r_s) <= TOLERANCE
    assert _rel(J_d, J_s) <= TOLERANCE


def test_displacement_map_agrees(pair):
    dist, serial, data = pair
    nodes = data[-1][[8, 17, 24, 31, 40]]
    out = []
    for problem in (dist, serial):
        pushed = _pushed(problem, nodes)
        z = problem.model.node_values(pushed.u, nodes) / problem.length_scale
        target = problem.targets["shear"]
        target.u, target.control_nodes = pushed.u, nodes
        residual, jacobian, _ = problem.displacement_map(target, nodes, gamma_f=1e-3)
        out.append((z, residual(z), jacobian(z)))
    (z_d, r_d, J_d), (z_s, r_s, J_s) = out
    assert _rel(z_d, z_s) <= TOLERANCE
    assert _rel(r_d, r_s) <= TOLERANCE
    assert _rel(J_d, J_s) <= TOLERANCE


def _products(residual, jacobian, x, rng, first):
    """r(x), J v and J^T w, with v and w drawn here or (``first``) those of the first run."""
    r, J = residual(x), jacobian(x)
    v = rng.standard_normal(J.shape[1]) if first is None else first[3]
    w = rng.standard_normal(J.shape[0]) if first is None else first[4]
    return r, J.matvec(v), J.rmatvec(w), v, w


def _assert_products_agree(distributed, serial):
    for a, b in zip(distributed[:3], serial[:3]):
        assert _rel(a, b) <= TOLERANCE


def test_material_map_agrees(pair):
    """One target pushed by forces (free), one held at its control nodes' displacements."""
    dist, serial, data = pair
    nodes = data[-1][[8, 17, 24, 31, 40]]
    rng = np.random.default_rng(9)
    out = []
    for problem in (dist, serial):
        free, held = problem.targets["raise"], problem.targets["shear"]
        nodal = np.zeros((problem.model.num_nodes, 3))
        nodal[nodes] = problem.force_scale * 0.1 * np.array([0.2, 0.0, 1.0])
        free.forces, free.control_nodes = problem.model.to_dofs(nodal), nodes
        held.u, held.control_nodes, held.held = _pushed(problem, nodes).u, nodes, True
        residual, jacobian = problem.material_map(gamma_f=1e-3)
        x = 0.2 * np.random.default_rng(4).standard_normal(problem.materials.size)
        out.append(_products(residual, jacobian, x, rng, out[0] if out else None))
    _assert_products_agree(*out)


def test_control_search_agrees(pair):
    dist, serial, _ = pair
    formulation = PAPER.replace(force_threshold_n=1e-4, max_control_nodes=6, search_batch=2, outer_iterations=0,
                                search_ridge=1e-4)
    out = []
    for problem in (dist, serial):
        candidates = np.ones(problem.model.num_nodes, dtype=bool)
        candidates[problem.solver.constrained_nodes] = False
        optimizer = Optimizer(problem.with_formulation(formulation), candidates, log=lambda line: None)
        rest = problem.solver.solve(None)
        out.append(optimizer.find_control_nodes(problem.targets["raise"], rest.factorization()))
    (nodes_d, z_d), (nodes_s, z_s) = out
    assert len(nodes_s) >= 3
    np.testing.assert_array_equal(nodes_d, nodes_s)
    assert _rel(z_d, z_s) <= TOLERANCE


def test_optimization_agrees(tmp_path_factory):
    """The shell scene's whole fit (control search, force and material LM), distributed and on
    one rank: LM takes the same steps, and the fit amplifies the forward maps' round-off
    (1e-15) to far less than 1e-4 of each vertex's error (the command line's bar is 2 %)."""
    folder = COMM.bcast(str(tmp_path_factory.mktemp("scene")) if COMM.rank == 0 else None)
    if COMM.rank == 0:
        make_scene(Path(folder))
    COMM.Barrier()
    scene = load_scene(Path(folder) / "scene.toml")
    out = []
    for comm in (COMM, MPI.COMM_SELF):
        setup = setup_face(scene, log=lambda line: None, comm=comm)
        result = Optimizer(setup.problem, setup.control_candidates, log=lambda line: None).run()
        out.append(result.targets["Bump"])
    dist, serial = out
    np.testing.assert_array_equal(dist.control_nodes, serial.control_nodes)
    assert serial.mean_error_cm > 0.0
    assert _rel(dist.errors_cm, serial.errors_cm) <= 1e-4


def test_joint_map_with_held_kernel_sites_agrees(pair):
    """Forces, held kernel sites and materials in one map (the shipped formulation): one
    target free with kernel loads, one held at its sites with kernel loads around them."""
    dist, serial, data = pair
    nodes = data[-1][[8, 17, 24, 31, 40]]
    rng = np.random.default_rng(12)
    z_free = 0.1 * rng.standard_normal(3 * len(nodes))
    z_held = 0.1 * rng.standard_normal(3 * len(nodes))
    out = []
    for problem in (dist, serial):
        problem.loads = ControlLoads(problem.model, problem.solver.constrained_dofs, 0.012)
        problem.reaction_weight = 0.3
        free, held = problem.targets["raise"], problem.targets["shear"]
        free.control_nodes, held.control_nodes = nodes, nodes
        pushed = problem.solver.solve(problem.loads.loads(nodes, problem.force_scale * z_held), rtol=1e-12)
        held.u, held.held = pushed.u, True
        d = problem.model.node_values(pushed.u, nodes) / problem.length_scale + 0.02
        residual, jacobian = problem.material_map(with_forces=True)
        p = 0.2 * np.random.default_rng(4).standard_normal(problem.materials.size)
        x = np.concatenate([z_free, z_held, d, p])
        out.append(_products(residual, jacobian, x, rng, out[0] if out else None))
    assert np.abs(out[1][0][-3 * len(nodes):]).max() > 0         # the reactions are part of it
    _assert_products_agree(*out)


def test_p2_kernel_loads_agree():
    """Kernel loads on a P2 model (their density interpolated in P1): the equilibrium they
    drive, seen on the skin, is the same distributed as on one rank."""
    points, tets, skin, _, _, top = slab()
    sites = top[[8, 17, 24, 31, 40]]
    forces = 0.05 * (np.tile([0.0, 0.0, 1.0], (len(sites), 1))
                     + 0.3 * np.random.default_rng(8).standard_normal((len(sites), 3)))
    out = []
    for comm in (COMM, MPI.COMM_SELF):
        model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4), degree=2, comm=comm)
        solver = QuasiStaticSolver(model, np.flatnonzero(points[:, 2] < 1e-9))
        f = ControlLoads(model, solver.constrained_dofs, 0.008).loads(sites, forces)
        total = model.sum_over_ranks(f.reshape(-1, 3).sum(axis=0))
        u = solver.solve(f, rtol=1e-12).u
        out.append((total, build_sampling_operator(model, skin).positions(u) - skin))
    (total_d, moved_d), (total_s, moved_s) = out
    np.testing.assert_allclose(total_s, forces.sum(axis=0), rtol=1e-12)   # no site reaches the clamp
    assert _rel(total_d, total_s) <= TOLERANCE
    assert np.abs(moved_s).max() > 1e-4
    assert _rel(moved_d, moved_s) <= TOLERANCE
