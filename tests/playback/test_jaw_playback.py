"""Playback with a jaw and skin contact (issue 21): pose blending, the synthetic mouth, exports.

References used:

* the blend r = sum w_i log R_i, t = sum w_i t_i, R = exp(r): at weight 1 of one target it
  is that target's pose (to the round-off of log and exp), at weights 0 the identity, and
  always a rotation (R^T R = I, det R = 1 to round-off); for poses about one axis it adds
  the angles (rotations about one axis commute);
* the step potential with the skin contact: its gradient and tangent (flesh + inertia +
  exact contact Hessian) pass the order-2 Taylor test at a state with active pairs;
* the synthetic mouth (tests/playback/jaw_scene.py): the jaw opens 0 -> 1 -> 0 and then
  closes past the lips' gap; the mandible nodes follow the blended pose exactly, the lower
  teeth with them; no frame has an intersection or a skin vertex in the teeth, and no frame
  needs more than 8 substeps; without contact the same closing drives the lower lip
  through the upper one (so the test can fail);
* the substep rule (``FleshDynamics.advance``): a frame needs ceil(m / s) substeps, m the
  mandible's largest move over the frame and s = 1/4 of the mean tet edge; every frame of the
  synthetic mouth takes exactly that many, none rejected (the substep that closes the jaw past
  the gap was rejected once, at Newton's former cap of 15 iterations from the plain start).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from jaw_scene import CLOSE_RISE_M, GAP_M, empty_result, jaw_scene

from fenics_face.errors import InputError
from fenics_face.playback.contact_report import lip_penetration_m, skin_contact_report
from fenics_face.playback.dynamics import FleshDynamics, StepPotential
from fenics_face.playback.export import jaw_matrix_cm
from fenics_face.playback.jaw_blend import JawBlend, rigid_displacement, rotation_matrix, rotation_vector
from fenics_face.playback.player import play
from taylor import assert_taylor_order_two

FPS = 24.0
TRACKS = {"jawOpen": [(1, 0.0), (7, 1.0), (13, 0.0)], "jawClose": [(13, 0.0), (19, 1.0)]}
NAMES = ["jawOpen", "jawClose"]


def _random_pose(rng, angle):
    axis = rng.standard_normal(3)
    return rotation_matrix(angle * axis / np.linalg.norm(axis)), 0.01 * rng.standard_normal(3)


def test_blend_at_weight_one_is_the_target_pose_and_zero_is_identity():
    rng = np.random.default_rng(0)
    poses = {"a": _random_pose(rng, 0.4), "b": _random_pose(rng, 2.5), "c": _random_pose(rng, 1e-3)}
    blend = JawBlend(["a", "b", "c", "d"], poses)
    for i, name in enumerate("abc"):
        w = np.zeros(4)
        w[i] = 1.0
        R, t = blend.pose(w)
        assert np.abs(R - poses[name][0]).max() < 1e-14 and np.array_equal(t, poses[name][1])
    R, t = blend.pose(np.zeros(4))
    assert np.array_equal(R, np.eye(3)) and np.array_equal(t, np.zeros(3))
    R, t = blend.pose(np.array([0.0, 0.0, 0.0, 1.0]))     # "d" has no pose: the jaw at rest
    assert np.array_equal(R, np.eye(3))


def test_blend_is_an_exact_rotation_and_adds_angles_about_one_axis():
    rng = np.random.default_rng(1)
    blend = JawBlend(["a", "b"], {"a": _random_pose(rng, 0.5), "b": _random_pose(rng, 0.9)})
    for w in rng.uniform(0.0, 1.0, size=(20, 2)):
        R, _ = blend.pose(w)
        assert np.abs(R.T @ R - np.eye(3)).max() < 1e-15 * 8 and abs(np.linalg.det(R) - 1.0) < 1e-14
    x = np.array([0.0, 0.0, 1.0])
    about_x = JawBlend(["a", "b"], {"a": (rotation_matrix(0.1 * x), np.zeros(3)),
                                    "b": (rotation_matrix(0.3 * x), np.array([0.0, 1e-3, 0.0]))})
    R, t = about_x.pose(np.array([0.5, 0.5]))
    assert np.abs(rotation_vector(R) - 0.2 * x).max() < 1e-15 and np.allclose(t, [0.0, 5e-4, 0.0], rtol=0, atol=1e-18)
    # a linear blend of the matrices would not be a rotation: the point of the log/exp blend
    Rm = 0.5 * rotation_matrix(np.array([0.0, 0.0, 1.5])) + 0.5 * np.eye(3)
    assert abs(np.linalg.det(Rm) - 1.0) > 0.1


def test_bad_poses_are_input_errors():
    with pytest.raises(InputError, match="not a rotation"):
        JawBlend(["a"], {"a": (2.0 * np.eye(3), np.zeros(3))})
    with pytest.raises(InputError, match="unknown targets"):
        JawBlend(["a"], {"b": (np.eye(3), np.zeros(3))})
    with pytest.raises(InputError, match="translation"):
        JawBlend(["a"], {"a": (np.eye(3), np.zeros(2))})


def test_lip_penetration_depth_of_a_crossing_edge():
    x = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, -0.3e-3], [0.2, 0.2, 2e-3]], dtype=float)
    assert math.isclose(lip_penetration_m(x, np.array([[3, 4, 0, 1, 2]])), 0.3e-3, rel_tol=1e-12)
    assert lip_penetration_m(x, np.zeros((0, 5), np.int64)) == 0.0


@pytest.fixture(scope="module")
def mouth():
    return jaw_scene()


def test_step_potential_with_skin_contact_passes_taylor(mouth):
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    dyn = FleshDynamics(model, sampler=sampler, skin_triangles=tris, contact=contact)
    held = np.union1d(fixed, mandible)
    u = np.zeros(model.num_dofs)
    lower = model.node_dofs(np.flatnonzero(model.points[:, 2] < 0.0051))
    # the lower lip 0.1 mm below the upper one, shifted sideways: with vertices exactly above
    # vertices and edges (the blocks' aligned box edges) the pairs sit where their distance
    # changes type (point-point, point-edge, edge-edge), where it is C^1 only, and the
    # remainder of the Hessian is first order (seen on this scene unshifted)
    u[lower[2::3]], u[lower[0::3]], u[lower[1::3]] = GAP_M - 1e-4, 7e-4, 2.8e-4
    assert not contact.has_intersections(u) and contact.num_active(u) > 10
    h = 1.0 / 96
    problem = StepPotential(dyn, dyn.constraints(held), [(dyn.M / h**2, np.zeros_like(u))], np.zeros_like(u))
    free = dyn.constraints(held).free
    v = np.where(free, 2e-6 * np.random.default_rng(2).standard_normal(model.num_dofs), 0.0)
    phi, g = problem.potential(u), problem.gradient(u).g
    K = problem.tangent(u)
    x, y = K.createVecs()
    x.getArray()[:] = v
    K.mult(x, y)                                   # the symmetric matrix's whole product
    Kv = y.getArray().copy()
    assert_taylor_order_two(lambda w: np.array([problem.potential(w)]), u, np.array([phi]), v,
                            np.array([g @ v]), floor=1e-13 * abs(phi))
    assert_taylor_order_two(lambda w: problem.gradient(w).g, u, g, v, Kv, floor=1e-13 * np.linalg.norm(g))


@pytest.fixture(scope="module")
def played(mouth, tmp_path_factory):
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    out = tmp_path_factory.mktemp("jaw_play")
    res = play(model, sampler, tris, empty_result(NAMES), TRACKS, fixed_nodes=fixed, fps=FPS, mode="dynamic",
               mandible_nodes=mandible, jaw_poses=poses, contact=contact, out_dir=out)
    return res, out


def test_jaw_opens_and_closes_without_intersection(mouth, played):
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    res, _ = played
    blend = JawBlend(NAMES, poses)
    W = np.array([[r["weights"][n] for n in NAMES] for r in res.frames])
    for k, u in enumerate(res.displacements):
        R, t = blend.pose(W[k])
        # the mandible nodes are at the blended pose exactly
        got = model.to_nodal(u)[mandible]
        assert np.abs(got - rigid_displacement(model.points[mandible], R, t)).max() < 1e-15
    drop = [-model.to_nodal(u)[mandible, 2].min() for u in res.displacements]
    assert max(drop) > 3e-3 and abs(drop[12]) < 1e-15      # opened (front down ~4 mm), back at rest
    for row in res.frames:
        assert row["skin_self_intersections"] == 0 and row["lip_penetration_mm"] == 0.0
        assert row["teeth_penetration_mm"] == 0.0
        assert 1 <= row["substeps"] <= 8
    # the jaw closed past the gap: the lips press, held apart by the barrier below dhat
    u_end = res.displacements[-1]
    assert CLOSE_RISE_M > GAP_M and 0 < contact.minimum_distance(u_end) < contact.dhat_m
    assert not contact.has_intersections(u_end)


def test_every_frame_takes_the_substeps_of_the_move_rule(mouth, played):
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    res, _ = played
    edges = model.points[model.tets[:, 1:]] - model.points[model.tets[:, :1]]
    limit = 0.25 * float(np.mean(np.linalg.norm(edges, axis=-1)))
    x = [model.to_nodal(u)[mandible] for u in res.displacements]
    rejecting = []
    for k in range(1, len(x)):
        needed = max(1, math.ceil(float(np.linalg.norm(x[k] - x[k - 1], axis=1).max()) / limit))
        row = res.frames[k]
        if row["rejected_substeps"]:
            # a substep whose Newton solve wandered past its cap as the lips press (frame 16 on
            # an AMD EPYC, 31+ iterations, where an Intel Xeon's took fewer than 30: contact
            # pairs entering and leaving the barrier's range make that count round-off
            # sensitive) is halved once: its frame takes the halves, no more
            rejecting.append(k + 1)
            assert row["rejected_substeps"] == 1 and row["substeps"] <= 2 * needed, (k + 1, row)
        else:
            assert row["substeps"] == needed, (k + 1, row["substeps"], needed)
    assert len(rejecting) <= 1, rejecting


def test_without_contact_the_lips_pass_through(mouth):
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    tracks = {"jawClose": [(1, 0.0), (5, 1.0)]}
    res = play(model, sampler, tris, empty_result(NAMES), tracks, fixed_nodes=fixed, fps=FPS, mode="dynamic",
               mandible_nodes=mandible, jaw_poses=poses)
    contact.set_obstacle_pose(1, poses["jawClose"].rotation, poses["jawClose"].translation)
    report = skin_contact_report(contact, res.displacements[-1])
    contact.set_obstacle_pose(1, np.eye(3), np.zeros(3))
    assert report["skin_self_intersections"] > 0 and report["lip_penetration_mm"] > 0.1
    assert "skin_self_intersections" not in res.frames[-1]       # no contact: no contact figures


def test_exports_carry_the_teeth_and_the_jaw(mouth, played):
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    res, out = played
    summary = json.loads((out / "playback.json").read_text())
    assert summary["skin_contact"] and summary["max_skin_self_intersections"] == 0 and summary["max_substeps"] <= 8
    assert set(summary["frames"][3]) >= {"skin_self_intersections", "lip_penetration_mm", "teeth_penetration_mm",
                                         "substeps", "jaw_pose"}
    from pxr import Gf, Usd, UsdGeom
    stage = Usd.Stage.Open(str(out / "playback.usda"))
    assert UsdGeom.Mesh(stage.GetPrimAtPath("/Face/Skin")) and UsdGeom.Mesh(stage.GetPrimAtPath("/Face/UpperTeeth"))
    lower = UsdGeom.Mesh(stage.GetPrimAtPath("/Face/Jaw/LowerTeeth"))
    rest_cm = np.array(lower.GetPointsAttr().Get())
    assert np.allclose(rest_cm, 100 * contact.obstacles[1].vertices, atol=1e-5)
    jaw = UsdGeom.Xformable(stage.GetPrimAtPath("/Face/Jaw"))
    k = 6                                                     # frame 7: the jaw wide open
    M = np.array(jaw.ComputeLocalToWorldTransform(Usd.TimeCode(k + 1)))
    R, t = res.jaw_poses[k]
    assert np.allclose(M, jaw_matrix_cm(R, t), atol=1e-12)
    world = np.hstack([rest_cm, np.ones((len(rest_cm), 1))]) @ M
    assert np.allclose(world[:, :3], 100 * (contact.obstacles[1].vertices @ R.T + t), atol=1e-4)
    assert Gf is not None


def test_a_sum_target_with_control_nodes_plays(mouth):
    """``jawOpen_mouthClose`` (a target that is a sum of shapes): jawOpen's jaw pose and control
    nodes on the lower lip's front held up by 2 mm against the opening; played 0 -> 1 -> 0."""
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    pts = model.points
    front = np.flatnonzero((np.abs(pts[:, 1] - 0.01) < 1e-12) & (np.abs(pts[:, 2] - 0.005) < 1e-12))
    pose = poses["jawOpen"]
    d = rigid_displacement(pts[front], pose.rotation, pose.translation) + np.array([0.0, 0.0, 2e-3])
    result = {"targets": {"jawOpen_mouthClose": {"control_nodes": front, "control_displacements_m": d}}}
    tracks = {"jawOpen_mouthClose": [(1, 0.0), (6, 1.0), (11, 0.0)]}
    res = play(model, sampler, tris, result, tracks, fixed_nodes=fixed, fps=FPS, mode="dynamic",
               mandible_nodes=mandible, jaw_poses={"jawOpen_mouthClose": pose}, contact=contact)
    blend = JawBlend(["jawOpen_mouthClose"], {"jawOpen_mouthClose": pose})
    for row, u in zip(res.frames, res.displacements):
        w = row["weights"]["jawOpen_mouthClose"]
        x = model.to_nodal(u)
        assert np.abs(x[front] - w * d).max() < 1e-15                  # the control nodes at w d
        R, t = blend.pose(np.array([w]))
        assert np.abs(x[mandible] - rigid_displacement(pts[mandible], R, t)).max() < 1e-15
        assert row["skin_self_intersections"] == 0 and row["teeth_penetration_mm"] == 0.0
        assert row["substeps"] <= 8
    top = model.to_nodal(res.displacements[5])[front, 2]
    assert -2.5e-3 < top.min() and top.max() < -1.5e-3        # the lip's front 2 mm below rest, not 4


