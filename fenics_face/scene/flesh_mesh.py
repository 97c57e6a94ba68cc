"""The flesh volume: the tissue between the skin and the skull, as tetrahedra.

``build_flesh_mesh(skin_vertices, skin_triangles, thickness=..., mesh_size=..., skull=None)``
(all lengths in metres) takes a skin of any shape (overhangs such as the nose base, the
alae and the lips included) and either a thickness (the skull is then the inward offset
of the skin by that distance) or an explicit skull surface, and:

1. checks the skin: finite, no degenerate triangles, every edge in at most two
   triangles, consistently oriented with OUTWARD normals (away from the skull, as the
   ICT FaceKit winding is), not crossing itself, no hole narrower than the mesh size
   (the flesh cannot follow it), a thickness smaller than the patch, and an estimated
   tet count within ``max_tets``; a skull surface likewise, and that it neither crosses
   the skin nor lies in front of it;
2. samples the flesh region on a grid of about a third of the mesh size
   (``fenics_face.scene.flesh_region``: behind the skin, not beyond its rim walls, within
   ``thickness`` of the skin or in front of the skull; closed at half the mesh size) and
   extracts its boundary as a closed triangle surface (``fenics_face.scene.isosurface``);
3. gmsh remeshes that surface at ``mesh_size`` (discrete surfaces classified and
   reparametrized, Frontal-Delaunay) and tetrahedralizes the volume it bounds (Delaunay
   with gmsh's optimizer), keeping the surface nodes;
4. labels the boundary nodes: those within one grid spacing of the skull surface are
   the skull-side nodes, and are put exactly on it (the offset surface, or the given
   skull); those near the skin are the skin-side nodes;
5. repairs the tet shapes: flat tets with two or more faces on the boundary are peeled
   off, then the corners of the tets below the quality bars (min dihedral 5 deg, radius
   ratio 0.1; ``fenics_face.scene.tet_quality``) are moved (skull nodes along the skull);
   every tet is returned positively oriented, and the quality (with a histogram) is
   recorded.

The tets are coarser than, and independent of, the skin triangles: the skin vertices
are embedded in them (``fenics_face.fem.skin_sampling``), so the flesh boundary only has to stay
within the scene's skin tolerance of the skin. Why this design and what it was measured
against (the radial envelope it replaces, fTetWild): docs/meshing.md.
"""
from __future__ import annotations

import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..fem.mesh_topology import surface_edges
from ..fem.tet_geometry import closest_point_on_triangles
from .facing_skin import facing_pairs
from .flesh_region import flesh_field
from .isosurface import zero_level_surface
from .surface_distance import SurfaceDistance
from .tet_quality import improve_quality, quality_histogram, tet_measures, tet_quality, tet_score, tet_volumes

__all__ = [
    "FleshMesh",
    "build_flesh_mesh",
    "classify_nodes",
    "optimized_tets",
    "tet_quality",
    "tet_volumes",
    "distance_outside",
    "write_xdmf",
    "surface_edges",
    "self_intersections",
    "crossing_triangles",
    "DEFAULT_MAX_TETS",
]

#: the largest tet count a mesh size may ask for before meshing refuses (scene: [flesh] max_tets)
DEFAULT_MAX_TETS = 1_000_000
#: tets per (volume / mesh_size^3): gmsh's Delaunay in a layer (measured: 5.7 on the ICT patch)
TETS_PER_CUBE = 5.7
#: recorded with every mesh: the algorithm that made it (docs/meshing.md)
MESHER_VERSION = "distance-field + gmsh 1"
#: a skin crossing itself less deep than this fraction of the mesh size is a contact (touching lips)
CONTACT_DEPTH = 0.1
#: gmsh attempts, in order, until one succeeds: (grid stride of the boundary surface handed to
#: gmsh, feature angle in deg of its classification); gmsh's reparametrization of a patch fails
#: now and then ("Wrong topology of boundary mesh for parametrization"), depending on both
GMSH_ATTEMPTS = ((2, 60.0), (2, 40.0), (1, 60.0), (2, 90.0), (1, 40.0))


