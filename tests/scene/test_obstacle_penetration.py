"""Depth of points inside a closed triangle surface (fenics_face.scene.obstacle_penetration).

References used: the winding number of a closed surface is exactly 1 inside, 0 outside (and
-1 inside when the triangles face inwards); in a cube of half-size a the depth of a point
is a minus its largest |coordinate| offset from the centre; on ICT FaceKit's lower teeth
(16 closed shells, tests/data/ict_lower_teeth.npz) a vertex moved 0.1 mm inwards along
its normal is inside at depth <= 0.1 mm (but at a few sharp creases).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.scene.obstacle_penetration import max_penetration_mm, penetration_depths, winding_numbers

DATA = Path(__file__).resolve().parents[1] / "data"


def cube(half=0.01):
    """A closed cube about the origin (8 vertices, 12 outward triangles), m."""
    V = half * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    T = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, T


def test_cube_depths_and_orientation():
    V, T = cube()
    rng = np.random.default_rng(0)
    inside = rng.uniform(-0.0099, 0.0099, (200, 3))
    outside = np.vstack([rng.uniform(0.0101, 0.03, (100, 3)), [[0.0, 0.0, 0.0105]]])
    w_in, w_out = winding_numbers(inside, V, T), winding_numbers(outside, V, T)
    np.testing.assert_allclose(w_in, 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(w_out, 0.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(winding_numbers(inside, V, T[:, ::-1]), -1.0, rtol=0, atol=1e-12)
    depth = penetration_depths(np.vstack([inside, outside]), V, T)
    np.testing.assert_allclose(depth[:200], 0.01 - np.abs(inside).max(axis=1), rtol=0, atol=1e-15)
    assert np.all(depth[200:] == 0.0)
    assert max_penetration_mm(np.array([[0.0, 0.0, 0.0095]]), V, T[:, ::-1]) == pytest.approx(0.5, abs=1e-12)


def test_open_surface():
    """One face missing (a hole of 1/6 of the surface): the centre still reads 5/6, inside."""
    V, T = cube()
    w = winding_numbers(np.zeros((1, 3)), V, T[2:])
    assert w[0] == pytest.approx(5 / 6, abs=1e-12)
    assert penetration_depths(np.zeros((1, 3)), V, T[2:])[0] > 0


def test_ict_lower_teeth():
    data = np.load(DATA / "ict_lower_teeth.npz")
    V, T = data["rest"], data["triangles"]
    fn = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, T[:, k], fn)
    vn /= np.linalg.norm(vn, axis=1, keepdims=True)
    pick = np.random.default_rng(0).choice(len(V), 400, replace=False)
    depth = penetration_depths(V[pick] - 1e-4 * vn[pick], V, T)
    # a few vertices sit on sharp creases where the averaged normal does not point inwards
    # (4 of the 2,204, whatever the offset): all but 1 % are inside
    assert np.mean(depth > 0) > 0.99 and depth.max() <= 1e-4 + 1e-12
    assert max_penetration_mm(V[pick] + [0.0, 0.0, 0.05], V, T) == 0.0     # 5 cm in front of the teeth


def test_bad_surface():
    with pytest.raises(InputError, match="obstacle surface"):
        winding_numbers(np.zeros((1, 3)), np.zeros((3, 3)), np.array([[0, 1, 5]]))
