"""Is this the mesh a file was made on? The fingerprint a result or checkpoint file records,
and the comparison of two meshes (the lowest layer: the optimizer's checkpoints and the
result files both use it)."""
from __future__ import annotations

import hashlib

import numpy as np

__all__ = ["SAME_MESH_TOLERANCE_M", "mesh_fingerprint", "same_mesh"]

#: node coordinates of the same mesh built twice may differ in the last bits (the skull
#: offset's floating-point sums are not bit-reproducible run to run: seen, 2.8e-16 m on
#: 570 of 1,820 nodes); two meshes are the same when their tets are and their nodes agree
#: to this (m)
SAME_MESH_TOLERANCE_M = 1e-9


def mesh_fingerprint(points: np.ndarray, tets: np.ndarray) -> str:
    """Hash of the connectivity and the node count (the coordinates: ``same_mesh``).

    Parameters
    ----------
    points : (N, 3) array
        Node coordinates (m); only their count enters.
    tets : (T, 4) int array
        The tets' node indices.

    Returns
    -------
    str
        16 hexadecimal digits of a SHA-256.
    """
    h = hashlib.sha256()
    h.update(np.array(np.shape(points), dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(tets, dtype=np.int64).tobytes())
    return h.hexdigest()[:16]


def same_mesh(points_a, tets_a, points_b, tets_b) -> bool:
    """The same tets on nodes that agree to ``SAME_MESH_TOLERANCE_M``.

    Parameters
    ----------
    points_a, points_b : (N, 3) arrays
        Node coordinates (m) of the two meshes.
    tets_a, tets_b : (T, 4) int arrays
        Their tets.

    Returns
    -------
    bool
        True when the tets are identical and every coordinate agrees to the tolerance.
    """
    points_a, points_b = np.asarray(points_a), np.asarray(points_b)
    return (points_a.shape == points_b.shape and np.array_equal(tets_a, tets_b)
            and bool(np.all(np.abs(points_a - points_b) <= SAME_MESH_TOLERANCE_M)))
