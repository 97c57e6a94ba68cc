"""Unit face normals of a triangulated surface and their exact Jacobian.

n_t = e1 x e2 / |e1 x e2| with e1 = x1 - x0, e2 = x2 - x0 for triangle t = (x0, x1, x2).
With m = e1 x e2, dn = (I - n n^T) dm / |m| and dm = -[e2]x de1 + [e1]x de2, where [a]x
is the cross-product matrix of a. The Jacobian is a sparse (3 T x 3 V) matrix in
vertex-major order (row 3 t + i, column 3 v + j).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse

from ..errors import InputError


def _cross_matrix(a: np.ndarray) -> np.ndarray:
    """[a]x for each row of a (n, 3): (n, 3, 3)."""
    z = np.zeros(len(a))
    return np.stack([np.stack([z, -a[:, 2], a[:, 1]], axis=1),
                     np.stack([a[:, 2], z, -a[:, 0]], axis=1),
                     np.stack([-a[:, 1], a[:, 0], z], axis=1)], axis=1)


def degenerate_triangles(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The triangles whose normal is undefined.

    Zero area against the triangle's own edges (sin of its angle at vertex 0 below 1e-12),
    or a zero-length edge.

    Parameters
    ----------
    positions : numpy.ndarray
        Vertex positions (m), shape (V, 3).
    triangles : numpy.ndarray
        Vertex indices per triangle, shape (T, 3).

    Returns
    -------
    numpy.ndarray
        Their indices.
    """
    x = np.asarray(positions, dtype=np.float64)[np.asarray(triangles, dtype=np.int64)]
    norm = np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), axis=1)
    edges = np.linalg.norm(x[:, 1] - x[:, 0], axis=1) * np.linalg.norm(x[:, 2] - x[:, 0], axis=1)
    return np.where(~(norm > 1e-12 * edges) | ~(edges > 0))[0]


def face_normals(positions: np.ndarray, triangles: np.ndarray, *, source: str = "skin") -> np.ndarray:
    """Unit normals of the triangles (right-handed in the vertex order).

    Parameters
    ----------
    positions : numpy.ndarray
        Vertex positions (m), shape (V, 3).
    triangles : numpy.ndarray
        Vertex indices per triangle, shape (T, 3).
    source : str
        What an error names.

    Returns
    -------
    numpy.ndarray
        Shape (T, 3).

    Raises
    ------
    InputError
        Degenerate triangles (``degenerate_triangles``).
    """
    x = positions[triangles]
    m = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    norm = np.linalg.norm(m, axis=1)
    bad = degenerate_triangles(positions, triangles)
    if len(bad):
        raise InputError(source, f"{len(bad)} degenerate (zero-area) triangles, e.g. triangle {bad[0]}: "
                                 f"face normals are undefined there")
    return m / norm[:, None]


def normals_jacobian(positions: np.ndarray, triangles: np.ndarray, *, source: str = "skin") -> scipy.sparse.csr_matrix:
    """The derivative of the face normals in the vertex positions.

    Parameters
    ----------
    positions : numpy.ndarray
        Vertex positions (m), shape (V, 3).
    triangles : numpy.ndarray
        Vertex indices per triangle, shape (T, 3).
    source : str
        What an error names.

    Returns
    -------
    scipy.sparse.csr_matrix
        Shape (3 T, 3 V), 1/m.

    Raises
    ------
    InputError
        Degenerate triangles.
    """
    x = positions[triangles]
    e1, e2 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]
    m = np.cross(e1, e2)
    norm = np.linalg.norm(m, axis=1)
    n = face_normals(positions, triangles, source=source)
    P = (np.eye(3)[None] - n[:, :, None] * n[:, None, :]) / norm[:, None, None]
    d1 = P @ _cross_matrix(e1)     # dn/dx2
    d2 = -P @ _cross_matrix(e2)    # dn/dx1
    blocks = np.stack([-(d1 + d2), d2, d1], axis=1)        # (T, 3 vertices, 3, 3)
    T = len(triangles)
    rows = np.broadcast_to((3 * np.arange(T))[:, None, None, None] + np.arange(3)[None, None, :, None], blocks.shape)
    cols = np.broadcast_to(3 * triangles[:, :, None, None] + np.arange(3)[None, None, None, :], blocks.shape)
    return scipy.sparse.csr_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())),
                                   shape=(3 * T, 3 * len(positions)))
