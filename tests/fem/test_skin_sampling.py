"""The embedded skin's sampling operator B (fenics_face.fem.skin_sampling).

References used:

* P1 reproduces affine fields exactly, and barycentric weights (extrapolated or not) are
  affine in the point, so B applied to the nodal values of u = A X + c gives A X_s + c to
  round-off, inside the mesh and just outside it;
* the outside distance of a point near an axis-aligned box mesh is its distance to the box
  (the union of the tets), computed by clamping.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse

from box_meshes import BOX_EXTENT, affine_field
from fenics_face.errors import InputError
from fenics_face.fem.skin_sampling import build_sampling_operator

EPS = np.finfo(np.float64).eps
LO, HI = np.asarray(BOX_EXTENT[0]), np.asarray(BOX_EXTENT[1])


def distance_to_box(p):
    return np.linalg.norm(p - np.clip(p, LO, HI), axis=1)


# =============================================================================== sampling operator


def test_affine_field_exact_inside(box_model):
    rng = np.random.default_rng(0)
    A, c, u = affine_field(box_model, rng)
    inside = LO + (HI - LO) * rng.uniform(0.01, 0.99, size=(60, 3))
    on_nodes = np.asarray(box_model.points)[::7]          # exactly at nodes (weight 1 on one node)
    on_faces = np.array([[0.01, 0.01, 0.01], [0.0, 0.007, 0.003], [0.013, 0.02, 0.006],
                         [0.004, 0.011, 0.0]])          # on the box surface
    skin = np.vstack([inside, on_nodes, on_faces])
    S = build_sampling_operator(box_model, skin)
    expected = skin @ A.T + c
    got = (S.matrix @ u).reshape(-1, 3)
    # barycentric solve with well-shaped 5 mm tets: error a few eps of |u| ~ 1e-3 m
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
    np.testing.assert_allclose(S.positions(u), skin + expected, rtol=0, atol=1e-12 * np.abs(expected).max())
    np.testing.assert_array_equal(S.outside_distance, 0.0)
    assert S.max_outside_distance == 0.0
    # inside (or on the closure): all weights in [0, 1] up to round-off
    assert S.weights.min() > -1e-12 and S.weights.max() < 1 + 1e-12


def test_affine_field_exact_slightly_outside(box_model):
    rng = np.random.default_rng(1)
    A, c, u = affine_field(box_model, rng)
    outside = np.array([
        [0.010, 0.010, 0.0105],      # 0.5 mm above the top face
        [-0.001, 0.005, 0.005],      # 1 mm beyond x = 0
        [0.0205, 0.0205, 0.0105],    # beyond a corner: sqrt(3) * 0.5 mm
        [0.007, -0.0015, -0.0008],   # beyond an edge: sqrt(1.5^2 + 0.8^2) mm
        [0.013, 0.021, 0.004],       # 1 mm beyond y = 0.02
    ])
    skin = np.vstack([outside, [[0.01, 0.01, 0.005]]])
    S = build_sampling_operator(box_model, skin, tolerance=2e-3)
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


def test_rows_sum_to_one_per_component(box_model):
    rng = np.random.default_rng(2)
    skin = np.vstack([LO + (HI - LO) * rng.uniform(0, 1, size=(20, 3)), [[0.01, 0.01, 0.0112]]])
    S = build_sampling_operator(box_model, skin)
    B = S.matrix
    assert scipy.sparse.isspmatrix_csr(B)
    assert B.shape == (3 * len(skin), box_model.num_dofs)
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
    u = box_model.to_dofs(np.tile(c, (box_model.num_nodes, 1)))
    np.testing.assert_allclose(S.positions(u) - skin, np.tile(c, (len(skin), 1)), rtol=0, atol=1e-15)


def test_too_far_outside_raises_with_source_and_mm(box_model):
    skin = np.array([[0.01, 0.01, 0.005], [0.01, 0.01, 0.015]])  # second: 5 mm above the top
    with pytest.raises(InputError) as err:
        build_sampling_operator(box_model, skin, tolerance=2e-3, source="sculpt/face_skin.obj")
    msg = str(err.value)
    assert err.value.source == "sculpt/face_skin.obj"
    assert "sculpt/face_skin.obj" in msg
    assert "5.00 mm" in msg and "2.00 mm" in msg
    assert "vertex 1" in msg


def test_tolerance_boundary(box_model):
    # 1.9 mm outside is accepted with a 2 mm tolerance, 2.1 mm is not
    ok = build_sampling_operator(box_model, np.array([[0.01, 0.01, 0.0119]]), tolerance=2e-3)
    assert ok.max_outside_distance == pytest.approx(1.9e-3, abs=1e-9)
    with pytest.raises(InputError, match="2.10 mm"):
        build_sampling_operator(box_model, np.array([[0.01, 0.01, 0.0121]]), tolerance=2e-3)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_skin_vertex_raises(box_model, bad):
    skin = np.array([[0.01, 0.01, 0.005], [0.01, bad, 0.005]])
    with pytest.raises(InputError) as err:
        build_sampling_operator(box_model, skin, source="skin.obj")
    assert err.value.source == "skin.obj"
    assert "NaN" in str(err.value)


@pytest.mark.parametrize("shape", [(0, 3), (4, 2), (12,)])
def test_bad_shape_raises(box_model, shape):
    with pytest.raises(InputError):
        build_sampling_operator(box_model, np.zeros(shape), source="skin.obj")
