"""The flesh mesh on the analytic shell: speed, geometry, quality, node classes, errors, XDMF."""
import time

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.scene.analytic_scene import analytic_target, shell_patch
from fenics_face.scene.flesh_mesh import (
    build_flesh_mesh,
    classify_nodes,
    distance_outside,
    moving_vertices,
    optimized_tets,
    self_intersections,
    tet_quality,
    tet_volumes,
    write_xdmf,
)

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
    assert seconds < 10.0   # on a shared 2-core machine; about 3 s when it is quiet
    assert 100 <= len(mesh.tets) <= 5000
    assert mesh.points.shape[1] == 3 and mesh.tets.dtype == np.int64
    assert len(np.unique(mesh.tets)) == len(mesh.points)  # no unused nodes


def test_mesh_size_scales_the_mesh(shell):
    v, t, coarse, _ = shell
    fine = build_flesh_mesh(v, t, thickness=T, mesh_size=0.7 * H)
    assert len(fine.tets) > 1.8 * len(coarse.tets)


def exact_distance(points, v, t):
    """Distance (m) from each point to the triangle surface (v, t), by brute force over all triangles."""
    from fenics_face.fem.tet_geometry import closest_point_on_triangles

    best = np.full(len(points), np.inf)
    for tri in t:
        a, b, c = (np.broadcast_to(v[k], points.shape) for k in tri)
        q = closest_point_on_triangles(points, a, b, c)
        best = np.minimum(best, np.linalg.norm(points - q, axis=1))
    return best


def boundary_nodes(mesh):
    from fenics_face.scene.flesh_mesh import boundary_faces

    on = np.zeros(len(mesh.points), dtype=bool)
    on[boundary_faces(mesh.tets).ravel()] = True
    return on


def chordal_error(v, t, radius):
    """Largest gap (m) between a triangulated sphere and the sphere: e^2 / (8 R) for the longest edge e."""
    e = np.concatenate([v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 1]], v[t[:, 0]] - v[t[:, 2]]])
    return float(np.linalg.norm(e, axis=1).max()) ** 2 / (8.0 * radius)


def test_quality_no_inverted_tets(shell):
    v, _, mesh, _ = shell
    vol = tet_volumes(mesh.points, mesh.tets)
    assert np.all(vol > 0)  # positively oriented, none degenerate
    q = tet_quality(mesh.points, mesh.tets)
    assert q["num_inverted"] == 0 and mesh.quality["num_inverted"] == 0
    # the quality bars of every shipped scene
    assert q["min_dihedral_deg"] >= 5.0 and q["min_radius_ratio"] >= 0.1 and q["meets_quality_bars"]
    assert mesh.quality["min_volume_m3"] == pytest.approx(vol.min())
    hist = mesh.quality["histogram"]
    assert sum(hist["min_dihedral_deg"]["counts"]) == sum(hist["radius_ratio"]["counts"]) == len(mesh.tets)
    assert hist["min_dihedral_deg"]["counts"][0] == 0 and hist["radius_ratio"]["counts"][0] == 0
    # volume of the layer: points behind the cap (or within the skin margin in front of it) no
    # farther than T from it, and beyond the rim only within the rim margin of the rim wall
    # (fenics_face.scene.flesh_region), integrated over the meridian half-plane (weight 2 pi rho)
    m_rim, m_skin = 0.5 * H, 0.5 * mesh.settings["grid_spacing_m"]
    alpha, step = np.radians(35.0), 5e-5
    rho, z = np.meshgrid(np.arange(step / 2, R + H, step), np.arange(0.0, R + H, step), indexing="ij")
    r, theta = np.hypot(rho, z), np.arctan2(rho, z)
    on_cap = theta <= alpha
    rim = np.array([R * np.sin(alpha), R * np.cos(alpha)])        # the rim circle, in the half-plane
    rel = np.stack([rho - rim[0], z - rim[1]], axis=-1)
    n_rim = rim / R                                                 # the cap's normal at the rim
    along = rel @ n_rim
    lateral = np.abs(rel @ np.array([n_rim[1], -n_rim[0]]))
    d = np.where(on_cap, np.abs(r - R), np.hypot(along, lateral))
    behind = np.where(on_cap, r < R, along < 0)
    inside = (behind | (d <= m_skin)) & (d <= T) & (on_cap | (lateral <= m_rim))
    region = float(np.sum(2 * np.pi * rho[inside]) * step * step)
    sector = 2 * np.pi * (1 - np.cos(alpha)) * (R ** 3 - (R - T) ** 3) / 3
    # the tets hold at least the shell sector under the skin; the margins, narrower than a tet,
    # are followed only in part (the tet faces cut the region's rim edges); and the tets' outer
    # faces, chords of ~H on radius R, bulge out of it by no more than their chordal error
    chord = H ** 2 / (8 * R)
    assert sector <= vol.sum() <= region + 2 * np.pi * (1 - np.cos(alpha)) * R ** 2 * chord


