"""Kernel sites in playback (``fenics_face.playback.player``): the loads follow the weights of
each substep's time, as the held sites' path does, and a released site is held by its
reaction less the kernel loads it already gets.

A box whose bottom is fixed and two targets of held top sites with kernel loads (a result
dict as ``load_result`` gives it): A's sites at (5, 10) mm and (15, 5) mm, B's at the centre
(10, 10) mm, 5 mm from A's first, inside its 6 mm kernel, so A's loads act on B's site.
"""
from __future__ import annotations

import numpy as np
import pytest

from box_meshes import grid_surface, make_box_mesh
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.playback.dynamics import DynamicsSettings, FleshDynamics, Sphere
from fenics_face.playback.player import driving_loads, play
from slab_scene import POISSON, YOUNGS_PA

FPS = 24.0
RADIUS_M = 0.006
SITE_MOVE_M = 3e-4


@pytest.fixture(scope="module")
def box():
    points, tets = make_box_mesh()
    model = FleshModel(points, tets, Material.uniform(len(tets), YOUNGS_PA, POISSON))
    fixed = np.flatnonzero(points[:, 2] < 1e-9)
    top_z = points[:, 2].max()

    def node_at(x, y):
        return int(np.argmin(np.linalg.norm(points - [x, y, top_z], axis=1)))

    a_sites = np.array([node_at(0.005, 0.010), node_at(0.015, 0.005)])
    b_sites = np.array([node_at(0.010, 0.010)])
    result = {"control_load": "kernel", "control_radius_m": RADIUS_M, "targets": {
        "A": {"control_nodes": a_sites, "control_displacements_m": np.array([[SITE_MOVE_M, 0, 0], [0, SITE_MOVE_M, 0]]),
              "forces_n": np.array([[0.02, 0.0, 0.0], [0.0, 0.01, 0.0]])},
        "B": {"control_nodes": b_sites, "control_displacements_m": np.array([[0.0, 0.0, -SITE_MOVE_M]]),
              "forces_n": np.array([[0.0, 0.0, -0.01]])}}}
    return model, fixed, result, b_sites, top_z


def test_kernel_loads_follow_the_weights_within_a_frame(box, monkeypatch):
    """A's weight ramped 0 -> 1 over one frame and held: every step of the dynamics is driven
    by w(t*) times A's loads, t* the step's time, not by the weight at the frame's end (which
    made the loads jump at every frame's start while the sites moved smoothly)."""
    model, fixed, result, _, _ = box
    loads = driving_loads(model, result, fixed)["A"]
    assert np.abs(loads).max() > 0
    seen = []                                   # (t*, the external load the step used)
    step = FleshDynamics.step

    def spy(self, h, *args, **kwargs):
        seen.append((self.t + h, np.array(self.external_force_at(self.t + h), dtype=float)))
        return step(self, h, *args, **kwargs)

    monkeypatch.setattr(FleshDynamics, "step", spy)
    # a move limit of a fifth of the sites' move: several substeps in the ramp's frame
    play(model, None, None, result, {"A": [0.0, 1.0, 1.0]}, fixed_nodes=fixed, fps=FPS, mode="dynamic",
         settings=DynamicsSettings(max_step_displacement_m=SITE_MOVE_M / 5))
    ramp = [(t, f) for t, f in seen if 0.0 < t < 1.0 / FPS - 1e-12]
    assert len(ramp) >= 2                       # substeps inside the ramp's frame
    for t, f in seen:
        w = float(np.clip(t * FPS, 0.0, 1.0))   # the track: 0 at frame 1 (t = 0), 1 from frame 2 on
        np.testing.assert_allclose(f, w * loads, rtol=0, atol=1e-12 * np.abs(loads).max(), err_msg=f"t* = {t} s")


def test_a_released_site_keeps_its_place_under_the_other_targets_loads(box):
    """A and B on at weight 1 throughout, quasi-static; a sphere comes down to 1 mm above the
    skin over B's site at frame 3 and never touches it. B's site (and A's nearer one) is
    released there (the sphere is within the release margin), held by its reaction: the state
    does not move. Held by its internal force alone, the other target's kernel load on it
    counted twice and moved it."""
    model, fixed, result, b_sites, top_z = box
    skin_points, skin_tris = grid_surface(8, 8, top_z - 1e-4)
    sampler = build_sampling_operator(model, skin_points)
    r = 0.003
    sphere = Sphere(r, [(1, (0.01, 0.01, top_z + 0.05)), (2, (0.01, 0.01, top_z + 0.05)),
                        (3, (0.01, 0.01, top_z + r + 1e-3))])
    res = play(model, sampler, skin_tris, result, {"A": [1.0] * 3, "B": [1.0] * 3}, fixed_nodes=fixed,
               fps=FPS, mode="quasi_static", sphere=sphere)
    released = [f["released_control_nodes"] for f in res.frames]
    assert released[:2] == [0, 0] and released[2] >= len(b_sites), released
    assert res.max_penetration_mm == 0.0
    assert np.abs(driving_loads(model, result, fixed)["A"][model.node_dofs(b_sites)]).max() > 1e-3   # N
    # frame 2's equilibrium, to Newton's relative tolerance (1e-9) of the 0.3 mm site motion;
    # the double-counted load moved it 2.9e-6 m
    moved = np.abs(res.displacements[2] - res.displacements[1]).max()
    assert moved < 1e-9 * SITE_MOVE_M, moved