@dataclass
class FleshMesh:
    """A tetrahedral flesh mesh (SI units)."""

    points: np.ndarray  # (N, 3) m
    tets: np.ndarray  # (T, 4) int64, positively oriented
    skull_nodes: np.ndarray  # bool (N,): nodes on the inner (skull) surface
    quality: dict = field(default_factory=dict)  # tet_quality(...) + histogram, peeled slivers, moved nodes
    skin_side_nodes: np.ndarray | None = None  # bool (N,): boundary nodes near the skin
    mesh_time_s: float = 0.0
    settings: dict = field(default_factory=dict)  # what it was made from (mesher settings, m)


# ----------------------------------------------------------------------------- surface utilities


def _check_patch(v: np.ndarray, t: np.ndarray, source: str, what: str = "skin") -> None:
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(source, f"the {what} is empty or not an (n, 3) vertex array (shape {v.shape})")
    if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
        raise InputError(source, f"the {what} has no triangles (shape {t.shape})")
    if not np.all(np.isfinite(v)):
        raise InputError(source, f"{what} vertices contain NaN or infinite coordinates")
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
        raise InputError(source, f"the {what} is non-manifold: {np.count_nonzero(cnt > 2)} edge(s) are "
                                 f"shared by more than two triangles (e.g. vertices {bad[0]}-{bad[1]})")
    # consistent orientation: an interior edge must be traversed once in each direction
    fwd = directed[:, 0] < directed[:, 1]
    sfwd = np.bincount(inv, weights=fwd, minlength=len(uniq))
    interior = cnt == 2
    if np.any(sfwd[interior] != 1):
        raise InputError(source, f"the {what} triangles are not consistently oriented "
                                 f"({np.count_nonzero(sfwd[interior] != 1)} edges traversed twice the same way)")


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


def _candidate_pairs(P):
    """Index pairs (i < j) of triangles P (m, 3, 3) whose bounding spheres overlap."""
    C = P.mean(axis=1)
    R = np.linalg.norm(P - C[:, None], axis=2).max(axis=1)
    r0 = float(np.quantile(R, 0.95))
    tree = cKDTree(C)
    pairs = [tree.query_pairs(2.0 * r0, output_type="ndarray")]
    big = np.flatnonzero(R > r0)
    if len(big):
        hits = tree.query_ball_point(C[big], R[big] + R.max())
        ii = np.repeat(big, [len(h) for h in hits])
        jj = np.fromiter((j for h in hits for j in h), dtype=np.int64, count=len(ii))
        pairs.append(np.stack([np.minimum(ii, jj), np.maximum(ii, jj)], axis=1))
    pairs = np.unique(np.concatenate(pairs).reshape(-1, 2), axis=0)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    i, j = pairs[:, 0], pairs[:, 1]
    near = np.linalg.norm(C[i] - C[j], axis=1) <= R[i] + R[j]
    return i[near], j[near]


def crossing_triangles(pts_a, tris_a, pts_b=None, tris_b=None, chunk=500_000) -> np.ndarray:
    """Pairs (k, 2) of triangles that cross: within one surface (``pts_b`` None; pairs sharing
    a vertex are not tested), or between surface a and surface b (indices into each)."""
    if pts_b is None:
        P = pts_a[tris_a]
        i, j = _candidate_pairs(P)
        share = (tris_a[i][:, :, None] == tris_a[j][:, None, :]).any(axis=(1, 2))
        i, j = i[~share], j[~share]
        Q, jj = P, j
    else:
        P, Q = pts_a[tris_a], pts_b[tris_b]
        i, j = _candidate_pairs(np.concatenate([P, Q]))
        cross = (i < len(P)) & (j >= len(P))
        i, j = i[cross], j[cross] - len(P)
        jj = j
    out = []
    for s in range(0, len(i), chunk):
        a_, b_ = i[s:s + chunk], jj[s:s + chunk]
        hit = np.zeros(len(a_), dtype=bool)
        for x, y in ((0, 1), (1, 2), (2, 0)):
            hit |= _segments_cross_triangles(P[a_, x], P[a_, y], Q[b_, 0], Q[b_, 1], Q[b_, 2])
            hit |= _segments_cross_triangles(Q[b_, x], Q[b_, y], P[a_, 0], P[a_, 1], P[a_, 2])
        out.append(np.stack([a_[hit], b_[hit]], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 2), dtype=np.int64)


def self_intersections(pts, tris) -> np.ndarray:
    """Pairs (k, 2) of triangles that do not share a vertex but cross each other."""
    return crossing_triangles(pts, tris)

