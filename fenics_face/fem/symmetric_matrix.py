"""Symmetric block matrices (PETSc SBAIJ, upper triangle stored) for constrained tangents.

A tangent assembled with Dirichlet conditions has identity rows and columns at the held
blocks, so their couplings to every other block are zero. Storing only the upper triangle
and leaving those couplings out of the pattern (rather than storing zeros) keeps them out
of the sparse factorization: such a matrix assembles and factors about twice as fast as
DOLFINx's full AIJ matrix. One rank only (the pattern is built from the local dofmap).

A term that couples blocks no cell joins (contact of the embedded skin: a vertex of the
upper lip against a face of the lower one) needs a larger pattern: ``block_pattern`` gives
a sparse matrix's block pattern, ``union_pattern`` joins patterns, and the matrix is made
again from the union (``constrained_symmetric_matrix`` of it), a new matrix whose
factorization analyses its pattern anew.
"""
from __future__ import annotations

import dolfinx.fem
import numpy as np
import scipy.sparse
from petsc4py import PETSc

from . import compat


def block_coupling_graph(V: dolfinx.fem.FunctionSpace) -> scipy.sparse.csr_matrix:
    """The block sparsity of any bilinear form on V x V.

    Parameters
    ----------
    V : dolfinx.fem.FunctionSpace
        A blocked (vector) space.

    Returns
    -------
    scipy.sparse.csr_matrix
        (num_blocks x num_blocks) pattern, sorted, values 1: the blocks that share a cell.
    """
    cells = compat.cell_dofs(V)
    n = compat.num_local_blocks(V)
    per_cell = cells.shape[1]
    rows = np.repeat(cells, per_cell, axis=1).ravel()
    cols = np.tile(cells, (1, per_cell)).ravel()
    graph = scipy.sparse.csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n, n))
    graph.sum_duplicates()
    graph.sort_indices()
    graph.data[:] = 1
    return graph


def block_pattern(X: scipy.sparse.spmatrix, block_size: int, num_blocks: int) -> scipy.sparse.csr_matrix:
    """The block pattern of a sparse matrix, made symmetric.

    Parameters
    ----------
    X : scipy.sparse.spmatrix
        (block_size num_blocks) square; its stored zeros are left out.
    block_size : int
        Dofs per block.
    num_blocks : int
        Blocks per side.

    Returns
    -------
    scipy.sparse.csr_matrix
        (num_blocks x num_blocks) pattern, sorted, values 1 (int8): block (i, j) and (j, i)
        wherever X has a non-zero entry between a dof of block i and one of block j.
    """
    coo = scipy.sparse.coo_matrix(X)
    nz = coo.data != 0
    r, c = coo.row[nz] // block_size, coo.col[nz] // block_size
    rows, cols = np.concatenate([r, c]), np.concatenate([c, r])
    pattern = scipy.sparse.csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)),
                                      shape=(num_blocks, num_blocks))
    pattern.sum_duplicates()
    pattern.sort_indices()
    pattern.data[:] = 1
    return pattern


def union_pattern(a: scipy.sparse.csr_matrix, b: scipy.sparse.csr_matrix) -> scipy.sparse.csr_matrix:
    """The union of two block patterns of one shape (sorted, values 1, int8)."""
    union = (a.astype(np.int8) + b.astype(np.int8)).tocsr()
    union.sort_indices()
    union.data[:] = 1
    return union


def same_pattern(a: scipy.sparse.csr_matrix, b: scipy.sparse.csr_matrix) -> bool:
    """Whether two sorted block patterns (``block_pattern``'s, ``union_pattern``'s) hold the
    same entries."""
    return a.shape == b.shape and np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)


def pattern_covers(pattern: scipy.sparse.csr_matrix, wanted: scipy.sparse.csr_matrix) -> bool:
    """Whether every entry of the block pattern ``wanted`` is in ``pattern`` (same shape)."""
    if wanted.nnz == 0:
        return True
    return (wanted.astype(np.int8) - wanted.multiply(pattern).astype(np.int8)).count_nonzero() == 0


