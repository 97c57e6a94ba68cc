"""Two flesh blocks, one above the other, with their boundary as an embedded contact skin
(test helper for the contact tests).

A lower block (1 x 1 x 0.5 cm) and a smaller upper block (0.6 x 0.6 x 0.5 cm) 1 mm above
it, E = 60 kPa, nu = 0.4, on this rank alone; the skin is both blocks' boundary triangles,
embedded by the project's sampling operator, with the default dhat (0.2 mm) and kappa = E.
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI

from box_meshes import make_box_mesh
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.fem.surface_contact import SurfaceContact, barrier_stiffness

E_PA, NU = 6.0e4, 0.4
LOWER = ((0.0, 0.0, 0.0), (0.01, 0.01, 0.005))
UPPER = ((0.002, 0.002, 0.006), (0.008, 0.008, 0.011))


def boundary_triangles(tets: np.ndarray) -> np.ndarray:
    """The faces of a tet mesh that belong to one tet only."""
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 2, 3]], tets[:, [0, 1, 3]], tets[:, [0, 1, 2]]])
    _, first, count = np.unique(np.sort(faces, axis=1), axis=0, return_index=True, return_counts=True)
    return faces[first[count == 1]]


def two_blocks(degree: int = 1, lower_cells=(4, 4, 2), upper_cells=(3, 3, 2)):
    """(model, contact, lower-bottom nodes, upper-top nodes, upper nodes), the blocks made
    of ``lower_cells`` and ``upper_cells`` hexes (6 tets each)."""
    pa, ta = make_box_mesh(LOWER, lower_cells)
    pb, tb = make_box_mesh(UPPER, upper_cells)
    points, tets = np.vstack([pa, pb]), np.vstack([ta, tb + len(pa)])
    model = FleshModel(points, tets, Material.uniform(len(tets), E_PA, NU), degree=degree, comm=MPI.COMM_SELF)
    tris = boundary_triangles(tets)
    nodes = np.unique(tris)
    renumber = np.full(len(points), -1)
    renumber[nodes] = np.arange(len(nodes))
    B = build_sampling_operator(model, points[nodes]).global_matrix
    contact = SurfaceContact(points[nodes], renumber[tris], B, kappa_pa=barrier_stiffness(E_PA))
    upper = np.arange(len(pa), len(points))
    bottom = np.flatnonzero(np.abs(points[:, 2]) < 1e-12)
    top = upper[np.abs(points[upper, 2] - UPPER[1][2]) < 1e-12]
    return model, contact, bottom, top, upper
