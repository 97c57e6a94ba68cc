"""The optimization result on disk (fenics_face.io.result_files)."""
from __future__ import annotations

from box_meshes import make_box_mesh
from fenics_face.mesh_identity import SAME_MESH_TOLERANCE_M, same_mesh
from slab_scene import CELLS, EXTENT


def test_result_files_compare_meshes_within_round_off():
    """What `fenics-face play` checks before replaying a result on a re-built mesh (the
    optimizer tests' slab)."""
    P, T = make_box_mesh(EXTENT, CELLS)
    assert same_mesh(P, T, P + 3e-16, T)
    assert not same_mesh(P, T, P + 10 * SAME_MESH_TOLERANCE_M, T)
    assert not same_mesh(P, T, P, T[:, [1, 0, 2, 3]])
    assert not same_mesh(P, T, P[:-1], T)