def constrained_symmetric_matrix(graph: scipy.sparse.csr_matrix, block_size: int,
                                 constrained_blocks: np.ndarray) -> PETSc.Mat:
    """A serial SBAIJ matrix for a symmetric form assembled with Dirichlet conditions on some blocks.

    The couplings of a constrained block to any other block are left out. The matrix ignores
    insertions outside its pattern and below the diagonal, so the ordinary DOLFINx assembly
    (blocked insertion) fills it (``compat.assemble_petsc_matrix``).

    Parameters
    ----------
    graph : scipy.sparse.csr_matrix
        The block pattern (``block_coupling_graph``).
    block_size : int
        Dofs per block.
    constrained_blocks : numpy.ndarray
        The blocks with Dirichlet conditions.

    Returns
    -------
    petsc4py.PETSc.Mat
        The empty, assembled SBAIJ matrix.
    """
    n = graph.shape[0]
    bs = int(block_size)
    constrained = np.zeros(n, dtype=bool)
    constrained[np.asarray(constrained_blocks, dtype=np.int64)] = True
    upper = scipy.sparse.triu(graph, format="coo")
    keep = ~(constrained[upper.row] | constrained[upper.col]) | (upper.row == upper.col)
    pattern = scipy.sparse.csr_matrix((upper.data[keep], (upper.row[keep], upper.col[keep])), shape=(n, n))
    pattern.sort_indices()
    A = PETSc.Mat().createSBAIJ((bs * n, bs * n), bs, comm=PETSc.COMM_SELF,
                                csr=(pattern.indptr.astype(PETSc.IntType),
                                     pattern.indices.astype(PETSc.IntType)))
    lgmap = PETSc.LGMap().create(np.arange(n, dtype=PETSc.IntType), bsize=bs, comm=PETSc.COMM_SELF)
    A.setLGMap(lgmap, lgmap)
    A.setOption(PETSc.Mat.Option.NEW_NONZERO_LOCATIONS, False)
    A.setOption(PETSc.Mat.Option.IGNORE_LOWER_TRIANGULAR, True)
    A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
    A.assemble()
    return A


def add_upper_triangle(Y: PETSc.Mat, X: scipy.sparse.csr_matrix, checked: bool = True) -> None:
    """Y += X for a symmetric SciPy matrix X and a symmetric block matrix Y.

    Insertion is by rows of the upper triangle (MatSetValuesCSR). (MatAXPY of an AIJ X into
    an SBAIJ Y, or a MatConvert of Y before the insertion, gave wrong sums with PETSc 3.18.)

    Parameters
    ----------
    Y : petsc4py.PETSc.Mat
        From ``constrained_symmetric_matrix``; its pattern must hold X's upper triangle.
    X : scipy.sparse.csr_matrix
        Symmetric, of Y's shape.
    checked : bool
        Check that Y's pattern holds X (False: the caller made Y's pattern from X's,
        ``block_pattern``, and the check's cost is saved).

    Raises
    ------
    ValueError
        X has entries outside the pattern of Y.
    """
    U = scipy.sparse.triu(X, format="csr")
    U.eliminate_zeros()
    U.sort_indices()
    if checked:
        _check_inside(Y, U)
    Y.setValuesCSR(U.indptr.astype(PETSc.IntType), U.indices.astype(PETSc.IntType), U.data,
                   addv=PETSc.InsertMode.ADD_VALUES)
    Y.assemble()


def _check_inside(Y: PETSc.Mat, U: scipy.sparse.csr_matrix) -> None:
    """ValueError unless the block pattern of Y holds the upper-triangular U."""
    # Y drops insertions outside its pattern (DOLFINx's assembly relies on that); in
    # add_upper_triangle one would be lost silently, so the block pattern is checked first.
    bs = Y.getBlockSize()
    ia, ja = Y.getRowIJ(symmetric=False, compressed=True)
    n = len(ia) - 1
    pattern = scipy.sparse.csr_matrix((np.ones(len(ja)), ja, ia), shape=(n, n))
    coo = U.tocoo()
    wanted = scipy.sparse.csr_matrix((np.ones(coo.nnz), (coo.row // bs, coo.col // bs)), shape=(n, n))
    if (wanted - wanted.multiply(pattern)).count_nonzero():
        raise ValueError("add_upper_triangle: X has entries outside the pattern of Y")
