"""Are the lips apart in the tet mesh, and how many tets thick is each lip?

The lips are found on the skin (``fenics_face.scene.facing_skin``): the skin vertex pairs
that face each other across an empty gap narrower than ``max_gap`` (the upper and the lower
lip across an open mouth; of each pair, the vertex whose normal points down is on the upper
lip). Two measures, on the tets:

* **bridging pairs**: a pair is bridged when the midpoint of the straight segment between
  its two vertices lies inside a tet, or when the two vertices lie in the same tet. A mesh
  whose upper and lower lip share no tet has none. Pairs at the mouth corners are not
  counted (``lip_corner_pairs``): there the lips meet, the gap narrowing to zero, and a
  vertex whose nearest facing partner is closer than ``CORNER_GAP_LIP_SIZES`` lip tet sizes
  lies where the grid that shapes the flesh cannot hold both sides apart (each side's flesh
  reaches about a grid spacing into the gap);
* **thickness in tets**: from each lip skin vertex (the skin vertices within one mesh size of
  a facing vertex: the lips' outer, red and inner surfaces) a straight line goes into the
  flesh along the vertex's inward normal, sampled every tenth of the lip mesh size, until it
  leaves the tets (or reaches ``depth``); the thickness is the number of distinct tets it
  passes through. Reported: the smallest, the median and how many are below two, over the
  lip vertices whose line
  enters the tets (a vertex outside the tets, within the skin tolerance, whose line misses
  them has no measure).

On a whole face the skin also faces itself across the eye openings, the ears' folds and the
nostrils; with the teeth given, only the pairs within ``LIP_REACH_M`` of them are the lips.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .facing_skin import facing_pairs, vertex_normals

__all__ = ["locate_points", "lip_separation"]

#: where along a facing pair's segment a tet must not be (fractions of its length)
SEGMENT_SAMPLES = (0.5,)
#: the mouth corners: where the gap between the lips is narrower than this many lip tet sizes
CORNER_GAP_LIP_SIZES = 1.25
#: the lips: facing skin within this distance of the teeth (m). On ICT's whole face (facing gaps
#: up to 8 mm) the lips' pairs lie within 1.0 cm of the teeth, the nostrils' 1.5 cm and farther
LIP_REACH_M = 0.012


def locate_points(points: np.ndarray, tets: np.ndarray, query: np.ndarray, *, k: int = 24) -> np.ndarray:
    """The index of a tet containing each query point (barycentric test on the ``k`` tets with
    the nearest centroids), -1 where none does.

    Parameters
    ----------
    points : numpy.ndarray
        Tet mesh nodes (m), shape (N, 3).
    tets : numpy.ndarray
        Shape (T, 4).
    query : numpy.ndarray
        Shape (q, 3), m.
    k : int
        Candidate tets per point.

    Returns
    -------
    numpy.ndarray
        int64 (q,).
    """
    P = points[tets]
    kk = min(k, len(tets))
    _, cand = cKDTree(P.mean(axis=1)).query(query, k=kk)
    cand = np.asarray(cand).reshape(len(query), kk)
    Tinv = np.linalg.inv(np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]], axis=2))
    found = np.full(len(query), -1, dtype=np.int64)
    for j in range(kk):
        c = cand[:, j]
        lam = np.einsum("kij,kj->ki", Tinv[c], query - P[c, 0])
        hit = (found < 0) & (lam.min(axis=1) >= -1e-9) & (lam.sum(axis=1) <= 1 + 1e-9)
        found[hit] = c[hit]
    return found


def _thickness_in_tets(points, tets, starts, inward, step, depth):
    """Distinct tets along each line start + s * inward, s in [0, depth] by ``step``, up to where it
    leaves the tets (after having entered them)."""
    s = np.arange(0.0, depth + 0.5 * step, step)
    samples = starts[:, None, :] + s[None, :, None] * inward[:, None, :]
    where = locate_points(points, tets, samples.reshape(-1, 3)).reshape(len(starts), len(s))
    counts = np.zeros(len(starts), dtype=np.int64)
    for i, row in enumerate(where):
        inside = np.flatnonzero(row >= 0)
        if not len(inside):
            continue
        first = inside[0]
        out = np.flatnonzero(row[first:] < 0)
        stop = first + (out[0] if len(out) else len(row) - first)
        counts[i] = len(np.unique(row[first:stop]))
    return counts


def lip_separation(points: np.ndarray, tets: np.ndarray, skin_vertices: np.ndarray, skin_triangles: np.ndarray,
                   *, max_gap: float, lip_size: float, depth: float, teeth: np.ndarray | None = None) -> dict:
    """The lips' separation and thickness in a tet mesh (module docstring).

    Parameters
    ----------
    points, tets : numpy.ndarray
        The flesh mesh (m).
    skin_vertices, skin_triangles : numpy.ndarray
        The skin it was made under (m).
    max_gap : float
        The widest gap between the lips looked for (m): the mesh size.
    lip_size : float
        The lips' tet size (m): the thickness lines' sampling is a tenth of it.
    depth : float
        How far a thickness line goes into the flesh at most (m).
    teeth : numpy.ndarray, optional
        The teeth's vertices (m): the lips are the facing pairs within ``LIP_REACH_M`` of them
        (None: every facing pair).

    Returns
    -------
    dict
        ``lip_facing_pairs``, ``lip_corner_pairs``, ``lip_bridging_pairs`` (of the pairs not at the
        corners), ``lip_vertices``, ``lip_thickness_tets_min``,
        ``lip_thickness_tets_median``, ``lip_lines_below_two_tets`` (0 when the skin faces itself nowhere).
    """
    v = np.asarray(skin_vertices, dtype=np.float64)
    pairs = facing_pairs(v, skin_triangles, max_gap)
    if teeth is not None and len(pairs):
        near = cKDTree(np.asarray(teeth, dtype=np.float64)).query(v[pairs.ravel()])[0].reshape(-1, 2)
        pairs = pairs[(near <= LIP_REACH_M).all(axis=1)]
    out = {"lip_facing_pairs": int(len(pairs)), "lip_corner_pairs": 0, "lip_bridging_pairs": 0, "lip_vertices": 0,
           "lip_thickness_tets_min": 0, "lip_thickness_tets_median": 0.0, "lip_lines_below_two_tets": 0}
    if not len(pairs):
        return out
    gap = np.linalg.norm(v[pairs[:, 0]] - v[pairs[:, 1]], axis=1)
    local = np.full(len(v), np.inf)
    np.minimum.at(local, pairs[:, 0], gap)
    np.minimum.at(local, pairs[:, 1], gap)
    open_ = np.minimum(local[pairs[:, 0]], local[pairs[:, 1]]) >= CORNER_GAP_LIP_SIZES * lip_size
    out["lip_corner_pairs"] = int(np.count_nonzero(~open_))
    a, b = v[pairs[open_, 0]], v[pairs[open_, 1]]
    seg = np.concatenate([a + f * (b - a) for f in SEGMENT_SAMPLES])
    inside = (locate_points(points, tets, seg) >= 0).reshape(len(SEGMENT_SAMPLES), -1).any(axis=0)
    ends = locate_points(points, tets, np.concatenate([a, b])).reshape(2, -1)
    inside |= (ends[0] >= 0) & (ends[0] == ends[1])
    used = np.unique(skin_triangles)
    facing = np.unique(pairs)
    d, _ = cKDTree(v[facing]).query(v[used], distance_upper_bound=max_gap)
    lip = used[np.isfinite(d)]
    nrm = vertex_normals(v, skin_triangles)
    thick = _thickness_in_tets(points, tets, v[lip], -nrm[lip], 0.1 * lip_size, depth)
    thick = thick[thick > 0] if np.any(thick > 0) else thick    # lines that never enter the tets: no measure
    out.update(lip_bridging_pairs=int(np.count_nonzero(inside)), lip_vertices=int(len(lip)),
               lip_thickness_tets_min=int(thick.min()), lip_thickness_tets_median=float(np.median(thick)),
               lip_lines_below_two_tets=int(np.count_nonzero(thick < 2)))
    return out
