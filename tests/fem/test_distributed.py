"""The model distributed over COMM_WORLD against the same model on one rank (COMM_SELF).

CI runs this file under ``mpirun -n 2 python -m pytest`` (and serially, where the two
sides are the same code on one rank). The problem: a 4 x 4 x 2 cm slab in shuffled node
and tet order, heterogeneous material, clamped bottom, a sheared and pressed top (Newton
takes several steps); skin points inside, on the top face, at mesh nodes and just above
the top (extrapolated). For P1 and P2 it compares the forward solve, the energy, the skin
sampling, the material sensitivities dR/dmu . d, dR/dlam . d and their transposes, and
solves with the kept factorization (du/dmu . d = -K^-1 dR/dmu . d). Both sides take the
same Newton path with the same forms, so they agree to round-off (1e-16 to 1e-15 on two
ranks); 1e-10 relative leaves room for the conditioning of the tangent without hiding a
numbering error (which gives O(1)).
"""
from __future__ import annotations

import numpy as np
import pytest
from mpi4py import MPI
from scipy.spatial import cKDTree

from box_meshes import shuffled_box_mesh
from fenics_face.errors import InputError
from fenics_face.fem import compat
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.forms import lame_from_youngs
from fenics_face.solvers.quasi_static import QuasiStaticSolver

COMM = MPI.COMM_WORLD
TOLERANCE = 1e-10
EXTENT = ((0.0, 0.0, 0.0), (0.04, 0.04, 0.02))


def slab_problem(cells=(6, 6, 4), num_skin: int = 150, seed: int = 7) -> dict:
    rng = np.random.default_rng(seed)
    points, tets = shuffled_box_mesh(EXTENT, cells, rng)
    E = 6.0e4 * rng.uniform(0.7, 1.3, len(tets))
    mu, lam = (np.array(a) for a in zip(*(lame_from_youngs(e, 0.4) for e in E)))
    z = points[:, 2]
    top = np.flatnonzero(z > EXTENT[1][2] - 1e-9)
    forces = np.zeros_like(points)
    x = points[top, 0] / EXTENT[1][0]
    forces[top] = np.column_stack([1.5 * x, 0.8 * np.ones_like(x), -1.0 - x]) * (4.0 / len(top))
    lo, hi = np.asarray(EXTENT[0]), np.asarray(EXTENT[1])
    k = num_skin // 15
    inside = lo + (hi - lo) * rng.uniform(0.02, 0.98, (num_skin - 3 * k, 3))
    face = np.column_stack([lo[:2] + (hi - lo)[:2] * rng.uniform(0.05, 0.95, (k, 2)), np.full(k, hi[2])])
    at_nodes = points[rng.choice(len(points), k, replace=False)]
    above = np.column_stack([lo[:2] + (hi - lo)[:2] * rng.uniform(0.05, 0.95, (k, 2)), np.full(k, hi[2] + 2e-4)])
    return dict(points=points, tets=tets, material=Material(mu, lam), fixed=np.flatnonzero(z < 1e-9),
                forces=forces, skin=np.concatenate([inside, face, at_nodes, above]),
                direction=rng.standard_normal(len(tets)) * mu)


def _forward(prob, degree, comm):
    model = FleshModel(prob["points"], prob["tets"], prob["material"], degree=degree, comm=comm)
    solver = QuasiStaticSolver(model, prob["fixed"])
    result = solver.solve(model.to_dofs(prob["forces"]))
    sampler = build_sampling_operator(model, prob["skin"])
    return model, solver, result, sampler


@pytest.fixture(scope="module", params=[1, 2], ids=["P1", "P2"])
def pair(request):
    prob = slab_problem()
    return prob, _forward(prob, request.param, COMM), _forward(prob, request.param, MPI.COMM_SELF)


def _same_blocks(dist, serial) -> np.ndarray:
    """The serial block of each block the distributed model's rank owns (matched by the
    coordinates of their nodes: vertex or edge midpoint)."""
    xs = compat.block_coordinates(serial.V)
    xd = compat.block_coordinates(dist.V)[: dist.num_owned_blocks]
    distance, index = cKDTree(xs).query(xd)
    assert distance.max(initial=0.0) < 1e-12
    return index


def _serial_dofs(dist, serial, serial_array) -> np.ndarray:
    """A serial dof array restricted to the distributed rank's owned dofs, in their order."""
    return np.asarray(serial_array).reshape(-1, 3)[_same_blocks(dist, serial)].reshape(-1)


def _rel(a, b) -> float:
    """max |a - b| / max |b| over all ranks."""
    diff = COMM.allreduce(float(np.max(np.abs(np.asarray(a) - np.asarray(b)), initial=0.0)), op=MPI.MAX)
    size = COMM.allreduce(float(np.max(np.abs(b), initial=0.0)), op=MPI.MAX)
    return diff / max(size, 1e-300)


def test_the_mesh_is_split_when_run_on_several_ranks(pair):
    _, (model, _, _, sampler), _ = pair
    counts = COMM.allgather((model.num_owned_blocks, compat.num_owned_cells(model.mesh), sampler.matrix.nnz))
    assert all(n > 0 and c > 0 and s > 0 for n, c, s in counts), counts
    # each skin vertex's weights, spread over the ranks' dof columns, sum to one
    sums = model.sum_over_ranks(np.asarray(sampler.matrix[0::3].sum(axis=1)).ravel())
    np.testing.assert_allclose(sums, 1.0, rtol=0, atol=1e-12)


