"""Playback (fenics_face.playback.player.play) on the model distributed over COMM_WORLD
against the same playback on one rank (COMM_SELF).

CI runs this file under ``mpirun -n 2 python -m pytest`` (and serially, where both sides
are the same code on one rank). A 4 x 4 x 2 cm slab in shuffled node and tet order,
clamped bottom, a skin grid just below the top (inside the tets: every skin vertex has one
tet that holds it, so both sides sample it alike); one target whose control nodes are
held at given displacements. Played quasi-statically, and dynamically (backward Euler)
with a sphere pressing onto the skin next to a control node, which is released while the
sphere is near. Skin positions, energies and penetrations are whole on every rank and
compared frame by frame; both sides take the same Newton paths, so they agree to
round-off, and 1e-10 relative leaves room for the conditioning without hiding a numbering
error.
"""
from __future__ import annotations

import numpy as np
import pytest
from mpi4py import MPI

from box_meshes import grid_surface, shuffled_box_mesh
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.playback.dynamics import Sphere, largest_node_move
from fenics_face.playback.player import play

COMM = MPI.COMM_WORLD
TOLERANCE = 1e-10
EXTENT = ((0.0, 0.0, 0.0), (0.04, 0.04, 0.02))
TOP_Z = EXTENT[1][2]


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(13)
    points, tets = shuffled_box_mesh(EXTENT, (6, 6, 4), rng)
    skin, tris = grid_surface(9, 9, TOP_Z - 1e-4, lo=(0.004, 0.004), hi=(0.036, 0.036))
    top = np.flatnonzero((points[:, 2] > TOP_Z - 1e-9) & np.all(np.abs(points[:, :2] - 0.02) < 0.013, axis=1))
    nodes = np.sort(top[:4])
    lift = np.column_stack([np.zeros(4), np.zeros(4), 1e-3 * (1.0 + 0.2 * np.arange(4))])
    result = {"targets": {"Lift": {"control_nodes": nodes, "control_displacements_m": lift}}}
    # a sphere coming down onto the skin beside the first control node, pressing 1 mm, leaving
    near = points[nodes[0]] + [0.004, 0.0, 0.0]
    up, down = near + [0, 0, 0.006 + 0.008], near + [0, 0, 0.006 + 0.001 - 0.001]
    sphere = Sphere(0.006, [(1, up), (3, down), (5, up)])
    return points, tets, skin, tris, np.flatnonzero(points[:, 2] < 1e-9), result, sphere


def _play(scene, comm, **options):
    points, tets, skin, tris, fixed, result, _ = scene
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4), comm=comm)
    sampler = build_sampling_operator(model, skin)
    tracks = {"Lift": [(1, 0.0), (3, 1.0)]}
    return model, play(model, sampler, tris, result, tracks, fixed_nodes=fixed, fps=24.0, num_frames=6, **options)


def _rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def test_quasi_static_playback_agrees(scene):
    dist_model, dist = _play(scene, COMM, mode="quasi_static")
    _, serial = _play(scene, MPI.COMM_SELF, mode="quasi_static")
    assert COMM.size == 1 or COMM.allreduce(dist_model.num_dofs) > dist_model.num_dofs
    moved = serial.skin_positions - serial.rest_skin
    assert np.abs(moved).max() > 5e-4
    assert _rel(dist.skin_positions - dist.rest_skin, moved) <= TOLERANCE


def test_the_largest_held_move_is_every_ranks():
    """The held nodes' largest move decides the substeps and the start (a linear solve,
    collective): held nodes on the first rank only, and every rank gets their move. (Taken
    per rank, a partition that gave one rank no moving node hung the dynamic playback.)"""
    a = np.zeros(6)
    b = np.array([0.0, 3e-3, 4e-3, 1e-3, 0.0, 0.0]) if COMM.rank == 0 else np.zeros(6)
    dofs = np.arange(6) if COMM.rank == 0 else np.arange(0)
    assert largest_node_move(COMM, a, b, dofs) == pytest.approx(5e-3, rel=1e-15)
    assert largest_node_move(COMM, a, a, np.arange(0)) == 0.0


def test_dynamic_playback_with_a_sphere_agrees(scene):
    sphere = scene[-1]
    _, dist = _play(scene, COMM, mode="dynamic", sphere=sphere)
    _, serial = _play(scene, MPI.COMM_SELF, mode="dynamic", sphere=sphere)
    assert serial.contact_built and max(r["released_control_nodes"] for r in serial.frames) >= 1
    assert serial.max_penetration_mm > 0.0
    for a, b in zip(dist.frames, serial.frames):
        assert a["substeps"] == b["substeps"] and a["released_control_nodes"] == b["released_control_nodes"]
        assert abs(a["energy_j"] - b["energy_j"]) <= TOLERANCE * abs(b["energy_j"])
    assert _rel(dist.skin_positions - dist.rest_skin, serial.skin_positions - serial.rest_skin) <= TOLERANCE
    assert dist.max_penetration_mm == pytest.approx(serial.max_penetration_mm, rel=1e-8)


def test_residual_detail_agrees_and_plays_the_sculpt(scene):
    """The sculpt's detail (fenics_face.playback.detail_frames) on K ranks: at weight 1 the
    sculpt to 1e-6 m (the issue's bar), and the same skins as one rank."""
    points, tets, skin, tris, fixed, result, _ = scene
    model, fit = _play(scene, MPI.COMM_SELF, mode="quasi_static")      # the "fit": weight 1 at frame 3
    rng = np.random.default_rng(5)
    sculpt = fit.skin_positions[2] + 2e-4 * rng.standard_normal(fit.skin_positions[2].shape)
    target = dict(result["targets"]["Lift"], vertex_displacements_m=model.to_nodal(fit.displacements[2]),
                  skin_m=fit.skin_positions[2], sculpt_m=sculpt)
    detailed = {"targets": {"Lift": target}}
    scene_d = scene[:5] + (detailed,) + scene[6:]
    _, dist = _play(scene_d, COMM, mode="quasi_static", detail="residual")
    _, serial = _play(scene_d, MPI.COMM_SELF, mode="quasi_static", detail="residual")
    for res in (dist, serial):
        assert np.linalg.norm(res.skin_positions[2] - sculpt, axis=1).max() < 1e-6
        assert np.linalg.norm(res.physics_skin[2] - sculpt, axis=1).max() > 1e-4    # the detail matters
    assert _rel(dist.skin_positions - dist.rest_skin, serial.skin_positions - serial.rest_skin) <= TOLERANCE