def test_quality_detects_an_inverted_tet():
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    assert tet_quality(p, np.array([[0, 1, 2, 3]]))["num_inverted"] == 0
    assert tet_quality(p, np.array([[0, 2, 1, 3]]))["num_inverted"] == 1
    assert tet_quality(p, np.array([[0, 1, 2, 3]]))["min_dihedral_deg"] == pytest.approx(
        np.degrees(np.arccos(1 / np.sqrt(3))))
    sliver = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.01]])
    qs = tet_quality(sliver, np.array([[0, 1, 2, 3]]))
    assert qs["min_dihedral_deg"] < 5.0 and qs["min_radius_ratio"] < 0.1 and not qs["meets_quality_bars"]


def test_skin_lies_in_the_tets_and_skull_is_the_offset(shell):
    v, t, mesh, _ = shell
    assert distance_outside(mesh.points, mesh.tets, v).max() < 1e-3
    d = exact_distance(mesh.points, v, t)
    # skull nodes are exactly at the thickness from the skin (put there by the mesher) ...
    assert np.all(np.abs(d[mesh.skull_nodes] - T) < 1e-12)
    # ... and they are exactly the boundary nodes at that distance: the layer closest to the skull
    assert np.array_equal(mesh.skull_nodes, boundary_nodes(mesh) & (np.abs(d - T) < 1e-12))
    r = np.linalg.norm(mesh.points, axis=1)
    cap = mesh.points[:, 2] / np.maximum(r, 1e-300) >= np.cos(np.radians(35.0))
    assert np.all(np.abs(r[mesh.skull_nodes & cap] - (R - T)) < chordal_error(v, t, R) + 1e-9)
    # skin-side nodes lie within one grid spacing of the skin
    assert mesh.skin_side_nodes.sum() > 0.5 * mesh.skull_nodes.sum()
    assert np.all(d[mesh.skin_side_nodes] <= mesh.settings["grid_spacing_m"] + 1e-12)


def test_distance_outside_measures_outside_points(box_mesh):
    points, tets = box_mesh   # the 2 x 2 x 1 cm box
    q = np.array([[0.01, 0.01, 0.005], [0.01, 0.01, 0.013], [0.01, -0.002, 0.005], [0.023, 0.024, 0.005]])
    d = distance_outside(points, tets, q)
    assert d[0] == 0.0
    assert d[1] == pytest.approx(0.003, abs=1e-12)
    assert d[2] == pytest.approx(0.002, abs=1e-12)
    assert d[3] == pytest.approx(0.005, abs=1e-12)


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
    with pytest.raises(ValueError):  # meshio.Mesh: incompatible cell data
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


def test_thickness_larger_than_the_patch():
    v, t = shell_patch(radius=R, n=6)
    problem = _err(v, t, thickness=0.95 * R, mesh_size=H)
    assert "thickness 76.0 mm is larger than the patch allows" in problem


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


def test_self_intersection_detector():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, -0.5], [0.3, 0.2, 0.5], [0.2, 0.3, 0.5]])
    tris = np.array([[0, 1, 2], [3, 4, 5]])
    assert len(self_intersections(pts, tris)) == 1
    pts[3:, 2] += 1.0  # lift the second triangle clear of the first
    assert len(self_intersections(pts, tris)) == 0


# ----------------------------------------------------------------------------- overhangs and skull surfaces


def overhang_patch(rings=16, radius=0.04, height=0.015, width=0.015, bend=70.0):
    """A disc of skin (``radius``, m) with a nose-like bump of ``height`` (a mesa, steep-sided,
    z = height / (1 + (r / width)^6)) bent sideways by the shear x -> x + bend z^2, so that one
    flank overhangs (faces down) as the nose base does, while the bump stays thicker than a
    tet. The shear is a bijection of space, so the skin cannot cross itself."""
    from scipy.spatial import Delaunay

    pts = [(0.0, 0.0)]
    for k in range(1, rings + 1):
        for j in range(6 * k):
            phi = 2 * np.pi * j / (6 * k)
            pts.append((k / rings * radius * np.cos(phi), k / rings * radius * np.sin(phi)))
    p = np.asarray(pts)
    t = Delaunay(p).simplices.astype(np.int64)
    z = height / (1.0 + (np.sum(p * p, axis=1) / width ** 2) ** 3)
    v = np.c_[p[:, 0] + bend * z ** 2, p[:, 1], z]
    fp = np.cross(np.c_[p[t[:, 1]] - p[t[:, 0]], np.zeros(len(t))], np.c_[p[t[:, 2]] - p[t[:, 0]], np.zeros(len(t))])
    t[fp[:, 2] < 0] = t[fp[:, 2] < 0][:, [0, 2, 1]]     # wound upward in the flat disc: outward normals
    return v, t


def test_offset_follows_an_overhang():
    v, t = overhang_patch()
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    assert fn[:, 2].min() < -0.3        # an overhang: part of the skin faces away from the mean normal
    assert len(self_intersections(v, t)) == 0
    mesh = build_flesh_mesh(v, t, thickness=T, mesh_size=0.006, source="overhang")
    q = mesh.quality
    assert q["meets_quality_bars"] and q["min_dihedral_deg"] >= 5.0 and q["min_radius_ratio"] >= 0.1
    # every skin vertex embedded within the scene's default skin tolerance (2 mm)
    assert distance_outside(mesh.points, mesh.tets, v).max() <= 0.002
    d = exact_distance(mesh.points, v, t)
    assert np.all(np.abs(d[mesh.skull_nodes] - T) < 1e-12)
    assert np.array_equal(mesh.skull_nodes, boundary_nodes(mesh) & (np.abs(d - T) < 1e-12))
    # no node deeper than the thickness: the offset does not fold through the skin
    assert d.max() <= T + 1e-12