def _loops(t):
    """Boundary loops as ordered vertex lists (following the triangles' edge direction);
    None if a boundary vertex is pinched (two loops touch there)."""
    uniq, cnt, directed, inv = surface_edges(t)
    be = directed[(cnt == 1)[inv]]
    nxt = {}
    for a_, b_ in be:
        if int(a_) in nxt:
            return None
        nxt[int(a_)] = int(b_)
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, k = [], start
        while k not in seen:
            seen.add(k)
            loop.append(k)
            k = nxt.get(k, start)
        loops.append(np.asarray(loop))
    return loops


def _check_holes(v, t, mesh_size, source):
    """Boundary loops narrower than the mesh size (other than the largest, the rim): the
    flesh cannot follow such a hole, so the skin must close it."""
    loops = _loops(t)
    if loops is None:
        raise InputError(source, "the skin has a pinched boundary vertex (two boundary loops touch there)")
    if len(loops) < 1:
        raise InputError(source, "the skin has no boundary: a closed surface is not a skin patch "
                                 "(the flesh lies behind the skin and is closed by side walls at its rim)")
    lengths = [float(np.linalg.norm(v[np.roll(lp, -1)] - v[lp], axis=1).sum()) for lp in loops]
    rim = int(np.argmax(lengths))
    for k, lp in enumerate(loops):
        if k == rim:
            continue
        width = float(np.ptp(v[lp], axis=0).max())
        if width < mesh_size:
            c = v[lp].mean(axis=0) * 100.0
            raise InputError(source, (
                f"the skin has a hole (a boundary loop of {len(lp)} edges, {width * 1000:.1f} mm across) at "
                f"({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) cm, narrower than the mesh size {mesh_size * 1000:.1f} mm: "
                f"the flesh cannot follow it, so the skin needs a closed rim there (fill the hole)"))


def _crossing_depth(v, t, pairs):
    """Per crossing pair: how deep the shallower of the two triangles reaches behind the other (m)."""
    P = v[t]
    fn = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    a, b = pairs[:, 0], pairs[:, 1]
    ha = np.einsum("kij,kj->ki", P[a] - P[b][:, :1], fn[b]).min(axis=1)
    hb = np.einsum("kij,kj->ki", P[b] - P[a][:, :1], fn[a]).min(axis=1)
    return np.minimum(np.maximum(-ha, 0.0), np.maximum(-hb, 0.0))


def _check_no_crossing(v, t, source, what, contact_depth=0.0):
    """A surface that crosses itself is refused, unless every crossing is a contact: two sheets facing
    each other (normals more than 120 deg apart) that overlap by no more than ``contact_depth`` (m),
    as the ICT lips, pressed together, do by 0.14 mm. Returns the number of contact pairs and their
    largest depth (m)."""
    bad = self_intersections(v, t)
    if not len(bad):
        return 0, 0.0
    depth = _crossing_depth(v, t, bad)
    P = v[t]
    fn = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    facing = np.einsum("ij,ij->i", fn[bad[:, 0]], fn[bad[:, 1]]) < -0.5      # two sheets pressed together
    depth = np.where(facing, depth, np.inf)
    if depth.max() > contact_depth:
        k = int(np.argmax(depth))
        if not np.isfinite(depth[k]):
            c = v[t[bad[k]]].mean(axis=(0, 1)) * 100.0
            raise InputError(source, (
                f"the {what} intersects itself ({len(bad)} crossing triangle pairs, {np.count_nonzero(~facing)} "
                f"of them passing through each other rather than pressed together, e.g. triangles {bad[k, 0]} "
                f"and {bad[k, 1]} near ({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) cm)"))
        c = v[t[bad[k]]].mean(axis=(0, 1)) * 100.0
        raise InputError(source, (
            f"the {what} intersects itself ({len(bad)} crossing triangle pairs, up to {depth.max() * 1000:.2f} mm "
            f"deep, near ({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) cm; contacts up to {contact_depth * 1000:.2f} mm "
            f"deep are accepted)"))
    return len(bad), float(depth.max())


def _area(v, t):
    return 0.5 * float(np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1).sum())


# ----------------------------------------------------------------------------- gmsh


def _gmsh_session():
    import gmsh

    gmsh.initialize([], readConfigFiles=False)
    gmsh.option.setNumber("General.Terminal", 0)
    gmsh.option.setNumber("General.Verbosity", 0)
    return gmsh




