"""The embedded skin: sampling operator B (fenics_face.fem.skin_sampling), face normals and their exact
Jacobian (fenics_face.optimize.normals), and the stacked observation (fenics_face.optimize.observations).

References used:

* P1 reproduces affine fields exactly, and barycentric weights (extrapolated or not) are
  affine in the point, so B applied to the nodal values of u = A X + c gives A X_s + c to
  round-off, inside the mesh and just outside it;
* the outside distance of a point near an axis-aligned box mesh is its distance to the box
  (the union of the tets), computed by clamping;
* normals against np.cross, Jacobians against Taylor remainders (order 2) and central finite
  differences.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse

import fenics_face.optimize.observations as observations_module
from conftest import BOX_EXTENT
from fenics_face.errors import InputError
from fenics_face.optimize.normals import face_normals, normals_jacobian
from fenics_face.optimize.observations import SkinObservation
from fenics_face.fem.skin_sampling import build_sampling_operator

EPS = np.finfo(np.float64).eps
LO, HI = np.asarray(BOX_EXTENT[0]), np.asarray(BOX_EXTENT[1])


@pytest.fixture(scope="module")
def model(box_mesh):
    from fenics_face.fem.model import FleshModel, Material

    points, tets = box_mesh
    return FleshModel(np.array(points), np.array(tets), Material.uniform(len(tets), 6.0e4, 0.4))


def affine_field(model, rng):
    """(A, c, u dofs) of a random affine displacement u = A X + c (strain ~ 5 %)."""
    A = 0.05 * rng.standard_normal((3, 3))
    c = 1e-3 * rng.standard_normal(3)
    return A, c, model.to_dofs(model.points @ A.T + c)


def grid_surface(nx: int, ny: int, z: float, lo=(0.003, 0.003), hi=(0.017, 0.017)):
    """A triangulated nx x ny grid of points at height z, counter-clockwise seen from +z."""
    xs, ys = np.linspace(lo[0], hi[0], nx), np.linspace(lo[1], hi[1], ny)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)])
    idx = np.arange(nx * ny).reshape(nx, ny)
    tris = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            tris += [(a, b, c), (a, c, d)]
    return pts, np.array(tris, dtype=np.int64)


def distance_to_box(p):
    return np.linalg.norm(p - np.clip(p, LO, HI), axis=1)


def taylor_orders(f, J, x, v, eps):
    """Remainders ||f(x + e v) - f(x) - e J v|| for each e and the orders between them."""
    f0, Jv = f(x), J @ v
    rem = np.array([np.linalg.norm(f(x + e * v) - f0 - e * Jv) for e in eps])
    orders = np.log(rem[:-1] / rem[1:]) / np.log(eps[:-1] / eps[1:])
    return rem, orders


# =============================================================================== sampling operator


def test_affine_field_exact_inside(model):
    rng = np.random.default_rng(0)
    A, c, u = affine_field(model, rng)
    inside = LO + (HI - LO) * rng.uniform(0.01, 0.99, size=(60, 3))
    on_nodes = np.asarray(model.points)[::7]          # exactly at nodes (weight 1 on one node)
    on_faces = np.array([[0.01, 0.01, 0.01], [0.0, 0.007, 0.003], [0.013, 0.02, 0.006],
                         [0.004, 0.011, 0.0]])          # on the box surface
    skin = np.vstack([inside, on_nodes, on_faces])
    S = build_sampling_operator(model, skin)
    expected = skin @ A.T + c
    got = (S.matrix @ u).reshape(-1, 3)
    # barycentric solve with well-shaped 5 mm tets: error a few eps of |u| ~ 1e-3 m
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
    np.testing.assert_allclose(S.positions(u), skin + expected, rtol=0, atol=1e-12 * np.abs(expected).max())
    np.testing.assert_array_equal(S.outside_distance, 0.0)
    assert S.max_outside_distance == 0.0
    # inside (or on the closure): all weights in [0, 1] up to round-off
    assert S.weights.min() > -1e-12 and S.weights.max() < 1 + 1e-12


def test_affine_field_exact_slightly_outside(model):
    rng = np.random.default_rng(1)
    A, c, u = affine_field(model, rng)
    outside = np.array([
        [0.010, 0.010, 0.0105],      # 0.5 mm above the top face
        [-0.001, 0.005, 0.005],      # 1 mm beyond x = 0
        [0.0205, 0.0205, 0.0105],    # beyond a corner: sqrt(3) * 0.5 mm
        [0.007, -0.0015, -0.0008],   # beyond an edge: sqrt(1.5^2 + 0.8^2) mm
        [0.013, 0.021, 0.004],       # 1 mm beyond y = 0.02
    ])
    skin = np.vstack([outside, [[0.01, 0.01, 0.005]]])
    S = build_sampling_operator(model, skin, tolerance=2e-3)
    expected = skin @ A.T + c
    # extrapolated weights are still affine in the point: exact for affine u up to round-off
    np.testing.assert_allclose((S.matrix @ u).reshape(-1, 3), expected, rtol=0,
                               atol=1e-12 * np.abs(expected).max())
    # the distance to the nearest tet is the distance to the box; GJK closest-cell search in
    # DOLFINx converges to ~1e-12 relative, i.e. far below 1 nm on a 2 cm box
    np.testing.assert_allclose(S.outside_distance, distance_to_box(skin), rtol=0, atol=1e-9)
    assert S.outside_distance[-1] == 0.0
    assert S.max_outside_distance == pytest.approx(distance_to_box(skin).max(), abs=1e-9)
    assert np.all(S.weights[:-1].min(axis=1) < -1e-3)    # really extrapolated, not clamped


def test_rows_sum_to_one_per_component(model):
    rng = np.random.default_rng(2)
    skin = np.vstack([LO + (HI - LO) * rng.uniform(0, 1, size=(20, 3)), [[0.01, 0.01, 0.0112]]])
    S = build_sampling_operator(model, skin)
    B = S.matrix
    assert scipy.sparse.isspmatrix_csr(B)
    assert B.shape == (3 * len(skin), model.num_dofs)
    # barycentric weights sum to one by construction (1 - sum(lam) + sum(lam)): few eps
    np.testing.assert_allclose(np.asarray(B.sum(axis=1)).ravel(), 1.0, rtol=0, atol=10 * EPS)
    for k in range(3):
        for l in range(3):
            block = B[k::3, l::3]
            sums = np.asarray(block.sum(axis=1)).ravel()
            # component k of x_s depends only on component k of u
            np.testing.assert_allclose(sums, 1.0 if k == l else 0.0, rtol=0, atol=10 * EPS)
            if k != l:
                assert block.count_nonzero() == 0
    # each skin vertex couples to the 4 nodes of one tet
    assert np.all(np.diff(B.indptr) <= 4)
    # translation: u = c everywhere moves every skin vertex by c exactly (weights sum to 1)
    c = np.array([1e-3, -2e-3, 5e-4])
    u = model.to_dofs(np.tile(c, (model.num_nodes, 1)))
    np.testing.assert_allclose(S.positions(u) - skin, np.tile(c, (len(skin), 1)), rtol=0, atol=1e-15)


def test_too_far_outside_raises_with_source_and_mm(model):
    skin = np.array([[0.01, 0.01, 0.005], [0.01, 0.01, 0.015]])  # second: 5 mm above the top
    with pytest.raises(InputError) as err:
        build_sampling_operator(model, skin, tolerance=2e-3, source="sculpt/face_skin.obj")
    msg = str(err.value)
    assert err.value.source == "sculpt/face_skin.obj"
    assert "sculpt/face_skin.obj" in msg
    assert "5.00 mm" in msg and "2.00 mm" in msg
    assert "vertex 1" in msg


def test_tolerance_boundary(model):
    # 1.9 mm outside is accepted with a 2 mm tolerance, 2.1 mm is not
    ok = build_sampling_operator(model, np.array([[0.01, 0.01, 0.0119]]), tolerance=2e-3)
    assert ok.max_outside_distance == pytest.approx(1.9e-3, abs=1e-9)
    with pytest.raises(InputError, match="2.10 mm"):
        build_sampling_operator(model, np.array([[0.01, 0.01, 0.0121]]), tolerance=2e-3)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_skin_vertex_raises(model, bad):
    skin = np.array([[0.01, 0.01, 0.005], [0.01, bad, 0.005]])
    with pytest.raises(InputError) as err:
        build_sampling_operator(model, skin, source="skin.obj")
    assert err.value.source == "skin.obj"
    assert "NaN" in str(err.value)


@pytest.mark.parametrize("shape", [(0, 3), (4, 2), (12,)])
def test_bad_shape_raises(model, shape):
    with pytest.raises(InputError):
        build_sampling_operator(model, np.zeros(shape), source="skin.obj")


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
    f = lambda x: face_normals(x.reshape(-1, 3), tris).ravel()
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
    f = lambda x: face_normals(x.reshape(-1, 3), tris).ravel()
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
def skin_setup(model):
    pts, tris = grid_surface(5, 5, 0.0099)    # 0.1 mm below the top face
    return build_sampling_operator(model, pts), tris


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


def test_zero_weight_never_touches_normals(skin_setup, monkeypatch, model):
    S, tris = skin_setup

    def boom(*args, **kwargs):
        raise AssertionError("normals computed although normal_weight_m = 0")

    monkeypatch.setattr(observations_module, "face_normals", boom)
    monkeypatch.setattr(observations_module, "normals_jacobian", boom)
    rng = np.random.default_rng(7)
    _, _, u = affine_field(model, rng)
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


def smooth_displacement(model, amplitude=2e-4):
    """A smooth nonlinear displacement (m), strains ~ amplitude / 1 cm * 2 pi ~ 10 %."""
    X = np.asarray(model.points)
    k = 2 * np.pi / 0.02
    nodal = amplitude * np.column_stack([np.sin(k * X[:, 1]) * X[:, 2] / 0.01,
                                         np.cos(k * X[:, 0]) * X[:, 2] / 0.01,
                                         np.sin(k * (X[:, 0] + X[:, 1])) * X[:, 2] / 0.01])
    return model.to_dofs(nodal)


def test_observation_jacobian_taylor_order_two(skin_setup, model):
    S, tris = skin_setup
    obs = SkinObservation(S, tris, 0.002)
    u0 = smooth_displacement(model)
    D = obs.jacobian(u0)
    assert scipy.sparse.issparse(D)
    # the positions block is B itself
    assert (D[:S.matrix.shape[0]] != S.matrix).nnz == 0
    eps = np.logspace(-1, -4, 7)
    for seed in range(3):
        v = 2e-4 * np.random.default_rng(200 + seed).standard_normal(model.num_dofs)
        rem, orders = taylor_orders(obs, D, u0, v, eps)
        # the normals block is smooth in u; remainder at eps = 1e-4 ~ 1e-13 m >> 1e-18 round-off
        assert orders.min() >= 1.9, (rem, orders)
    # against the Jacobian of the normals alone at the deformed positions (chain rule)
    x = S.positions(u0)
    np.testing.assert_allclose(D[S.matrix.shape[0]:].toarray(),
                               (0.002 * normals_jacobian(x, tris) @ S.matrix).toarray(), rtol=0, atol=1e-14)
