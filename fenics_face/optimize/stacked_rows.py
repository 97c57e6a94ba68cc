"""A Jacobian whose row blocks share one right factor, kept as its factors.

The skin rows of the fit's Jacobian are [B; w_n dN/dx B; w_L L B] (positions, normals,
Laplacian of the sampled skin x = X + B u), followed by rows of their own (the tet
barriers). Multiplied out, the normal and Laplacian blocks hold every sampling weight of
every vertex they touch (about three times the nonzeros of B, dN/dx and L together);
kept as factors, a product applies B once and each small left factor to its result.

It is a ``scipy.sparse.linalg.LinearOperator`` (the one operator type of the fit): ``@``
with a vector or a dense (columns, k) array, ``.T`` for the transposed products.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse
from scipy.sparse.linalg import LinearOperator


def _csr(A) -> scipy.sparse.csr_matrix:
    return scipy.sparse.csr_matrix(A)


class StackedRows(LinearOperator):
    """``scale * [M_1 @ base; M_2 @ base; ...]`` stacked over ``extra`` rows (or none).

    Parameters
    ----------
    base : sparse matrix
        The shared right factor (rows, n).
    left : list of sparse matrix or None
        The left factors M_i; None stands for the identity.
    scale : float
        A factor on every block but ``extra``.
    extra : sparse matrix, optional
        Rows of their own (p, n) below the blocks.

    Raises
    ------
    ValueError
        When ``extra`` has another number of columns than ``base``.
    """

    def __init__(self, base, left, scale: float = 1.0, extra=None):
        self.base = _csr(base)
        self.left = [None if M is None else _csr(M) for M in left]
        self.scale = float(scale)
        self.extra = None if extra is None else _csr(extra)
        n = self.base.shape[1]
        if self.extra is not None and self.extra.shape[1] != n:
            raise ValueError(f"extra rows have {self.extra.shape[1]} columns, expected {n}")
        sizes = [self.base.shape[0] if M is None else M.shape[0] for M in self.left]
        if self.extra is not None:
            sizes.append(self.extra.shape[0])
        self._offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        super().__init__(np.dtype(float), (int(self._offsets[-1]), n))
        self._transposes = None

    def with_rows(self, extra) -> "StackedRows":
        """The same rows followed by the sparse rows ``extra`` (one set of extra rows)."""
        if self.extra is not None:
            raise ValueError("StackedRows already has extra rows")
        return StackedRows(self.base, self.left, self.scale, extra)

    def _matmat(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        s = self.scale * (self.base @ x)
        parts = [s if M is None else M @ s for M in self.left]
        if self.extra is not None:
            parts.append(self.extra @ x)
        return np.concatenate(parts, axis=0)

    _matvec = _matmat

    def _rmatmat(self, w: np.ndarray) -> np.ndarray:
        # row-ordered (CSR) copies of every factor's transpose: a product with a transposed
        # CSR view runs column by column, at less than half the speed
        if self._transposes is None:
            self._transposes = (self.base.T.tocsr(),
                                [None if M is None else M.T.tocsr() for M in self.left],
                                None if self.extra is None else self.extra.T.tocsr())
        base_t, left_t, extra_t = self._transposes
        w = np.asarray(w, dtype=float)
        o = self._offsets
        acc = 0.0
        for i, Mt in enumerate(left_t):
            block = w[o[i]:o[i + 1]]
            acc = acc + (block if Mt is None else Mt @ block)
        out = self.scale * (base_t @ acc)
        if extra_t is not None:
            out = out + extra_t @ w[o[len(left_t)]:]
        return out

    _rmatvec = _rmatmat

    def toarray(self) -> np.ndarray:
        """The multiplied-out matrix, dense (for tests)."""
        return self @ np.eye(self.shape[1])