class _GmshFailed(Exception):
    pass


@dataclass
class _LipRefinement:
    """Finer tets at the lips: ``size`` (m) within ``reach`` (m) of the lip points (m, (k, 3)),
    growing linearly to ``mesh_size`` at twice that distance."""

    points: np.ndarray
    size: float
    reach: float
    mesh_size: float


def _gmsh_lip_field(gmsh, lips: _LipRefinement) -> None:
    """gmsh's background size field for ``lips``: a Threshold of the Distance to the lip points
    (free geometric points, in no surface: gmsh meshes no tet at them)."""
    tags = [gmsh.model.geo.addPoint(*map(float, p)) for p in lips.points]
    gmsh.model.geo.synchronize()
    f = gmsh.model.mesh.field
    dist = f.add("Distance")
    f.setNumbers(dist, "PointsList", tags)
    thr = f.add("Threshold")
    f.setNumber(thr, "InField", dist)
    for name, value in (("SizeMin", lips.size), ("SizeMax", lips.mesh_size), ("DistMin", lips.reach),
                        ("DistMax", 2.0 * lips.reach)):
        f.setNumber(thr, name, value)
    f.setAsBackgroundMesh(thr)


def _gmsh_remesh_and_fill(pts, tris, mesh_size, feature_angle_deg, lips=None):
    """gmsh: remesh the closed surface (pts, tris) at ``mesh_size`` and tetrahedralize inside.

    The surface is split into patches at edges sharper than ``feature_angle_deg`` (and
    further where gmsh needs it to reparametrize each patch by one map). ``lips`` (a
    ``_LipRefinement``, optional) makes the tets finer near the lips. Returns
    (points, tets); raises _GmshFailed with gmsh's message."""
    gmsh = _gmsh_session()
    try:
        gmsh.model.add("flesh")
        s = gmsh.model.addDiscreteEntity(2)
        gmsh.model.mesh.addNodes(2, s, np.arange(1, len(pts) + 1, dtype=np.uint64), pts.ravel())
        gmsh.model.mesh.addElementsByType(s, 2, [], (tris + 1).astype(np.uint64).ravel())
        # split into patches gmsh can reparametrize (feature edges at 40 deg), then remesh them
        gmsh.model.mesh.classifySurfaces(math.radians(feature_angle_deg), True, True, math.pi)
        gmsh.model.mesh.createGeometry()
        surfaces = [tag for _, tag in gmsh.model.getEntities(2)]
        loop = gmsh.model.geo.addSurfaceLoop(surfaces)
        gmsh.model.geo.addVolume([loop])
        gmsh.model.geo.synchronize()
        if lips is not None:
            _gmsh_lip_field(gmsh, lips)
        size_min = mesh_size / 3.0 if lips is None else min(mesh_size / 3.0, lips.size / 2.0)
        for name, value in (("Mesh.MeshSizeMax", mesh_size), ("Mesh.MeshSizeMin", size_min),
                            ("Mesh.MeshSizeFromCurvature", 0), ("Mesh.MeshSizeExtendFromBoundary", 0),
                            ("Mesh.MeshSizeFromPoints", 0), ("Mesh.Algorithm", 6), ("Mesh.Algorithm3D", 1),
                            ("Mesh.Optimize", 1), ("General.NumThreads", 1), ("Mesh.RandomSeed", 1)):
            gmsh.option.setNumber(name, value)
        gmsh.model.mesh.generate(3)
        ntags, coords, _ = gmsh.model.mesh.getNodes()
        _, tnodes = gmsh.model.mesh.getElementsByType(4)
    except Exception as exc:
        raise _GmshFailed(str(exc)) from None
    finally:
        gmsh.finalize()
    tet_tags = np.asarray(tnodes, dtype=np.int64).reshape(-1, 4)
    if len(tet_tags) == 0:
        raise _GmshFailed("no tetrahedra")
    ntags = np.asarray(ntags, dtype=np.int64)
    coords = np.asarray(coords, dtype=np.float64).reshape(-1, 3)
    lookup = np.full(ntags.max() + 1, -1, dtype=np.int64)
    lookup[ntags] = np.arange(len(ntags))
    used = np.unique(lookup[tet_tags])
    new = np.full(len(ntags), -1, dtype=np.int64)
    new[used] = np.arange(len(used))
    tets = new[lookup[tet_tags]]
    points = coords[used]
    vol = tet_volumes(points, tets)
    if np.all(vol < 0):  # a global orientation convention, not inversion
        tets = tets[:, [0, 2, 1, 3]]
    return points, tets


