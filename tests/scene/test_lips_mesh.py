"""Separated lips: the mesher keeps an open mouth's lips apart and meshes them finer
([flesh] lip_mesh_size_m), the check counts the tets bridging them and through each lip,
the shipped lips scene's stored mesh has its lips apart, and bad input for the new key."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.scene.facing_skin import facing_pairs
from fenics_face.scene.flesh_mesh import build_flesh_mesh
from fenics_face.scene.lip_check import lip_separation

MESHES = Path(__file__).resolve().parents[2] / "meshes"
GAP = 0.004          # m, between the synthetic lips
THICK = 0.008        # m, the flesh layer
MESH = 0.008         # m, away from the lips: one tet through the layer
LIP = 0.002          # m, at the lips


def synthetic_mouth(a=0.012, b=0.5 * GAP, h=0.002, n_t=48, front_rings=5, tube_rings=4):
    """A flat skin (z = 0, outward +z) with an elliptic mouth slit (semi-axes a, b) whose walls
    run back into the flesh as a tube THICK deep (the inner lip surface): the slit's upper and
    lower walls face each other GAP apart, its ends are the mouth corners."""
    t = np.linspace(0.0, 2 * np.pi, n_t, endpoint=False)
    p = np.stack([a * np.cos(t), b * np.sin(t)], axis=1)
    nrm = np.stack([b * np.cos(t), a * np.sin(t)], axis=1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    rings = []
    for r in range(tube_rings, 0, -1):                 # the tube, deepest ring first
        rings.append(np.column_stack([p, np.full(n_t, -THICK * r / tube_rings)]))
    for r in range(front_rings + 1):                   # the front, from the slit outward
        grow = h * r * (1.0 + 0.15 * r)
        rings.append(np.column_stack([p + grow * nrm, np.zeros(n_t)]))
    v = np.concatenate(rings)
    quads = []
    for r in range(len(rings) - 1):
        for k in range(n_t):
            k1 = (k + 1) % n_t
            quads.append([r * n_t + k, r * n_t + k1, (r + 1) * n_t + k1, (r + 1) * n_t + k])
    q = np.asarray(quads)
    tris = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    # outward: the front's normals point to +z
    front = tris[(v[tris][:, :, 2] == 0).all(axis=1)][0]
    fn = np.cross(v[front[1]] - v[front[0]], v[front[2]] - v[front[0]])
    if fn[2] < 0:
        tris = tris[:, [0, 2, 1]]
    return v, tris


def test_synthetic_mouth_faces_itself_across_the_slit():
    v, t = synthetic_mouth()
    pairs = facing_pairs(v, t, MESH)
    d = np.linalg.norm(v[pairs[:, 0]] - v[pairs[:, 1]], axis=1)
    assert len(pairs) > 20
    assert d.max() <= MESH and np.count_nonzero(np.abs(d - GAP) < 0.2 * GAP) > 10   # across the slit
    # the two ends of each pair are on opposite walls of the slit
    assert np.all(np.sign(v[pairs[:, 0], 1]) != np.sign(v[pairs[:, 1], 1]))


@pytest.fixture(scope="module")
def meshes():
    v, t = synthetic_mouth()
    joined = build_flesh_mesh(v, t, thickness=THICK, mesh_size=MESH)
    apart = build_flesh_mesh(v, t, thickness=THICK, mesh_size=MESH, lip_mesh_size=LIP)
    return v, t, joined, apart


def _check(mesh, v, t):
    return lip_separation(mesh.points, mesh.tets, v, t, max_gap=MESH, lip_size=LIP, depth=THICK)


def test_without_lip_size_the_closing_joins_the_lips(meshes):
    v, t, joined, _ = meshes
    c = _check(joined, v, t)
    assert c["lip_facing_pairs"] > 20
    assert c["lip_bridging_pairs"] > 0.5 * c["lip_facing_pairs"]   # today's behaviour: the slit is filled


def test_lip_size_keeps_the_lips_apart_and_two_tets_thick(meshes):
    v, t, joined, apart = meshes
    c = _check(apart, v, t)
    assert c["lip_facing_pairs"] > 20
    assert c["lip_bridging_pairs"] == 0
    assert c["lip_thickness_tets_min"] >= 2
    assert _check(joined, v, t)["lip_thickness_tets_min"] < c["lip_thickness_tets_min"]
    assert apart.quality["meets_quality_bars"]
    assert apart.settings["lip_mesh_size_m"] == LIP


def test_with_teeth_only_the_facing_skin_near_them_is_lips(meshes):
    """The teeth given, facing pairs farther than LIP_REACH_M from them (a face's eyes, ears,
    nostrils) are not counted; near them every pair is."""
    from fenics_face.scene.lip_check import LIP_REACH_M

    v, t, _, apart = meshes
    plain = _check(apart, v, t)
    behind = np.column_stack([np.linspace(-0.012, 0.012, 13), np.zeros(13), np.full(13, -0.5 * THICK)])  # "teeth"
    near = lip_separation(apart.points, apart.tets, v, t, max_gap=MESH, lip_size=LIP, depth=THICK, teeth=behind)
    assert near == plain
    far = lip_separation(apart.points, apart.tets, v, t, max_gap=MESH, lip_size=LIP, depth=THICK,
                         teeth=behind + [0.0, 0.0, -10 * LIP_REACH_M])
    assert far["lip_facing_pairs"] == 0 and far["lip_vertices"] == 0


def test_lip_size_larger_than_mesh_size_is_refused():
    v, t = synthetic_mouth()
    with pytest.raises(InputError, match="lip_mesh_size"):
        build_flesh_mesh(v, t, thickness=THICK, mesh_size=MESH, lip_mesh_size=2 * MESH)


def _scene_text(extra: str) -> str:
    return (f'name = "lips"\n[skin]\nfile = "{MESHES / "ict_lips.npz"}"\n[targets]\njawOpen = "jawOpen"\n'
            f"[flesh]\nmesh_size_m = 0.0048\n{extra}\n")


@pytest.mark.parametrize("value, problem", [("-0.001", "must be positive"), ('"fine"', "must be a number"),
                                            ("0.01", "must not exceed mesh_size_m")])
def test_bad_lip_mesh_size_names_file_and_key(tmp_path, value, problem):
    from fenics_face.scene.scene_file import load_scene

    toml = tmp_path / "lips.toml"
    toml.write_text(_scene_text(f"lip_mesh_size_m = {value}"))
    with pytest.raises(InputError) as exc:
        load_scene(toml)
    msg = str(exc.value)
    assert str(toml) in msg and "[flesh] lip_mesh_size_m" in msg and "\n" not in msg
    assert problem in msg


def test_shipped_lips_mesh_loads_with_lips_apart():
    from fenics_face.scene.scene_file import build_scene_mesh, load_scene

    sm = build_scene_mesh(load_scene(MESHES / "ict_lips.toml"))
    assert sm.stored is not None and sm.stored.name == "ict_lips_flesh_4.8mm.npz"
    k = sm.counts
    assert k["lip_facing_pairs"] > 50
    assert k["lip_bridging_pairs"] == 0
    assert k["lip_thickness_tets_min"] >= 2
    assert sm.mesh.quality["meets_quality_bars"]
    assert k["tets"] < 30_000


def test_shipped_face_rig_mesh_keeps_the_lips_apart_and_holds_the_neck():
    """The whole face with the mouth (meshes/ict_face_rig.toml): its stored mesh has the lips
    apart, the quality bars, a mandible, and the neck's skull side held with the cranium."""
    import scipy.spatial

    from fenics_face.scene.scene_file import build_scene_mesh, load_scene

    scene = load_scene(MESHES / "ict_face_rig.toml")
    assert len(scene.targets) == 27                  # the neutral and ICT's 26 face shapes
    sm = build_scene_mesh(scene)
    assert sm.stored is not None and sm.stored.name == "ict_face_lips_flesh_8mm.npz"
    k = sm.counts
    assert k["lip_facing_pairs"] > 300 and k["lip_bridging_pairs"] == 0
    assert k["lip_thickness_tets_median"] >= 2
    assert sm.mesh.quality["meets_quality_bars"]
    c, pts = sm.node_classes, sm.mesh.points
    assert k["mandible_nodes"] == np.count_nonzero(c["mandible"]) > 0
    reach = scipy.spatial.cKDTree(scene.teeth.lower_vertices).query(pts)[0]
    side = sm.mesh.skull_nodes & ((pts - scene.jaw.plane_point_m) @ scene.jaw.plane_normal > 0.5 * scene.jaw.gap_m)
    neck = side & (reach > scene.jaw.soft_reach_m)
    assert neck.any() and c["fixed"][neck].all()


@pytest.mark.parametrize("made, asked", [(0.0024, None), (None, 0.0024), (0.0024, 0.002)])
def test_stored_mesh_with_another_lip_size_is_refused(tmp_path, made, asked):
    import json

    from fenics_face.scene.shipped_mesh import select_stored_mesh

    settings = {"mesh_size_m": 0.0048, "thickness_m": 0.015, "skull": False}
    if made is not None:
        settings["lip_mesh_size_m"] = made
    f = tmp_path / "stored.npz"
    np.savez(f, settings=np.array(json.dumps(settings)))
    with pytest.raises(InputError, match="lip mesh size"):
        select_stored_mesh([f], 0.0048, 0.015, False, "scene: [flesh] meshes", lip_mesh_size=asked)
    assert select_stored_mesh([f], 0.0048, 0.015, False, "w", lip_mesh_size=made) == f
