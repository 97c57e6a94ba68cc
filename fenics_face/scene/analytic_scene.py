"""A small curved test scene with an analytic target, for fast tests.

``shell_patch`` is a spherical cap (part of a sphere of ``radius`` about the origin,
around the +z axis) with outward normals (away from the centre); ``analytic_target``
pushes it out by a smooth bump along the normal that vanishes at the rim. Meshed with
``build_flesh_mesh(v, t, thickness=0.01, mesh_size=0.01)`` it gives about 220 nodes /
600 tets in a few seconds. A concentric ``shell_patch`` of smaller radius and wider
angle is an analytic skull surface under it (``build_flesh_mesh(..., skull=(kv, kt))``).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial import Delaunay

from ..errors import InputError

__all__ = ["shell_patch", "analytic_target"]


def shell_patch(radius: float = 0.08, half_angle_deg: float = 35.0, n: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Skin of a spherical cap.

    Vertices lie on ``n`` hexagonal rings (1 + 3 n (n + 1) vertices: n = 12 gives 469) of a
    triangular lattice in azimuthal-equidistant coordinates about +z, mapped onto the sphere;
    the triangles are wound so the normals point away from the centre.

    Parameters
    ----------
    radius : float
        The sphere's radius (m).
    half_angle_deg : float
        The cap's half angle, in (0, 90) degrees.
    n : int
        The number of rings, >= 2.

    Returns
    -------
    vertices : numpy.ndarray
        Shape (m, 3), m.
    triangles : numpy.ndarray
        Shape (k, 3), int64.

    Raises
    ------
    InputError
        A radius, angle or ring count out of range.
    """
    if not (radius > 0 and math.isfinite(radius)):
        raise InputError("shell_patch: radius", f"must be a positive length in m, got {radius!r}")
    if not (0 < half_angle_deg < 90):
        raise InputError("shell_patch: half_angle_deg", f"must lie in (0, 90) degrees, got {half_angle_deg!r}")
    if int(n) < 2:
        raise InputError("shell_patch: n", f"needs at least 2 rings, got {n!r}")
    n = int(n)
    amax = math.radians(half_angle_deg)
    pts = [(0.0, 0.0)]
    for k in range(1, n + 1):  # hexagonal ring k has 6k points, at polar angle k/n * amax
        for j in range(6 * k):
            phi = 2.0 * math.pi * j / (6 * k)
            pts.append((k / n * amax * math.cos(phi), k / n * amax * math.sin(phi)))
    p = np.asarray(pts)
    tri = Delaunay(p).simplices.astype(np.int64)
    alpha = np.linalg.norm(p, axis=1)
    beta = np.arctan2(p[:, 1], p[:, 0])
    v = radius * np.stack([np.sin(alpha) * np.cos(beta), np.sin(alpha) * np.sin(beta), np.cos(alpha)], axis=1)
    fn = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    flip = np.einsum("ij,ij->i", fn, v[tri].mean(axis=1)) < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return v, tri


def analytic_target(vertices: np.ndarray, amplitude: float = 0.003) -> np.ndarray:
    """A smooth bump on the cap: the target positions of its vertices.

    Each vertex moves along its outward normal (from the origin) by
    ``amplitude * cos^2(pi/2 * alpha / alpha_max)``, alpha its polar angle about +z:
    ``amplitude`` at the pole, zero (with zero slope) at the rim.

    Parameters
    ----------
    vertices : numpy.ndarray
        The cap's vertices (m), shape (m, 3).
    amplitude : float
        The bump's height at the pole (m).

    Returns
    -------
    numpy.ndarray
        The moved vertices (m), shape (m, 3).

    Raises
    ------
    InputError
        A vertex at the origin.
    """
    v = np.asarray(vertices, dtype=np.float64)
    r = np.linalg.norm(v, axis=1)
    if not np.all(r > 0):
        raise InputError("analytic_target", "vertices must not sit at the origin (the shell centre)")
    nrm = v / r[:, None]
    alpha = np.arccos(np.clip(nrm[:, 2], -1.0, 1.0))
    amax = float(alpha.max()) if alpha.max() > 0 else 1.0
    bump = amplitude * np.cos(0.5 * math.pi * np.clip(alpha / amax, 0.0, 1.0)) ** 2
    return v + bump[:, None] * nrm
