"""Per-tet and per-node geometry the optimizer's safeguards need (NumPy only, m).

``deformation_gradients``: F of each tet from its four corners (exact for P1; for P2 the
straight-corner value, which is what collapses or tears first); ``volume_ratios``: J = det F;
``isochoric_stretch``: I1_bar = tr(F^T F) / J^(2/3), 3 for a rigid motion, lambda^2 + 2/lambda
for a volume-keeping stretch lambda (``stretch_invariant``); ``largest_stretches``: the
largest principal stretch of each tet.
``shortest_edges``: per node, the shortest rest edge of the tets around it, the length a
held control node may move in one optimizer step before its smallest tet can invert.
"""
from __future__ import annotations

import numpy as np

from . import portable_math


def deformation_gradients(points: np.ndarray, tets: np.ndarray, u_nodal: np.ndarray) -> np.ndarray:
    """The deformation gradient F per tet (P1: constant on a tet).

    Parameters
    ----------
    points : numpy.ndarray
        Rest node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).
    u_nodal : numpy.ndarray
        Corner displacements (m), shape (N, 3).

    Returns
    -------
    numpy.ndarray
        Shape (T, 3, 3).
    """
    X = points[tets]
    x = X + u_nodal[tets]
    rest = np.transpose(X[:, 1:] - X[:, :1], (0, 2, 1))          # columns: rest edges
    now = np.transpose(x[:, 1:] - x[:, :1], (0, 2, 1))
    return now @ np.linalg.inv(rest)


def volume_ratios(points: np.ndarray, tets: np.ndarray, u_nodal: np.ndarray) -> np.ndarray:
    """The volume ratio J = det F per tet: deformed over rest signed volume.

    Parameters
    ----------
    points : numpy.ndarray
        Rest node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).
    u_nodal : numpy.ndarray
        Corner displacements (m), shape (N, 3).

    Returns
    -------
    numpy.ndarray
        Shape (T,); negative for an inverted tet.
    """
    X = points[tets]
    x = X + u_nodal[tets]
    rest = np.linalg.det(X[:, 1:] - X[:, :1])
    return np.linalg.det(x[:, 1:] - x[:, :1]) / rest


def stretch_invariant(stretch: float) -> float:
    """I1_bar of a volume-keeping uniaxial stretch lambda: lambda^2 + 2 / lambda.

    Parameters
    ----------
    stretch : float
        lambda > 0.

    Returns
    -------
    float
        I1_bar (3 at lambda = 1).
    """
    return float(stretch) ** 2 + 2.0 / float(stretch)


def isochoric_stretch(points: np.ndarray, tets: np.ndarray, u_nodal: np.ndarray) -> np.ndarray:
    """I1_bar = tr(F^T F) / J^(2/3) per tet.

    Parameters
    ----------
    points : numpy.ndarray
        Rest node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).
    u_nodal : numpy.ndarray
        Corner displacements (m), shape (N, 3).

    Returns
    -------
    numpy.ndarray
        Shape (T,); inf where J <= 0.
    """
    F = deformation_gradients(points, tets, u_nodal)
    J = np.linalg.det(F)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.einsum("kij,kij->k", F, F) / portable_math.cbrt(J) ** 2
    return np.where(J > 0, out, np.inf)


def largest_stretches(points: np.ndarray, tets: np.ndarray, u_nodal: np.ndarray) -> np.ndarray:
    """The largest principal stretch (largest singular value of F) per tet.

    Parameters
    ----------
    points : numpy.ndarray
        Rest node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).
    u_nodal : numpy.ndarray
        Corner displacements (m), shape (N, 3).

    Returns
    -------
    numpy.ndarray
        Shape (T,).
    """
    return np.linalg.svd(deformation_gradients(points, tets, u_nodal), compute_uv=False)[:, 0]


def shortest_edges(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """For each node the shortest rest edge of the tets that contain it.

    Parameters
    ----------
    points : numpy.ndarray
        Node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).

    Returns
    -------
    numpy.ndarray
        Shape (N,), m; inf for a node in no tet.
    """
    corners = points[tets]
    pairs = [(i, j) for i in range(4) for j in range(i)]
    lengths = np.stack([np.linalg.norm(corners[:, i] - corners[:, j], axis=1) for i, j in pairs], axis=1)
    per_tet = lengths.min(axis=1)
    out = np.full(len(points), np.inf)
    for c in range(4):
        np.minimum.at(out, tets[:, c], per_tet)
    return out
