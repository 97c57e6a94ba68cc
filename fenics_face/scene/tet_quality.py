"""Tet shape quality: per-tet measures, the mesh's summary and histogram, and its repair.

Measures (per tet): the smallest and largest dihedral angle (degrees) and the radius ratio
3 r_in / r_circ (1 for the regular tet, 0 for a flat one). A mesh meets the quality bars
when every tet has a smallest dihedral angle of at least ``MIN_DIHEDRAL_DEG`` and a
radius ratio of at least ``MIN_RADIUS_RATIO``: slivers (four nearly coplanar corners)
fail both, and they are the tets that crush first under load.

``improve_quality`` moves the corners of the tets below the bars (with a margin), one
node at a time, to the candidate position that most raises the worst tet around it
(``tet_score``), and keeps a move only if it does; a node on a constraint surface is put
back onto it (``project``) before it is scored. Nodes that must not move are left alone.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp

__all__ = ["MIN_DIHEDRAL_DEG", "MIN_RADIUS_RATIO", "tet_volumes", "tet_measures", "tet_quality",
           "quality_histogram", "tet_score", "improve_quality"]

MIN_DIHEDRAL_DEG = 5.0
MIN_RADIUS_RATIO = 0.1
#: histogram bin edges of mesh.json / mesh.png
DIHEDRAL_BINS_DEG = (0, 5, 10, 15, 20, 30, 40, 50, 60, 70.6)
RADIUS_RATIO_BINS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)

_FACES = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))   # face k opposite corner k, outward for positive tets


def _corner_volumes(p: np.ndarray) -> np.ndarray:
    """Signed volumes (m^3) of tets given by their corners p (n, 4, 3)."""
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6.0


def tet_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed tet volumes (positive for positively oriented tets).

    Parameters
    ----------
    points : numpy.ndarray
        Node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).

    Returns
    -------
    numpy.ndarray
        Shape (T,), m^3.
    """
    return _corner_volumes(points[tets])


def tet_measures(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The shape measures of each tet.

    Parameters
    ----------
    points : numpy.ndarray
        Node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).

    Returns
    -------
    volume, min_dihedral, max_dihedral, radius_ratio : numpy.ndarray
        Per tet: signed volume (m^3), smallest and largest dihedral angle (deg) and
        3 r_in / r_circ (0 for a tet with volume <= 0).
    """
    return corner_measures(points[tets])


def corner_measures(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``tet_measures`` of tets given by their corners.

    Parameters
    ----------
    p : numpy.ndarray
        Corner coordinates (m), shape (..., 4, 3).

    Returns
    -------
    volume, min_dihedral, max_dihedral, radius_ratio : numpy.ndarray
        Of shape p.shape[:-2] each.
    """
    shape = p.shape[:-2]
    p = p.reshape(-1, 4, 3)
    vol = _corner_volumes(p)
    fn = np.stack([np.cross(p[:, j] - p[:, i], p[:, k] - p[:, i]) for i, j, k in _FACES], axis=1)
    area = 0.5 * np.linalg.norm(fn, axis=2)
    un = fn / np.maximum(np.linalg.norm(fn, axis=2, keepdims=True), 1e-300)
    dih = np.stack([np.degrees(np.arccos(np.clip(-np.einsum("ij,ij->i", un[:, a], un[:, b]), -1.0, 1.0)))
                    for a in range(4) for b in range(a + 1, 4)], axis=1)
    r_in = 3.0 * np.abs(vol) / np.maximum(area.sum(axis=1), 1e-300)
    a_, b_, c_ = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    num = (np.sum(a_ * a_, 1)[:, None] * np.cross(b_, c_) + np.sum(b_ * b_, 1)[:, None] * np.cross(c_, a_)
           + np.sum(c_ * c_, 1)[:, None] * np.cross(a_, b_))
    r_circ = np.linalg.norm(num, axis=1) / np.maximum(12.0 * np.abs(vol), 1e-300)
    rr = 3.0 * r_in / np.maximum(r_circ, 1e-300)
    rr = np.where(vol > 0, rr, 0.0)
    return (vol.reshape(shape), dih.min(axis=1).reshape(shape), dih.max(axis=1).reshape(shape),
            rr.reshape(shape))


def quality_histogram(points: np.ndarray, tets: np.ndarray) -> dict:
    """Tet counts per bin of the smallest dihedral angle (deg) and of the radius ratio.

    Parameters
    ----------
    points : numpy.ndarray
        Node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).

    Returns
    -------
    dict
        ``{"min_dihedral_deg": {"bin_edges", "counts"}, "radius_ratio": {...}}``
        (DIHEDRAL_BINS_DEG, RADIUS_RATIO_BINS).
    """
    _, dmin, _, rr = tet_measures(points, tets)
    hd, _ = np.histogram(np.clip(dmin, 0, DIHEDRAL_BINS_DEG[-1]), bins=DIHEDRAL_BINS_DEG)
    hr, _ = np.histogram(np.clip(rr, 0, 1), bins=RADIUS_RATIO_BINS)
    return {"min_dihedral_deg": {"bin_edges": list(DIHEDRAL_BINS_DEG), "counts": [int(c) for c in hd]},
            "radius_ratio": {"bin_edges": list(RADIUS_RATIO_BINS), "counts": [int(c) for c in hr]}}