def _boundary_nodes(tets, n):
    on = np.zeros(n, dtype=bool)
    on[boundary_faces(tets).ravel()] = True
    return on


# ----------------------------------------------------------------------------- the mesher


def _check_size(name, val, source):
    if isinstance(val, bool) or not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
        raise InputError(source, f"{name} must be a positive length in metres, got {val!r}")
    return float(val)


def _skull_surface(skull, source):
    """(vertices, triangles) of an explicit skull, checked like the skin (it may be closed)."""
    try:
        kv, kt = skull
    except (TypeError, ValueError):
        raise InputError(source, "the skull must be given as (vertices, triangles)") from None
    kv = np.asarray(kv, dtype=np.float64)
    kt = np.asarray(kt)
    if kt.size and not np.issubdtype(kt.dtype, np.integer):
        raise InputError(source, f"skull triangles must be integer indices, got {kt.dtype}")
    kt = kt.astype(np.int64)
    _check_patch(kv, kt, source, what="skull")
    _check_no_crossing(kv, kt, source, "skull surface")
    return kv, kt


@dataclass
class _Layer:
    """The checked flesh layer (step 1): the skin's used vertices and triangles, its distance
    field, and either the thickness (m) or the skull's distance field; ``depth`` (m) is the
    thickness or the skull's largest distance behind the skin."""

    vs: np.ndarray
    ts: np.ndarray
    skin: SurfaceDistance
    thickness: float | None
    skull_sd: SurfaceDistance | None
    depth: float
    contacts: tuple          # (contact pairs, their largest depth m) where the skin touches itself


def _skin_arrays(skin_vertices, skin_triangles, source):
    """The skin as (float64 vertices, int64 triangles); triangles must be integers."""
    v = np.asarray(skin_vertices, dtype=np.float64)
    t = np.asarray(skin_triangles)
    if t.size and not np.issubdtype(t.dtype, np.integer):
        raise InputError(source, f"skin triangles must be integer indices, got {t.dtype}")
    return v, t.astype(np.int64)


def _checked_skin(v, t, mesh_size, source):
    """Step 1, the skin: (used vertices, triangles reindexed to them, patch size m, contacts)."""
    _check_patch(v, t, source)
    used = np.unique(t)  # only the vertices used by triangles take part in the surface
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    vs, ts = v[used], remap[t]
    size = float(np.ptp(vs, axis=0).max())
    if mesh_size > 0.5 * size:
        raise InputError(source, f"mesh size {mesh_size * 1000:.1f} mm is too large for the skin patch "
                                 f"({size * 1000:.1f} mm across): it would give no usable tetrahedra")
    contacts = _check_no_crossing(vs, ts, source, "skin", CONTACT_DEPTH * mesh_size)
    _check_holes(vs, ts, mesh_size, source)
    return vs, ts, size, contacts


def _checked_skull(vs, ts, skin, skull, mesh_size, ksrc):
    """Step 1, an explicit skull: (its distance field, the layer's depth m), checked to lie
    behind the skin, not crossing or touching it."""
    kv, kt = _skull_surface(skull, ksrc)
    cross = crossing_triangles(vs, ts, kv, kt)
    if len(cross):
        c = vs[ts[cross[:, 0]]].mean(axis=(0, 1)) * 100.0
        raise InputError(ksrc, (f"the skull crosses the skin ({len(cross)} crossing triangle pairs, near "
                                f"({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) cm): it must lie behind the skin"))
    skull_sd = SurfaceDistance(kv, kt)
    dk, _, side_k, rim_k, _ = skull_sd.query(vs)
    wrong = (side_k < 0) & ~rim_k
    if np.count_nonzero(wrong) or np.count_nonzero(rim_k) == len(vs):
        raise InputError(ksrc, (
            f"the skull lies outside the skin: {np.count_nonzero(wrong)} of {len(vs)} skin vertices are on "
            f"its inner side (the skull must lie behind the skin, with its normals pointing towards it)"))
    ds, _, side_s, rim_s, _ = skin.query(kv)
    front = (side_s > 0) & ~rim_s & (ds > 1e-9)
    if np.count_nonzero(front):
        raise InputError(ksrc, (
            f"the skull lies outside the skin: {np.count_nonzero(front)} of {len(kv)} skull vertices lie in "
            f"front of the skin (the skull must lie behind it)"))
    covered = ~rim_k
    if dk[covered].min() < 0.1 * mesh_size:
        i = int(np.flatnonzero(covered)[np.argmin(dk[covered])])
        c = vs[i] * 100.0
        raise InputError(ksrc, (
            f"the skull touches the skin ({dk[i] * 1000:.2f} mm from it at ({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) "
            f"cm; at least a tenth of the mesh size, {0.1 * mesh_size * 1000:.2f} mm, is needed)"))
    return skull_sd, float(np.max(dk[covered]))


