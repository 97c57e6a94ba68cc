"""Where the skin faces itself across an empty gap: the two lips across an open mouth.

Two skin vertices i, j *face each other* when they are at most ``max_gap`` apart, their
vertex normals are opposed (n_i . n_j < -0.5), each lies in front of the other (the
outward side: (x_j - x_i) . n_i > 0.5 |x_j - x_i| and the same from j) and they are far
apart on the skin (more than ``FAR_RINGS`` edge rings: not two vertices of one crease).
The gap between them is empty space (outside the flesh), bounded by skin on both sides:
the slit between the upper and the lower lip, or a nostril. The mesher keeps such gaps
open (``fenics_face.scene.flesh_region``) and meshes the flesh behind them finer; the
mesh report checks that no tet bridges them and counts the tets through the flesh behind
each side (``fenics_face.io.mesh_report``).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

__all__ = ["FAR_RINGS", "vertex_normals", "facing_pairs"]

#: two vertices closer than this many edge rings on the skin are one sheet, not two facing ones
FAR_RINGS = 4


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (n, 3) of an oriented triangle surface."""
    v, t = np.asarray(vertices, dtype=np.float64), np.asarray(triangles, dtype=np.int64)
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, t[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _near_on_skin(triangles: np.ndarray, n: int, rings: int) -> sp.csr_matrix:
    """Boolean sparse (n, n): vertices within ``rings`` edge rings of each other."""
    t = np.asarray(triangles, dtype=np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    a = ((a + a.T + sp.identity(n)) > 0).astype(np.float64)
    reach = a.copy()
    for _ in range(rings - 1):
        reach = ((reach @ a) > 0).astype(np.float64)
    return reach.tocsr()


def facing_pairs(vertices: np.ndarray, triangles: np.ndarray, max_gap: float) -> np.ndarray:
    """Pairs (k, 2), i < j, of skin vertices that face each other across a gap of at most ``max_gap`` (m).

    Parameters
    ----------
    vertices : numpy.ndarray
        The skin's vertices (m), shape (n, 3), triangles oriented with outward normals.
    triangles : numpy.ndarray
        Shape (m, 3).
    max_gap : float
        The widest gap looked for (m).

    Returns
    -------
    numpy.ndarray
        int64 (k, 2); empty when the skin faces itself nowhere.
    """
    v = np.asarray(vertices, dtype=np.float64)
    nrm = vertex_normals(v, triangles)
    pairs = cKDTree(v).query_pairs(float(max_gap), output_type="ndarray")
    if not len(pairs):
        return np.zeros((0, 2), dtype=np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    d = v[j] - v[i]
    dist = np.maximum(np.linalg.norm(d, axis=1), 1e-300)
    ok = (np.einsum("ij,ij->i", nrm[i], nrm[j]) < -0.5)
    ok &= np.einsum("ij,ij->i", d, nrm[i]) > 0.5 * dist
    ok &= np.einsum("ij,ij->i", -d, nrm[j]) > 0.5 * dist
    i, j = i[ok], j[ok]
    if len(i):
        near = _near_on_skin(triangles, len(v), FAR_RINGS)
        far = np.asarray(near[i, j]).ravel() == 0
        i, j = i[far], j[far]
    return np.stack([i, j], axis=1).astype(np.int64)
