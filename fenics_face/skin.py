"""The embedded (non-conforming) skin: sampling the displacement at skin vertices.

The skin surface is not part of the tet mesh; each skin vertex is located in a tet
(bounding-box tree + exact point-in-cell test, through ``compat``) and carries the
barycentric weights of that tet's four nodes. That gives the sparse sampling operator B
with

    x_s = X_s + B u          (skin positions, m; u the displacement dof array)

and the same B serves every Jacobian (dx_s/dp = B du/dp). For a P2 model (straight tets)
B holds the ten P2 basis functions of the tet at the vertex instead, functions of the same
barycentric coordinates (``fenics_face.higher_order.p2_basis``); u stays linear in the
dofs, so B is still exact. A vertex that lies just outside
the (coarser) tet mesh uses its nearest tet with extrapolated barycentric weights; the
largest such distance is reported, and beyond ``tolerance`` the build fails with an
InputError.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse

from . import compat
from .errors import InputError


@dataclass
class SamplingOperator:
    """B (3 n_skin x n_dofs, CSR) and how each skin vertex was located."""

    matrix: scipy.sparse.csr_matrix
    rest_positions: np.ndarray      # (n, 3) skin vertices X_s, m
    cells: np.ndarray               # (n,) local DOLFINx cell holding (or nearest to) each vertex
    weights: np.ndarray             # (n, 4) barycentric weights (extrapolated outside); P1: B's values
    outside_distance: np.ndarray    # (n,) m, 0 for vertices inside the mesh

    @property
    def max_outside_distance(self) -> float:
        return float(self.outside_distance.max(initial=0.0))

    def positions(self, u_dofs: np.ndarray) -> np.ndarray:
        """Deformed skin positions (n, 3), m."""
        return self.rest_positions + (self.matrix @ u_dofs).reshape(-1, 3)


def _barycentric(vertices: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of points (n,3) in tets with vertices (n,4,3)."""
    T = np.transpose(vertices[:, 1:] - vertices[:, :1], (0, 2, 1))  # (n, 3, 3) columns = edges
    lam = np.linalg.solve(T, (points - vertices[:, 0])[..., None])[..., 0]
    return np.column_stack([1.0 - lam.sum(axis=1), lam])


def _distance_to_tets(vertices: np.ndarray, points: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Distance from each point to its tet (0 when inside), by projection onto the faces."""
    dist = np.zeros(len(points))
    outside = np.where(bary.min(axis=1) < -1e-12)[0]
    faces = ((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2))
    for i in outside:
        best = np.inf
        for f in faces:
            best = min(best, _point_triangle_distance(points[i], vertices[i, list(f)]))
        dist[i] = best
    return dist


def _point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> float:
    """Euclidean distance from p to the closed triangle tri (3, 3)."""
    a, b, c = tri
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return float(np.linalg.norm(ap))
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return float(np.linalg.norm(bp))
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        v = d1 / (d1 - d3)
        return float(np.linalg.norm(p - (a + v * ab)))
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return float(np.linalg.norm(cp))
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        w = d2 / (d2 - d6)
        return float(np.linalg.norm(p - (a + w * ac)))
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return float(np.linalg.norm(p - (b + w * (c - b))))
    denom = 1.0 / (va + vb + vc)
    v, w = vb * denom, vc * denom
    return float(np.linalg.norm(p - (a + ab * v + ac * w)))


def build_sampling_operator(model, skin_vertices: np.ndarray, *, tolerance: float = 2e-3,
                            source: str = "skin") -> SamplingOperator:
    """Locate skin vertices (n, 3), m, in the model's tet mesh and build B.

    Raises InputError (naming ``source``) if a vertex lies more than ``tolerance`` (m)
    outside the tet mesh.
    """
    pts = np.ascontiguousarray(skin_vertices, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(source, f"skin vertices must be a non-empty (n, 3) array, got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InputError(source, "skin vertices contain NaN or infinite coordinates")
    mesh = model.mesh
    tree = compat.bounding_box_tree(mesh)
    colliding = compat.cells_containing(mesh, tree, pts)
    cells = np.full(len(pts), -1, dtype=np.int64)
    for i in range(len(pts)):
        links = colliding.links(i)
        if len(links):
            cells[i] = links[0]
    missing = np.where(cells < 0)[0]
    if len(missing):
        cells[missing] = compat.closest_cells(mesh, tree, pts[missing])
    coords = compat.cell_vertex_coordinates(mesh)[cells]
    bary = _barycentric(coords, pts)
    dist = np.zeros(len(pts))
    if len(missing):
        dist[missing] = _distance_to_tets(coords[missing], pts[missing], bary[missing])
    worst = int(np.argmax(dist))
    if dist[worst] > tolerance:
        raise InputError(source, f"skin vertex {worst} lies {dist[worst] * 1e3:.2f} mm outside the "
                                 f"tet mesh (tolerance {tolerance * 1e3:.2f} mm); the flesh volume does "
                                 f"not cover the skin")
    if model.degree == 1:
        blocks = compat.cell_block_dofs(model.V)[cells]            # (n, 4)
        basis = bary
    else:                                                          # P2: (n, 10)
        from .higher_order import p2_basis

        blocks = compat.cell_dof_blocks(model.V)[cells]
        basis = p2_basis(bary)
    n, k = basis.shape
    rows = (3 * np.arange(n)[:, None, None] + np.arange(3)[None, None, :]).repeat(k, axis=1)
    cols = 3 * blocks[:, :, None] + np.arange(3)[None, None, :]
    vals = np.broadcast_to(basis[:, :, None], (n, k, 3))
    B = scipy.sparse.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * n, model.num_dofs))
    return SamplingOperator(B, pts.copy(), cells, bary, dist)
