"""The paper's tet smoothness operator (fenics_face.optimize.tet_laplacian).

L_ii = number of vertex-neighbour tets of tet i (tets sharing >= 1 node with it), L_ij = -1
for each such neighbour, 0 otherwise; material_smoothness = blockdiag(L, L). Checked
exactly on hand-made tets (integer matrices: exact equality, no tolerance) and against a
brute-force set-intersection reference on the default box mesh.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse

from fenics_face.optimize.tet_laplacian import material_smoothness, vertex_neighbour_laplacian

# Five tets over 14 nodes, chosen so that neighbours share 3, 1 and 1 nodes and one tet
# shares nothing. Shared nodes: t0-t1 {1, 2, 3}; t1-t2 {4}; t0-t4 {0}; t2-t4 {5}; t3 none.
HAND_TETS = np.array([
    [0, 1, 2, 3],
    [1, 2, 3, 4],
    [4, 5, 6, 7],
    [8, 9, 10, 11],
    [0, 5, 12, 13],
])
HAND_L = np.array([
    [2, -1, 0, 0, -1],
    [-1, 2, -1, 0, 0],
    [0, -1, 2, 0, -1],
    [0, 0, 0, 0, 0],
    [-1, 0, -1, 0, 2],
], dtype=float)


def brute_force_laplacian(tets: np.ndarray) -> np.ndarray:
    """Dense L from pairwise node-set intersections (the paper's definition, verbatim)."""
    sets = [set(map(int, t)) for t in tets]
    T = len(tets)
    L = np.zeros((T, T))
    for i in range(T):
        for j in range(T):
            if i != j and sets[i] & sets[j]:
                L[i, j] = -1.0
        L[i, i] = -L[i].sum()
    return L


def test_hand_made_tets_exact_matrix():
    L = vertex_neighbour_laplacian(HAND_TETS)
    assert scipy.sparse.issparse(L)
    assert L.shape == (5, 5)
    dense = L.toarray()
    # integer-valued matrix built from counts: exact equality
    np.testing.assert_array_equal(dense, HAND_L)
    np.testing.assert_array_equal(dense, brute_force_laplacian(HAND_TETS))


def test_sharing_three_nodes_counts_once():
    # two tets sharing a face (3 nodes) are one neighbour pair: -1, not -3
    L = vertex_neighbour_laplacian(np.array([[0, 1, 2, 3], [1, 2, 3, 4]])).toarray()
    np.testing.assert_array_equal(L, [[1, -1], [-1, 1]])


def test_node_order_inside_tets_is_irrelevant():
    rng = np.random.default_rng(3)
    shuffled = np.array([rng.permutation(t) for t in HAND_TETS])
    np.testing.assert_array_equal(vertex_neighbour_laplacian(shuffled).toarray(), HAND_L)


def test_box_mesh_matches_brute_force_and_structure(box_mesh):
    _, tets = box_mesh
    L = vertex_neighbour_laplacian(tets)
    dense = L.toarray()
    ref = brute_force_laplacian(tets)
    np.testing.assert_array_equal(dense, ref)
    # symmetric, zero row sums (a uniform material is not penalized), off-diagonals in {0, -1}
    np.testing.assert_array_equal(dense, dense.T)
    np.testing.assert_array_equal(dense.sum(axis=1), 0.0)
    off = dense[~np.eye(len(tets), dtype=bool)]
    assert set(np.unique(off)) <= {0.0, -1.0}
    # every tet of a connected mesh has neighbours; positive semi-definite (graph Laplacian)
    assert np.all(np.diag(dense) > 0)
    assert np.linalg.eigvalsh(dense).min() > -1e-9 * np.abs(dense).max()  # PSD up to LAPACK round-off


def test_subset_of_mesh_tets(box_mesh):
    # the optimizer passes only the optimized tets (rows of the full tet array)
    _, tets = box_mesh
    subset = np.asarray(tets)[::3]
    np.testing.assert_array_equal(vertex_neighbour_laplacian(subset).toarray(), brute_force_laplacian(subset))


def test_material_smoothness_is_blockdiag():
    L = HAND_L
    S = material_smoothness(HAND_TETS)
    assert scipy.sparse.issparse(S)
    assert S.shape == (10, 10)
    dense = S.toarray()
    np.testing.assert_array_equal(dense[:5, :5], L)
    np.testing.assert_array_equal(dense[5:, 5:], L)
    np.testing.assert_array_equal(dense[:5, 5:], 0.0)
    np.testing.assert_array_equal(dense[5:, :5], 0.0)
    # p = [mu-part; lambda-part]: uniform in each part -> not penalized (dyadic values: exact)
    p = np.concatenate([np.full(5, 0.25), np.full(5, -1.5)])
    np.testing.assert_array_equal(S @ p, 0.0)
