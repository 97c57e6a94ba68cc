"""The flesh model of either degree (fenics_face.fem.model.FleshModel) on one rank or many:
numbering, constraints from DOLFINx's topology, rest state, the energy's derivatives, the
affine patch test, and that P2 removes P1's volumetric locking.

Every test runs on COMM_WORLD, so the file also runs under ``mpirun -n 2 python -m pytest``
(CI does both): dof arrays are then each rank's owned dofs and the checks are collective.
"""
from __future__ import annotations

import numpy as np
import pytest
from mpi4py import MPI

from box_meshes import BOX_EXTENT, box_boundary_nodes, make_box_mesh
from fenics_face.bench import stability as bs
from fenics_face.fem import compat
from fenics_face.fem.model import FleshModel, Material
from fenics_face.solvers.newton import dot, norm
from fenics_face.solvers.quasi_static import QuasiStaticSolver

DEGREES = (1, 2)
COMM = MPI.COMM_WORLD


def _random_material(num_tets: int, seed: int = 0) -> Material:
    rng = np.random.default_rng(seed)
    E = 6e4 * rng.uniform(0.5, 2.0, num_tets)
    nu = rng.uniform(0.3, 0.45, num_tets)
    return Material(E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu)))


def _global_max(a) -> float:
    return COMM.allreduce(float(np.max(np.abs(a), initial=0.0)), op=MPI.MAX)


@pytest.fixture(scope="module")
def box():
    points, tets = make_box_mesh(cells=(3, 3, 2))
    # shuffle the tets so that input tet order differs from DOLFINx's cell order
    tets = tets[np.random.default_rng(3).permutation(len(tets))]
    return points, tets


def _edges(tets):
    return {tuple(sorted(e)) for t in tets for e in ((t[0], t[1]), (t[0], t[2]), (t[0], t[3]),
                                                     (t[1], t[2]), (t[1], t[3]), (t[2], t[3]))}


@pytest.mark.parametrize("degree", DEGREES)
def test_numbering(box, degree):
    """One block per vertex (P2: and per edge), the vertex blocks where the input points
    are, nodal round trips in input order, and the P1 interpolant exact for affine fields."""
    points, tets = box
    m = FleshModel(points, tets, Material.uniform(len(tets), 6e4, 0.4), degree=degree)
    expected = len(points) + (len(_edges(tets)) if degree == 2 else 0)
    assert COMM.allreduce(m.num_owned_blocks, op=MPI.SUM) == expected
    here = np.flatnonzero(m.node_to_block >= 0)
    xb = compat.block_coordinates(m.V)
    np.testing.assert_allclose(xb[m.node_to_block[here]], points[here], rtol=0, atol=1e-15)
    assert np.array_equal(m.block_to_node[m.node_to_block[here]], here)
    x = np.random.default_rng(1).normal(size=(len(points), 3))
    np.testing.assert_array_equal(m.to_nodal(m.to_dofs(x)), x)
    A = np.array([[1.0, 0.5, -0.3], [0.2, -0.8, 0.4], [0.1, 0.3, 0.6]])
    affine = m.to_dofs(points @ A.T, interpolate=True).reshape(-1, 3)
    np.testing.assert_allclose(affine, xb[: m.num_owned_blocks] @ A.T, rtol=0, atol=1e-15)


@pytest.mark.parametrize("degree", DEGREES)
def test_constraints_hold_the_clamped_vertices_and_the_entities_between_them(box, degree):
    """On a flat clamp the held blocks are exactly those on the clamp plane: its vertices
    and (P2) the edges between two of them; clamping only part of the held nodes holds
    only the edges between the clamped ones."""
    points, tets = box
    m = FleshModel(points, tets, Material.uniform(len(tets), 6e4, 0.4), degree=degree)
    bottom = np.flatnonzero(points[:, 2] < 1e-9)
    solver = QuasiStaticSolver(m, bottom)
    xb = compat.block_coordinates(m.V)
    on_plane = np.flatnonzero(np.abs(xb[:, 2]) < 1e-12)
    np.testing.assert_array_equal(solver.constraints.blocks, on_plane)
    owned = on_plane[on_plane < m.num_owned_blocks]
    owned_dofs = (3 * owned[:, None] + np.arange(3)).ravel()
    np.testing.assert_array_equal(np.sort(solver.constrained_dofs), np.sort(owned_dofs))
    assert np.count_nonzero(~solver.free_mask) == len(solver.constrained_dofs)
    # hold the bottom and one top vertex, clamp the bottom only: the top vertex holds no edge
    top = int(np.flatnonzero(points[:, 2] > BOX_EXTENT[1][2] - 1e-9)[0])
    held = QuasiStaticSolver(m, np.append(bottom, top), clamped_nodes=bottom).constraints
    extra = np.setdiff1d(held.blocks, on_plane)
    np.testing.assert_array_equal(extra, m.node_to_block[[top]][m.node_to_block[[top]] >= 0])