def _checked_layer(v, t, thickness, mesh_size, skull, source, ksrc, max_tets):
    """Step 1: the skin, the thickness or skull, and the tet count the mesh size asks for."""
    vs, ts, size, contacts = _checked_skin(v, t, mesh_size, source)
    skin = SurfaceDistance(vs, ts)
    if skull is None:
        if thickness > 0.5 * size:
            raise InputError(source, (
                f"thickness {thickness * 1000:.1f} mm is larger than the patch allows ({size * 1000:.1f} mm "
                f"across; at most half of it): the flesh would be a lump, not a layer under the skin"))
        depth = thickness
        skull_sd = None
    else:
        skull_sd, depth = _checked_skull(vs, ts, skin, skull, mesh_size, ksrc)
        thickness = None
    est = TETS_PER_CUBE * _area(vs, ts) * depth / mesh_size ** 3
    if est > max_tets:
        raise InputError(source, (f"mesh size {mesh_size * 1000:.2f} mm would give about {est:,.0f} tets, more "
                                  f"than the limit of {max_tets:,} ([flesh] max_tets): use a larger mesh size"))
    return _Layer(vs, ts, skin, thickness, skull_sd, depth, contacts)


def _lip_refinement(layer: _Layer, mesh_size, lip_mesh_size, source):
    """The lips to keep apart and mesh finer (``lip_mesh_size`` m; None: none): the skin
    vertices facing another part of the skin across a gap narrower than the mesh size
    (``facing_skin.facing_pairs``: the gaps the closing would fill), refined within one mesh size."""
    if lip_mesh_size is None:
        return None
    lip_mesh_size = _check_size("lip_mesh_size", lip_mesh_size, source)
    if lip_mesh_size > mesh_size:
        raise InputError(source, f"lip_mesh_size {lip_mesh_size * 1000:.2f} mm must not exceed the mesh size "
                                 f"{mesh_size * 1000:.2f} mm")
    pairs = facing_pairs(layer.vs, layer.ts, mesh_size)
    return _LipRefinement(points=layer.vs[np.unique(pairs)], size=lip_mesh_size, reach=mesh_size,
                          mesh_size=mesh_size)


def _flesh_region(layer: _Layer, mesh_size, ksrc, lips=None):
    """Step 2: the flesh region sampled on a grid (``flesh_region.flesh_field``) and the
    grid spacing asked for (m); with ``lips`` the grid resolves a third of the lip size and
    the closing keeps the gap between the lips open."""
    spacing = min(mesh_size / 3.0, layer.depth / 5.0)   # the layer at least five grid cells thick
    if lips is not None:
        spacing = min(spacing, lips.size / 3.0)
    field_ = flesh_field(layer.skin, thickness=layer.thickness, mesh_size=mesh_size, spacing=spacing,
                         skull=layer.skull_sd, depth=layer.depth,
                         keep_open=lips.points if lips is not None else None)
    if field_.touches_border:
        raise InputError(ksrc, "the skull does not close the flesh: behind part of the skin no skull surface "
                               "is found (the skull must cover the whole patch)")
    return field_, spacing


