"""The flesh as a region of space, sampled on a grid: between the skin and the skull.

A grid point x belongs to the flesh when

* it lies *behind* the skin (the pseudo-normal side of its closest skin point, see
  ``fenics_face.scene.surface_distance``: this follows overhangs such as the nose base, the
  alae and the lips, where a per-vertex normal offset folds), and
* its closest skin point is not on the skin's rim (a boundary edge or vertex): the
  points that see the rim first lie beyond the patch's side walls, the ruled surfaces
  swept by the rim's normals. Every boundary loop (the outer rim, an open mouth, the
  eyes) is such a wall, so holes in the skin go through the flesh; and
* either (no skull surface) its distance to the skin is at most ``thickness``: the skull
  is the iso-surface at ``thickness`` of the skin's distance, an offset that cannot fold
  (it has creases where offsets from two sides meet, e.g. under the nose), or (a skull
  surface is given) it lies in front of the skull (the outward side of the skull's
  pseudo-normal) and its closest skull point is not on the skull's rim.

The region is then *closed* at half the mesh size (a morphological closing with exact
Euclidean distance transforms): gaps and cavities narrower than one tet, such as the
slit between touching lips or a nostril, are filled with flesh, since tets of that size
cannot follow them (the skin vertices there are embedded in the filled flesh), except
near the ``keep_open`` skin points: the gap between lips that must stay apart. Only the
largest connected piece is kept. ``flesh_field`` returns a smoothed signed distance to
the region's boundary on the grid, negative inside, whose zero level set is the flesh
boundary handed to the tetrahedralizer.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage
from scipy.spatial import cKDTree

from .surface_distance import SurfaceDistance

__all__ = ["FleshField", "flesh_field", "grid_for"]


@dataclass
class FleshField:
    """A signed distance to the flesh boundary on a regular grid (m, negative inside).

    Parameters
    ----------
    phi : numpy.ndarray
        The distance per grid point (m), shape (nx, ny, nz).
    origin : numpy.ndarray
        The position of grid point (0, 0, 0) (m), shape (3,).
    spacing : float
        The grid spacing (m).
    touches_border : bool
        Whether the region reaches the grid's border (unbounded behind the skin).
    volume_m3 : float
        The volume of the closed region (m^3).
    """

    phi: np.ndarray            # (nx, ny, nz)
    origin: np.ndarray         # (3,) m, grid point (0, 0, 0)
    spacing: float             # m
    touches_border: bool       # the region reaches the grid's border (unbounded behind the skin)
    volume_m3: float           # of the closed region


def grid_for(lo: ArrayLike, hi: ArrayLike, spacing: float, pad: float) -> tuple[np.ndarray, tuple[int, ...]]:
    """A grid of ``spacing`` covering the box [lo - pad, hi + pad].

    Parameters
    ----------
    lo, hi : array_like
        The box's corners (m), 3 values each.
    spacing : float
        The grid spacing (m).
    pad : float
        The margin around the box (m).

    Returns
    -------
    origin : numpy.ndarray
        The position of grid point (0, 0, 0) (m).
    shape : tuple of int
        Grid points per axis (at least 2).
    """
    lo = np.asarray(lo, dtype=np.float64) - pad
    hi = np.asarray(hi, dtype=np.float64) + pad
    shape = np.maximum(np.ceil((hi - lo) / spacing).astype(np.int64) + 1, 2)
    return lo, tuple(int(s) for s in shape)


def _closed(mask, close_r, spacing, x, keep_open):
    """The closing of ``mask`` at radius ``close_r`` (m; dilate, then erode, exact distances), but
    for the points it would add within ``close_r`` of a ``keep_open`` point (grid points ``x``)."""
    r_vox = close_r / spacing
    grown = ndimage.distance_transform_edt(~mask) <= r_vox
    closed = ndimage.distance_transform_edt(grown) > r_vox
    if keep_open is not None and len(keep_open):
        filled = np.flatnonzero((closed & ~mask).ravel())
        near, _ = cKDTree(np.asarray(keep_open, dtype=np.float64)).query(x[filled], distance_upper_bound=close_r)
        closed.reshape(-1)[filled[np.isfinite(near)]] = False
    return closed


def flesh_field(skin: SurfaceDistance, *, thickness: float | None, mesh_size: float, spacing: float,
                skull: SurfaceDistance | None = None, depth: float | None = None,
                rim_margin: float | None = None, skin_margin: float | None = None,
                keep_open: np.ndarray | None = None) -> FleshField:
    """The flesh region (module docstring) on a grid, closed at mesh_size / 2.

    The region reaches ``rim_margin`` beyond the rim walls and ``skin_margin`` in front of the
    skin, so that the tets, whose faces cut the corners and curves of the region, still hold
    the skin's rim and ridges.

    Parameters
    ----------
    skin : SurfaceDistance
        The skin surface.
    thickness : float or None
        The flesh thickness behind the skin (m); None with a skull.
    mesh_size : float
        The target tet size (m).
    spacing : float
        The grid spacing (m).
    skull : SurfaceDistance, optional
        The skull surface the flesh ends at.
    depth : float, optional
        How far behind the skin the grid reaches (m); default the thickness. With a skull it
        must cover the largest skin-to-skull distance.
    rim_margin : float, optional
        Default mesh_size / 2 (m).
    skin_margin : float, optional
        Default half a grid spacing (m).
    keep_open : numpy.ndarray, optional
        Skin points (m, shape (k, 3)) whose gap the closing must not fill: the sides of a gap
        where the skin faces itself (the lips across an open mouth,
        ``fenics_face.scene.facing_skin``). Points the closing adds within half the mesh size
        of them stay outside the flesh. None: the closing fills every gap narrower than a tet.

    Returns
    -------
    FleshField
    """
    rim_margin = 0.5 * mesh_size if rim_margin is None else float(rim_margin)
    skin_margin = 0.5 * spacing if skin_margin is None else float(skin_margin)
    reach = float(depth if depth is not None else thickness)
    close_r = 0.5 * mesh_size
    # the grid covers the skin's box widened by the depth, the closing radius and a border
    pad = reach + max(close_r, rim_margin) + 3 * spacing
    origin, shape = grid_for(skin.v.min(axis=0), skin.v.max(axis=0), spacing, pad)
    idx = np.indices(shape).reshape(3, -1).T
    x = origin + spacing * idx
    d, q, side, rim, nrm = skin.query(x, upper_bound=reach + rim_margin + 2 * spacing)
    ok = np.isfinite(d)
    rel = x - q
    along = np.einsum("ij,ij->i", np.where(ok[:, None], rel, 0.0), np.where(ok[:, None], nrm, 0.0))
    along /= np.maximum(np.linalg.norm(np.where(ok[:, None], nrm, 1.0), axis=1), 1e-300)
    lateral = np.sqrt(np.maximum(np.where(ok, d, 0.0) ** 2 - along ** 2, 0.0))
    # behind the skin (or just in front of it) and not beyond the rim walls (but for the margin)
    inside = ok & ((side < 0) | (d <= skin_margin)) & (~rim | (lateral <= rim_margin))
    if skull is None:
        inside &= d <= thickness
    else:
        cand = np.flatnonzero(inside)
        _, _, side_k, rim_k, _ = skull.query(x[cand], upper_bound=np.inf)
        inside[cand] = (side_k > 0) & ~rim_k
    mask = inside.reshape(shape)
    mask = _closed(mask, close_r, spacing, x, keep_open)
    lab, n = ndimage.label(mask)
    if n > 1:
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        mask = lab == int(np.argmax(sizes))
    border = bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()
                  or mask[:, :, 0].any() or mask[:, :, -1].any())
    phi = (ndimage.distance_transform_edt(~mask) - ndimage.distance_transform_edt(mask))
    phi = np.where(mask, phi + 0.5, phi - 0.5) * spacing
    phi = ndimage.gaussian_filter(phi, sigma=1.0, mode="nearest")
    # the grid's outermost layer is outside, so the level set is closed
    for axis in range(3):
        sl = [slice(None)] * 3
        sl[axis] = 0
        phi[tuple(sl)] = np.maximum(phi[tuple(sl)], spacing)
        sl[axis] = -1
        phi[tuple(sl)] = np.maximum(phi[tuple(sl)], spacing)
    return FleshField(phi=phi, origin=origin, spacing=float(spacing), touches_border=border,
                      volume_m3=float(np.count_nonzero(mask)) * spacing ** 3)
