"""The flesh volume: the tissue layer between the skin patch and the skull, as tets.

``build_flesh_mesh`` (all lengths in metres):

1. checks the skin patch: non-empty, finite, no degenerate triangles, every edge in at
   most two triangles, consistently oriented. The triangle winding must give OUTWARD
   normals (out of the face, away from the skull), as the ICT FaceKit winding does;
2. a radial chart: a centre c behind the patch (the least-squares sphere centre, or a
   point one patch-size behind the centroid) and, per skin vertex, its direction from c
   (flattened azimuthal-equidistantly about the mean normal) and its radius r;
3. the projected domain (inside the projected outer rim; an inner boundary loop stays a
   hole only if it is visible from c, i.e. an open mouth) is meshed by gmsh at
   ``mesh_size`` (finer where the skin curves, down to mesh_size/3) and lifted to the
   OUTER ENVELOPE of the skin: each node gets the largest r of the skin along its ray.
   This surface follows the skin to well under a millimetre where the skin faces the
   centre, and covers hidden curls: in the ICT neutral the lips touch at the front and
   the lip-opening loop lies on the inner lip, about 4 mm behind the contact, so the
   envelope closes the mouth in the FLESH (the lip flaps of the skin patch stay
   separate; the skin vertices of the inner lips are embedded in the flesh behind the
   contact). A straight per-vertex offset of such a surface along (smoothed) normals
   folds over itself at any useful thickness, which is why this is not done;
4. the inner (skull) surface is the envelope moved towards c by ``thickness``
   (r - thickness along the same rays: it cannot fold unless it reaches c); side walls
   join the envelope's boundary loops to their inner copies, split into
   round(thickness / mesh_size) rows. The closed surface is checked for
   self-intersections, then gmsh tetrahedralizes it (Delaunay + optimization) keeping
   the surface nodes; the tets are coarser than, and independent of, the skin
   triangles (the lead's sampling operator embeds the skin vertices in them);
5. checks: flat boundary slivers (>= 2 boundary faces, min dihedral < 5 deg, left by
   nearly coplanar surface nodes at rim corners) are peeled off; no zero-volume or
   inverted tets remain (all tets are returned positively oriented); quality statistics.

Requirements on the patch: seen from its centre of curvature it must be a radial
height field apart from hidden curls (no overhangs sticking out of the projected rim:
the base of the nose is such an overhang, which is why meshes/make_ict_mouth.py leaves
it out). Skull surfaces: only the offset mode is implemented; passing ``skull=`` raises
an ``InputError`` saying that explicit skull surfaces are not supported yet.
"""
from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .errors import InputError

__all__ = [
    "FleshMesh",
    "build_flesh_mesh",
    "classify_nodes",
    "optimized_tets",
    "tet_quality",
    "distance_outside",
    "write_xdmf",
    "surface_edges",
]

#: labels of the triangles of the closed boundary handed to gmsh
SKIN, SKULL, WALL = 0, 1, 2


@dataclass
class FleshMesh:
    """A tetrahedral flesh mesh (SI units)."""

    points: np.ndarray  # (N, 3) m
    tets: np.ndarray  # (T, 4) int64, positively oriented
    skull_nodes: np.ndarray  # bool (N,): nodes on the inner (skull) surface
    quality: dict = field(default_factory=dict)  # min_dihedral_deg, min_radius_ratio, min_volume_m3, num_inverted
    skin_side_nodes: np.ndarray | None = None  # bool (N,): nodes on the remeshed skin surface
    mesh_time_s: float = 0.0


# ----------------------------------------------------------------------------- surface utilities


