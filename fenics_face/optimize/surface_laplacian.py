"""The uniform graph Laplacian of the skin, and how lumpy a simulated skin is against the sculpt.

(L x)_i = x_i - mean of x_j over the edge neighbours j of vertex i, on the interior
vertices of the skin triangles (a vertex on a boundary edge has a one-sided neighbourhood
and no row). L x changes where the surface bends at the scale of its edges: a sculpted
crease changes it, and so does a bump left by a concentrated control load.

``laplacian_error_ratio``: mean |L x_sim - L y| / mean |L y - L x_rest| over the interior
vertices: 0 when the simulation reproduces the sculpt's surface detail, 1 when it adds as
much detail error as the sculpt has detail change (a skin left at rest gives exactly 1).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse

from ..fem.mesh_topology import surface_edges


def interior_vertices(triangles: np.ndarray, num_vertices: int) -> np.ndarray:
    """Indices of the vertices on no boundary edge (and on some triangle), in order."""
    edges, counts, _, _ = surface_edges(np.asarray(triangles, dtype=np.int64))
    interior = np.zeros(int(num_vertices), dtype=bool)
    interior[edges.ravel()] = True
    interior[edges[counts == 1].ravel()] = False
    return np.flatnonzero(interior)


def uniform_laplacian(triangles: np.ndarray, num_vertices: int) -> scipy.sparse.csr_matrix:
    """L (interior vertices x vertices) of the module docstring; row k belongs to
    ``interior_vertices(...)[k]``."""
    edges, _, _, _ = surface_edges(np.asarray(triangles, dtype=np.int64))
    n = int(num_vertices)
    i = np.concatenate([edges[:, 0], edges[:, 1]])
    j = np.concatenate([edges[:, 1], edges[:, 0]])
    A = scipy.sparse.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    rows = interior_vertices(triangles, n)
    degree = np.asarray(A[rows].sum(axis=1)).ravel()
    return (scipy.sparse.identity(n, format="csr")[rows] - scipy.sparse.diags(1.0 / degree) @ A[rows]).tocsr()


def laplacian_error_ratio(rest: np.ndarray, target: np.ndarray, simulated: np.ndarray,
                          triangles: np.ndarray, laplacian: scipy.sparse.csr_matrix | None = None) -> float:
    """mean |L x_sim - L y| / mean |L y - L x_rest| (module docstring); inf if the target
    changes no Laplacian. ``laplacian``: ``uniform_laplacian(triangles, len(rest))`` when
    the caller has it already (many frames of one skin)."""
    L = uniform_laplacian(triangles, len(rest)) if laplacian is None else laplacian
    change = np.linalg.norm(L @ (np.asarray(target) - rest), axis=1).mean()
    error = np.linalg.norm(L @ (np.asarray(simulated) - target), axis=1).mean()
    return float(error / change) if change > 0 else float("inf")