def tet_quality(points: np.ndarray, tets: np.ndarray) -> dict:
    """The mesh's quality summary.

    Parameters
    ----------
    points : numpy.ndarray
        Node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).

    Returns
    -------
    dict
        min / max dihedral angle (deg), min and mean radius ratio (3 r_in / r_circ, 1 =
        regular), min volume (m^3), the number of inverted tets and of tets below each bar,
        and whether the mesh meets both (``meets_quality_bars``).
    """
    vol, dmin, dmax, rr = tet_measures(points, tets)
    below_d = int(np.count_nonzero(dmin < MIN_DIHEDRAL_DEG))
    below_r = int(np.count_nonzero(rr < MIN_RADIUS_RATIO))
    return {
        "min_dihedral_deg": float(dmin.min()),
        "max_dihedral_deg": float(dmax.max()),
        "min_radius_ratio": float(rr.min()),
        "mean_radius_ratio": float(rr.mean()),
        "min_volume_m3": float(vol.min()),
        "num_inverted": int(np.count_nonzero(vol <= 0)),
        "tets_below_min_dihedral": below_d,
        "tets_below_min_radius_ratio": below_r,
        "meets_quality_bars": bool(below_d == 0 and below_r == 0 and np.all(vol > 0)),
    }


def tet_score(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Per tet: min(min dihedral / MIN_DIHEDRAL_DEG, radius ratio / MIN_RADIUS_RATIO).

    Parameters
    ----------
    points : numpy.ndarray
        Node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).

    Returns
    -------
    numpy.ndarray
        Shape (T,): >= 1 meets the bars; -1 for a flat or inverted tet.
    """
    return corner_score(points[tets])


def corner_score(p: np.ndarray) -> np.ndarray:
    """``tet_score`` of tets given by their corners.

    Parameters
    ----------
    p : numpy.ndarray
        Corner coordinates (m), shape (..., 4, 3).

    Returns
    -------
    numpy.ndarray
        Of shape p.shape[:-2].
    """
    vol, dmin, _, rr = corner_measures(p)
    s = np.minimum(dmin / MIN_DIHEDRAL_DEG, rr / MIN_RADIUS_RATIO)
    return np.where(vol > 0, s, -1.0)


def _directions():
    d = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)],
                 dtype=np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _better_position(pts, star, v, start, limit, dirs, project, target):
    """A position of node ``v`` that raises the worst score of its tets ``star`` (s, 4)
    below ``target``, within ``limit`` (m) of its ``start``; None when it is at the target
    already or no candidate does better."""
    cur = tet_score(pts, star).min()
    if cur >= target:
        return None
    nb = np.unique(star)
    h = float(np.mean(np.linalg.norm(pts[nb] - pts[v], axis=1)))
    cands = [pts[nb[nb != v]].mean(axis=0)]
    for step in (0.03, 0.08, 0.15, 0.25):
        cands.extend(pts[v] + step * h * dirs)
    cands = np.asarray(cands)
    off = cands - start
    dist = np.linalg.norm(off, axis=1)
    over = dist > limit
    cands[over] = start + off[over] * (limit / dist[over])[:, None]
    if project is not None:
        cands = project(np.full(len(cands), v), cands)
    corners = np.broadcast_to(pts[star], (len(cands), len(star), 4, 3)).copy()
    at = star == v                                       # (s, 4)
    corners[:, at] = cands[:, None, :]
    s = corner_score(corners).min(axis=1)
    k = int(np.argmax(s))
    return cands[k] if s[k] > cur + 1e-9 else None


def improve_quality(points: np.ndarray, tets: np.ndarray, movable: np.ndarray, *,
                    project: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None, target: float = 1.5,
                    rounds: int = 8, max_move: float | None = None) -> tuple[np.ndarray, int]:
    """Move nodes so that the tets around them meet the quality bars (module docstring).

    Parameters
    ----------
    points : numpy.ndarray
        Node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).
    movable : numpy.ndarray
        bool (N,): the nodes that may move.
    project : callable, optional
        ``project(ids, xyz) -> xyz`` puts candidate positions of nodes ``ids`` back onto
        their constraint surface (identity for free nodes); none when omitted.
    target : float
        The score (``tet_score``) aimed for.
    rounds : int
        At most this many passes over the tets below ``target``.
    max_move : float, optional
        How far a node may move in total (m); default a third of its shortest edge.

    Returns
    -------
    points : numpy.ndarray
        The new node coordinates (m), shape (N, 3).
    moved : int
        The number of nodes moved.
    """
    pts = np.array(points, dtype=np.float64)
    n = len(pts)
    inc = sp.csr_matrix((np.ones(tets.size), (tets.ravel(), np.repeat(np.arange(len(tets)), 4))),
                        shape=(n, len(tets)))
    start = pts.copy()
    dirs = _directions()
    moved = set()
    if max_move is None:
        e = np.concatenate([tets[:, [a, b]] for a in range(4) for b in range(a + 1, 4)])
        L = np.linalg.norm(pts[e[:, 0]] - pts[e[:, 1]], axis=1)
        shortest = np.full(n, np.inf)
        np.minimum.at(shortest, e[:, 0], L)
        np.minimum.at(shortest, e[:, 1], L)
        limit = shortest / 3.0
    else:
        limit = np.full(n, float(max_move))
    for _ in range(rounds):
        score = tet_score(pts, tets)
        bad = np.flatnonzero(score < target)
        if not len(bad):
            break
        changed = False
        for ti in bad[np.argsort(score[bad])]:
            for v in tets[ti]:
                if not movable[v]:
                    continue
                star = tets[inc.indices[inc.indptr[v]:inc.indptr[v + 1]]]
                better = _better_position(pts, star, v, start[v], limit[v], dirs, project, target)
                if better is not None:
                    pts[v] = better
                    moved.add(int(v))
                    changed = True
        if not changed:
            break
    return pts, len(moved)
