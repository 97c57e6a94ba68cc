"""The embedded (non-conforming) skin: sampling the displacement at skin vertices.

The skin surface is not part of the tet mesh; each skin vertex is located in a tet
(bounding-box tree + exact point-in-cell test, through ``compat``), and the basis of the
model's displacement space is tabulated (basix) at the vertex's reference coordinates in
that tet. That gives the sparse sampling operator B with

    x_s = X_s + B u          (skin positions, m; u the displacement dof array)

for any degree (P1: the tet's four barycentric weights; P2: its ten quadratic basis
functions), and the same B serves every Jacobian (dx_s/dp = B du/dp). A vertex that lies
just outside the (coarser) tet mesh uses its nearest tet with extrapolated reference
coordinates; the largest such distance is reported, and beyond ``tolerance`` the build
fails with an InputError.

Distributed, each skin vertex is located by the rank that owns a cell containing it (a
vertex on a rank interface by the lowest rank, one outside the mesh by the rank with the
nearest cell), and its weights go to the ranks that own the dofs they weigh: every rank's
B has a row for every skin vertex and a column for each of its owned dofs (one rank: the
whole B). So skin arrays are whole and the same on every rank, as the caller's arrays are:
``positions`` sums the ranks' parts B u, and B^T w of a skin vector w is this rank's part
of a dof array with no communication (the Jacobian products of fenics_face.optimize).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse
from mpi4py import MPI

from ..errors import InputError
from . import compat
from .tet_geometry import closest_point_on_triangles

if TYPE_CHECKING:
    from .model import FleshModel


@dataclass
class SamplingOperator:
    """B of the skin vertices (module docstring) and what locating them found.

    Parameters
    ----------
    matrix : scipy.sparse.csr_matrix
        B, (3 n_skin x num_dofs): this rank's dof columns (one rank: all).
    global_matrix : scipy.sparse.csr_matrix
        B with a column per global dof (one rank: ``matrix``).
    rest_positions : numpy.ndarray
        The skin vertices X_s (m), shape (n_skin, 3).
    tets : numpy.ndarray
        The input tet holding (or nearest to) each vertex, shape (n_skin,).
    weights : numpy.ndarray
        Barycentric coordinates in that tet, shape (n_skin, 4).
    outside_distance : numpy.ndarray
        How far each vertex lies outside the tets (m), 0 inside, shape (n_skin,).
    max_outside_distance : float
        The largest of them (m).
    model : FleshModel
        The model B samples.
    """

    matrix: scipy.sparse.csr_matrix  # B, (3 n_skin x num_dofs): this rank's dof columns (one rank: all)
    global_matrix: scipy.sparse.csr_matrix  # B with a column per global dof (one rank: ``matrix``)
    rest_positions: np.ndarray      # (n_skin, 3) skin vertices X_s, m
    tets: np.ndarray                # (n_skin,) the input tet holding (or nearest to) each vertex
    weights: np.ndarray             # (n_skin, 4) barycentric coordinates in the tet holding (or nearest to) each vertex
    outside_distance: np.ndarray    # (n_skin,) m, 0 for vertices inside the tets
    max_outside_distance: float     # m, the largest of them
    model: FleshModel

    def positions(self, u_dofs: np.ndarray) -> np.ndarray:
        """The deformed skin positions, on every rank (collective).

        Parameters
        ----------
        u_dofs : numpy.ndarray
            This rank's displacement dof array (m).

        Returns
        -------
        numpy.ndarray
            X_s + B u (m), shape (n_skin, 3).
        """
        return self.rest_positions + self.model.sum_over_ranks(self.matrix @ u_dofs).reshape(-1, 3)


def _barycentric(vertices: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of points (n,3) in tets with vertices (n,4,3)."""
    T = np.transpose(vertices[:, 1:] - vertices[:, :1], (0, 2, 1))  # (n, 3, 3) columns = edges
    lam = np.linalg.solve(T, (points - vertices[:, 0])[..., None])[..., 0]
    return np.column_stack([1.0 - lam.sum(axis=1), lam])


