"""The sculpt's detail carried in the flesh's local frames (fenics_face.playback.residual_detail).

Exact by construction at a fitted state and under a rigid motion of the whole face; the
tolerances are float64 round-off on centimetre-sized coordinates.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from box_meshes import grid_surface, make_box_mesh
from fenics_face.errors import InputError
from fenics_face.playback.residual_detail import ResidualDetail, polar_rotations

ROUND_OFF_M = 1e-15      # a few ulps of 2 cm coordinates (ulp 3.5e-18 m) after two rotations


def _skin_tets(points, tets, skin):
    """The tet holding each skin point (barycentric coordinates all >= 0)."""
    X = points[tets]
    T = np.stack([X[:, 1] - X[:, 0], X[:, 2] - X[:, 0], X[:, 3] - X[:, 0]], axis=2)
    inv = np.linalg.inv(T)
    found = np.empty(len(skin), dtype=np.int64)
    for k, p in enumerate(skin):
        lam = np.einsum("tij,tj->ti", inv, p - X[:, 0])
        bary = np.column_stack([1 - lam.sum(axis=1), lam])
        found[k] = int(np.argmax(bary.min(axis=1)))
    return found


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    points, tets = make_box_mesh()
    skin, _ = grid_surface(6, 6, 0.0085)
    skin_tets = _skin_tets(points, tets, skin)
    # a smooth non-rigid "fitted" displacement, its embedded skin, and a sculpt with fine detail
    u = 0.002 * np.sin(points[:, [1, 2, 0]] * 150.0) + 0.05 * points @ rng.standard_normal((3, 3)).T
    X = points[tets[skin_tets]]
    bary = np.array([np.linalg.solve(np.vstack([np.ones(4), x.T]), np.r_[1.0, p]) for x, p in zip(X, skin)])
    simulated = skin + np.einsum("ka,kaj->kj", bary, u[tets[skin_tets]])
    sculpt = simulated + 3e-4 * rng.standard_normal(simulated.shape)
    return points, tets, skin_tets, u, simulated, sculpt


def test_polar_rotations_are_rotations_and_recover_a_rotated_stretch():
    rng = np.random.default_rng(1)
    Q = Rotation.random(20, random_state=2).as_matrix()
    A = rng.standard_normal((20, 3, 3))
    S = A @ A.transpose(0, 2, 1) + 3 * np.eye(3)          # symmetric positive definite
    R = polar_rotations(Q @ S)
    assert np.allclose(R, Q, atol=1e-13)
    F = rng.standard_normal((50, 3, 3))                    # half of them with det < 0
    R = polar_rotations(F)
    assert np.allclose(R.transpose(0, 2, 1) @ R, np.eye(3), atol=1e-13)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-13)


def test_weight_one_at_the_fitted_state_gives_the_sculpt(scene):
    points, tets, skin_tets, u, simulated, sculpt = scene
    detail = ResidualDetail.from_fit(points, tets, skin_tets, {"Smile": (u, simulated, sculpt),
                                                               "Frown": (0.5 * u, simulated, simulated)})
    played = simulated + detail.offsets(u, {"Smile": 1.0, "Frown": 0.0})
    assert np.abs(played - sculpt).max() <= ROUND_OFF_M


def test_detail_turns_with_a_rigid_rotation_of_the_whole_face(scene):
    points, tets, skin_tets, u, simulated, sculpt = scene
    detail = ResidualDetail.from_fit(points, tets, skin_tets, {"Smile": (u, simulated, sculpt)})
    Q = Rotation.from_rotvec([0.3, -0.9, 0.4]).as_matrix()
    c = np.array([0.01, -0.02, 0.005])
    moved = (points + u) @ Q.T + c - points                # the fitted state, rotated and moved
    offsets = detail.offsets(moved, {"Smile": 1.0})
    assert np.abs(offsets - (sculpt - simulated) @ Q.T).max() <= ROUND_OFF_M
    played = simulated @ Q.T + c + offsets                 # the rotated fitted skin plus the detail
    assert np.abs(played - (sculpt @ Q.T + c)).max() <= 5 * ROUND_OFF_M


def test_weights_blend_linearly_in_one_state(scene):
    points, tets, skin_tets, u, simulated, sculpt = scene
    detail = ResidualDetail.from_fit(points, tets, skin_tets, {"A": (u, simulated, sculpt),
                                                               "B": (0.3 * u, simulated, 2 * sculpt - simulated)})
    a, b = detail.offsets(u, {"A": 1.0}), detail.offsets(u, {"B": 1.0})
    assert np.allclose(detail.offsets(u, {"A": 0.25, "B": 0.5}), 0.25 * a + 0.5 * b, atol=ROUND_OFF_M, rtol=0)
    assert not np.any(detail.offsets(u, {}))


def test_unknown_target_and_bad_shapes_are_input_errors(scene):
    points, tets, skin_tets, u, simulated, sculpt = scene
    detail = ResidualDetail.from_fit(points, tets, skin_tets, {"Smile": (u, simulated, sculpt)})
    with pytest.raises(InputError, match="no stored detail for 'Jaw'"):
        detail.offsets(u, {"Jaw": 1.0})
    with pytest.raises(InputError, match="residual detail of 'Smile'"):
        ResidualDetail.from_fit(points, tets, skin_tets, {"Smile": (u[:-1], simulated, sculpt)})
