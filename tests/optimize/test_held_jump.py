"""A held-site step that LM may take with contact: ``FaceProblem.held_jump_fraction`` and
``Optimizer._contact_step_scale``.

Scene: the 2 x 2 x 1 cm box, its skin a grid 0.1 mm under the top, and a 1 cm square sheet
(an obstacle, "lower teeth") 0.5 mm above the skin. Three top nodes under the sheet are held.
A trial solve starts from the held nodes' jump with the free nodes left where they are; a
jump that carries the skin through the sheet is refused (``check_contact_start``), and LM
would only raise its damping. The fraction of the jump that crosses nothing, cut by
``HELD_JUMP_SAFETY``, is a start the solve takes.
"""
from __future__ import annotations

import numpy as np
import pytest

from box_face_problem import NORMAL_WEIGHT_M, TOP_Z
from box_meshes import grid_surface
from fenics_face.errors import SolverError
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.fem.surface_contact import Obstacle, SurfaceContact
from fenics_face.optimize.formulation import SOUND
from fenics_face.optimize.forward_maps import FaceProblem
from fenics_face.optimize.observations import SkinObservation
from fenics_face.optimize.optimizer import HELD_JUMP_SAFETY, Optimizer
from fenics_face.solvers.quasi_static import QuasiStaticSolver

SKIN_Z = TOP_Z - 1e-4
GAP_M = 5e-4                      # the sheet above the skin


@pytest.fixture()
def sheet_problem(box_mesh):
    points, tets = (np.array(a) for a in box_mesh)
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4))
    bottom = np.flatnonzero(points[:, 2] < 1e-9)
    skin, tris = grid_surface(5, 5, SKIN_Z)
    sampler = build_sampling_operator(model, skin)
    z = SKIN_Z + GAP_M
    sheet = np.array([[0.005, 0.005, z], [0.015, 0.005, z], [0.015, 0.015, z], [0.005, 0.015, z]])
    contact = SurfaceContact(skin, tris, sampler.global_matrix, dhat_m=1e-4, kappa_pa=6.0e4,
                             obstacles=[Obstacle(sheet, np.array([[0, 1, 2], [0, 2, 3]]), "lower teeth")])
    solver = QuasiStaticSolver(model, bottom, contact=contact)
    problem = FaceProblem(model, solver, SkinObservation(sampler, tris, NORMAL_WEIGHT_M),
                          {"up": skin + np.array([0.0, 0.0, 3e-4])}, formulation=SOUND,
                          optimized_tets=np.ones(len(tets), dtype=bool))
    target = problem.targets["up"]
    top = np.flatnonzero(points[:, 2] > TOP_Z - 1e-9)
    centre = np.abs(points[top, :2] - 0.01).max(axis=1) < 0.004       # under the sheet
    target.control_nodes = top[centre][:3]
    target.u = np.zeros(model.num_dofs)          # the rest: an equilibrium without loads
    target.held = True
    return problem, target


def _lifted(problem, target, dz_m):
    d = np.zeros(problem.model.num_dofs)
    d[problem.control_dofs(target.control_nodes)[2::3]] = dz_m
    return d


def test_a_jump_through_the_sheet_is_cut_to_a_start_the_solve_takes(sheet_problem):
    problem, target = sheet_problem
    through = _lifted(problem, target, 4 * GAP_M)              # the held skin would pass the sheet
    alpha = problem.held_jump_fraction(target, through)
    assert 0.0 < alpha < 0.25                                  # it reaches the sheet within a quarter
    with pytest.raises(SolverError, match="carries a surface into another"):
        problem.solve_target(target, None, held=through)
    result = problem.solve_target(target, None, held=HELD_JUMP_SAFETY * alpha * through)
    assert problem.contact.minimum_distance(result.u) > 0.0
    # a short jump is whole
    assert problem.held_jump_fraction(target, _lifted(problem, target, 0.1 * GAP_M)) == 1.0


def test_the_step_scale_of_a_held_target(sheet_problem):
    """``Optimizer._contact_step_scale`` on a held kernel target's z = [loads; d / length_scale]
    (SOUND's sites): the cut fraction of a step through the sheet, 1 for one that stays clear
    and for a free target."""
    problem, target = sheet_problem
    assert problem.holds_kernel_sites(target)
    opt = Optimizer.__new__(Optimizer)             # only its problem is used
    opt.p = problem
    n = 3 * len(target.control_nodes)
    z0 = np.zeros(2 * n)
    up = np.zeros(2 * n)
    up[n + 2::3] = 4 * GAP_M / problem.length_scale   # the displacements' z components
    scale = opt._contact_step_scale(target, z0, up)
    expected = HELD_JUMP_SAFETY * problem.held_jump_fraction(target, _lifted(problem, target, 4 * GAP_M))
    assert scale == pytest.approx(expected, rel=1e-12) and scale < 0.25
    assert opt._contact_step_scale(target, z0, 0.025 * up) == 1.0
    target.held = False
    assert opt._contact_step_scale(target, z0, up) == 1.0
