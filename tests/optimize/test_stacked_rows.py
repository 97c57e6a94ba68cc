"""StackedRows (the fit's Jacobian kept as factors) against the matrix it stands for."""
import numpy as np
import pytest
import scipy.sparse

from fenics_face.optimize.stacked_rows import StackedRows


def _random(rows, cols, seed):
    return scipy.sparse.random(rows, cols, density=0.2, format="csr", random_state=seed)


@pytest.mark.parametrize("with_extra", [False, True])
def test_products_match_the_multiplied_out_matrix(with_extra):
    base, normals, laplacian = _random(12, 9, 0), _random(7, 12, 1), _random(12, 12, 2)
    extra = _random(5, 9, 3)
    rows = StackedRows(base, [None, normals, laplacian], scale=2.5)
    full = 2.5 * scipy.sparse.vstack([base, normals @ base, laplacian @ base])
    if with_extra:
        rows = rows.with_rows(extra)
        full = scipy.sparse.vstack([full, extra])
    full = full.toarray()
    rng = np.random.default_rng(4)
    v, w, X = rng.standard_normal(9), rng.standard_normal(full.shape[0]), rng.standard_normal((9, 3))
    eps = np.finfo(float).eps * np.abs(full).sum()    # a sum of that many products
    assert rows.shape == full.shape and rows.T.shape == full.T.shape
    np.testing.assert_allclose(rows @ v, full @ v, rtol=0, atol=eps)
    np.testing.assert_allclose(rows @ X, full @ X, rtol=0, atol=eps)
    np.testing.assert_allclose(rows.T @ w, full.T @ w, rtol=0, atol=eps)
    np.testing.assert_allclose(rows.toarray(), full, rtol=0, atol=eps)


def test_mismatched_extra_rows_are_refused():
    rows = StackedRows(_random(4, 3, 0), [None])
    with pytest.raises(ValueError, match="columns"):
        rows.with_rows(_random(2, 5, 1))
    with pytest.raises(ValueError, match="already"):
        rows.with_rows(_random(2, 3, 1)).with_rows(_random(2, 3, 1))
