"""The rigid least-squares fit (fenics_face.scene.rigid_fit).

References used: points moved by a known rotation and translation are fitted back to
round-off (1e-12 m on centimetre-sized sets); a reflection is never returned; a non-rigid
motion leaves a residual equal to what it added, and past the caller's tolerance raises an
InputError naming the source; ICT FaceKit's jawOpen carries the lower teeth rigidly up to
0.023 cm, by a 25.3 degree rotation (../shared/data/ict-facekit/SOURCE.md; the points are
in tests/data/ict_lower_teeth.npz).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.scene.rigid_fit import fit_rigid

DATA = Path(__file__).resolve().parents[1] / "data"


def rotation(axis, angle_rad):
    """Rodrigues' rotation about ``axis`` by ``angle_rad``."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1 - np.cos(angle_rad)) * K @ K


@pytest.mark.parametrize("angle_deg", [0.0, 25.3, 170.0])
def test_recovers_a_known_motion(angle_deg):
    rng = np.random.default_rng(1)
    X = 0.02 * rng.standard_normal((200, 3)) + [0.0, -0.035, 0.1]     # a jaw-sized cloud, m
    R = rotation([1.0, 0.2, -0.3], np.radians(angle_deg))
    t = np.array([0.001, 0.007, 0.004])
    fit = fit_rigid(X, X @ R.T + t, tolerance_m=1e-9)
    np.testing.assert_allclose(fit.rotation, R, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fit.translation, t, rtol=0, atol=1e-12)
    assert fit.max_residual_m < 1e-12 and fit.rms_residual_m <= fit.max_residual_m
    assert abs(fit.angle_deg - angle_deg) < 1e-9
    np.testing.assert_allclose(fit.apply(X), X @ R.T + t, rtol=0, atol=1e-12)


def test_never_a_reflection():
    X = np.random.default_rng(2).standard_normal((50, 3))
    fit = fit_rigid(X, X * [1.0, 1.0, -1.0])                # a mirror image: no rotation does it
    assert np.isclose(np.linalg.det(fit.rotation), 1.0)
    assert fit.max_residual_m > 0.1


def test_non_rigid_motion_raises_naming_the_source():
    rng = np.random.default_rng(3)
    X = 0.02 * rng.standard_normal((100, 3))
    moved = X.copy()
    moved[0] += [0.0, 0.0, 1e-3]                             # one vertex sculpted 1 mm off
    fit = fit_rigid(X, moved)
    assert 0.5e-3 < fit.max_residual_m <= 1e-3
    with pytest.raises(InputError, match=r"^jawOpen.obj: lower teeth: does not move rigidly"):
        fit_rigid(X, moved, tolerance_m=1e-4, source="jawOpen.obj: lower teeth")


def test_bad_input():
    X = np.zeros((10, 3))
    with pytest.raises(InputError, match="collinear"):
        fit_rigid(X, X)
    with pytest.raises(InputError, match=r"\(n, 3\)"):
        fit_rigid(np.ones((5, 3)), np.ones((4, 3)))
    with pytest.raises(InputError, match="NaN"):
        fit_rigid(np.eye(3), np.full((3, 3), np.nan))


def test_ict_jaw_open_lower_teeth():
    data = np.load(DATA / "ict_lower_teeth.npz")
    fit = fit_rigid(data["rest"], data["jaw_open"], tolerance_m=0.5e-3, source="jawOpen")
    assert len(data["rest"]) == 2204
    assert abs(fit.angle_deg - 25.3) < 0.05
    assert 0.0225e-2 < fit.max_residual_m < 0.0235e-2                 # 0.023 cm
    with pytest.raises(InputError, match="^jawOpen: does not move rigidly"):
        fit_rigid(data["rest"], data["jaw_open"], tolerance_m=0.1e-3, source="jawOpen")