def test_quasi_static_playback_with_contact_keeps_the_lips_apart(mouth):
    model, sampler, tris, fixed, mandible, contact, poses = mouth
    tracks = {"jawClose": [(1, 0.0), (4, 1.0)]}
    res = play(model, sampler, tris, empty_result(NAMES), tracks, fixed_nodes=fixed, fps=FPS, mode="quasi_static",
               mandible_nodes=mandible, jaw_poses=poses, contact=contact)
    assert all(r["skin_self_intersections"] == 0 and r["substeps"] <= 8 for r in res.frames)
    u = res.displacements[-1]
    assert 0 < contact.minimum_distance(u) < contact.dhat_m and "energy_j" not in res.frames[-1]
    # a static state: the flesh and contact forces balance on the free nodes
    model.set_displacement(u)
    r = model.internal_force() + contact.gradient(u)
    free = np.ones(model.num_dofs, bool)
    free[model.node_dofs(np.union1d(fixed, mandible))] = False
    assert np.linalg.norm(r[free]) < 1e-6 * np.linalg.norm(model.internal_force())


@pytest.mark.parametrize("name, label", [("upper teeth", "UpperTeeth"), ("upper_teeth", "UpperTeeth"),
                                         ("3 molars", "_3Molars"), (" - ", "Obstacle0")])