@pytest.mark.parametrize("degree", DEGREES)
def test_rest_state_has_zero_residual(box, degree):
    points, tets = box
    m = FleshModel(points, tets, _random_material(len(tets)), degree=degree)
    m.set_displacement(np.zeros(m.num_dofs))
    assert _global_max(m.internal_force()) == 0.0
    assert m.energy() == 0.0
    res = QuasiStaticSolver(m, box_boundary_nodes(points)).solve(np.zeros(m.num_dofs))
    assert res.iterations == 0 and np.all(res.u == 0.0) and res.converged


@pytest.mark.parametrize("degree", DEGREES)
def test_residual_tangent_and_sensitivities_are_derivatives_of_the_energy(box, degree):
    """Taylor remainders of order two for Pi(u + e v) - Pi(u) - e R.v and R(u + e v) - R(u) -
    e K v, at a deformed state with a random material; R is linear in mu, so
    R(mu + e q) - R(mu) - e dR/dmu q is round-off."""
    points, tets = box
    mat = _random_material(len(tets), seed=4)
    m = FleshModel(points, tets, mat, degree=degree)
    rng = np.random.default_rng(5)
    u = m.to_dofs(3e-4 * rng.normal(size=points.shape), interpolate=True)
    v = m.to_dofs(1e-4 * rng.normal(size=points.shape), interpolate=True)
    m.set_displacement(u)
    e0, r0 = m.energy(), m.internal_force()
    K = m.assemble_tangent()
    x, y = K.createVecs()
    x.getArray()[:] = v
    K.mult(x, y)
    Kv = y.getArray().copy()
    dmu, dlam = m.material_sensitivities()
    assert dmu.shape == dlam.shape == (m.num_dofs, m.num_tets)
    q = 0.3 * mat.mu * rng.normal(size=len(tets))
    dR = dmu @ q
    eps = np.array([1e-1, 5e-2, 2.5e-2])
    rem_e, rem_r, rem_p = [], [], []
    for e in eps:
        m.set_displacement(u + e * v)
        rem_e.append(abs(m.energy() - e0 - e * dot(COMM, r0, v)))
        rem_r.append(norm(COMM, m.internal_force() - r0 - e * Kv))
        m.set_displacement(u)
        m.set_material(Material(mat.mu + e * q, mat.lam))
        rem_p.append(norm(COMM, m.internal_force() - r0 - e * dR))
        m.set_material(mat)
    for rem in (rem_e, rem_r):
        orders = np.log(np.array(rem[:-1]) / np.array(rem[1:])) / np.log(2.0)
        assert np.all(orders > 1.8), (rem, orders)
    # a few hundred eps of |e dR| (summation order of the assembly)
    assert np.all(np.array(rem_p) <= 1e-12 * eps * norm(COMM, dR)), rem_p


def test_p1_field_energy_matches_p1_model_with_per_tet_material(box):
    """A P1 displacement (edge nodes at the mean of their ends) is a P2 field whose gradient
    is constant per tet, so P1 (1 point) and P2 (degree 4) integrate the same energy
    exactly: checks the per-tet DG0 material mapping and the vertex/edge numbering."""
    points, tets = box
    mat = _random_material(len(tets), seed=5)
    u = 1e-4 * np.random.default_rng(2).normal(size=points.shape)
    p1, p2 = FleshModel(points, tets, mat), FleshModel(points, tets, mat, degree=2)
    p1.set_displacement(p1.to_dofs(u))
    p2.set_displacement(p2.to_dofs(u, interpolate=True))
    assert p2.energy() == pytest.approx(p1.energy(), rel=1e-12)
    # a wrong material mapping would change it: the same u with the material reversed
    p2.set_material(Material(mat.mu[::-1].copy(), mat.lam[::-1].copy()))
    assert abs(p2.energy() / p1.energy() - 1.0) > 1e-3


