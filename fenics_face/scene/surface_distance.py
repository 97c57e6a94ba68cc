"""Distances to a triangle surface: closest point, side (pseudo-normal sign) and rim contact.

``SurfaceDistance(vertices, triangles)`` answers, for many query points at once, the
distance to the surface, the closest point, on which side of the surface the point lies
(+1 in front of the outward normals, -1 behind them) and whether the closest point lies
on the surface's rim (a boundary edge or vertex of an open patch).

The side is the sign of (x - q) . n with n the *pseudo-normal* of the closest feature
(the face normal inside a triangle, the sum of the two face normals on an edge, the
angle-weighted vertex normal at a vertex; Baerentzen & Aanaes 2005), which is exact for a
consistently oriented manifold surface, overhangs included.

Closest triangles are found through dense samples of the surface (a k-d tree over points
about ``sample_spacing`` apart on every triangle): the exact point-triangle distance is
taken over the triangles of the ``k`` nearest samples. A closer triangle can only be
missed when none of its samples is among them, and then the distance found is still
within the sampling error (< sample_spacing / sqrt(3) near the surface).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..fem.tet_geometry import closest_point_on_triangles

__all__ = ["SurfaceDistance"]


def _barycentric(p, a, b, c):
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (np.einsum("ij,ij->i", v0, v0), np.einsum("ij,ij->i", v0, v1),
                     np.einsum("ij,ij->i", v1, v1))
    d20, d21 = np.einsum("ij,ij->i", v2, v0), np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 0, den, 1.0)
    lb = (d11 * d20 - d01 * d21) / den
    lc = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - lb - lc, lb, lc], axis=1)


class SurfaceDistance:
    """Closest-point queries on a triangle surface (module docstring).

    Parameters
    ----------
    vertices : numpy.ndarray
        The surface's vertices (m), shape (n, 3).
    triangles : numpy.ndarray
        Its triangles, shape (m, 3), consistently oriented.
    sample_spacing : float, optional
        The spacing of the surface samples (m); default the median longest triangle edge.
    k : int
        The number of nearest samples whose triangles are tested.
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, sample_spacing: float | None = None, k: int = 8):
        v = np.asarray(vertices, dtype=np.float64)
        t = np.asarray(triangles, dtype=np.int64)
        self.v, self.t, self.k = v, t, int(k)
        e1, e2 = v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]
        fn = np.cross(e1, e2)
        self.face_normals = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        # angle-weighted vertex pseudo-normals
        vn = np.zeros_like(v)
        for k_ in range(3):
            a, b, c = t[:, k_], t[:, (k_ + 1) % 3], t[:, (k_ + 2) % 3]
            u1, u2 = v[b] - v[a], v[c] - v[a]
            cosang = np.einsum("ij,ij->i", u1, u2) / np.maximum(
                np.linalg.norm(u1, axis=1) * np.linalg.norm(u2, axis=1), 1e-300)
            ang = np.arccos(np.clip(cosang, -1.0, 1.0))
            np.add.at(vn, a, ang[:, None] * self.face_normals)
        self.vertex_normals = vn
        # edges: sorted keys, pseudo-normals (sum of adjacent face normals), boundary flags
        n = len(v)
        directed = np.concatenate([t[:, [1, 2]], t[:, [2, 0]], t[:, [0, 1]]])  # edge opposite corner 0, 1, 2
        key = np.sort(directed, axis=1)
        code = key[:, 0] * n + key[:, 1]
        self._edge_codes, inv, cnt = np.unique(code, return_inverse=True, return_counts=True)
        en = np.zeros((len(self._edge_codes), 3))
        np.add.at(en, inv, np.tile(self.face_normals, (3, 1)))
        self.edge_normals = en
        self.boundary_edge = cnt == 1
        self.nonmanifold_edge = cnt > 2
        self._tri_edge = inv.reshape(3, -1).T  # (m, 3): edge opposite corner j of triangle i
        bv = np.zeros(n, dtype=bool)
        bk = key[(cnt == 1)[inv]]
        bv[bk.ravel()] = True
        self.boundary_vertex = bv
        # samples
        lengths = np.linalg.norm(np.stack([e1, e2, v[t[:, 2]] - v[t[:, 1]]], axis=1), axis=2).max(axis=1)
        if sample_spacing is None:
            sample_spacing = float(np.median(lengths))
        self.sample_spacing = float(sample_spacing)
        subdiv = np.clip(np.ceil(lengths / self.sample_spacing).astype(np.int64), 1, 64)
        pts, owner = [], []
        for s in np.unique(subdiv):
            idx = np.flatnonzero(subdiv == s)
            i, j = np.meshgrid(np.arange(s + 1), np.arange(s + 1), indexing="ij")
            keep = (i + j) <= s
            bary = np.stack([s - i[keep] - j[keep], i[keep], j[keep]], axis=1) / float(s)
            P = np.einsum("sk,tkd->tsd", bary, v[t[idx]])
            pts.append(P.reshape(-1, 3))
            owner.append(np.repeat(idx, len(bary)))
        self._samples = np.concatenate(pts)
        self._owner = np.concatenate(owner)
        self._tree = cKDTree(self._samples)

    def query(self, x: np.ndarray, upper_bound: float = np.inf, chunk: int = 100_000,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Distance, closest point, side, rim contact and pseudo-normal of many points.

        Points farther than ``upper_bound`` from every sample get distance inf, side +1, on_rim
        False and NaN closest points and normals (they are not computed).

        Parameters
        ----------
        x : numpy.ndarray
            The query points (m), shape (p, 3).
        upper_bound : float
            How far (m) to look.
        chunk : int
            Points per k-d tree query (memory).

        Returns
        -------
        distance : numpy.ndarray
            Shape (p,), m.
        closest : numpy.ndarray
            Shape (p, 3), m.
        side : numpy.ndarray
            Shape (p,): +1 in front of the outward normals, -1 behind.
        on_rim : numpy.ndarray
            bool (p,): the closest point lies on a boundary edge or vertex.
        normal : numpy.ndarray
            Shape (p, 3): the closest feature's pseudo-normal (not of unit length).
        """
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        dist = np.full(len(x), np.inf)
        close = np.full((len(x), 3), np.nan)
        side = np.ones(len(x))
        rim = np.zeros(len(x), dtype=bool)
        normal = np.full((len(x), 3), np.nan)
        k = min(self.k, len(self._samples))
        for s in range(0, len(x), chunk):
            xs = x[s:s + chunk]
            dd, ii = self._tree.query(xs, k=k, distance_upper_bound=upper_bound)
            dd, ii = np.asarray(dd).reshape(len(xs), k), np.asarray(ii).reshape(len(xs), k)
            ok = np.isfinite(dd[:, 0])
            if not ok.any():
                continue
            rows = np.flatnonzero(ok)
            ii = ii[rows]
            valid = ii < len(self._samples)
            tri = np.where(valid, self._owner[np.where(valid, ii, 0)], -1)
            best_d = np.full(len(rows), np.inf)
            best_q = np.zeros((len(rows), 3))
            best_t = np.zeros(len(rows), dtype=np.int64)
            p = xs[rows]
            for j in range(k):
                tj = tri[:, j]
                m = tj >= 0
                if not m.any():
                    continue
                tt = self.t[tj[m]]
                q = closest_point_on_triangles(p[m], self.v[tt[:, 0]], self.v[tt[:, 1]], self.v[tt[:, 2]])
                d = np.linalg.norm(p[m] - q, axis=1)
                sel = np.flatnonzero(m)
                better = d < best_d[sel]
                best_d[sel[better]] = d[better]
                best_q[sel[better]] = q[better]
                best_t[sel[better]] = tj[m][better]
            nrm, on_rim = self._feature(best_q, best_t)
            sgn = np.sign(np.einsum("ij,ij->i", p - best_q, nrm))
            sgn[sgn == 0] = 1.0
            g = s + rows
            dist[g], close[g], side[g], rim[g], normal[g] = best_d, best_q, sgn, on_rim, nrm
        return dist, close, side, rim, normal

    def closest_exact(self, x: np.ndarray) -> np.ndarray:
        """Exact closest points on the surface (for the few points put onto a surface).

        Every triangle that can be closer than the sampled answer is tested.

        Parameters
        ----------
        x : numpy.ndarray
            The points (m), shape (p, 3).

        Returns
        -------
        numpy.ndarray
            Shape (p, 3), m.
        """
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        d0, q0, _, _, _ = self.query(x)
        if not hasattr(self, "_ctree"):
            P = self.v[self.t]
            c = P.mean(axis=1)
            self._crad = float(np.linalg.norm(P - c[:, None], axis=2).max())
            self._ctree = cKDTree(c)
        out = q0.copy()
        for i, cand in enumerate(self._ctree.query_ball_point(x, d0 + self._crad + 1e-12)):
            if not cand:
                continue
            tt = self.t[np.asarray(cand)]
            p = np.broadcast_to(x[i], (len(tt), 3))
            q = closest_point_on_triangles(p, self.v[tt[:, 0]], self.v[tt[:, 1]], self.v[tt[:, 2]])
            d = np.linalg.norm(p - q, axis=1)
            out[i] = q[int(np.argmin(d))]
        return out

    def _feature(self, q, tri, eps=1e-7):
        """Pseudo-normal and rim flag of the feature (face, edge, vertex) holding each q."""
        tt = self.t[tri]
        lam = _barycentric(q, self.v[tt[:, 0]], self.v[tt[:, 1]], self.v[tt[:, 2]])
        zero = lam < eps
        nz = zero.sum(axis=1)
        nrm = self.face_normals[tri].copy()
        rim = np.zeros(len(q), dtype=bool)
        edge = nz == 1
        if edge.any():
            j = np.argmax(zero[edge], axis=1)              # the corner opposite the edge
            e = self._tri_edge[tri[edge], j]
            nrm[edge] = self.edge_normals[e]
            rim[edge] = self.boundary_edge[e]
        vert = nz >= 2
        if vert.any():
            j = np.argmax(~zero[vert], axis=1)             # the corner q sits on
            vid = tt[vert, j]
            nrm[vert] = self.vertex_normals[vid]
            rim[vert] = self.boundary_vertex[vid]
        return nrm, rim
