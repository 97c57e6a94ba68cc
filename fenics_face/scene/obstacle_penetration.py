"""How deep points (skin vertices) are inside a closed triangle surface (the teeth).

A point is inside when the generalized winding number of the surface at it,

    w(p) = (1 / 4 pi) * sum_t Omega_t(p)

(Omega_t the signed solid angle of triangle t seen from p; Van Oosterom & Strackee 1983), is
above one half in magnitude. For a closed, consistently oriented surface w is exactly 1
inside and 0 outside (-1 inside if the triangles face inwards: the magnitude makes the test
independent of the orientation), so the test is exact up to round-off. Several closed
shells (ICT FaceKit's teeth are one per tooth row, plus gums) add up: a point inside any of
them counts. For a surface that is only nearly closed (a small hole, a shell left open where
it meets another) w drifts smoothly from 1 towards 0 near the hole, so a point far from the
holes is still classified correctly and one next to a hole may be missed; an open patch has
no inside, and its w stays below one half in magnitude away from its rim.

The depth of an inside point is its distance to the surface (m), found through
``SurfaceDistance``; points outside have depth 0. ``penetration_depths`` evaluates w only at
the points inside the surface's bounding box (a point outside it is outside a closed
surface): the sum is dense, (points x triangles).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from .surface_distance import SurfaceDistance

__all__ = ["winding_numbers", "penetration_depths", "max_penetration_mm"]

#: Points per block of the dense (points x triangles) winding-number sum.
_BLOCK = 64


def _checked(points: np.ndarray, vertices: np.ndarray,
             triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (p, 3), vertices (n, 3), triangles (m, 3) int64), or InputError."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    V = np.asarray(vertices, dtype=np.float64)
    T = np.asarray(triangles)
    if V.ndim != 2 or V.shape[1] != 3 or T.ndim != 2 or T.shape[1] != 3 or len(T) == 0:
        raise InputError("obstacle surface", f"needs (n, 3) vertices and (m, 3) triangles, got {V.shape}, {T.shape}")
    if not np.issubdtype(T.dtype, np.integer) or T.min() < 0 or T.max() >= len(V):
        raise InputError("obstacle surface", f"triangles must index vertices 0..{len(V) - 1}")
    return P, V, T.astype(np.int64)


def winding_numbers(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The generalized winding number of the surface at each point.

    Parameters
    ----------
    points : (p, 3) array
        Query points (m).
    vertices, triangles : (n, 3) array, (m, 3) int array
        The surface.

    Returns
    -------
    (p,) array
        w: 1 (or -1 for inward-facing triangles) inside a closed surface, 0 outside.
    """
    P, V, T = _checked(points, vertices, triangles)
    corners = [V[T[:, j]].T[:, None, :] for j in range(3)]          # 3 x (3, 1, m)
    out = np.empty(len(P))
    for start in range(0, len(P), _BLOCK):
        p = P[start:start + _BLOCK].T[:, :, None]                    # (3, k, 1)
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = (c - p for c in corners)   # each (k, m)
        la, lb, lc = (np.sqrt(x * x + y * y + z * z) for x, y, z in ((ax, ay, az), (bx, by, bz), (cx, cy, cz)))
        det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc
               + (bx * cx + by * cy + bz * cz) * la + (cx * ax + cy * ay + cz * az) * lb)
        out[start:start + _BLOCK] = np.arctan2(det, den).sum(axis=1) / (2.0 * np.pi)
    return out


def penetration_depths(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The depth (m) of each point inside the closed surface; 0 for points outside.

    Parameters
    ----------
    points : (p, 3) array
        Query points (m), e.g. the skin's vertices.
    vertices, triangles : (n, 3) array, (m, 3) int array
        The obstacle's surface (m): closed for an exact inside test (module docstring).

    Returns
    -------
    (p,) array
        Distance to the surface (m) of the points inside it, 0 elsewhere.
    """
    P, V, T = _checked(points, vertices, triangles)
    depth = np.zeros(len(P))
    lo, hi = V[T].reshape(-1, 3).min(axis=0), V[T].reshape(-1, 3).max(axis=0)
    near = np.flatnonzero(np.all((P >= lo) & (P <= hi), axis=1))   # outside the box is outside
    inside = near[np.abs(winding_numbers(P[near], V, T)) > 0.5]
    if len(inside):
        depth[inside] = SurfaceDistance(V, T).query(P[inside])[0]
    return depth


def max_penetration_mm(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> float:
    """The largest depth of the points inside the closed surface, in mm (0 when none is).

    Parameters
    ----------
    points : (p, 3) array
        Query points (m).
    vertices, triangles : (n, 3) array, (m, 3) int array
        The obstacle's surface (m).

    Returns
    -------
    float
        The largest penetration depth (mm).
    """
    depth = penetration_depths(points, vertices, triangles)
    return float(1e3 * depth.max()) if len(depth) else 0.0
