"""The flesh mesh on the analytic shell: speed, geometry, quality, node classes, errors, XDMF."""
import time

import numpy as np
import pytest

from fenics_face.analytic_scene import analytic_target, shell_patch
from fenics_face.errors import InputError
from fenics_face.flesh_mesh import (build_flesh_mesh, classify_nodes, distance_outside, moving_vertices,
                                    optimized_tets, self_intersections, tet_quality, tet_volumes, write_xdmf)

R, T, H = 0.08, 0.01, 0.01  # shell radius, flesh thickness, mesh size (m)


@pytest.fixture(scope="module")
def shell():
    v, t = shell_patch(radius=R)
    t0 = time.perf_counter()
    mesh = build_flesh_mesh(v, t, thickness=T, mesh_size=H, source="shell")
    return v, t, mesh, time.perf_counter() - t0


def test_shell_patch_and_target():
    v, t = shell_patch(radius=R, half_angle_deg=35, n=12)
    assert 200 <= len(v) <= 600
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), R, rtol=1e-12)
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    assert np.all(np.einsum("ij,ij->i", fn, v[t].mean(axis=1)) > 0)  # outward
    tgt = analytic_target(v, amplitude=0.003)
    d = np.linalg.norm(tgt - v, axis=1)
    assert d.max() == pytest.approx(0.003)
    rim = np.linalg.norm(v[:, :2], axis=1) >= np.linalg.norm(v[:, :2], axis=1).max() - 1e-12
    assert np.all(d[rim] < 1e-12)


def test_shell_meshes_quickly_with_few_tets(shell):
    v, t, mesh, seconds = shell
    assert seconds < 5.0
    assert 100 <= len(mesh.tets) <= 5000
    assert mesh.points.shape[1] == 3 and mesh.tets.dtype == np.int64
    assert len(np.unique(mesh.tets)) == len(mesh.points)  # no unused nodes


def test_mesh_size_scales_the_mesh(shell):
    v, t, coarse, _ = shell
    fine = build_flesh_mesh(v, t, thickness=T, mesh_size=0.7 * H)
    assert len(fine.tets) > 1.8 * len(coarse.tets)


def test_quality_no_inverted_tets(shell):
    _, _, mesh, _ = shell
    vol = tet_volumes(mesh.points, mesh.tets)
    assert np.all(vol > 0)  # positively oriented, none degenerate
    q = tet_quality(mesh.points, mesh.tets)
    assert q["num_inverted"] == 0 and mesh.quality["num_inverted"] == 0
    # A smooth shell meshed by gmsh's Delaunay + optimizer: well-shaped tets; 10 deg leaves
    # margin over the ~20 deg seen, and catches slivers (which go to ~0 deg).
    assert q["min_dihedral_deg"] > 10.0
    assert q["min_radius_ratio"] > 0.1
    assert mesh.quality["min_volume_m3"] == pytest.approx(vol.min())
    # volume of the layer: spherical shell sector between R - T and R
    cap = 2 * np.pi * (1 - np.cos(np.radians(35)))
    assert vol.sum() == pytest.approx(cap * (R ** 3 - (R - T) ** 3) / 3, rel=0.05)


def test_quality_detects_an_inverted_tet():
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    assert tet_quality(p, np.array([[0, 1, 2, 3]]))["num_inverted"] == 0
    assert tet_quality(p, np.array([[0, 2, 1, 3]]))["num_inverted"] == 1
    assert tet_quality(p, np.array([[0, 1, 2, 3]]))["min_dihedral_deg"] == pytest.approx(
        np.degrees(np.arccos(1 / np.sqrt(3))))


def test_skin_lies_in_the_tets_and_skull_is_the_inner_layer(shell):
    v, _, mesh, _ = shell
    assert distance_outside(mesh.points, mesh.tets, v).max() < 1e-3
    r = np.linalg.norm(mesh.points, axis=1)
    # skull nodes lie on the inner sphere (R - T, up to the envelope's chordal error) ...
    assert np.all(np.abs(r[mesh.skull_nodes] - (R - T)) < 5e-4)
    # ... and they are exactly the layer of nodes closest to the skull
    assert np.array_equal(mesh.skull_nodes, r < R - T + 5e-4)
    assert np.all(np.abs(r[mesh.skin_side_nodes] - R) < 5e-4)


def test_distance_outside_measures_outside_points(shell):
    _, _, mesh, _ = shell
    q = np.array([[0, 0, R - T / 2], [0, 0, R + 0.003], [0, 0, R - T - 0.002]])
    d = distance_outside(mesh.points, mesh.tets, q)
    assert d[0] == 0.0
    assert d[1] == pytest.approx(0.003, abs=2e-4)
    assert d[2] == pytest.approx(0.002, abs=2e-4)


def test_node_classes_default(shell):
    _, _, mesh, _ = shell
    c = classify_nodes(mesh)
    assert np.array_equal(c["fixed"], mesh.skull_nodes)
    assert np.array_equal(c["control_candidates"], ~mesh.skull_nodes)
    assert not c["free"].any()
    total = c["fixed"].astype(int) + c["control_candidates"] + c["free"]
    assert np.all(total == 1)  # disjoint and covering


