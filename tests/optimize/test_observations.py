"""Face normals and their exact Jacobian (fenics_face.optimize.normals), and the stacked
observation of the embedded skin (fenics_face.optimize.observations).

Normals against np.cross, Jacobians against Taylor remainders (order 2) and central finite
differences.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse

import fenics_face.optimize.observations as observations_module
from box_meshes import affine_field, grid_surface
from fenics_face.errors import InputError
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.optimize.normals import face_normals, normals_jacobian
from fenics_face.optimize.observations import SkinObservation

EPS = np.finfo(np.float64).eps


def taylor_orders(f, J, x, v, eps):
    """Remainders ||f(x + e v) - f(x) - e J v|| for each e and the orders between them."""
    f0, Jv = f(x), J @ v
    rem = np.array([np.linalg.norm(f(x + e * v) - f0 - e * Jv) for e in eps])
    orders = np.log(rem[:-1] / rem[1:]) / np.log(eps[:-1] / eps[1:])
    return rem, orders


# =============================================================================== normals


def bumpy_surface(rng):
    """A 5 x 4 grid (edge 3.5 mm / 4.7 mm) with random heights: non-planar, well shaped."""
    pts, tris = grid_surface(5, 4, 0.0)
    pts[:, 2] = 1e-3 * rng.standard_normal(len(pts))
    return pts, tris


def test_normal_of_simple_triangle_and_orientation():
    x = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    np.testing.assert_array_equal(face_normals(x, np.array([[0, 1, 2]])), [[0.0, 0.0, 1.0]])
    # reversing the vertex order flips the normal
    np.testing.assert_array_equal(face_normals(x, np.array([[0, 2, 1]])), [[0.0, 0.0, -1.0]])
    # a cyclic permutation keeps it
    np.testing.assert_allclose(face_normals(x, np.array([[1, 2, 0]])), [[0.0, 0.0, 1.0]], rtol=0, atol=EPS)


def test_normals_match_cross_product_and_are_unit():
    rng = np.random.default_rng(4)
    pts, tris = bumpy_surface(rng)
    n = face_normals(pts, tris)
    assert n.shape == (len(tris), 3)
    x = pts[tris]
    m = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    # the same formula: a few eps per component
    np.testing.assert_allclose(n, m / np.linalg.norm(m, axis=1)[:, None], rtol=0, atol=4 * EPS)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=0, atol=4 * EPS)
    assert np.all(n[:, 2] > 0.5)    # counter-clockwise from +z, small bumps: pointing up


def test_normals_jacobian_taylor_order_two():
    rng = np.random.default_rng(5)
    pts, tris = bumpy_surface(rng)
    h = 3.5e-3                                  # grid edge length (m)
    J = normals_jacobian(pts, tris)
    assert J.shape == (3 * len(tris), 3 * len(pts))

    def f(x):
        return face_normals(x.reshape(-1, 3), tris).ravel()

    x0 = pts.ravel()
    eps = np.logspace(-2, -5, 7)
    for seed in range(3):
        v = h * np.random.default_rng(100 + seed).standard_normal(x0.size)
        rem, orders = taylor_orders(f, J, x0, v, eps)
        # smooth map, remainder ~ eps^2 (1e-10 at the smallest eps >> 1e-16 round-off)
        assert orders.min() >= 1.9, (rem, orders)
    # the test can fail: a 1 % wrong Jacobian gives a first-order remainder
    rem, orders = taylor_orders(f, 1.01 * J, x0, v, eps)
    assert orders[-1] < 1.2


def test_normals_jacobian_matches_central_differences():
    rng = np.random.default_rng(6)
    pts, tris = bumpy_surface(rng)
    J = normals_jacobian(pts, tris).toarray()
    x0 = pts.ravel()
    step = 1e-6 * 3.5e-3                       # 1e-6 of an edge

    def f(x):
        return face_normals(x.reshape(-1, 3), tris).ravel()

    fd = np.empty_like(J)
    for j in range(x0.size):
        e = np.zeros(x0.size)
        e[j] = step
        fd[:, j] = (f(x0 + e) - f(x0 - e)) / (2 * step)
    # truncation ~ step^2 ~ 1e-12 relative, round-off ~ eps / 1e-6 ~ 2e-10 relative
    np.testing.assert_allclose(J, fd, rtol=0, atol=1e-8 * np.abs(J).max())
    # sparsity: each triangle row block depends only on its own three vertices
    for t, tri in enumerate(tris):
        cols = np.concatenate([3 * v + np.arange(3) for v in tri])
        mask = np.ones(x0.size, dtype=bool)
        mask[cols] = False
        assert not np.any(J[3 * t:3 * t + 3][:, mask])


@pytest.mark.parametrize("tri_pts", [
    [[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0], [2e-3, 0.0, 0.0]],     # collinear
    [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 1e-3, 0.0]],      # repeated vertex
    [[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0], [0.0, np.nan, 0.0]],   # NaN
])
def test_degenerate_triangle_raises(tri_pts):
    good = np.array([[0.0, 0.0, 1e-2], [1e-3, 0.0, 1e-2], [0.0, 1e-3, 1e-2]])
    pts = np.vstack([good, np.array(tri_pts)])
    tris = np.array([[0, 1, 2], [3, 4, 5]])
    for fn in (face_normals, normals_jacobian):
        with pytest.raises(InputError) as err:
            fn(pts, tris, source="sculpt.obj")
        assert err.value.source == "sculpt.obj"
        assert "triangle 1" in str(err.value)


# =============================================================================== observation


@pytest.fixture(scope="module")
def skin_setup(box_model):
    pts, tris = grid_surface(5, 5, 0.0099)    # 0.1 mm below the top face
    return build_sampling_operator(box_model, pts), tris


def test_observation_sizes(skin_setup):
    S, tris = skin_setup
    n, T = len(S.rest_positions), len(tris)
    with_normals = SkinObservation(S, tris, 0.002)
    without = SkinObservation(S, tris, 0.0)
    assert with_normals.uses_normals and not without.uses_normals
    assert with_normals.size == 3 * n + 3 * T
    assert without.size == 3 * n
    u = np.zeros(S.matrix.shape[1])
    y = with_normals(u)
    assert y.shape == (with_normals.size,)
    np.testing.assert_array_equal(y[:3 * n], S.rest_positions.ravel())
    # flat grid, counter-clockwise from +z: w * (0, 0, 1)
    np.testing.assert_allclose(y[3 * n:].reshape(-1, 3), np.tile([0, 0, 0.002], (T, 1)), rtol=0, atol=1e-18)
    assert without(u).shape == (3 * n,)
    assert with_normals.jacobian(u).shape == (3 * n + 3 * T, S.matrix.shape[1])
    assert without.jacobian(u).shape == (3 * n, S.matrix.shape[1])


@pytest.mark.parametrize("w", [-1e-3, np.nan])
def test_observation_rejects_bad_weight(skin_setup, w):
    S, tris = skin_setup
    with pytest.raises(ValueError):
        SkinObservation(S, tris, w)


def test_zero_weight_never_touches_normals(skin_setup, monkeypatch, box_model):
    S, tris = skin_setup

    def boom(*args, **kwargs):
        raise AssertionError("normals computed although normal_weight_m = 0")

    monkeypatch.setattr(observations_module, "face_normals", boom)
    monkeypatch.setattr(observations_module, "normals_jacobian", boom)
    rng = np.random.default_rng(7)
    _, _, u = affine_field(box_model, rng)
    obs = SkinObservation(S, tris, 0.0)
    np.testing.assert_array_equal(obs(u), S.positions(u).ravel())
    np.testing.assert_array_equal(obs.of_positions(S.positions(u)), S.positions(u).ravel())
    D = obs.jacobian(u)
    assert (D != S.matrix).nnz == 0
    # the patch is effective: with w > 0 the same calls reach it
    with pytest.raises(AssertionError, match="normals computed"):
        SkinObservation(S, tris, 0.002)(u)
    with pytest.raises(AssertionError, match="normals computed"):
        SkinObservation(S, tris, 0.002).jacobian(u)


def smooth_displacement(box_model, amplitude=2e-4):
    """A smooth nonlinear displacement (m), strains ~ amplitude / 1 cm * 2 pi ~ 10 %."""
    X = np.asarray(box_model.points)
    k = 2 * np.pi / 0.02
    nodal = amplitude * np.column_stack([np.sin(k * X[:, 1]) * X[:, 2] / 0.01,
                                         np.cos(k * X[:, 0]) * X[:, 2] / 0.01,
                                         np.sin(k * (X[:, 0] + X[:, 1])) * X[:, 2] / 0.01])
    return box_model.to_dofs(nodal)


def test_observation_jacobian_taylor_order_two(skin_setup, box_model):
    S, tris = skin_setup
    obs = SkinObservation(S, tris, 0.002)
    u0 = smooth_displacement(box_model)
    D = obs.jacobian(u0)
    assert scipy.sparse.issparse(D)
    # the positions block is B itself
    assert (D[:S.matrix.shape[0]] != S.matrix).nnz == 0
    eps = np.logspace(-1, -4, 7)
    for seed in range(3):
        v = 2e-4 * np.random.default_rng(200 + seed).standard_normal(box_model.num_dofs)
        rem, orders = taylor_orders(obs, D, u0, v, eps)
        # the normals block is smooth in u; remainder at eps = 1e-4 ~ 1e-13 m >> 1e-18 round-off
        assert orders.min() >= 1.9, (rem, orders)
    # against the Jacobian of the normals alone at the deformed positions (chain rule)
    x = S.positions(u0)
    np.testing.assert_allclose(D[S.matrix.shape[0]:].toarray(),
                               (0.002 * normals_jacobian(x, tris) @ S.matrix).toarray(), rtol=0, atol=1e-14)
