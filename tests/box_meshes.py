"""Small tetrahedral boxes and skin grids over them, as plain NumPy arrays (test helpers).

Meshes are returned as ``(points, tets)``: points (N, 3) float64 in metres, tets (T, 4)
int64 node indices, the same input format ``fenics_face.fem.model.FleshModel`` takes. They are
built with DOLFINx's ``create_box`` (``compat.box_tet_mesh``, serial), so they need no gmsh
and no files.
"""
from __future__ import annotations

import numpy as np

from fenics_face.fem.compat import box_tet_mesh

#: Extent (m) and cell counts of the default box: a 2 cm x 2 cm x 1 cm slab of "flesh".
BOX_EXTENT = ((0.0, 0.0, 0.0), (0.02, 0.02, 0.01))
BOX_CELLS = (4, 4, 2)


def make_box_mesh(extent=BOX_EXTENT, cells=BOX_CELLS) -> tuple[np.ndarray, np.ndarray]:
    """(points, tets) of a box split into 6 tets per hexahedron (every node used)."""
    return box_tet_mesh(extent, cells)


def shuffled_box_mesh(extent, cells, rng) -> tuple[np.ndarray, np.ndarray]:
    """``make_box_mesh`` with its nodes and tets in a random order (``rng``), so that the input
    order differs from DOLFINx's on any number of ranks."""
    points, tets = make_box_mesh(extent, cells)
    perm = rng.permutation(len(points))           # new index of old node
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(points))
    return points[inv], perm[tets][rng.permutation(len(tets))]


def box_boundary_nodes(points: np.ndarray, extent=BOX_EXTENT) -> np.ndarray:
    """Indices of the nodes on the surface of an axis-aligned box mesh."""
    lo, hi = np.asarray(extent[0]), np.asarray(extent[1])
    tol = 1e-9 * float(np.max(hi - lo))
    on = np.any((np.abs(points - lo) < tol) | (np.abs(points - hi) < tol), axis=1)
    return np.flatnonzero(on)


def grid_surface(nx: int, ny: int, z: float, lo=(0.003, 0.003), hi=(0.017, 0.017)):
    """A triangulated nx x ny grid of points at height z (m), counter-clockwise seen from +z:
    a skin embedded in the default box."""
    xs, ys = np.linspace(lo[0], hi[0], nx), np.linspace(lo[1], hi[1], ny)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)])
    idx = np.arange(nx * ny).reshape(nx, ny)
    tris = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            tris += [(a, b, c), (a, c, d)]
    return pts, np.array(tris, dtype=np.int64)


def affine_field(model, rng):
    """(A, c, u dofs) of a random affine displacement u = A X + c (strain ~ 5 %) on ``model``."""
    A = 0.05 * rng.standard_normal((3, 3))
    c = 1e-3 * rng.standard_normal(3)
    return A, c, model.to_dofs(model.points @ A.T + c)