def _distance_to_tets(vertices: np.ndarray, points: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Distance from each point to its tet (0 when inside), by projection onto the faces."""
    dist = np.zeros(len(points))
    outside = np.where(bary.min(axis=1) < -1e-12)[0]
    if len(outside):
        p, v = points[outside], vertices[outside]
        faces = ((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2))
        dist[outside] = np.min([np.linalg.norm(p - closest_point_on_triangles(p, v[:, i], v[:, j], v[:, k]), axis=1)
                                for i, j, k in faces], axis=0)
    return dist


def build_sampling_operator(model: FleshModel, skin_vertices: np.ndarray, *, tolerance: float = 2e-3,
                            source: str = "skin") -> SamplingOperator:
    """Locate skin vertices in the model's tet mesh and build B (collective).

    Parameters
    ----------
    model : FleshModel
        The flesh model.
    skin_vertices : numpy.ndarray
        The skin vertices (m), shape (n, 3), the same on every rank.
    tolerance : float
        How far (m) a vertex may lie outside the tet mesh; it is then sampled in the nearest tet.
    source : str
        What an error names.

    Returns
    -------
    SamplingOperator
        B and the location of every vertex.

    Raises
    ------
    InputError
        Bad vertex arrays, or a vertex more than ``tolerance`` outside the tet mesh.
    """
    pts = np.ascontiguousarray(skin_vertices, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(source, f"skin vertices must be a non-empty (n, 3) array, got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InputError(source, "skin vertices contain NaN or infinite coordinates")
    mesh, comm = model.mesh, model.comm
    n = len(pts)
    owner, cells, distance = _locate(mesh, comm, pts)
    worst = int(np.argmax(distance))
    if distance[worst] > tolerance:
        raise InputError(source, f"skin vertex {worst} lies {distance[worst] * 1e3:.2f} mm outside the "
                                 f"tet mesh (tolerance {tolerance * 1e3:.2f} mm); the flesh volume does "
                                 f"not cover the skin")
    mine = np.flatnonzero(owner == comm.rank)
    cells = cells[mine]
    blocks = compat.cell_dofs(model.V)[cells]
    m, k = blocks.shape
    bary, basis = np.zeros((0, 4)), np.zeros((0, k))
    if m:
        bary = _barycentric(compat.cell_vertex_coordinates(mesh)[cells], pts[mine])
        # the reference coordinates of a point in an affine tet are its barycentric
        # coordinates of vertices 1..3 (DOLFINx maps reference vertex i to geometry node i)
        basis = compat.basis_values(model.V, bary[:, 1:])
    rows = (3 * mine[:, None, None] + np.arange(3)[None, None, :]).repeat(k, axis=1)
    cols = 3 * blocks[:, :, None] + np.arange(3)[None, None, :]
    vals = np.broadcast_to(basis[:, :, None], (m, k, 3))
    rows, cols, vals = rows.ravel(), cols.ravel(), vals.ravel()
    tets = model.cell_tets[cells]
    B_global = None
    if comm.size > 1:
        # each weight to the rank that owns its dof, as a column of that rank's owned dofs
        first, owned = compat.owned_range(model.V)
        cols = 3 * compat.local_to_global_blocks(model.V, cols // 3) + cols % 3
        parts = comm.allgather((rows, cols, vals))
        rows, cols, vals = (np.concatenate(a) for a in zip(*parts))
        B_global = scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(3 * n, 3 * compat.num_global_blocks(model.V)))
        here = (cols >= 3 * first) & (cols < 3 * (first + owned))
        rows, cols, vals = rows[here], cols[here] - 3 * first, vals[here]
        whole, located = np.zeros((n, 4)), np.zeros(n)
        whole[mine], located[mine] = bary, tets
        bary, tets = model.sum_over_ranks(whole), model.sum_over_ranks(located).astype(np.int64)
    B = scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(3 * n, model.num_dofs))
    return SamplingOperator(B, B if B_global is None else B_global, pts.copy(), tets, bary, distance,
                            float(distance.max(initial=0.0)), model)


def _locate(mesh, comm, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each point is sampled (collective): (its owning rank, the local cell it would be
    sampled in on this rank, its distance (m) outside the tets). A point inside the mesh goes
    to the lowest rank with a cell holding it; one outside to the lowest rank whose nearest
    owned cell is nearest."""
    n = len(pts)
    has_cells = compat.num_owned_cells(mesh) > 0
    cells = np.full(n, -1, dtype=np.int64)
    if has_cells:
        tree = compat.owned_cell_tree(mesh)
        colliding = compat.cells_containing(mesh, tree, pts)
        for i in range(n):
            links = colliding.links(i)
            if len(links):
                cells[i] = links[0]
    owner = _lowest_rank(comm, cells >= 0)
    distance = np.zeros(n)
    missing = np.flatnonzero(owner == comm.size)
    if len(missing):
        # outside the mesh: the nearest owned cell over all ranks, extrapolated weights
        near = np.full(len(missing), -1, dtype=np.int64)
        dist = np.full(len(missing), np.inf)
        if has_cells:
            near = compat.closest_cells(mesh, tree, pts[missing])
            coords = compat.cell_vertex_coordinates(mesh)[near]
            dist = _distance_to_tets(coords, pts[missing], _barycentric(coords, pts[missing]))
        best = dist.copy()
        if comm.size > 1:
            comm.Allreduce(MPI.IN_PLACE, best, op=MPI.MIN)
        owner[missing] = _lowest_rank(comm, dist == best)
        cells[missing] = near
        distance[missing] = best
    return owner, cells, distance


def _lowest_rank(comm, found: np.ndarray) -> np.ndarray:
    """For each point, the lowest rank on which ``found`` holds (comm.size where none)."""
    claim = np.where(found, comm.rank, comm.size).astype(np.int64)
    if comm.size > 1:
        comm.Allreduce(MPI.IN_PLACE, claim, op=MPI.MIN)
    return claim