def skull_cap(radius=R - T, half_angle_deg=45.0, rings=14):
    """A skull surface under the shell: a concentric cap wider than the skin's (normals outward)."""
    return shell_patch(radius=radius, half_angle_deg=half_angle_deg, n=rings)


def test_explicit_skull_surface():
    v, t = shell_patch(radius=R)
    kv, kt = skull_cap()
    mesh = build_flesh_mesh(v, t, skull=(kv, kt), mesh_size=H, source="shell", skull_source="skull.npz")
    assert mesh.settings["skull"] and mesh.settings["thickness_m"] is None
    assert mesh.quality["meets_quality_bars"]
    assert distance_outside(mesh.points, mesh.tets, v).max() <= 0.002   # the default skin tolerance
    dk = exact_distance(mesh.points, kv, kt)
    # the skull-side nodes lie exactly on the given skull surface, and are all the boundary nodes there
    assert mesh.skull_nodes.sum() > 20 and np.all(dk[mesh.skull_nodes] < 1e-12)
    assert np.array_equal(mesh.skull_nodes, boundary_nodes(mesh) & (dk < 1e-12))
    # the flesh lies between the skin and the skull: no node behind the skull sphere
    r = np.linalg.norm(mesh.points, axis=1)
    assert r.min() >= R - T - chordal_error(kv, kt, R - T) - 1e-12


def test_skull_crossing_the_skin():
    v, t = shell_patch(radius=R, n=8)
    kv, kt = skull_cap(rings=8)
    kv = kv + [0.03, 0.0, 0.0]              # moved sideways: behind the skin's pole, in front of its +x rim
    with pytest.raises(InputError) as ei:
        build_flesh_mesh(v, t, skull=(kv, kt), mesh_size=H, source="patch.npz", skull_source="skull.npz")
    assert ei.value.source == "skull.npz" and "the skull crosses the skin" in ei.value.problem


def test_skull_outside_the_skin():
    v, t = shell_patch(radius=R, n=8)
    kv, kt = skull_cap(radius=R + T, rings=8)   # a cap in front of the skin
    with pytest.raises(InputError) as ei:
        build_flesh_mesh(v, t, skull=(kv, kt), mesh_size=H, source="patch.npz", skull_source="skull.npz")
    assert ei.value.source == "skull.npz" and "the skull lies outside the skin" in ei.value.problem


def test_skull_wound_inward_is_outside():
    v, t = shell_patch(radius=R, n=8)
    kv, kt = skull_cap(rings=8)
    with pytest.raises(InputError, match="the skull lies outside the skin"):
        build_flesh_mesh(v, t, skull=(kv, kt[:, ::-1]), mesh_size=H, skull_source="skull.npz")


def test_self_intersecting_skin():
    v, t = shell_patch(radius=R, n=8)
    v = v.copy()
    a = int(np.argmax(v[:, 0]))           # a rim vertex, pulled across the cap to 2 mm in front of the pole:
    v[a] = [0.0, 0.0, R + 0.002]          # its triangles dip behind the skin (sagitta 3.3 mm) and come out
    problem = _err(v, t, thickness=T, mesh_size=H)
    assert "the skin intersects itself" in problem and "crossing triangle pairs" in problem


def test_too_many_tets():
    v, t = shell_patch(radius=R, n=6)
    problem = _err(v, t, thickness=T, mesh_size=H, max_tets=100)
    assert "would give about" in problem and "more than the limit of 100 ([flesh] max_tets)" in problem


def test_hole_narrower_than_the_mesh_size():
    v, t = shell_patch(radius=R, n=8)
    at_pole = np.flatnonzero((t == 0).any(axis=1))[0]       # one triangle at the pole missing
    problem = _err(v, np.delete(t, at_pole, axis=0), thickness=T, mesh_size=H)
    assert "the skin has a hole" in problem and "narrower than the mesh size 10.0 mm" in problem
    assert "closed rim" in problem


def test_wide_hole_goes_through_the_flesh():
    v, t = shell_patch(radius=R, n=12)
    polar = np.degrees(np.arccos(v[:, 2] / R))
    keep = ~(polar[t] < 12.0).all(axis=1)                   # an opening about 3 cm across at the pole
    mesh = build_flesh_mesh(v, t[keep], thickness=T, mesh_size=H, source="open")
    assert mesh.quality["meets_quality_bars"]
    # the opening's wall goes down to the skull: points under the hole's centre are outside the flesh
    centre = np.array([[0.0, 0.0, R - 0.3 * T], [0.0, 0.0, R - 0.7 * T]])
    assert np.all(distance_outside(mesh.points, mesh.tets, centre) > 0.005)