def test_forward_solve_agrees(pair):
    prob, (dist, solver, res_d, _), (serial, _, res_s, _) = pair
    assert res_d.iterations == res_s.iterations >= 3              # nonlinear, the same path
    assert np.all(res_d.u[solver.constrained_dofs] == 0.0)
    assert np.all(dist.to_nodal(res_d.u)[prob["fixed"]] == 0.0)
    assert np.abs(res_s.u).max() > 1e-4
    assert _rel(res_d.u, _serial_dofs(dist, serial, res_s.u)) <= TOLERANCE
    assert _rel(dist.to_nodal(res_d.u), serial.to_nodal(res_s.u)) <= TOLERANCE
    dist.set_displacement(res_d.u)
    serial.set_displacement(res_s.u)
    assert abs(dist.energy() / serial.energy() - 1.0) <= TOLERANCE


def test_skin_sampling_agrees(pair):
    prob, (_, _, res_d, s_d), (_, _, res_s, s_s) = pair
    X = prob["skin"]
    assert s_d.max_outside_distance == pytest.approx(s_s.max_outside_distance, rel=1e-12)
    assert s_s.max_outside_distance > 1e-4                          # some points extrapolated
    positions = s_d.positions(res_d.u)
    assert _rel(positions - X, s_s.positions(res_s.u) - X) <= TOLERANCE
    np.testing.assert_array_equal(s_d.rest_positions, X)
    # B^T of a skin vector: this rank's part of the dof array, without communication
    w = np.sin(100.0 * np.arange(3 * len(X)))
    assert _rel(s_d.matrix.T @ w, _serial_dofs(s_d.model, s_s.model, s_s.matrix.T @ w)) <= TOLERANCE


@pytest.mark.parametrize("which", [0, 1], ids=["mu", "lambda"])
def test_material_sensitivities_agree(pair, which):
    prob, (dist, _, res_d, _), (serial, _, res_s, _) = pair
    dist.set_displacement(res_d.u)
    serial.set_displacement(res_s.u)
    G_d, G_s = dist.material_sensitivities()[which], serial.material_sensitivities()[which]
    d = prob["direction"]
    assert _rel(G_d @ d, _serial_dofs(dist, serial, G_s @ d)) <= TOLERANCE
    w_s = np.sin(100.0 * np.arange(serial.num_dofs))                  # weights on the serial dofs
    transpose = COMM.allreduce(G_d.T @ _serial_dofs(dist, serial, w_s), op=MPI.SUM)
    assert _rel(transpose, G_s.T @ w_s) <= TOLERANCE


def test_solves_with_the_kept_factorization_agree(pair):
    prob, (dist, solver_d, res_d, _), (serial, solver_s, res_s, _) = pair
    responses = []
    for model, solver, res in ((dist, solver_d, res_d), (serial, solver_s, res_s)):
        model.set_displacement(res.u)
        rhs = model.material_sensitivities()[0] @ prob["direction"]
        rhs[solver.constrained_dofs] = 0.0
        fact = res.factorization()
        columns = np.column_stack([rhs, model.to_dofs(prob["forces"])])
        columns[solver.constrained_dofs] = 0.0
        responses.append((-fact.solve(rhs), fact.solve_many(columns)))
    (du_d, many_d), (du_s, many_s) = responses
    assert _rel(du_d, _serial_dofs(dist, serial, du_s)) <= TOLERANCE
    for k in range(2):
        assert _rel(many_d[:, k], _serial_dofs(dist, serial, many_s[:, k])) <= TOLERANCE
    assert np.all(du_d[solver_d.constrained_dofs] == 0.0)


def test_input_errors_are_raised_on_every_rank(pair):
    prob, (dist, solver, _, _), _ = pair
    with pytest.raises(InputError, match="outside the tet mesh"):
        build_sampling_operator(dist, np.array([[1.0, 1.0, 1.0]]))
    with pytest.raises(InputError, match="one value per tet"):
        dist.set_material(Material(prob["material"].mu[:3], prob["material"].lam))
    bad = np.zeros(dist.num_dofs)
    if COMM.rank == COMM.size - 1:
        bad[:] = np.nan                       # one rank's part only: every rank must refuse it
    with pytest.raises(InputError, match="NaN"):
        solver.solve(bad)


def test_cli_solve_runs_distributed(tmp_path_factory):
    """`fenics-face solve` on every rank: rank 0 writes the vertex displacements, which are
    the one-rank solution's."""
    import meshio

    from fenics_face.cli import main

    prob = slab_problem()
    folder = COMM.bcast(str(tmp_path_factory.mktemp("solve")) if COMM.rank == 0 else None)
    mesh, out = f"{folder}/slab.vtu", f"{folder}/u.vtu"
    if COMM.rank == 0:
        meshio.write(mesh, meshio.Mesh(prob["points"], [("tetra", prob["tets"])]))
    COMM.Barrier()
    top_centre = [0.02, 0.02, EXTENT[1][2]]
    force = [0.3, 0.2, -1.0]
    assert main(["solve", mesh, "--fix-below", "z", "0.0", "--force", *map(str, top_centre + force),
                 "--degree", "2", "--out", out]) == 0
    COMM.Barrier()
    u = meshio.read(out).point_data["displacement_m"]
    model = FleshModel(prob["points"], prob["tets"], Material.uniform(len(prob["tets"]), 6e4, 0.4),
                       degree=2, comm=MPI.COMM_SELF)
    forces = np.zeros_like(prob["points"])
    forces[np.argmin(np.linalg.norm(prob["points"] - top_centre, axis=1))] = force
    res = QuasiStaticSolver(model, prob["fixed"]).solve(model.to_dofs(forces))
    expected = model.to_nodal(res.u)
    assert np.abs(expected).max() > 1e-4
    assert np.abs(u - expected).max() <= TOLERANCE * np.abs(expected).max()