@pytest.mark.parametrize("degree", DEGREES)
def test_affine_patch_test_nonlinear(box, degree):
    """Homogeneous material, affine displacement prescribed on the boundary vertices (and,
    through them, on the boundary edges): the nonlinear solution is that affine field at
    every node, vertex and edge."""
    points, tets = box
    m = FleshModel(points, tets, Material.uniform(len(tets), 6e4, 0.45), degree=degree)
    A = 2e-2 * np.array([[1.0, 0.5, -0.3], [0.2, -0.8, 0.4], [0.1, 0.3, 0.6]])
    boundary = box_boundary_nodes(points)
    assert len(boundary) < len(points)         # there are free vertices
    res = QuasiStaticSolver(m, boundary).solve(None, prescribed=m.to_dofs(points @ A.T))
    # the affine field is not the start (rest), so Newton must step; quadratic convergence
    # from rest on this small strain takes a handful of steps
    assert 1 <= res.iterations <= 6
    exact = compat.block_coordinates(m.V)[: m.num_owned_blocks] @ A.T
    scale = np.abs(points @ A.T).max()
    assert _global_max(res.u.reshape(-1, 3) - exact) < 1e-10 * scale


def test_p2_removes_most_of_the_locking_at_nu_049():
    """nu = 0.49 cantilever (bench.stability's), 2 and 4 elements through the thickness.
    Reference: P2 linear elasticity (scikit-fem). P1 is 85 % / 68 % too stiff; the nonlinear
    P2 solution on the coarse mesh is 4.5 % off (P2 still converges in h), and against a
    P2 linear solution on the same mesh it differs only by the geometric nonlinearity
    (measured 1.6e-4)."""
    import skfem  # noqa: F401  (a test extra: without the reference the test fails, it does not skip)
    nu = 0.49
    points, tets, fixed, tip = bs._cantilever(2)
    f = bs.traction_forces(points, tip, bs.CANTILEVER_LOAD_N)
    p2 = FleshModel(points, tets, Material.uniform(len(tets), bs.FLESH_E, nu), degree=2)
    solver = QuasiStaticSolver(p2, fixed)
    res = solver.solve(p2.to_dofs(f))
    # Newton converged in a few steps to the relative tolerance
    assert res.iterations <= 6
    assert res.residual_history[-1] <= 1e-10 * np.linalg.norm(f) * 10
    # the clamp: the vertices and the edges between them (all on the plane x = 0) are
    # exactly zero, every other node (edges with a free end among them) is not
    xb = compat.block_coordinates(p2.V)[: p2.num_owned_blocks]
    u = res.u.reshape(-1, 3)
    clamp = np.abs(xb[:, 0]) < 1e-12
    held = COMM.allreduce(int(clamp.sum()), op=MPI.SUM)
    assert held > 2 * len(fixed)                                 # more edges than vertices held
    assert np.all(u[clamp] == 0.0) and np.all(np.linalg.norm(u[~clamp], axis=1) > 0.0)

    tip_p2 = bs._tip_mean(p2, points, tip, res.u)
    lin_same_mesh = bs.p2_cantilever_tip(2, nu)
    lin_ref = bs.p2_cantilever_tip(4, nu)
    assert abs(tip_p2 / lin_same_mesh - 1.0) < 2e-3

    def p1_tip(n):
        pts, tt, fx, tp = bs._cantilever(n)
        model = FleshModel(pts, tt, Material.uniform(len(tt), bs.FLESH_E, nu))
        row, u = bs._solve_row("p1", model, fx, bs.traction_forces(pts, tp, bs.CANTILEVER_LOAD_N))
        assert row.converged
        return bs.face_mean(pts, tp, u)[2]

    err_p2 = abs(tip_p2 / lin_ref - 1.0)
    err_p1 = abs(p1_tip(2) / lin_ref - 1.0)
    err_p1_fine = abs(p1_tip(4) / lin_ref - 1.0)
    assert err_p1 > 0.5 and err_p1_fine > 0.3          # P1 locks, refined or not
    print(f"tip error vs P2 linear h/2: P1 h {err_p1:.3f}, P1 h/2 {err_p1_fine:.3f}, P2 h {err_p2:.4f}")
    assert err_p2 < 0.08
    assert err_p2 < err_p1 / 10 and err_p2 < err_p1_fine / 5
