"""The paper's smoothness operator L over tetrahedra (after Bickel et al. 2009).

For the set of optimized tets, L_ii = number of vertex-neighbours of tet i (tets of the
set sharing at least one node with it) and L_ij = -1 for each vertex-neighbour j. Rows sum
to zero, so a uniform material has L p = 0 and is not penalized. The material parameters
(mu, lambda) each get their own copy: the full operator is blockdiag(L, L), the paper's
2T x 2T matrix.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse


def vertex_neighbour_laplacian(tets: np.ndarray) -> scipy.sparse.csr_matrix:
    """The graph Laplacian L of tets that share a node.

    Parameters
    ----------
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4); the rows of L are the rows of ``tets``.

    Returns
    -------
    scipy.sparse.csr_matrix
        Shape (T, T): each tet's number of neighbours on the diagonal, -1 per neighbour.
    """
    tets = np.asarray(tets, dtype=np.int64)
    T = len(tets)
    num_nodes = int(tets.max()) + 1 if T else 0
    node_tet = scipy.sparse.csr_matrix(
        (np.ones(4 * T), (tets.reshape(-1), np.repeat(np.arange(T), 4))), shape=(num_nodes, T))
    shared = (node_tet.T @ node_tet).tocsr()       # > 0 where two tets share a node
    shared.data[:] = 1.0
    shared.setdiag(0.0)
    shared.eliminate_zeros()
    degree = np.asarray(shared.sum(axis=1)).ravel()
    return (scipy.sparse.diags(degree) - shared).tocsr()


def material_smoothness(tets: np.ndarray) -> scipy.sparse.csr_matrix:
    """blockdiag(L, L) for parameters stacked as [mu-part; lambda-part].

    Parameters
    ----------
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).

    Returns
    -------
    scipy.sparse.csr_matrix
        Shape (2 T, 2 T).
    """
    L = vertex_neighbour_laplacian(tets)
    return scipy.sparse.block_diag([L, L], format="csr")
