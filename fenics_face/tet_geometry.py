"""Per-tet and per-node geometry the optimizer's safeguards need (NumPy only, m).

``volume_ratios``: J = det F of each tet from its four corners, deformed over rest signed
volume (exact for P1; for P2 the straight-corner value, which is what collapses first).
``shortest_edges``: per node, the shortest rest edge of the tets around it, the length a
held control node may move in one optimizer step before its smallest tet can invert.
"""
from __future__ import annotations

import numpy as np


def volume_ratios(points: np.ndarray, tets: np.ndarray, u_nodal: np.ndarray) -> np.ndarray:
    """J per tet for corner displacements u_nodal (N, 3) m: deformed / rest signed volume."""
    X = points[tets]
    x = X + u_nodal[tets]
    rest = np.linalg.det(X[:, 1:] - X[:, :1])
    return np.linalg.det(x[:, 1:] - x[:, :1]) / rest


def shortest_edges(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(N,) m: for each node the shortest rest edge of the tets that contain it
    (inf for a node in no tet)."""
    corners = points[tets]
    pairs = [(i, j) for i in range(4) for j in range(i)]
    lengths = np.stack([np.linalg.norm(corners[:, i] - corners[:, j], axis=1) for i, j in pairs], axis=1)
    per_tet = lengths.min(axis=1)
    out = np.full(len(points), np.inf)
    for c in range(4):
        np.minimum.at(out, tets[:, c], per_tet)
    return out