def surface_edges(triangles: np.ndarray):
    """Unique undirected edges (E, 2) and, per edge, how many triangles use it."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    key = np.sort(e, axis=1)
    uniq, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return uniq, cnt, e, inv.ravel()


def _check_patch(v: np.ndarray, t: np.ndarray, source: str) -> None:
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(source, f"the skin patch is empty or not an (n, 3) vertex array (shape {v.shape})")
    if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
        raise InputError(source, f"the skin patch has no triangles (shape {t.shape})")
    if not np.all(np.isfinite(v)):
        raise InputError(source, "skin vertices contain NaN or infinite coordinates")
    if t.min() < 0 or t.max() >= len(v):
        raise InputError(source, f"triangle indices must lie in [0, {len(v) - 1}]")
    if np.any((t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]) | (t[:, 0] == t[:, 2])):
        raise InputError(source, "some triangles repeat a vertex (degenerate triangles)")
    area2 = np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
    flat = np.flatnonzero(area2 <= 1e-14 * max(np.ptp(v, axis=0).max(), 1e-300) ** 2)
    if len(flat):
        raise InputError(source, f"{len(flat)} triangle(s) have zero area, e.g. triangle {flat[0]}")
    uniq, cnt, directed, inv = surface_edges(t)
    if np.any(cnt > 2):
        bad = uniq[cnt > 2][0]
        raise InputError(source, f"the skin patch is non-manifold: {np.count_nonzero(cnt > 2)} edge(s) are "
                                 f"shared by more than two triangles (e.g. vertices {bad[0]}-{bad[1]})")
    # consistent orientation: an interior edge must be traversed once in each direction
    fwd = directed[:, 0] < directed[:, 1]
    sfwd = np.bincount(inv, weights=fwd, minlength=len(uniq))
    interior = cnt == 2
    if np.any(sfwd[interior] != 1):
        raise InputError(source, f"the skin triangles are not consistently oriented "
                                 f"({np.count_nonzero(sfwd[interior] != 1)} edges traversed twice the same way)")


def _vertex_normals(v, t):
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])  # area weighted
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, t[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300), fn


def _adjacency(n, t):
    i = np.concatenate([t[:, 0], t[:, 1], t[:, 2], t[:, 1], t[:, 2], t[:, 0]])
    j = np.concatenate([t[:, 1], t[:, 2], t[:, 0], t[:, 0], t[:, 1], t[:, 2]])
    A = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    A.data[:] = 1.0
    return A


def _smooth(normals, A, passes):
    nrm = normals.copy()
    for _ in range(passes):
        nrm = nrm + A @ nrm
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    return nrm


def _segments_cross_triangles(p0, p1, a, b, c):
    """Segment p0-p1 crosses the interior of triangle abc (Moller-Trumbore, vectorized)."""
    dvec, e1, e2 = p1 - p0, b - a, c - a
    h = np.cross(dvec, e2)
    det = np.einsum("ij,ij->i", e1, h)
    scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * np.linalg.norm(dvec, axis=1)
    ok = np.abs(det) > 1e-12 * scale
    f = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s_ = p0 - a
    u = f * np.einsum("ij,ij->i", s_, h)
    q = np.cross(s_, e1)
    vv = f * np.einsum("ij,ij->i", dvec, q)
    tt = f * np.einsum("ij,ij->i", e2, q)
    eps = 1e-9
    return ok & (u > eps) & (vv > eps) & (u + vv < 1 - eps) & (tt > eps) & (tt < 1 - eps)


def self_intersections(pts, tris) -> np.ndarray:
    """Pairs (k, 2) of triangles that do not share a vertex but cross each other."""
    P = pts[tris]
    C = P.mean(axis=1)
    R = np.linalg.norm(P - C[:, None], axis=2).max(axis=1)
    tree = cKDTree(C)
    pairs = tree.query_pairs(2.0 * float(R.max()), output_type="ndarray")
    if len(pairs) == 0:
        return pairs.reshape(0, 2)
    i, j = pairs[:, 0], pairs[:, 1]
    near = np.linalg.norm(C[i] - C[j], axis=1) <= R[i] + R[j]
    i, j = i[near], j[near]
    share = (tris[i][:, :, None] == tris[j][:, None, :]).any(axis=(1, 2))
    i, j = i[~share], j[~share]
    hit = np.zeros(len(i), dtype=bool)
    for x, y in ((0, 1), (1, 2), (2, 0)):
        hit |= _segments_cross_triangles(P[i, x], P[i, y], P[j, 0], P[j, 1], P[j, 2])
        hit |= _segments_cross_triangles(P[j, x], P[j, y], P[i, 0], P[i, 1], P[i, 2])
    return np.stack([i[hit], j[hit]], axis=1)


def closed_boundary(v, t, w, layers=1):
    """Closed outward-oriented surface: skin (label SKIN), reversed offset (SKULL), walls (WALL).

    Node ids: skin vertex i -> i, its offset copy -> n + i; walls are split into
    ``layers`` rows of triangles through intermediate rings of nodes (ids from 2n on).
    """
    n = len(v)
    uniq, cnt, directed, inv = surface_edges(t)
    be = directed[(cnt == 1)[inv]]  # boundary edges, in their triangle's direction a -> b
    bverts = np.unique(be)
    slot = np.full(n, -1, dtype=np.int64)
    slot[bverts] = np.arange(len(bverts))
    rings = [v[bverts] + (w[bverts] - v[bverts]) * (k / layers) for k in range(1, layers)]

    def level(idx, k):
        if k == 0:
            return idx
        if k == layers:
            return idx + n
        return 2 * n + (k - 1) * len(bverts) + slot[idx]

    a, b = be[:, 0], be[:, 1]
    walls = []
    for k in range(layers):
        a0, b0, a1, b1 = level(a, k), level(b, k), level(a, k + 1), level(b, k + 1)
        walls += [np.stack([b0, a0, a1], 1), np.stack([b0, a1, b1], 1)]
    walls = np.concatenate(walls)
    tris = np.concatenate([t, t[:, ::-1] + n, walls])
    labels = np.concatenate([np.full(len(t), SKIN), np.full(len(t), SKULL), np.full(len(walls), WALL)])
    pts = np.concatenate([v, w] + rings) if rings else np.concatenate([v, w])
    return pts, tris, labels, len(be)


# ----------------------------------------------------------------------------- quality


def tet_volumes(points, tets):
    p = points[tets]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6.0


def _min_dihedral(points, tets):
    p = points[tets]
    faces = [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)]
    fn = np.stack([np.cross(p[:, j] - p[:, i], p[:, k] - p[:, i]) for i, j, k in faces], axis=1)
    un = fn / np.maximum(np.linalg.norm(fn, axis=2, keepdims=True), 1e-300)
    ds = [np.arccos(np.clip(-np.einsum("ij,ij->i", un[:, a], un[:, b]), -1.0, 1.0))
          for a in range(4) for b in range(a + 1, 4)]
    return np.degrees(np.min(ds, axis=0))


def _peel_boundary_slivers(points, tets, *node_masks, min_deg=5.0, rounds=3):
    """Remove flat tets that sit on the boundary with two or more boundary faces.

    gmsh keeps the boundary nodes we give it, and where four of them are nearly coplanar
    (sharp rim corners) it can only join them by a flat tet, which its optimizer cannot
    move. Such a tet with >= 2 faces on the boundary can be dropped: the boundary then
    runs along its other faces, a change of (near) zero volume. Returns the new arrays
    (unused nodes removed) and the number of tets peeled.
    """
    peeled = 0
    for _ in range(rounds):
        md = _min_dihedral(points, tets)
        cand = np.nonzero(md < min_deg)[0]
        if not len(cand):
            break
        faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
        _, inv, cnt = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
        nb = (cnt[inv.ravel()] == 1).reshape(4, -1).sum(axis=0)
        drop = cand[nb[cand] >= 2]
        if not len(drop):
            break
        keep = np.ones(len(tets), dtype=bool)
        keep[drop] = False
        tets = tets[keep]
        peeled += len(drop)
    used = np.unique(tets)
    new = np.full(len(points), -1, dtype=np.int64)
    new[used] = np.arange(len(used))
    return (points[used], new[tets], *[m[used] for m in node_masks], peeled)


def tet_quality(points, tets) -> dict:
    """min dihedral angle (deg), min radius ratio (3 r_in / r_circ, 1 = regular), min volume (m^3)."""
    p = points[tets]
    vol = tet_volumes(points, tets)
    faces = [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)]  # face k opposite vertex k, outward
    fn = np.stack([np.cross(p[:, j] - p[:, i], p[:, k] - p[:, i]) for i, j, k in faces], axis=1)
    area = 0.5 * np.linalg.norm(fn, axis=2)
    un = fn / np.maximum(np.linalg.norm(fn, axis=2, keepdims=True), 1e-300)
    dih = []
    for a in range(4):
        for b in range(a + 1, 4):
            c = np.clip(-np.einsum("ij,ij->i", un[:, a], un[:, b]), -1.0, 1.0)
            dih.append(np.degrees(np.arccos(c)))
    dih = np.stack(dih, axis=1)
    r_in = 3.0 * np.abs(vol) / np.maximum(area.sum(axis=1), 1e-300)
    # circumradius: |a|^2 (b x c) + |b|^2 (c x a) + |c|^2 (a x b) over 12 V
    a_, b_, c_ = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    num = (np.sum(a_ * a_, 1)[:, None] * np.cross(b_, c_) + np.sum(b_ * b_, 1)[:, None] * np.cross(c_, a_)
           + np.sum(c_ * c_, 1)[:, None] * np.cross(a_, b_))
    r_circ = np.linalg.norm(num, axis=1) / np.maximum(12.0 * np.abs(vol), 1e-300)
    rr = 3.0 * r_in / np.maximum(r_circ, 1e-300)
    return {
        "min_dihedral_deg": float(dih.min()),
        "max_dihedral_deg": float(dih.max()),
        "min_radius_ratio": float(rr.min()),
        "mean_radius_ratio": float(rr.mean()),
        "min_volume_m3": float(vol.min()),
        "num_inverted": int(np.count_nonzero(vol <= 0)),
    }


# ----------------------------------------------------------------------------- gmsh


def _size_function(v, t, mesh_size, chord_tol, grading=0.3):
    """Per-skin-vertex target sizes: ``mesh_size`` where flat, finer where the skin curves.

    A curvature radius R is estimated at the scale of the mesh (normal turn over the
    vertices within mesh_size/2); the size that keeps the chordal deviation below
    ``chord_tol`` is sqrt(8 R chord_tol). Sizes are clamped to [mesh_size/3, mesh_size]
    and graded (h_i <= h_j + grading * |x_i - x_j|). Returns (sizes, kd-tree of v).
    """
    n0, _ = _vertex_normals(v, t)
    A = _adjacency(len(v), t)
    nrm = _smooth(n0, A, 1)
    tree = cKDTree(v)
    pairs = tree.query_pairs(0.5 * mesh_size, output_type="ndarray")
    h = np.full(len(v), float(mesh_size))
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        dist = np.linalg.norm(v[i] - v[j], axis=1)
        ok = dist > 1e-3 * mesh_size
        i, j, dist = i[ok], j[ok], dist[ok]
        ang = np.arccos(np.clip(np.einsum("ij,ij->i", nrm[i], nrm[j]), -1.0, 1.0))
        kappa = np.zeros(len(v))
        np.maximum.at(kappa, i, ang / dist)
        np.maximum.at(kappa, j, ang / dist)
        with np.errstate(divide="ignore"):
            hk = np.sqrt(8.0 * chord_tol / kappa)
        h = np.clip(np.minimum(h, hk), mesh_size / 3.0, mesh_size)
        pairs2 = tree.query_pairs(mesh_size, output_type="ndarray")
        d2 = np.linalg.norm(v[pairs2[:, 0]] - v[pairs2[:, 1]], axis=1)
        for _ in range(3):
            np.minimum.at(h, pairs2[:, 0], h[pairs2[:, 1]] + grading * d2)
            np.minimum.at(h, pairs2[:, 1], h[pairs2[:, 0]] + grading * d2)
    return h, tree


def _gmsh_session():
    import gmsh

    gmsh.initialize([], readConfigFiles=False)
    gmsh.option.setNumber("General.Terminal", 0)
    gmsh.option.setNumber("General.Verbosity", 0)
    return gmsh


def _set_size(gmsh, sizes, tree, mesh_size, grading=0.3):
    def size(dim, tag, x, y, z):
        d, i = tree.query((x, y, z))
        return float(min(mesh_size, sizes[i] + grading * d))

    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeMin", mesh_size / 3.0)
    gmsh.option.setNumber("Mesh.MeshSizeMax", mesh_size)
    gmsh.model.mesh.setSizeCallback(size)


def _triangles_of(gmsh):
    ntags, xc, _ = gmsh.model.mesh.getNodes()
    ntags = np.asarray(ntags, dtype=np.int64)
    _, enodes = gmsh.model.mesh.getElementsByType(2)
    tri_tags = np.asarray(enodes, dtype=np.int64).reshape(-1, 3)
    lut = np.full(ntags.max() + 1, -1, dtype=np.int64)
    lut[ntags] = np.arange(len(ntags))
    P = np.asarray(xc, dtype=np.float64).reshape(-1, 3)
    T = lut[tri_tags]
    used = np.unique(T)
    new = np.full(len(P), -1, dtype=np.int64)
    new[used] = np.arange(len(used))
    return P[used], new[T]


def _gmsh_tetrahedralize(pts, tris, sizes, tree, mesh_size, source):
    """Tets inside the closed triangle surface (pts, tris), which gmsh keeps as it is."""
    gmsh = _gmsh_session()
    try:
        gmsh.model.add("flesh")
        s = gmsh.model.addDiscreteEntity(2)
        gmsh.model.mesh.addNodes(2, s, np.arange(1, len(pts) + 1, dtype=np.uint64), pts.ravel())
        gmsh.model.mesh.addElementsByType(s, 2, [], (tris + 1).astype(np.uint64).ravel())
        loop = gmsh.model.geo.addSurfaceLoop([s])
        gmsh.model.geo.addVolume([loop])
        gmsh.model.geo.synchronize()
        _set_size(gmsh, sizes, tree, mesh_size)
        gmsh.option.setNumber("Mesh.Algorithm3D", 1)  # Delaunay
        gmsh.option.setNumber("Mesh.Optimize", 1)
        gmsh.model.mesh.generate(3)
        ntags, coords, _ = gmsh.model.mesh.getNodes()
        _, tnodes = gmsh.model.mesh.getElementsByType(4)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(source, f"gmsh failed to tetrahedralize the flesh volume at mesh size "
                                 f"{mesh_size * 1000:.2f} mm (is the offset surface self-intersecting?): {exc}") from None
    finally:
        gmsh.finalize()
    tet_tags = np.asarray(tnodes, dtype=np.int64).reshape(-1, 4)
    if len(tet_tags) == 0:
        raise InputError(source, f"mesh size {mesh_size * 1000:.2f} mm gave no tetrahedra")
    ntags = np.asarray(ntags, dtype=np.int64)
    coords = np.asarray(coords, dtype=np.float64).reshape(-1, 3)
    lookup = np.full(max(ntags.max(), len(pts)) + 1, -1, dtype=np.int64)
    lookup[ntags] = np.arange(len(ntags))
    used = np.unique(lookup[tet_tags])
    new = np.full(len(ntags), -1, dtype=np.int64)
    new[used] = np.arange(len(used))
    tets = new[lookup[tet_tags]]
    points = coords[used]
    boundary_tag = ntags[used]  # gmsh keeps the tags of the surface nodes we gave it
    return points, tets, boundary_tag


# ----------------------------------------------------------------------------- radial chart


@dataclass
class _Chart:
    """Directions from a centre ``c`` behind the patch, flattened azimuthal-equidistantly about ``axis``."""

    c: np.ndarray
    axis: np.ndarray
    e1: np.ndarray
    e2: np.ndarray

    def to_param(self, x):
        d = x - self.c
        r = np.linalg.norm(d, axis=1)
        s = d / np.maximum(r[:, None], 1e-300)
        alpha = np.arccos(np.clip(s @ self.axis, -1.0, 1.0))
        beta = np.arctan2(s @ self.e2, s @ self.e1)
        return np.stack([alpha * np.cos(beta), alpha * np.sin(beta)], axis=1), r

    def to_xyz(self, p, r):
        alpha = np.linalg.norm(p, axis=1)
        beta = np.arctan2(p[:, 1], p[:, 0])
        s = (np.cos(alpha)[:, None] * self.axis
             + np.sin(alpha)[:, None] * (np.cos(beta)[:, None] * self.e1 + np.sin(beta)[:, None] * self.e2))
        return self.c + r[:, None] * s


def _make_chart(v, t, thickness, source):
    n, fn = _vertex_normals(v, t)
    mean_n = fn.sum(axis=0)
    if np.linalg.norm(mean_n) < 1e-12 * max(np.abs(fn).sum(), 1e-300):
        raise InputError(source, "the skin patch has no dominant outward direction (it closes on itself)")
    axis = mean_n / np.linalg.norm(mean_n)
    size = float(np.ptp(v, axis=0).max())
    cen = v.mean(axis=0)
    # least-squares sphere; use its centre if it lies behind the patch at a sensible distance
    A = np.c_[2.0 * v, np.ones(len(v))]
    sol = np.linalg.lstsq(A, np.sum(v * v, axis=1), rcond=None)[0]
    c = sol[:3]
    R = float(np.sqrt(max(sol[3] + c @ c, 0.0)))
    if not (np.isfinite(R) and (cen - c) @ axis > 0 and 0.25 * size <= R <= 5.0 * size):
        c = cen - size * axis
    tmp = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, tmp)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    chart = _Chart(c, axis, e1, e2)
    p, r = chart.to_param(v)
    if np.linalg.norm(p, axis=1).max() > 0.75 * math.pi:
        raise InputError(source, "the skin patch wraps around too far (more than ~135 degrees from its mean "
                                 "normal, seen from its centre of curvature); use a smaller patch")
    return chart, p, r


def _loops(t, source="skin"):
    """Boundary loops as ordered vertex lists (following the triangles' edge direction)."""
    uniq, cnt, directed, inv = surface_edges(t)
    be = directed[(cnt == 1)[inv]]
    nxt = {}
    for a_, b_ in be:
        if int(a_) in nxt:
            raise InputError(source, f"boundary vertex {int(a_)} is pinched (two boundary loops touch there)")
        nxt[int(a_)] = int(b_)
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, k = [], start
        while k not in seen:
            seen.add(k)
            loop.append(k)
            k = nxt[k]
        loops.append(np.asarray(loop))
    return loops


def _polygon_area(q):
    x, y = q[:, 0], q[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _ray_cast_outer(p_nodes, p_tri, r_tri):
    """For 2D nodes, the largest r over all projected skin triangles containing them (nan if none)."""
    out = np.full(len(p_nodes), -np.inf)
    tree = cKDTree(p_nodes)
    cent = p_tri.mean(axis=1)
    rad = np.linalg.norm(p_tri - cent[:, None], axis=2).max(axis=1) * (1 + 1e-9)
    cand = tree.query_ball_point(cent, rad)
    ti = np.repeat(np.arange(len(p_tri)), [len(c) for c in cand])
    ni = np.fromiter((k for c in cand for k in c), dtype=np.int64, count=len(ti))
    if len(ti):
        a_, b_, c_ = p_tri[ti, 0], p_tri[ti, 1], p_tri[ti, 2]
        q = p_nodes[ni]
        det = (b_[:, 0] - a_[:, 0]) * (c_[:, 1] - a_[:, 1]) - (c_[:, 0] - a_[:, 0]) * (b_[:, 1] - a_[:, 1])
        ok = np.abs(det) > 1e-300
        det = np.where(ok, det, 1.0)
        l1 = ((q[:, 0] - a_[:, 0]) * (c_[:, 1] - a_[:, 1]) - (c_[:, 0] - a_[:, 0]) * (q[:, 1] - a_[:, 1])) / det
        l2 = ((b_[:, 0] - a_[:, 0]) * (q[:, 1] - a_[:, 1]) - (q[:, 0] - a_[:, 0]) * (b_[:, 1] - a_[:, 1])) / det
        l0 = 1.0 - l1 - l2
        eps = 1e-9
        hit = ok & (l0 >= -eps) & (l1 >= -eps) & (l2 >= -eps)
        rr = l0 * r_tri[ti, 0] + l1 * r_tri[ti, 1] + l2 * r_tri[ti, 2]
        np.maximum.at(out, ni[hit], rr[hit])
    out[~np.isfinite(out)] = np.nan
    return out


def _envelope_surface(v, t, p, r, mesh_size, sizes, source):
    """A gmsh triangulation of the patch's projected domain, lifted to the outer envelope of the skin.

    Returns (2D nodes, triangles, outer radii, list of kept hole loops).
    """
    loops = _loops(t, source)
    if not loops:
        raise InputError(source, "the skin patch has no boundary (a closed surface is not a patch)")
    areas = [abs(_polygon_area(p[lp])) for lp in loops]
    outer = loops[int(np.argmax(areas))]
    holes = []
    p_tri, r_tri = p[t], r[t]
    r_med = float(np.median(r))
    for k, lp in enumerate(loops):
        if lp is outer:
            continue
        q = p[lp]
        # a hole stays open if the skin does not cover it when seen from the centre (open mouth)
        qc = q.mean(axis=0)
        samples = np.concatenate([qc[None], qc + 0.5 * (q - qc)])
        if np.mean(np.isnan(_ray_cast_outer(samples, p_tri, r_tri))) > 0.5:
            holes.append(lp)
    import gmsh

    h2 = mesh_size / r_med
    ptree = cKDTree(p)

    def size2d(dim, tag, x, y, z):
        d, i = ptree.query((x, y))
        return float(min(h2, sizes[i] / r_med + 0.3 * d))

    gmsh.initialize([], readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.Verbosity", 0)
        gmsh.model.add("domain")

        def curve_loop(lp):
            # keep boundary vertices about mesh_size/2 apart along the loop (3D arc length)
            seg = np.linalg.norm(v[np.roll(lp, -1)] - v[lp], axis=1)
            keep, acc = [0], 0.0
            for i in range(1, len(lp)):
                acc += seg[i - 1]
                if acc >= 0.5 * sizes[lp[i]]:
                    keep.append(i)
                    acc = 0.0
            ids = lp[keep]
            if len(ids) < 3:
                ids = lp
            pts = [gmsh.model.geo.addPoint(p[i, 0], p[i, 1], 0.0, h2) for i in ids]
            lines = [gmsh.model.geo.addLine(pts[i], pts[(i + 1) % len(pts)]) for i in range(len(pts))]
            return gmsh.model.geo.addCurveLoop(lines)

        cl = [curve_loop(outer)] + [curve_loop(h) for h in holes]
        gmsh.model.geo.addPlaneSurface(cl)
        gmsh.model.geo.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.MeshSizeMax", h2)
        gmsh.option.setNumber("Mesh.Algorithm", 6)
        gmsh.model.mesh.setSizeCallback(size2d)
        gmsh.model.mesh.generate(2)
        P2, T2 = _triangles_of(gmsh)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(source, f"gmsh failed to mesh the projected skin patch at mesh size "
                                 f"{mesh_size * 1000:.2f} mm: {exc}") from None
    finally:
        gmsh.finalize()
    q2 = P2[:, :2]
    if len(T2) == 0:
        raise InputError(source, f"mesh size {mesh_size * 1000:.2f} mm gave no surface triangles")
    r_out = _ray_cast_outer(q2, p_tri, r_tri)
    miss = np.isnan(r_out)
    if miss.any():  # nodes on the rim (rays graze the boundary): the largest radius of nearby skin vertices
        _, nb = ptree.query(q2[miss], k=min(6, len(p)))
        r_out[miss] = r[nb].max(axis=1)
    return q2, T2, r_out, holes


def build_flesh_mesh(skin_vertices, skin_triangles, *, thickness=0.015, mesh_size=0.005, skull=None,
                     source="skin") -> FleshMesh:
    """Tetrahedralize the flesh layer of ``thickness`` (m) under a skin patch at ``mesh_size`` (m).

    ``skin_triangles`` must be consistently wound with outward normals (away from the
    skull). ``skull`` (an explicit inner surface) is not supported yet: passing one raises
    ``InputError``. See the module docstring for the steps and checks.
    """
    import time

    t0 = time.perf_counter()
    v = np.asarray(skin_vertices, dtype=np.float64)
    t = np.asarray(skin_triangles)
    if t.size and not np.issubdtype(t.dtype, np.integer):
        raise InputError(source, f"skin triangles must be integer indices, got {t.dtype}")
    t = t.astype(np.int64)
    if skull is not None:
        raise InputError(source, "explicit skull surfaces are not supported yet; leave [flesh] skull out and "
                                 "set thickness_m (the skull is then the inward offset of the skin)")
    for name, val in (("thickness", thickness), ("mesh_size", mesh_size)):
        if isinstance(val, bool) or not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise InputError(source, f"{name} must be a positive length in metres, got {val!r}")
    thickness, mesh_size = float(thickness), float(mesh_size)
    _check_patch(v, t, source)
    used = np.unique(t)  # only the vertices used by triangles take part in the surface
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    vs, ts = v[used], remap[t]
    size = float(np.ptp(vs, axis=0).max())
    if mesh_size > 0.5 * size:
        raise InputError(source, f"mesh size {mesh_size * 1000:.1f} mm is too large for the skin patch "
                                 f"({size * 1000:.1f} mm across): it would give no usable tetrahedra")
    chart, p, r = _make_chart(vs, ts, thickness, source)
    sizes, tree = _size_function(vs, ts, mesh_size, 0.3e-3)
    q2, T2, r_out, _ = _envelope_surface(vs, ts, p, r, mesh_size, sizes, source)
    r_in = r_out - thickness
    if np.any(r_in <= 0.1 * r_out):
        raise InputError(source, (
            f"thickness {thickness * 1000:.1f} mm folds the offset (skull) surface over itself: the patch's "
            f"centre of curvature is only {r_out.min() * 1000:.1f} mm behind the skin; use a smaller thickness"))
    P_out = chart.to_xyz(q2, r_out)
    P_in = chart.to_xyz(q2, r_in)
    # outward orientation: the outer triangles must face away from the centre
    fn = np.cross(P_out[T2[:, 1]] - P_out[T2[:, 0]], P_out[T2[:, 2]] - P_out[T2[:, 0]])
    if np.einsum("ij,ij->i", fn, P_out[T2].mean(axis=1) - chart.c).sum() < 0:
        T2 = T2[:, [0, 2, 1]]
    _check_patch(P_out, T2, f"{source} (outer envelope at {mesh_size * 1000:.2f} mm)")
    fo = np.cross(P_in[T2[:, 1]] - P_in[T2[:, 0]], P_in[T2[:, 2]] - P_in[T2[:, 0]])
    fs = np.cross(P_out[T2[:, 1]] - P_out[T2[:, 0]], P_out[T2[:, 2]] - P_out[T2[:, 0]])
    if np.any(np.einsum("ij,ij->i", fo, fs) <= 0):
        raise InputError(source, f"thickness {thickness * 1000:.1f} mm folds the offset (skull) surface over itself "
                                 f"({np.count_nonzero(np.einsum('ij,ij->i', fo, fs) <= 0)} offset triangles reverse)")
    pts, tris, labels, _ = closed_boundary(P_out, T2, P_in, layers=max(1, int(round(thickness / mesh_size))))
    bad = self_intersections(pts, tris)
    if len(bad):
        names = {SKIN: "skin", SKULL: "offset (skull) surface", WALL: "side wall"}
        kinds = sorted({tuple(sorted((names[labels[a_]], names[labels[b_]]))) for a_, b_ in bad})
        c = pts[tris[bad[:, 0]]].mean(axis=(0, 1))
        raise InputError(source, (
            f"the flesh boundary intersects itself ({len(bad)} crossing triangle pairs: "
            + ", ".join(f"{x} x {y}" for x, y in kinds)
            + f") near ({c[0] * 100:.1f}, {c[1] * 100:.1f}, {c[2] * 100:.1f}) cm: thickness "
            f"{thickness * 1000:.1f} mm is too large for the patch (the offset surface folds over itself)"))
    points, tets, tags = _gmsh_tetrahedralize(pts, tris, sizes, tree, mesh_size, source)
    n_skin = len(P_out)
    skin_nodes = (tags >= 1) & (tags <= n_skin)
    skull_nodes = (tags > n_skin) & (tags <= 2 * n_skin)
    vol = tet_volumes(points, tets)
    scale = mesh_size ** 3
    if np.any(vol > 0) and np.any(vol < 0):
        raise InputError(source, f"gmsh produced {min(np.count_nonzero(vol < 0), np.count_nonzero(vol > 0))} "
                                 f"inverted tetrahedra")
    if np.all(vol < 0):  # a global orientation convention, not inversion
        tets = tets[:, [0, 2, 1, 3]]
        vol = -vol
    points, tets, skull_nodes, skin_nodes, peeled = _peel_boundary_slivers(points, tets, skull_nodes, skin_nodes)
    vol = tet_volumes(points, tets)
    if np.any(vol <= 1e-9 * scale):
        raise InputError(source, f"gmsh produced {np.count_nonzero(vol <= 1e-9 * scale)} zero-volume tetrahedra")
    q = tet_quality(points, tets)
    q["peeled_boundary_slivers"] = peeled
    if q["num_inverted"]:
        raise InputError(source, f"gmsh produced {q['num_inverted']} inverted tetrahedra")
    return FleshMesh(points=points, tets=tets, skull_nodes=skull_nodes, quality=q, skin_side_nodes=skin_nodes,
                     mesh_time_s=time.perf_counter() - t0)


# ----------------------------------------------------------------------------- node classes and regions


def _closest_point_on_triangles(p, a, b, c):
    """Closest points on triangles (a, b, c) to points p, all (k, 3) (Ericson, vectorized)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
        out = a + ab * v[:, None] + ac * w[:, None]
        # edge regions
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t_ = d1 / (d1 - d3)
        out[m] = (a + ab * t_[:, None])[m]
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t_ = d2 / (d2 - d6)
        out[m] = (a + ac * t_[:, None])[m]
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        t_ = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        out[m] = (b + (c - b) * t_[:, None])[m]
    # vertex regions
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    return out


def boundary_faces(tets):
    """Boundary triangles of a tet mesh, oriented outward for positively oriented tets."""
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    key = np.sort(faces, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[cnt[inv.ravel()] == 1]


def distance_outside(points, tets, query, *, k=24) -> np.ndarray:
    """For each query point, 0 if it lies in a tet, else its distance (m) to the tet mesh boundary."""
    query = np.asarray(query, dtype=np.float64)
    P = points[tets]
    cent = P.mean(axis=1)
    tree = cKDTree(cent)
    kk = min(k, len(tets))
    _, cand = tree.query(query, k=kk)
    cand = np.asarray(cand).reshape(len(query), kk)
    # barycentric test on the candidates
    T = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]], axis=2)  # (T,3,3)
    Tinv = np.linalg.inv(T)
    inside = np.zeros(len(query), dtype=bool)
    tol = 1e-9
    for j in range(kk):
        c = cand[:, j]
        lam = np.einsum("kij,kj->ki", Tinv[c], query - P[c, 0])
        inside |= (lam.min(axis=1) >= -tol) & (lam.sum(axis=1) <= 1 + tol)
    dist = np.zeros(len(query))
    out = np.nonzero(~inside)[0]
    if len(out):
        bf = boundary_faces(tets)
        A, B, C = points[bf[:, 0]], points[bf[:, 1]], points[bf[:, 2]]
        ftree = cKDTree((A + B + C) / 3.0)
        kf = min(16, len(bf))
        _, fc = ftree.query(query[out], k=kf)
        fc = np.asarray(fc).reshape(len(out), kf)
        best = np.full(len(out), np.inf)
        sign = np.ones(len(out))
        fn = np.cross(B - A, C - A)
        for j in range(kf):
            f = fc[:, j]
            q = _closest_point_on_triangles(query[out], A[f], B[f], C[f])
            d = np.linalg.norm(query[out] - q, axis=1)
            better = d < best
            best[better] = d[better]
            sign[better] = np.sign(np.einsum("ij,ij->i", query[out] - q, fn[f]))[better]
        # a point missed by the candidate search but behind the nearest boundary face is inside
        best[sign < 0] = 0.0
        dist[out] = best
    return dist


def classify_nodes(mesh: FleshMesh, *, fixed="skull_layer", control="all", control_distance=None,
                   skin_vertices=None) -> dict:
    """Node classes (bool arrays over the N nodes, disjoint, covering all nodes).

    * ``fixed="skull_layer"``: the nodes on the inner (skull) surface -- the paper's
      "layer of nodes closest to the skull";
    * ``control="all"`` (default): every non-fixed node is a control candidate;
      ``control="skin_side"``: only non-fixed nodes within ``control_distance`` (m) of a
      skin vertex (``skin_vertices`` required) -- or of the remeshed skin surface when no
      skin vertices are given;
    * free: the rest.
    """
    n = len(mesh.points)
    if fixed != "skull_layer":
        raise InputError("nodes.fixed", f"unknown fixed-node rule {fixed!r} (known: 'skull_layer')")
    fx = np.asarray(mesh.skull_nodes, dtype=bool).copy()
    if fx.shape != (n,):
        raise InputError("nodes.fixed", "skull_nodes must be a boolean array over the mesh nodes")
    if control == "all":
        ctrl = ~fx
    elif control == "skin_side":
        if control_distance is None or not (control_distance > 0):
            raise InputError("nodes.control_distance_m", "control = 'skin_side' needs a positive control distance")
        ref = np.asarray(skin_vertices, dtype=np.float64) if skin_vertices is not None else \
            mesh.points[np.asarray(mesh.skin_side_nodes, dtype=bool)]
        d, _ = cKDTree(ref).query(mesh.points)
        ctrl = ~fx & (d <= control_distance)
    else:
        raise InputError("nodes.control", f"unknown control rule {control!r} (known: 'all', 'skin_side')")
    free = ~fx & ~ctrl
    return {"fixed": fx, "control_candidates": ctrl, "free": free}


def optimized_tets(mesh: FleshMesh, skin_vertices, moving_mask, distance) -> np.ndarray:
    """Tets whose centroid lies within ``distance`` (m) of a moving skin vertex (paper's #OT)."""
    sv = np.asarray(skin_vertices, dtype=np.float64)
    mv = np.asarray(moving_mask, dtype=bool)
    out = np.zeros(len(mesh.tets), dtype=bool)
    if not mv.any():
        return out
    cent = mesh.points[mesh.tets].mean(axis=1)
    d, _ = cKDTree(sv[mv]).query(cent, distance_upper_bound=float(distance) * (1 + 1e-12))
    return np.isfinite(d) & (d <= distance)


def moving_vertices(skin_vertices, targets: dict, threshold) -> np.ndarray:
    """Skin vertices that some target moves by more than ``threshold`` (m)."""
    sv = np.asarray(skin_vertices, dtype=np.float64)
    m = np.zeros(len(sv), dtype=bool)
    for tgt in targets.values():
        m |= np.linalg.norm(np.asarray(tgt) - sv, axis=1) > threshold
    return m


# ----------------------------------------------------------------------------- output


def write_xdmf(path, mesh: FleshMesh, node_classes: dict, optimized) -> None:
    """XDMF (+ HDF5) for ParaView: point data fixed/control/free (0/1), cell data optimized (0/1).

    Atomic: both files are written under temporary names in the same folder and then
    renamed (the .h5 first, then the .xdmf that points at it).
    """
    import meshio

    path = Path(path)
    if path.suffix != ".xdmf":
        raise InputError(path, "the mesh output must end in .xdmf")
    path.parent.mkdir(parents=True, exist_ok=True)
    h5 = path.with_suffix(".h5")
    tmpdir = tempfile.mkdtemp(prefix="." + path.stem + ".", dir=path.parent)
    tmp_x = Path(tmpdir) / path.name
    tmp_h = Path(tmpdir) / h5.name
    try:
        m = meshio.Mesh(
            mesh.points,
            [("tetra", np.asarray(mesh.tets, dtype=np.int64))],
            point_data={
                "fixed": node_classes["fixed"].astype(np.int32),
                "control": node_classes["control_candidates"].astype(np.int32),
                "free": node_classes["free"].astype(np.int32),
            },
            cell_data={"optimized": [np.asarray(optimized).astype(np.int32)]},
        )
        meshio.write(tmp_x, m, file_format="xdmf")
        if not tmp_h.exists():  # meshio names the heavy data after the xdmf file
            raise InputError(path, "meshio wrote no HDF5 file next to the XDMF")
        os.replace(tmp_h, h5)
        os.replace(tmp_x, path)
    finally:
        for f in (tmp_x, tmp_h):
            if f.exists():
                f.unlink()
        os.rmdir(tmpdir)
