"""The formulation the small test scenes are fitted in (test helper): the paper's preset
(point forces, free log mu and log lambda, force and material LM alternating) with the
search and LM settings these scenes were tuned with (a coarser greedy search, stronger
material smoothing, a few short outer iterations, no material step limit)."""
from __future__ import annotations

from fenics_face.optimize.formulation import PAPER, Formulation

SMALL_SCENE_SETTINGS = dict(force_threshold_n=0.02, search_batch=10, search_ridge=1e-4, gamma_f=1e-4,
                            gamma_m=1e-2, outer_iterations=3, force_iterations=8, material_iterations=6,
                            material_step_limit=None)


def small_fit(**flat) -> Formulation:
    """The small scenes' formulation with the flat keys ``flat`` changed."""
    return PAPER.replace(**{**SMALL_SCENE_SETTINGS, **flat})