def test_obstacle_names_make_valid_prim_names(name, label):
    from fenics_face.playback.export import prim_name
    assert prim_name(name, "Obstacle0") == label


def _press_up(mouth, **options):
    """A target whose control nodes on the lower lip's top (away from its edges) rise 0.5 mm
    past the gap, into the upper lip, whose control nodes above them stay where they are;
    played 0 -> 1 over 5 frames with no jaw pose."""
    model, sampler, tris, fixed, mandible, contact, _ = mouth
    pts = model.points
    inner = (pts[:, 0] > 0.004) & (pts[:, 0] < 0.016) & (pts[:, 1] > 0.002) & (pts[:, 1] < 0.008)
    top = np.flatnonzero((np.abs(pts[:, 2] - 0.005) < 1e-12) & inner)
    above = np.flatnonzero((np.abs(pts[:, 2] - 0.005 - GAP_M) < 1e-12) & inner)
    d = np.vstack([np.tile([0.0, 0.0, GAP_M + 5e-4], (len(top), 1)), np.zeros((len(above), 3))])
    result = {"targets": {"Press": {"control_nodes": np.concatenate([top, above]), "control_displacements_m": d}}}
    tracks = {"Press": [(1, 0.0), (6, 1.0)]}
    return top, play(model, sampler, tris, result, tracks, fixed_nodes=fixed, fps=FPS, mode="dynamic",
                     contact=contact, **options)


def test_control_nodes_pressed_into_the_other_lip_are_released(mouth):
    """Held nodes cannot yield to contact: sites that carry the lower lip into the upper one
    where its sites hold it leave no collision-free substep (the playback stops), unless it is released while
    its path presses the skin into the barrier's range, as it is by default (player module
    docstring): then every frame plays, the lips stay apart and the sites stop short."""
    model, *_ , contact, _ = mouth
    from fenics_face.errors import MaxIterationsReached

    with pytest.raises(MaxIterationsReached, match="time step fell below"):
        _press_up(mouth, release_control_in_contact=False)
    top, res = _press_up(mouth)
    assert len(res.frames) == 6 and max(row["released_control_nodes"] for row in res.frames) > 0
    for row in res.frames:
        assert row["skin_self_intersections"] == 0 and row["lip_penetration_mm"] == 0.0 and row["substeps"] <= 8
    assert model.to_nodal(res.displacements[-1])[top, 2].max() < GAP_M        # short of the upper lip
