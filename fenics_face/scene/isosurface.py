"""The zero level set of a field sampled on a regular grid, as a closed triangle surface.

Marching tetrahedra on the Kuhn split of every grid cube (six tets around the cube's main
diagonal, the same split in every cube, so the pieces join without cracks). A tet whose
corners change sign gives one triangle (one corner apart) or two (two and two); the
vertices sit where the field, linearly interpolated along the grid edge, is zero, and
each is shared by every triangle that cuts the same edge. Triangles are wound so that
their normals point towards positive values (outward, for a field negative inside).
A field that is negative only away from the grid's border gives a closed, consistently
oriented 2-manifold.
"""
from __future__ import annotations

import numpy as np

__all__ = ["zero_level_surface"]

#: cube corner (dx, dy, dz) by index bit pattern i = dx + 2 dy + 4 dz
_CORNERS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)])
#: Kuhn's six tets of the unit cube, all sharing the diagonal 0-7
_KUHN = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]])


def _cut_cubes(neg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices (i, j, k) of the grid cubes whose corners are of both signs."""
    nx, ny, nz = neg.shape
    anyneg = np.zeros((nx - 1, ny - 1, nz - 1), dtype=bool)
    allneg = np.ones((nx - 1, ny - 1, nz - 1), dtype=bool)
    for dx, dy, dz in _CORNERS:
        s = neg[dx:nx - 1 + dx, dy:ny - 1 + dy, dz:nz - 1 + dz]
        anyneg |= s
        allneg &= s
    return np.nonzero(anyneg & ~allneg)


def _triangle_edges(flat: np.ndarray, base: np.ndarray, corner_off: np.ndarray) -> list[np.ndarray]:
    """Per Kuhn tet of the cubes at grid node ids ``base`` and per sign pattern: the grid edges
    (m, 3, 2) the corners of its triangles lie on (one triangle for a lone corner, two for
    two and two)."""
    tris_all = []
    for tet in _KUHN:
        ids = base[:, None] + corner_off[tet][None, :]           # (m, 4) grid node ids
        val = flat[ids]
        sneg = val < 0
        cnt = sneg.sum(axis=1)
        for ncount in (1, 2, 3):
            sel = cnt == ncount
            if not sel.any():
                continue
            I, S = ids[sel], sneg[sel]
            order = np.argsort(~S, axis=1, kind="stable")         # negatives first
            I = np.take_along_axis(I, order, axis=1)
            if ncount == 1 or ncount == 3:
                # the lone corner (negative for 1, positive for 3) and the other three
                lone = I[:, 0] if ncount == 1 else I[:, 3]
                rest = I[:, 1:] if ncount == 1 else I[:, :3]
                e = np.stack([np.stack([lone, rest[:, k]], axis=1) for k in range(3)], axis=1)  # (m, 3, 2)
                tris_all.append(e)
            else:
                a0, a1, b0, b1 = I[:, 0], I[:, 1], I[:, 2], I[:, 3]   # a: negative, b: positive
                e00 = np.stack([a0, b0], 1)
                e01 = np.stack([a0, b1], 1)
                e11 = np.stack([a1, b1], 1)
                e10 = np.stack([a1, b0], 1)
                tris_all.append(np.stack([e00, e01, e11], axis=1))
                tris_all.append(np.stack([e00, e11, e10], axis=1))
    return tris_all


def zero_level_surface(phi, origin, spacing, snap=0.1) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of {phi = 0} for ``phi`` on the grid origin + spacing * (i, j, k).

    Parameters
    ----------
    phi : (nx, ny, nz) array
        The field, best a distance (in the units of ``spacing``), negative inside.
    origin : (3,) array
        The position of grid node (0, 0, 0).
    spacing : float
        The grid spacing.
    snap : float
        Values closer to zero than ``snap * spacing`` are pushed out to it (zeros to the
        positive side): the surface moves by at most that much, every vertex stays away from
        the grid nodes, and no triangle degenerates where the surface passes near a node.

    Returns
    -------
    vertices : (p, 3) array
    triangles : (m, 3) int64 array
        Wound with their normals towards phi > 0.
    """
    phi = np.array(phi, dtype=np.float64)
    small = np.abs(phi) < snap * spacing
    phi[small] = np.where(phi[small] < 0, -snap * spacing, snap * spacing)
    nx, ny, nz = phi.shape
    ci, cj, ck = _cut_cubes(phi < 0)
    strides = np.array([ny * nz, nz, 1])
    base = ci * strides[0] + cj * strides[1] + ck * strides[2]
    corner_off = _CORNERS @ strides                              # (8,)
    flat = phi.ravel()
    tris_all = _triangle_edges(flat, base, corner_off)
    if not tris_all:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    E = np.concatenate(tris_all)                                  # (m, 3, 2) grid-edge per triangle corner
    lo, hi = np.minimum(E[..., 0], E[..., 1]), np.maximum(E[..., 0], E[..., 1])
    code = lo * flat.size + hi
    uniq, inv = np.unique(code.ravel(), return_inverse=True)
    ulo, uhi = uniq // flat.size, uniq % flat.size
    f0, f1 = flat[ulo], flat[uhi]
    w = f0 / (f0 - f1)

    def xyz(node):
        i = node // strides[0]
        j = (node // strides[1]) % ny
        k = node % nz
        return np.asarray(origin, dtype=np.float64) + spacing * np.stack([i, j, k], axis=1)

    P0, P1 = xyz(ulo), xyz(uhi)
    verts = P0 + w[:, None] * (P1 - P0)
    tris = inv.reshape(-1, 3).astype(np.int64)
    # orientation: normal towards the positive corner of each triangle's first edge
    pos_node = np.where(flat[E[:, 0, 0]] >= 0, E[:, 0, 0], E[:, 0, 1])
    neg_node = np.where(flat[E[:, 0, 0]] >= 0, E[:, 0, 1], E[:, 0, 0])
    direction = xyz(pos_node) - xyz(neg_node)
    fn = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    flip = np.einsum("ij,ij->i", fn, direction) < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return verts, tris
