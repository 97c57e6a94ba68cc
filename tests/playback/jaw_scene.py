"""A small synthetic mouth for jaw playback tests: two lip blocks, teeth boxes, a hinged jaw.

Upper lip: a block whose top is the cranium (fixed). Lower lip: a block GAP_M below it
whose bottom is the mandible. The skin is the two blocks' boundary surfaces (embedded: its
vertices are the boundary nodes). Teeth: a closed box behind each lip, clear of the skin;
the lower one moves with the jaw (obstacle 1). The jaw opens by a rotation about the
x-axis through a hinge HINGE_BACK_M behind the lips (the front of the lower lip drops
about OPEN_DROP_M) and closes (``jawClose``: the front rises by CLOSE_RISE_M, more than
the gap, so the lips press and only contact keeps them apart).
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
from mpi4py import MPI

from box_meshes import make_box_mesh
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.fem.surface_contact import Obstacle, SurfaceContact, barrier_stiffness
from fenics_face.playback.jaw_blend import rotation_matrix

E_PA, NU = 3.0e4, 0.45
GAP_M = 5e-4                       # between the lips at rest (> dhat)
DHAT_M = 2e-4
LOWER = ((0.0, 0.0, 0.0), (0.02, 0.01, 0.005))
UPPER = ((0.0, 0.0, 0.005 + GAP_M), (0.02, 0.01, 0.0105))
HINGE = np.array([0.0, -0.05, 0.0025])     # the jaw's hinge axis: x through this point (m)
OPEN_DROP_M = 4e-3
CLOSE_RISE_M = 1e-3


def boundary_triangles(tets: np.ndarray) -> np.ndarray:
    """The faces of a tet mesh that belong to one tet only, oriented outwards is not needed."""
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 2, 3]], tets[:, [0, 1, 3]], tets[:, [0, 1, 2]]])
    _, first, count = np.unique(np.sort(faces, axis=1), axis=0, return_index=True, return_counts=True)
    return faces[first[count == 1]]


def box_surface(lo, hi):
    """(vertices, triangles) of a closed axis-aligned box (m)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[(hi if (i >> k) & 1 else lo)[k] for k in range(3)] for i in range(8)])
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    tris = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return corners, np.array(tris, dtype=np.int32)


def hinge_pose(front_drop_m: float):
    """The jaw pose (R, t) rotating about the hinge so that the lips' front edge (y = 0.01 m)
    drops by ``front_drop_m`` (negative: rises)."""
    arm = 0.01 - HINGE[1]
    angle = math.asin(front_drop_m / arm)        # rotation about +x lowers +y points for angle < 0
    R = rotation_matrix(np.array([-angle, 0.0, 0.0]))
    return SimpleNamespace(rotation=R, translation=HINGE - R @ HINGE, teeth_residual_m=None)


def jaw_scene(cells_lower=(4, 2, 2), cells_upper=(5, 3, 2)):
    """(model, sampler, triangles, fixed nodes, mandible nodes, contact, poses)."""
    pa, ta = make_box_mesh(LOWER, cells_lower)
    pb, tb = make_box_mesh(UPPER, cells_upper)
    points, tets = np.vstack([pa, pb]), np.vstack([ta, tb + len(pa)])
    model = FleshModel(points, tets, Material.uniform(len(tets), E_PA, NU), comm=MPI.COMM_SELF)
    tris = boundary_triangles(tets)
    nodes = np.unique(tris)
    renumber = np.full(len(points), -1)
    renumber[nodes] = np.arange(len(nodes))
    skin, skin_tris = points[nodes], renumber[tris]
    sampler = build_sampling_operator(model, skin)
    upper = np.arange(len(pa), len(points))
    fixed = upper[np.abs(points[upper, 2] - UPPER[1][2]) < 1e-12]
    mandible = np.flatnonzero(np.abs(points[:, 2] - LOWER[0][2]) < 1e-12)
    up_v, up_t = box_surface((0.005, -0.004, 0.006), (0.015, -0.001, 0.009))
    lo_v, lo_t = box_surface((0.005, -0.004, 0.001), (0.015, -0.001, 0.004))
    contact = SurfaceContact(skin, skin_tris, sampler.global_matrix, dhat_m=DHAT_M, kappa_pa=barrier_stiffness(E_PA),
                             obstacles=[Obstacle(up_v, up_t, "upper_teeth"), Obstacle(lo_v, lo_t, "lower_teeth")])
    poses = {"jawOpen": hinge_pose(OPEN_DROP_M), "jawClose": hinge_pose(-CLOSE_RISE_M)}
    return model, sampler, skin_tris, fixed, mandible, contact, poses


def empty_result(names):
    """A result whose targets hold no control node (the jaw alone moves the face)."""
    return {"targets": {n: {"control_nodes": np.zeros(0, np.int64), "control_displacements_m": np.zeros((0, 3))}
                        for n in names}}
