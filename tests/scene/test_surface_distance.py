"""Closest points and sides on a triangle surface, the zero level set on a grid, tet repair."""
import numpy as np
import pytest

from fenics_face.fem.tet_geometry import closest_point_on_triangles
from fenics_face.scene.analytic_scene import shell_patch
from fenics_face.scene.flesh_mesh import surface_edges
from fenics_face.scene.isosurface import zero_level_surface
from fenics_face.scene.surface_distance import SurfaceDistance
from fenics_face.scene.tet_quality import improve_quality, tet_quality, tet_score

R = 0.08


def brute_force(x, v, t):
    best = np.full(len(x), np.inf)
    for tri in t:
        q = closest_point_on_triangles(x, *(np.broadcast_to(v[k], x.shape) for k in tri))
        best = np.minimum(best, np.linalg.norm(x - q, axis=1))
    return best


def test_distance_side_and_rim_on_a_cap():
    v, t = shell_patch(radius=R, n=8)
    sd = SurfaceDistance(v, t)
    rng = np.random.default_rng(1)
    # points around the cap: in front, behind, and beyond the rim
    d = rng.normal(size=(400, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.5
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(R - 0.02, R + 0.02, size=400)
    x = d * r[:, None]
    dist, q, side, rim, _ = sd.query(x)
    exact = brute_force(x, v, t)
    # the sampled search finds the closest triangle (or one within the sampling error)
    assert np.all(dist >= exact - 1e-15) and np.all(dist - exact <= sd.sample_spacing / np.sqrt(3))
    assert np.mean(np.abs(dist - exact) < 1e-12) > 0.99
    polar = np.degrees(np.arccos(d[:, 2]))
    under = polar < 33.0            # well inside the cap's 35 degrees: the closest point is no rim point
    assert not rim[under].any()
    assert np.array_equal(side[under] < 0, r[under] < np.linalg.norm(q[under], axis=1))
    beyond = polar > 38.0
    assert rim[beyond].all()
    np.testing.assert_allclose(sd.closest_exact(x), q, atol=sd.sample_spacing)
    np.testing.assert_allclose(np.linalg.norm(x - sd.closest_exact(x), axis=1), exact, atol=1e-15)


def test_side_follows_an_overhang():
    """A fold-like ridge seen from below: points under the overhang are in front of it."""
    # a strip bent into a C (a half cylinder of radius 1 cm opening to +x), normals outward
    a = np.linspace(-np.pi / 2, np.pi / 2, 25)
    y = np.linspace(-0.02, 0.02, 9)
    A, Y = np.meshgrid(a, y, indexing="ij")
    v = np.c_[-0.01 * np.cos(A).ravel(), Y.ravel(), 0.01 * np.sin(A).ravel()]
    n = len(y)
    quads = [(i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1)
             for i in range(len(a) - 1) for j in range(n - 1)]
    t = np.array([(q[0], q[2], q[1]) for q in quads] + [(q[0], q[3], q[2]) for q in quads])
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    if np.einsum("ij,ij->i", fn, v[t].mean(axis=1) * [1, 0, 1]).mean() < 0:
        t = t[:, ::-1]
    sd = SurfaceDistance(v, t)
    # inside the C (radius 5 mm): behind the outward normals; outside it (15 mm): in front,
    # also under and over the overhanging arms
    for angle in (-1.2, 0.0, 1.2):
        inner = np.array([[-0.005 * np.cos(angle), 0.0, 0.005 * np.sin(angle)]])
        outer = np.array([[-0.015 * np.cos(angle), 0.0, 0.015 * np.sin(angle)]])
        assert sd.query(inner)[2][0] < 0 and sd.query(outer)[2][0] > 0


def test_zero_level_surface_of_a_sphere():
    h, r = 0.002, 0.0131
    g = np.arange(-0.02, 0.0201, h)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    phi = np.sqrt(X ** 2 + Y ** 2 + Z ** 2) - r
    v, t = zero_level_surface(phi, (g[0], g[0], g[0]), h, snap=0.1)
    _, cnt, directed, inv = surface_edges(t)
    assert np.all(cnt == 2)                                        # closed, manifold
    fwd = np.bincount(inv, weights=directed[:, 0] < directed[:, 1], minlength=len(cnt))
    assert np.all(fwd == 1)                                        # consistently oriented
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    assert np.all(np.einsum("ij,ij->i", fn, v[t].mean(axis=1)) > 0)   # outward (towards phi > 0)
    # vertices: linear interpolation of a distance along grid edges, moved by at most the snap
    rad = np.linalg.norm(v, axis=1)
    assert np.all(np.abs(rad - r) <= 0.1 * h + (np.sqrt(3) * h) ** 2 / (2 * r))
    # enclosed volume (divergence theorem) close to the sphere's
    vol = np.einsum("ij,ij->i", v[t[:, 0]], np.cross(v[t[:, 1]], v[t[:, 2]])).sum() / 6.0
    assert vol == pytest.approx(4 / 3 * np.pi * r ** 3, rel=0.03)


def test_improve_quality_mends_bad_tets_and_keeps_fixed_nodes(box_mesh):
    from fenics_face.scene.tet_quality import tet_volumes

    pts0, tets = np.array(box_mesh[0]), np.array(box_mesh[1])
    centre = np.array([0.01, 0.01, 0.005])                       # an interior node of the 2 x 2 x 1 cm box
    k = int(np.argmin(np.linalg.norm(pts0 - centre, axis=1)))
    star = tets[(tets == k).any(axis=1)]
    bad = None
    for tet in star:                      # slide it towards the opposite face of one of its tets
        a, b, c = [i for i in tet if i != k]
        n = np.cross(pts0[b] - pts0[a], pts0[c] - pts0[a])
        n /= np.linalg.norm(n)
        h = float((pts0[k] - pts0[a]) @ n)
        for left in (0.1, 0.2, 0.3):      # mm of height left over that face
            pts = pts0.copy()
            pts[k] -= (h - np.sign(h) * left * 1e-3) * n
            if np.all(tet_volumes(pts, star) > 0) and not tet_quality(pts, star)["meets_quality_bars"]:
                bad = pts
                break
        if bad is not None:
            break
    assert bad is not None
    movable = np.zeros(len(bad), dtype=bool)
    movable[k] = True
    new, moved = improve_quality(bad, tets, movable)
    assert moved == 1
    assert np.array_equal(np.delete(new, k, axis=0), np.delete(bad, k, axis=0))   # nothing else moved
    assert tet_score(new, tets).min() > tet_score(bad, tets).min()
    assert tet_quality(new, tets)["meets_quality_bars"]
