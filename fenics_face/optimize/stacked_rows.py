"""A Jacobian whose row blocks share one right factor, kept as its factors.

The skin rows of the fit's Jacobian are [B; w_n dN/dx B; w_L L B] (positions, normals,
Laplacian of the sampled skin x = X + B u), followed by rows of their own (the tet
barriers). Multiplied out, the normal and Laplacian blocks hold every sampling weight of
every vertex they touch (about three times the nonzeros of B, dN/dx and L together);
kept as factors, a product applies B once and each small left factor to its result.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse


def _csr(A):
    return scipy.sparse.csr_matrix(A)


class StackedRows:
    """``scale * [M_1 @ base; M_2 @ base; ...]`` stacked over ``extra`` rows (or none),
    with each M_i a sparse matrix or None for the identity. Supports ``@`` with a vector
    or a dense (columns, k) array, ``.shape`` and ``.T`` (the transposed operator), and
    ``toarray()`` (for tests)."""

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
        self.shape = (int(self._offsets[-1]), n)
        self._transposed = None

    def with_rows(self, extra) -> "StackedRows":
        """The same rows followed by the sparse rows ``extra`` (one set of extra rows)."""
        if self.extra is not None:
            raise ValueError("StackedRows already has extra rows")
        return StackedRows(self.base, self.left, self.scale, extra)

    def __matmul__(self, x):
        x = np.asarray(x, dtype=float)
        s = self.scale * (self.base @ x)
        parts = [s if M is None else M @ s for M in self.left]
        if self.extra is not None:
            parts.append(self.extra @ x)
        return np.concatenate(parts, axis=0)

    @property
    def T(self) -> "_TransposedStackedRows":
        if self._transposed is None:
            self._transposed = _TransposedStackedRows(self)
        return self._transposed

    def toarray(self) -> np.ndarray:
        return self @ np.eye(self.shape[1])


class _TransposedStackedRows:
    """The transpose of a StackedRows, with row-ordered (CSR) copies of every factor's
    transpose."""

    def __init__(self, rows: StackedRows):
        self._rows = rows
        self.shape = (rows.shape[1], rows.shape[0])
        self._base_t = rows.base.T.tocsr()
        self._left_t = [None if M is None else M.T.tocsr() for M in rows.left]
        self._extra_t = None if rows.extra is None else rows.extra.T.tocsr()

    def __matmul__(self, w):
        w = np.asarray(w, dtype=float)
        rows, o = self._rows, self._rows._offsets
        acc = 0.0
        for i, Mt in enumerate(self._left_t):
            block = w[o[i]:o[i + 1]]
            acc = acc + (block if Mt is None else Mt @ block)
        out = rows.scale * (self._base_t @ acc)
        if self._extra_t is not None:
            out = out + self._extra_t @ w[o[len(self._left_t)]:]
        return out
