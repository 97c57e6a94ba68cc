"""Connectivity of triangle surfaces (NumPy only): which edges a surface has and how many
triangles share each. The mesher checks skins with it, the skin's Laplacian is built on it."""
from __future__ import annotations

import numpy as np

__all__ = ["surface_edges"]


def surface_edges(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The undirected edges of a triangle surface and how often each is used.

    Parameters
    ----------
    triangles : (m, 3) int array
        Vertex indices of the triangles.

    Returns
    -------
    edges : (E, 2) int array
        The unique undirected edges, each as (smaller, larger) vertex index, sorted.
    counts : (E,) int array
        How many triangles use each edge (1: a boundary edge, 2: interior, more: non-manifold).
    directed : (3 m, 2) int array
        Every triangle's edges as traversed: edges (0, 1) of all triangles, then (1, 2), then (2, 0).
    index : (3 m,) int array
        For each directed edge, the row of ``edges`` it is.
    """
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    key = np.sort(e, axis=1)
    uniq, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return uniq, cnt, e, inv.ravel()
