"""P2 displacement for forward solves (fenics_face.higher_order): numbering, constraints,
rest state, affine patch test, and that it removes P1's volumetric locking."""
from __future__ import annotations

import numpy as np
import pytest

from fenics_face import bench_stability as bs
from fenics_face.higher_order import P2FleshModel
from fenics_face.model import FleshModel, Material

from conftest import box_boundary_nodes, make_box_mesh


def _random_material(num_tets: int, seed: int = 0) -> Material:
    rng = np.random.default_rng(seed)
    E = 6e4 * rng.uniform(0.5, 2.0, num_tets)
    nu = rng.uniform(0.3, 0.45, num_tets)
    return Material(E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu)))


@pytest.fixture(scope="module")
def box():
    points, tets = make_box_mesh(cells=(3, 3, 2))
    # shuffle the tets so that input tet order differs from DOLFINx's cell order
    tets = tets[np.random.default_rng(3).permutation(len(tets))]
    return points, tets


def test_numbering_vertices_and_edges(box):
    points, tets = box
    m = P2FleshModel(points, tets, Material.uniform(len(tets), 6e4, 0.4))
    # every vertex and every edge has its own block, and they cover the whole space
    edges = {tuple(sorted(e)) for t in tets for e in ((t[0], t[1]), (t[0], t[2]), (t[0], t[3]),
                                                      (t[1], t[2]), (t[1], t[3]), (t[2], t[3]))}
    assert len(m.edges) == len(edges)
    blocks = np.concatenate([m.node_to_block, m.edge_to_block])
    assert sorted(blocks) == list(range(m.num_blocks))
    # to_dofs / to_nodal round trip in input node order
    x = np.random.default_rng(1).normal(size=(len(points), 3))
    assert np.array_equal(m.to_nodal(m.to_dofs(x)), x)
    assert np.allclose(m.to_edges(m.to_dofs(x, interpolate_edges=True)),
                       0.5 * (x[m.edges[:, 0]] + x[m.edges[:, 1]]))


def test_rest_state_has_zero_residual(box):
    points, tets = box
    m = P2FleshModel(points, tets, _random_material(len(tets)))
    m.set_displacement(np.zeros(m.num_dofs))
    assert np.max(np.abs(m.internal_force())) == 0.0
    assert m.energy() == 0.0
    res = m.solve(np.zeros((len(points), 3)), box_boundary_nodes(points))
    assert res.iterations == 0 and np.all(res.u == 0.0) and np.all(res.u_edges == 0.0)


def test_p1_field_energy_matches_p1_model_with_per_tet_material(box):
    """A P1 displacement (edge nodes at the mean of their ends) is a P2 field whose gradient
    is constant per tet, so P1 (1 point) and P2 (degree 4) integrate the same energy
    exactly: checks the per-tet DG0 material mapping and the edge numbering."""
    points, tets = box
    mat = _random_material(len(tets), seed=5)
    u = 1e-4 * np.random.default_rng(2).normal(size=points.shape)
    p1, p2 = FleshModel(points, tets, mat), P2FleshModel(points, tets, mat)
    p1.set_displacement(p1.to_dofs(u))
    p2.set_displacement(p2.to_dofs(u, interpolate_edges=True))
    assert p2.energy() == pytest.approx(p1.energy(), rel=1e-12)
    # a wrong material mapping would change it: the same u with the material reversed
    p2.set_material(Material(mat.mu[::-1].copy(), mat.lam[::-1].copy()))
    assert abs(p2.energy() / p1.energy() - 1.0) > 1e-3


def test_affine_patch_test_nonlinear(box):
    """Homogeneous material, affine displacement prescribed on the boundary vertices (and,
    through them, on the boundary edges): the nonlinear P2 solution is that affine field at
    every interior vertex and edge node."""
    points, tets = box
    m = P2FleshModel(points, tets, Material.uniform(len(tets), 6e4, 0.45))
    A = 2e-2 * np.array([[1.0, 0.5, -0.3], [0.2, -0.8, 0.4], [0.1, 0.3, 0.6]])
    u_exact = points @ A.T
    boundary = box_boundary_nodes(points)
    res = m.solve(None, boundary, prescribed_nodal=u_exact)
    # the affine field is not the start (rest), so Newton must step; quadratic convergence
    # from rest on this small strain takes a handful of steps
    assert 1 <= res.iterations <= 6
    scale = np.abs(u_exact).max()
    assert np.abs(res.u - u_exact).max() < 1e-10 * scale
    edge_exact = 0.5 * (u_exact[m.edges[:, 0]] + u_exact[m.edges[:, 1]])
    assert np.abs(res.u_edges - edge_exact).max() < 1e-10 * scale
    assert len(box_boundary_nodes(points)) < len(points)         # there are free vertices


def test_p2_removes_most_of_the_locking_at_nu_049():
    """nu = 0.49 cantilever (bench_stability's), 2 and 4 elements through the thickness.
    Reference: P2 linear elasticity (scikit-fem). P1 is 85 % / 68 % too stiff; the nonlinear
    P2 solution on the coarse mesh is 4.5 % off (P2 still converges in h), and against a
    P2 linear solution on the same mesh it differs only by the geometric nonlinearity
    (measured 1.6e-4)."""
    pytest.importorskip("skfem")
    nu = 0.49
    points, tets, fixed, tip = bs._cantilever(2)
    f = bs.traction_forces(points, tip, bs.CANTILEVER_LOAD_N)
    p2 = P2FleshModel(points, tets, Material.uniform(len(tets), bs.FLESH_E, nu))
    res = p2.solve(f, fixed)
    # Newton converged in a few steps to the relative tolerance
    assert res.iterations <= 6
    assert res.residual_history[-1] <= 1e-10 * np.linalg.norm(f) * 10
    # the clamp: vertices and the edges between them are exactly zero, edges with a free end are not
    clamp_edges = p2.edges_between(fixed)
    assert len(clamp_edges) > len(fixed)
    assert np.all(res.u[fixed] == 0.0) and np.all(res.u_edges[clamp_edges] == 0.0)
    one_end = np.isin(p2.edges[:, 0], fixed) ^ np.isin(p2.edges[:, 1], fixed)
    assert np.all(np.linalg.norm(res.u_edges[one_end], axis=1) > 0.0)

    tip_p2 = bs._p2_tip_mean(p2, points, tip, res.u_edges)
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


def test_cli_solve_degree_2(tmp_path, capsys):
    """`fenics-face solve MESH --degree 2` runs the P2 model and writes vertex displacements
    that are much larger than P1's at nu = 0.49 (less locking)."""
    import meshio

    from fenics_face import cli

    points, tets, fixed, tip = bs._cantilever(2)
    mesh = tmp_path / "cantilever.vtu"
    meshio.write(mesh, meshio.Mesh(points, [("tetra", tets)]))
    tips = {}
    for degree in (1, 2):
        out = tmp_path / f"u{degree}.vtu"
        argv = ["solve", str(mesh), "--fix-below", "x", "0.0", "--force", "0.1", "0.0125", "0.0125",
                "0", "0", "-0.01", "--poisson-ratio", "0.49", "--degree", str(degree), "--out", str(out)]
        assert cli.main(argv) == 0
        u = meshio.read(out).point_data["displacement_m"]
        assert np.all(u[fixed] == 0.0)
        tips[degree] = np.abs(u[:, 2]).max()
    assert tips[2] > 3 * tips[1]
    assert "converged" in capsys.readouterr().out
