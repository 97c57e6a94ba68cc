r"""Per-frame contact figures of a played skin: self-intersections, lip and teeth penetration.

For a state u of a skin contact (``fenics_face.fem.surface_contact.SurfaceContact``: the skin
first in its collision mesh, then the obstacles at their current poses):

* ``skin_self_intersections``: the number of skin edge-triangle pairs that cross (skin
  alone; an edge and a triangle sharing a vertex are adjacent, not crossing);
* ``lip_penetration_mm``: how far the skin is through itself. For a crossing pair the
  edge's two ends lie on either side of the triangle's plane; the shorter of their two
  distances to that plane is how far the edge pokes through. The largest over the crossing
  pairs, in mm; 0 when no pair crosses. (Bounded by half an edge; for the reports' purpose,
  0 versus a positive depth matters, and the depth says whether it is a graze or a pass.)
* ``teeth_penetration_mm``: the deepest skin vertex inside any posed obstacle (generalized
  winding number, ``fenics_face.scene.obstacle_penetration``), in mm; only with obstacles.
"""
from __future__ import annotations

import numpy as np

from ..scene.obstacle_penetration import max_penetration_mm

__all__ = ["skin_contact_report", "skin_crossings"]


def skin_crossings(contact, u: np.ndarray) -> np.ndarray:
    """The crossing skin edge-triangle pairs at u, as (k, 5) vertex ids (edge a, b; triangle p, q, r).

    Parameters
    ----------
    contact : SurfaceContact
        The skin's contact.
    u : numpy.ndarray
        A displacement dof array (m).

    Returns
    -------
    numpy.ndarray
        Shape (k, 5), int; empty when the skin does not pass through itself.
    """
    if not contact.has_intersections(u):          # C++; the pairs only when there are any
        return np.zeros((0, 5), dtype=np.int64)
    pairs = contact.intersecting_pairs(u)
    E, F, n = np.asarray(contact.mesh.edges), np.asarray(contact.mesh.faces), contact.num_skin
    ids = np.hstack([E[pairs[:, 0]], F[pairs[:, 1]]]).astype(np.int64) if len(pairs) else np.zeros((0, 5), np.int64)
    return ids[np.all(ids < n, axis=1)]


def lip_penetration_m(x: np.ndarray, crossings: np.ndarray) -> float:
    """The largest over ``crossings`` of the shorter distance (m) of the edge's ends to the triangle's plane.

    Parameters
    ----------
    x : numpy.ndarray
        Shape (n, 3), the skin's vertex positions (m).
    crossings : numpy.ndarray
        Shape (k, 5), from ``skin_crossings``.

    Returns
    -------
    float
        m; 0 for no crossing.
    """
    if len(crossings) == 0:
        return 0.0
    a, b = x[crossings[:, 0]], x[crossings[:, 1]]
    p, q, r = x[crossings[:, 2]], x[crossings[:, 3]], x[crossings[:, 4]]
    normal = np.cross(q - p, r - p)
    normal /= np.maximum(np.linalg.norm(normal, axis=1), 1e-300)[:, None]
    da = np.abs(np.einsum("ij,ij->i", a - p, normal))
    db = np.abs(np.einsum("ij,ij->i", b - p, normal))
    return float(np.minimum(da, db).max())


def skin_contact_report(contact, u: np.ndarray) -> dict:
    """The frame's figures (module docstring): skin_self_intersections, lip_penetration_mm
    and, with obstacles, teeth_penetration_mm.

    Parameters
    ----------
    contact : SurfaceContact
        The skin's contact, its obstacles at the frame's poses.
    u : numpy.ndarray
        The frame's displacement dof array (m).

    Returns
    -------
    dict
    """
    crossings = skin_crossings(contact, u)
    x = contact.skin_positions(u)
    out = {"skin_self_intersections": int(len(crossings)), "lip_penetration_mm": 1e3 * lip_penetration_m(x, crossings)}
    if contact.obstacles:
        out["teeth_penetration_mm"] = max(max_penetration_mm(x, ob.positions(), ob.triangles)
                                          for ob in contact.obstacles)
    return out
