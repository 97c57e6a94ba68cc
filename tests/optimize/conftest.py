"""Fixtures of the optimizer tests: the forward maps' box problem (box_face_problem)."""
from __future__ import annotations

import pytest

from box_face_problem import TOP_Z, box_face_problem, load_targets


@pytest.fixture(params=[TOP_Z - 1e-4, 2e-3], ids=["skin_below_top", "skin_near_clamp"])
def scene(box_mesh, request):
    """A fresh model / solver / problem per test (the maps change the model's material).

    Two skin heights: just below the top face, and 2 mm above the clamped bottom, where the
    skin is sampled in tets that touch constrained nodes (so B has columns at constrained
    dofs, and the material map's zeroing of dR/dp at those rows matters).
    """
    return box_face_problem(box_mesh, request.param)


@pytest.fixture
def loaded_scene(scene):
    """Targets with the forces (a few % strain) that the material map holds fixed."""
    problem, top = scene
    load_targets(problem, top)
    return problem, top