def _tetrahedralize(field_, mesh_size, source, lips=None):
    """Steps 2-3: the region's boundary surface, remeshed and filled by gmsh (GMSH_ATTEMPTS in
    turn until one succeeds), and the flat boundary tets peeled off. Returns (points, tets,
    peeled, failed attempts' messages, the surface stride and feature angle that worked)."""
    points = tets = None
    errors = []
    # with lips kept apart the surface is taken on the full grid first: a coarser one closes the
    # gap near the mouth corners
    attempts = GMSH_ATTEMPTS if lips is None else sorted(GMSH_ATTEMPTS, key=lambda a: a[0])
    for stride, angle in attempts:
        # the boundary is extracted on every stride-th grid point (gmsh's classification of the
        # surface takes most of the meshing time, and grows with its triangle count)
        P, T = zero_level_surface(field_.phi[::stride, ::stride, ::stride], field_.origin, field_.spacing * stride)
        if len(T) == 0:
            raise InputError(source, "no flesh region behind the skin (is the skin wound inward?)")
        try:
            points, tets = _gmsh_remesh_and_fill(P, T, mesh_size, angle, lips)
            break
        except _GmshFailed as exc:
            errors.append(f"{exc} (surface grid {field_.spacing * stride * 1000:.2f} mm, feature angle {angle:g} deg)")
    if points is None:
        raise InputError(source, f"gmsh failed to mesh the flesh at mesh size {mesh_size * 1000:.2f} mm: "
                                 + "; ".join(errors))
    points, tets, peeled = _peel_boundary_slivers(points, tets)
    return points, tets, peeled, errors, stride, angle


def _label_boundary(points, tets, layer: _Layer, spacing):
    """Step 4: the skull-side boundary nodes (put exactly on the skull: ``points`` is changed)
    and the skin-side ones. Returns (on_skull, skin_side, project) with ``project(ids, xyz)``
    the skull nodes' projection onto the skull."""
    skin, thickness, skull_sd = layer.skin, layer.thickness, layer.skull_sd
    bnd = _boundary_nodes(tets, len(points))
    delta = 1.0 * spacing
    ds, qs, side, rim, _ = skin.query(points)
    if skull_sd is None:
        on_skull = bnd & (side < 0) & (np.abs(ds - thickness) <= delta)

        def project(ids, xyz):
            # to the point at the thickness along the line from the closest skin point; repeated,
            # as the closest point of the moved point can differ (near edges and vertices)
            for _ in range(4):
                q = skin.closest_exact(xyz)
                u = xyz - q
                xyz = q + thickness * u / np.maximum(np.linalg.norm(u, axis=1), 1e-300)[:, None]
            return xyz
    else:
        dk, _, _, _, _ = skull_sd.query(points)
        on_skull = bnd & (dk <= delta)

        def project(ids, xyz):
            return skull_sd.closest_exact(xyz)
    skin_side = bnd & ~on_skull & (ds <= delta)
    sk = np.flatnonzero(on_skull)
    points[sk] = project(sk, points[sk])
    return on_skull, skin_side, project


def _repair_shapes(points, tets, on_skull, skin_side, project):
    """Step 5: move the corners of the tets below the quality bars (skull nodes along the
    skull), peel the flat boundary tets; as a last resort release the skull nodes of the
    slivers left. Returns (points, tets, on_skull, skin_side, peeled, moved, released)."""
    def project_some(ids, xyz):
        out = np.array(xyz)
        m = on_skull[ids]
        if m.any():
            out[m] = project(ids[m], xyz[m])
        return out

    points, moved = improve_quality(points, tets, np.ones(len(points), dtype=bool), project=project_some)
    points, tets, on_skull, skin_side, peeled = _peel_boundary_slivers(points, tets, on_skull, skin_side)
    bad = tet_score(points, tets) < 1.0
    if not bad.any():
        return points, tets, on_skull, skin_side, peeled, moved, 0
    # last resort: a sliver pressed flat onto the skull by its four skull nodes cannot be mended
    # along the skull; its skull nodes leave the skull (they become flesh nodes next to it)
    released = np.zeros(len(points), dtype=bool)
    released[np.unique(tets[bad])] = True
    released &= on_skull
    on_skull = on_skull & ~released
    points, moved2 = improve_quality(points, tets, np.ones(len(points), dtype=bool), project=project_some)
    moved += moved2
    points, tets, on_skull, skin_side, peeled2 = _peel_boundary_slivers(points, tets, on_skull, skin_side)
    return points, tets, on_skull, skin_side, peeled + peeled2, moved, int(np.count_nonzero(released))


