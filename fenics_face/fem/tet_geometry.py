"""Per-tet and per-node geometry the optimizer's safeguards need (NumPy only, m).

``deformation_gradients``: F of each tet from its four corners (exact for P1; for P2 the
straight-corner value, which is what collapses or tears first); ``volume_ratios``: J = det F;
``isochoric_stretch``: I1_bar = tr(F^T F) / J^(2/3), 3 for a rigid motion, lambda^2 + 2/lambda
for a volume-keeping stretch lambda (``stretch_invariant``); ``largest_stretches``: the
largest principal stretch of each tet.
``shortest_edges``: per node, the shortest rest edge of the tets around it, the length a
held control node may move in one optimizer step before its smallest tet can invert.
``closest_point_on_triangles``: the closest point of a triangle to a point, many at once
(the skin sampling's distance outside the tets, the scene's surface distances).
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


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points on triangles to points, one triangle per point (Ericson's regions, vectorized).

    Parameters
    ----------
    p : numpy.ndarray
        The points, shape (k, 3).
    a, b, c : numpy.ndarray
        The corners of each point's triangle, shape (k, 3) each.

    Returns
    -------
    numpy.ndarray
        The closest point of each triangle (closed: its edges and corners included), shape (k, 3).
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
        out = a + ab * v[:, None] + ac * w[:, None]
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t_ = d1 / (d1 - d3)
        out[m] = (a + ab * t_[:, None])[m]
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t_ = d2 / (d2 - d6)
        out[m] = (a + ac * t_[:, None])[m]
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        t_ = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        out[m] = (b + (c - b) * t_[:, None])[m]
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    return out
