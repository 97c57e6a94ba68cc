"""The substep rule of ``FleshDynamics.advance``: equal substeps to the frame's end, and a
halved step that grows back to the move rule's.

A box whose top is driven sideways over one frame: the move rule (``max_step_displacement_m``
a fraction of the top's move) asks for 4 substeps; in the last test a load on its middle
layer moves the free nodes more than the top. The easy-step doubling is switched off
(``EASY_NEWTON_ITERATIONS = -1``) so that only the rule under test can change the step.
"""
from __future__ import annotations

import numpy as np
import pytest

import fenics_face.playback.dynamics as dynamics
from box_meshes import make_box_mesh
from fenics_face.fem.model import FleshModel, Material
from fenics_face.playback.dynamics import DynamicsSettings, FleshDynamics
from slab_scene import POISSON, YOUNGS_PA

FPS = 24.0
SPAN_S = 1.0 / FPS
MOVE_M = 1e-3                      # the top's sideways move over the frame
RULE_SUBSTEPS = 4                  # the move rule's count: MOVE_M / max_step = 3.5 -> 4


@pytest.fixture()
def driven_box(monkeypatch):
    monkeypatch.setattr(dynamics, "EASY_NEWTON_ITERATIONS", -1)
    points, tets = make_box_mesh()
    model = FleshModel(points, tets, Material.uniform(len(tets), YOUNGS_PA, POISSON))
    bottom = np.flatnonzero(points[:, 2] < 1e-9)
    top = np.flatnonzero(points[:, 2] > points[:, 2].max() - 1e-9)
    held = np.concatenate([bottom, top])
    top_x = model.node_dofs(top)[0::3]

    def prescribed_at(t):
        p = np.zeros(model.num_dofs)
        p[top_x] = MOVE_M * t / SPAN_S
        return p

    dyn = FleshDynamics(model, DynamicsSettings(max_step_displacement_m=MOVE_M / 3.5), fps=FPS)
    return dyn, prescribed_at, held, top_x


def test_a_hint_a_hair_short_of_the_rule_gives_no_sliver(driven_box):
    """A hint 1e-5 shorter than a quarter of the frame: 4 equal substeps, not 4 and a sliver of
    4e-7 s (the old ``min(h, t_end - t)``)."""
    dyn, prescribed_at, held, top_x = driven_box
    info = dyn.advance(SPAN_S, prescribed_at, held, h_hint=SPAN_S / RULE_SUBSTEPS * (1 - 1e-5))
    assert (info.substeps, info.rejected) == (RULE_SUBSTEPS, 0)
    assert info.last_step_s == pytest.approx(SPAN_S / RULE_SUBSTEPS, rel=1e-12)
    assert dyn.t == SPAN_S and np.allclose(dyn.u[top_x], MOVE_M, rtol=0, atol=1e-15)


def test_a_halved_step_grows_back_to_the_move_rule(driven_box):
    """A hint of 1/16 frame (the last frame's halved step): its substeps converge well within
    half of Newton's cap and their moves, doubled, keep within the limit, so the step doubles
    back to the move rule's quarter frame: 1/16, 1/8, then 4 equal steps of the remaining
    13/16 (6 substeps, where staying at the hint takes 16)."""
    dyn, prescribed_at, held, top_x = driven_box
    info = dyn.advance(SPAN_S, prescribed_at, held, h_hint=SPAN_S / 16)
    assert info.rejected == 0
    assert info.substeps == 6
    assert info.last_step_s == pytest.approx(SPAN_S / RULE_SUBSTEPS, rel=1e-12)   # the next frame's hint


def test_a_step_grows_when_its_move_scaled_to_the_longer_step_keeps_within_the_limit(driven_box):
    """The box's middle layer pushed sideways too (a load ramped over the frame, as playback's
    kernel loads), so the free nodes move more than the top: a hint of 3/4 of the move rule's
    step moves them more than half the limit but, scaled to the rule's step, less than the
    limit, so the step grows back: 3/16 of the frame, then 4 equal steps of the remaining
    13/16 (5 substeps; staying at the hint, as a rule asking the move to keep within half the
    limit did, takes 6)."""
    dyn, prescribed_at, held, top_x = driven_box
    points = dyn.model.points
    middle_x = dyn.model.node_dofs(np.flatnonzero(np.abs(points[:, 2] - 0.5 * points[:, 2].max()) < 1e-9))[0::3]
    load = np.zeros(dyn.model.num_dofs)
    load[middle_x] = 0.03                        # N per node at the frame's end
    dyn.external_force = lambda t: load * t / SPAN_S
    hint = 0.75 * SPAN_S / RULE_SUBSTEPS
    u0 = dyn.u.copy()
    first = dyn.step(hint, prescribed_at(hint), held)
    move = dyn.max_increment(u0, held)
    assert first.iterations <= dyn.s.max_newton_iterations // 2
    assert 0.5 * dyn.max_step_m < move < 0.75 * dyn.max_step_m     # the case under test
    dyn.u, dyn.v, dyn.t = u0, np.zeros_like(u0), 0.0
    info = dyn.advance(SPAN_S, prescribed_at, held, h_hint=hint)
    assert (info.substeps, info.rejected) == (5, 0)