def test_node_classes_skin_side_rule(shell):
    v, _, mesh, _ = shell
    c = classify_nodes(mesh, control="skin_side", control_distance=0.004, skin_vertices=v)
    assert np.array_equal(c["fixed"], mesh.skull_nodes)
    total = c["fixed"].astype(int) + c["control_candidates"] + c["free"]
    assert np.all(total == 1)
    assert c["free"].any() and c["control_candidates"].any()
    r = np.linalg.norm(mesh.points, axis=1)
    assert np.all(r[c["control_candidates"]] > R - 0.0045)
    with pytest.raises(InputError, match="control distance"):
        classify_nodes(mesh, control="skin_side")
    with pytest.raises(InputError, match="unknown control rule"):
        classify_nodes(mesh, control="everything")


def test_optimized_tets(shell):
    v, _, mesh, _ = shell
    moving = moving_vertices(v, {"bump": analytic_target(v)}, 1e-4)
    assert 0 < moving.sum() < len(v)  # the rim does not move
    none = optimized_tets(mesh, v, np.zeros(len(v), bool), 0.05)
    near = optimized_tets(mesh, v, moving, 0.004)
    far = optimized_tets(mesh, v, moving, 0.02)
    everything = optimized_tets(mesh, v, np.ones(len(v), bool), 1.0)
    assert not none.any() and everything.all()
    assert 0 < near.sum() < far.sum() and np.all(far[near])
    cent = mesh.points[mesh.tets].mean(axis=1)
    d = np.min(np.linalg.norm(cent[:, None] - v[moving][None], axis=2), axis=1)
    assert np.array_equal(near, d <= 0.004)


def test_write_xdmf(tmp_path, shell):
    import meshio

    _, _, mesh, _ = shell
    c = classify_nodes(mesh)
    opt = np.arange(len(mesh.tets)) % 2 == 0
    write_xdmf(tmp_path / "m.xdmf", mesh, c, opt)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["m.h5", "m.xdmf"]
    m = meshio.read(tmp_path / "m.xdmf")
    np.testing.assert_array_equal(m.point_data["fixed"], c["fixed"].astype(int))
    np.testing.assert_array_equal(m.cell_data["optimized"][0], opt.astype(int))


def test_write_xdmf_failure_leaves_nothing(tmp_path, shell):
    _, _, mesh, _ = shell
    c = classify_nodes(mesh)
    with pytest.raises(Exception):
        write_xdmf(tmp_path / "m.xdmf", mesh, c, np.zeros(3))  # wrong number of cell values
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match=".xdmf"):
        write_xdmf(tmp_path / "m.vtk", mesh, c, np.zeros(len(mesh.tets)))
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- errors


def _err(v, t, **kw):
    with pytest.raises(InputError) as ei:
        build_flesh_mesh(v, t, source="patch.npz", **kw)
    assert ei.value.source == "patch.npz"
    return ei.value.problem


def test_empty_patch():
    assert "empty" in _err(np.zeros((0, 3)), np.zeros((0, 3), int))
    assert "no triangles" in _err(np.eye(3), np.zeros((0, 3), int))


def test_non_manifold_patch():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1.0]])
    t = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # edge 0-1 in three triangles
    assert "non-manifold" in _err(v, t)


def test_inconsistent_orientation():
    v, t = shell_patch(n=4)
    t = t.copy()
    t[0] = t[0][[0, 2, 1]]
    assert "not consistently oriented" in _err(v, t)


def test_nan_vertices():
    v, t = shell_patch(n=4)
    v = v.copy()
    v[3, 1] = np.nan
    assert "NaN" in _err(v, t)


def test_thickness_that_folds_the_offset_surface():
    v, t = shell_patch(radius=R, n=6)
    problem = _err(v, t, thickness=0.95 * R, mesh_size=H)
    assert "thickness 76.0 mm folds the offset (skull) surface" in problem


@pytest.mark.parametrize("kw, text", [
    (dict(thickness=0.0), "thickness must be a positive length"),
    (dict(thickness=-0.01), "thickness must be a positive length"),
    (dict(mesh_size=0.0), "mesh_size must be a positive length"),
    (dict(mesh_size=float("nan")), "mesh_size must be a positive length"),
    (dict(mesh_size=0.2), "too large for the skin patch"),
])
def test_bad_sizes(kw, text):
    v, t = shell_patch(n=4)
    assert text in _err(v, t, **kw)


def test_skull_surface_not_supported_yet():
    v, t = shell_patch(n=4)
    assert "not supported yet" in _err(v, t, skull=(v, t))


def test_self_intersection_detector():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, -0.5], [0.3, 0.2, 0.5], [0.2, 0.3, 0.5]])
    tris = np.array([[0, 1, 2], [3, 4, 5]])
    assert len(self_intersections(pts, tris)) == 1
    pts[3:, 2] += 1.0  # lift the second triangle clear of the first
    assert len(self_intersections(pts, tris)) == 0