def build_flesh_mesh(skin_vertices, skin_triangles, *, thickness=0.015, mesh_size=0.005, skull=None,
                     source="skin", skull_source=None, max_tets=DEFAULT_MAX_TETS,
                     lip_mesh_size=None) -> FleshMesh:
    """Tetrahedralize the flesh under a skin patch (the steps of the module docstring).

    Parameters
    ----------
    skin_vertices : (n, 3) array
        The skin (m), outward normals (away from the skull).
    skin_triangles : (m, 3) int array
        Its triangles.
    thickness : float
        The flesh's depth behind the skin (m) when no skull is given.
    mesh_size : float
        The tet size (m).
    skull : (vertices, triangles), optional
        An explicit skull surface (m, normals towards the skin); the flesh reaches down to it.
    source, skull_source : str
        Where the skin and the skull came from, for the messages.
    max_tets : int
        The largest tet count the mesh size may ask for.
    lip_mesh_size : float, optional
        Keep the lips apart and mesh them finer (m): where the skin faces itself across a gap
        narrower than the mesh size (the lips of an open mouth, ``facing_skin``) the closing
        leaves the gap empty and the tets are this size within one mesh size of it. None: the
        closing fills every gap narrower than a tet (the lips of a closed mouth are joined).

    Returns
    -------
    FleshMesh

    Raises
    ------
    InputError
        A skin or skull the flesh cannot be meshed under (module docstring, step 1), or a
        mesh gmsh cannot make.
    """
    t0 = time.perf_counter()
    v, t = _skin_arrays(skin_vertices, skin_triangles, source)
    mesh_size = _check_size("mesh_size", mesh_size, source)
    if skull is None:
        thickness = _check_size("thickness", thickness, source)
    ksrc = skull_source or source
    layer = _checked_layer(v, t, thickness, mesh_size, skull, source, ksrc, max_tets)
    lips = _lip_refinement(layer, mesh_size, lip_mesh_size, source)
    field_, spacing = _flesh_region(layer, mesh_size, ksrc, lips)
    points, tets, peeled, errors, stride, angle = _tetrahedralize(field_, mesh_size, source, lips)
    on_skull, skin_side, project = _label_boundary(points, tets, layer, spacing)
    points, tets, on_skull, skin_side, peeled2, moved, released_n = _repair_shapes(
        points, tets, on_skull, skin_side, project)
    peeled += peeled2
    vol = tet_volumes(points, tets)
    scale = mesh_size ** 3
    if np.any(vol <= 1e-9 * scale):
        raise InputError(source, f"the mesher produced {np.count_nonzero(vol <= 1e-9 * scale)} flat or inverted "
                                 f"tetrahedra at mesh size {mesh_size * 1000:.2f} mm")
    q = tet_quality(points, tets)
    q["histogram"] = quality_histogram(points, tets)
    q["peeled_boundary_slivers"] = int(peeled)
    q["nodes_moved_for_quality"] = int(moved)
    q["skull_nodes_released_for_quality"] = released_n
    settings = {"mesher": MESHER_VERSION, "mesh_size_m": mesh_size,
                "thickness_m": layer.thickness, "grid_spacing_m": spacing, "skull": skull is not None,
                "skin_contact_pairs": layer.contacts[0], "skin_contact_depth_m": layer.contacts[1],
                "gmsh_attempts_failed": len(errors), "gmsh_surface_stride": stride, "gmsh_feature_angle_deg": angle}
    if lips is not None:
        settings.update(lip_mesh_size_m=lips.size, lip_vertices=int(len(lips.points)))
    return FleshMesh(points=points, tets=tets, skull_nodes=on_skull, quality=q, skin_side_nodes=skin_side,
                     mesh_time_s=time.perf_counter() - t0, settings=settings)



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
        md = tet_measures(points, tets)[1]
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




# ----------------------------------------------------------------------------- node classes and regions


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
            q = closest_point_on_triangles(query[out], A[f], B[f], C[f])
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
    """XDMF (+ HDF5) for ParaView: point data fixed/control/free (+ mandible when the classes have it)
    (0/1), cell data optimized (0/1).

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
        point_data = {
            "fixed": node_classes["fixed"].astype(np.int32),
            "control": node_classes["control_candidates"].astype(np.int32),
            "free": node_classes["free"].astype(np.int32),
        }
        if "mandible" in node_classes:
            point_data["mandible"] = node_classes["mandible"].astype(np.int32)
        m = meshio.Mesh(
            mesh.points,
            [("tetra", np.asarray(mesh.tets, dtype=np.int64))],
            point_data=point_data,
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
