"""The jaw in the scene (fenics_face.scene.jaw, scene_file): [targets] sums of source shapes,
each target's jaw pose from its lower teeth, the mandible node class, and bad [jaw] input.

References: a target listed as source shapes is neutral + sum(S - neutral) to round-off; the
poses of teeth moved by a known rotation about a hinge are recovered to round-off (1e-12);
the plane y = 0 (normal -y) takes the skull-side nodes with y < 0 as the mandible and leaves
the others fixed; a plane that takes none or all of them is a one-line error, exit 2.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.scene.flesh_mesh import classify_nodes
from fenics_face.scene.jaw import JawPose
from fenics_face.scene.scene_file import build_scene_mesh, load_scene
from jaw_scenes import make_mouth_scene, motion, mouth_arrays
from shell_scenes import user_error


def test_list_targets_are_sums_of_source_shapes(tmp_path):
    scene = load_scene(make_mouth_scene(tmp_path, edits=[("Bump = [\"bump\"]", "Bump = \"bump\"")]))
    a = mouth_arrays()
    n = a["neutral"]
    assert np.array_equal(scene.targets["Bump"], a["bump"])            # a plain string: the array itself
    np.testing.assert_allclose(scene.targets["Open"], n + (a["jawOpen"] - n), rtol=0, atol=1e-16)
    np.testing.assert_allclose(scene.targets["OpenBump"], a["jawOpen"] + a["bump"] - n, rtol=0, atol=1e-16)
    assert np.abs(scene.targets["OpenBump"] - scene.targets["Open"]).max() > 1e-3   # the bump is in it
    lower = scene.teeth.lower_by_target
    np.testing.assert_allclose(lower["OpenBump"], a["lower_teeth_jawOpen"], rtol=0, atol=1e-16)
    np.testing.assert_array_equal(lower["Bump"], a["lower_teeth_bump"])


def test_a_subset_of_the_targets_keeps_their_poses_and_teeth(tmp_path):
    from fenics_face.scene.scene_file import with_targets

    scene = load_scene(make_mouth_scene(tmp_path))
    some = with_targets(scene, ["OpenBump", "Bump"])
    assert list(some.targets) == ["Bump", "OpenBump"]
    assert set(some.jaw_poses) == set(some.teeth.lower_by_target) == {"Bump", "OpenBump"}
    assert some.jaw_poses["OpenBump"] is scene.jaw_poses["OpenBump"]
    assert set(scene.jaw_poses) == set(scene.targets)               # the scene itself is unchanged


def test_poses_recover_the_known_rotation(tmp_path):
    scene = load_scene(make_mouth_scene(tmp_path, edits=[("OpenBump = [\"jawOpen\", \"bump\"]",
                                                          "OpenBump = [\"jawOpen\", \"bump\"]\nLeft = [\"jawLeft\"]")]))
    assert set(scene.jaw_poses) == set(scene.targets)
    for name, shape in (("Open", "jawOpen"), ("OpenBump", "jawOpen"), ("Left", "jawLeft")):
        R, t = motion(shape)
        pose = scene.jaw_poses[name]
        np.testing.assert_allclose(pose.rotation, R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pose.translation, t, rtol=0, atol=1e-12)
        assert pose.teeth_residual_m < 1e-12
        np.testing.assert_allclose(pose.apply(scene.teeth.lower_vertices), scene.teeth.lower_by_target[name],
                                   rtol=0, atol=1e-12)
    np.testing.assert_allclose(scene.jaw_poses["Bump"].rotation, np.eye(3), rtol=0, atol=1e-12)
    assert np.abs(scene.jaw_poses["Bump"].translation).max() < 1e-12


def test_fitted_poses_start_at_rest(tmp_path):
    scene = load_scene(make_mouth_scene(tmp_path, edits=[("pose = \"teeth\"", "pose = \"fitted\"")]))
    for pose in scene.jaw_poses.values():
        assert isinstance(pose, JawPose) and pose.teeth_residual_m is None
        assert np.array_equal(pose.rotation, np.eye(3)) and np.array_equal(pose.translation, np.zeros(3))


def test_scene_without_the_sections_has_none(tmp_path):
    text = make_mouth_scene(tmp_path).read_text()
    (tmp_path / "scene.toml").write_text(text[:text.index("[teeth]")])
    scene = load_scene(tmp_path / "scene.toml")
    assert scene.teeth is scene.jaw is scene.jaw_poses is scene.contact is None
    sm = build_scene_mesh(scene)
    assert "mandible" not in sm.node_classes and "mandible_nodes" not in sm.counts


def test_mandible_nodes_split_the_skull_side(tmp_path):
    scene = load_scene(make_mouth_scene(tmp_path))
    sm = build_scene_mesh(scene)
    cls = sm.node_classes
    skull = classify_nodes(sm.mesh)["fixed"]            # the skull-side nodes, as without [jaw]
    pts = sm.mesh.points
    assert np.array_equal(cls["mandible"], skull & (pts[:, 1] < 0))
    assert np.array_equal(cls["fixed"], skull & ~(pts[:, 1] < 0))
    assert not (cls["fixed"] & cls["mandible"]).any()
    assert sm.counts["mandible_nodes"] == np.count_nonzero(cls["mandible"]) > 0
    assert np.count_nonzero(cls["fixed"]) > 0
    total = sum(np.count_nonzero(cls[k]) for k in ("fixed", "mandible", "control_candidates", "free"))
    assert total == len(pts)


def test_a_gap_frees_the_skull_side_nodes_between_the_jaws(tmp_path):
    """[jaw] gap_m: skull-side nodes closer than gap_m / 2 to the plane (y = 0) are neither
    cranium nor mandible but free flesh; the others split as without a gap."""
    gap = 0.01
    scene = load_scene(make_mouth_scene(tmp_path, edits=[("pose = \"teeth\"", f"pose = \"teeth\"\ngap_m = {gap}")]))
    assert scene.jaw.gap_m == gap
    sm = build_scene_mesh(scene)
    cls, pts = sm.node_classes, sm.mesh.points
    skull = classify_nodes(sm.mesh)["fixed"]
    band = skull & (np.abs(pts[:, 1]) <= gap / 2)
    assert band.any() and (skull & ~band).any()
    assert np.array_equal(cls["mandible"], skull & (pts[:, 1] < -gap / 2))
    assert np.array_equal(cls["fixed"], skull & (pts[:, 1] > gap / 2))
    assert not (band & (cls["fixed"] | cls["mandible"] | cls["control_candidates"])).any() and cls["free"][band].all()
    total = sum(np.count_nonzero(cls[k]) for k in ("fixed", "mandible", "control_candidates", "free"))
    assert total == len(pts)


def test_a_bone_reach_frees_the_mandible_side_far_from_the_lower_teeth(tmp_path):
    """[jaw] bone_reach_m: a mandible-side skull node farther than it from every rest lower
    teeth vertex is free (not bone); the nearer ones stay the mandible, the cranium is as
    without it."""
    import scipy.spatial

    plain = build_scene_mesh(load_scene(make_mouth_scene(tmp_path / "plain")))
    scene = load_scene(make_mouth_scene(tmp_path / "reach", edits=[("pose = \"teeth\"",
                                                                    "pose = \"teeth\"\nbone_reach_m = 0.03")]))
    assert scene.jaw.bone_reach_m == 0.03
    sm = build_scene_mesh(scene)
    near = scipy.spatial.cKDTree(scene.teeth.lower_vertices).query(sm.mesh.points)[0] <= 0.03
    was = plain.node_classes["mandible"]
    assert (was & near).any() and (was & ~near).any()           # the reach splits the mandible
    assert np.array_equal(sm.node_classes["mandible"], was & near)
    assert np.array_equal(sm.node_classes["fixed"], plain.node_classes["fixed"])
    assert sm.node_classes["free"][was & ~near].all()


def test_a_soft_reach_holds_the_mandible_side_beyond_it_with_the_cranium(tmp_path):
    """[jaw] soft_reach_m: mandible-side skull nodes farther than it from every rest lower teeth
    vertex (a whole face's neck) are held fixed with the cranium; those between bone_reach_m
    and it stay free; the mandible is as with bone_reach_m alone."""
    import scipy.spatial

    def classes(name, extra):
        scene = load_scene(make_mouth_scene(tmp_path / name, edits=[("pose = \"teeth\"",
                                                                     "pose = \"teeth\"\n" + extra)]))
        sm = build_scene_mesh(scene)
        return scene, sm, sm.node_classes

    _, _, plain = classes("reach", "bone_reach_m = 0.02")
    scene, sm, held = classes("soft", "bone_reach_m = 0.02\nsoft_reach_m = 0.03")
    assert scene.jaw.soft_reach_m == 0.03
    reach = scipy.spatial.cKDTree(scene.teeth.lower_vertices).query(sm.mesh.points)[0]
    freed = plain["free"] & ~held["free"]
    assert freed.any() and (reach[freed] > 0.03).all()                # the far free nodes now held
    assert np.array_equal(held["fixed"], plain["fixed"] | freed)
    assert np.array_equal(held["mandible"], plain["mandible"])
    between = plain["free"] & (reach > 0.02) & (reach <= 0.03) & sm.mesh.skull_nodes
    assert between.any() and held["free"][between].all()              # the floor of the mouth stays free


def test_mesh_command_prints_and_writes_the_mandible(tmp_path, capsys):
    from fenics_face.cli import main

    toml = make_mouth_scene(tmp_path / "scene")
    assert main(["mesh", str(toml), "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    info = json.loads((tmp_path / "out" / "mesh.json").read_text())
    k = info["counts"]["mandible_nodes"]
    assert k > 0 and info["node_classes"]["mandible"] == k
    assert f"mandible: {k} nodes" in printed
    import meshio

    m = meshio.read(tmp_path / "out" / "mesh.xdmf")
    assert int(m.point_data["mandible"].sum()) == k


# ----------------------------------------------------------------------------- bad input: one line, exit 2

BAD = [
    # (edits, npz arrays, the section and key named, words of the problem)
    ([("plane_point_m = [0.0, 0.0, 0.0]", "plane_point_m = [0.0, -0.5, 0.0]")], {}, "[jaw] mandible", "selects none"),
    ([("plane_point_m = [0.0, 0.0, 0.0]", "plane_point_m = [0.0, 0.5, 0.0]")], {}, "[jaw] mandible", "selects all"),
    ([("plane_normal = [0.0, -1.0, 0.0]", "plane_normal = [0, 0, 0]")], {}, "[jaw] plane_normal", "zero"),
    ([("plane_normal = [0.0, -1.0, 0.0]", "plane_normal = [0, 1]")], {}, "[jaw] plane_normal", "three"),
    ([("plane_point_m = [0.0, 0.0, 0.0]\n", "")], {}, "[jaw] plane_point_m", "missing"),
    ([("mandible = \"plane\"", "mandible = \"sphere\"")], {}, "[jaw] mandible", "unknown rule"),
    ([("pose = \"teeth\"", "pose = \"guessed\"")], {}, "[jaw] pose", "unknown pose"),
    ([("pose = \"teeth\"", "pose = \"teeth\"\nhinge = 1")], {}, "[jaw] hinge", "unknown key"),
    ([("pose = \"teeth\"", "pose = \"teeth\"\ngap_m = -0.01")], {}, "[jaw] gap_m", "length >= 0"),
    ([("pose = \"teeth\"", "pose = \"teeth\"\nbone_reach_m = 0")], {}, "[jaw] bone_reach_m", "length > 0"),
    ([("pose = \"teeth\"", "pose = \"teeth\"\nsoft_reach_m = 0.05")], {}, "[jaw] soft_reach_m", "needs bone_reach_m"),
    ([("pose = \"teeth\"", "pose = \"teeth\"\nbone_reach_m = 0.03\nsoft_reach_m = 0.02")], {}, "[jaw] soft_reach_m",
     "larger than bone_reach_m"),
    ([("[teeth]\nfile = \"mouth.npz\"\nrigid_tolerance_m = 0.0005\n", ""), ("teeth = true\n", "")], {},
     "[jaw] pose", "needs a [teeth]"),
    ([("Open = [\"jawOpen\"]", "Open = [\"jawOpen\", \"missing\"]")], {}, "[targets] Open", "no array 'missing'"),
    ([("Open = [\"jawOpen\"]", "Open = []")], {}, "[targets] Open", "non-empty list"),
    ([("Open = [\"jawOpen\"]", "Open = [\"jawOpen\", \"jawOpen\"]")], {}, "[targets] Open", "more than once"),
    ([], {"neutral": None}, "[targets] Bump", "no array 'neutral'"),
]


@pytest.mark.parametrize("edits, arrays, key, words", BAD, ids=[f"{b[2]}-{b[3]}" for b in BAD])
def test_bad_jaw_input_is_one_line_exit_2(tmp_path, capsys, edits, arrays, key, words):
    toml = make_mouth_scene(tmp_path / "scene", edits=edits, arrays=arrays)
    out = tmp_path / "out"
    line = user_error(capsys, ["mesh", toml, "--out", out], out, toml, key, words)
    assert not out.exists(), line


def test_non_rigid_teeth_name_the_target(tmp_path, capsys):
    a = mouth_arrays()
    moved = a["lower_teeth_jawOpen"].copy()
    moved[0] += [0.0, 0.0, 0.002]                        # one teeth vertex sculpted 2 mm off
    toml = make_mouth_scene(tmp_path / "scene", arrays={"lower_teeth_jawOpen": moved})
    out = tmp_path / "out"
    for command in ("mesh", "optimize"):
        user_error(capsys, [command, toml, "--out", out], out, toml, "[targets] Open: lower teeth",
                   "does not move rigidly")
    # a looser tolerance accepts it and reports the residual
    toml = make_mouth_scene(tmp_path / "loose", arrays={"lower_teeth_jawOpen": moved},
                            edits=[("rigid_tolerance_m = 0.0005", "rigid_tolerance_m = 0.003")])
    residual = load_scene(toml).jaw_poses["Open"].teeth_residual_m
    assert 0.001 < residual < 0.002


def test_load_errors_name_file_section_key(tmp_path):
    toml = make_mouth_scene(tmp_path, edits=[("Bump = [\"bump\"]", "Bump = 3")])
    with pytest.raises(InputError, match=r"scene.toml: \[targets\] Bump: must be a string"):
        load_scene(toml)


def test_scene_from_arrays_takes_teeth_jaw_contact():
    from fenics_face.scene.contact_spec import Contact
    from fenics_face.scene.jaw import Jaw
    from fenics_face.scene.scene_file import scene_from_arrays
    from fenics_face.scene.teeth import Teeth

    a = mouth_arrays()
    teeth = Teeth(a["upper_teeth_vertices"], a["upper_teeth_triangles"], a["lower_teeth_vertices"],
                  a["lower_teeth_triangles"], {"Open": a["lower_teeth_jawOpen"]})
    jaw = Jaw("plane", np.zeros(3), np.array([0.0, -1.0, 0.0]), "teeth")
    scene = scene_from_arrays("arrays", a["vertices"], a["triangles"], {"Open": a["jawOpen"]}, teeth=teeth, jaw=jaw,
                              contact=Contact(True, True, 2e-4, 1.0), thickness=0.01, mesh_size=0.01,
                              skin_tolerance=0.005)
    R, t = motion("jawOpen")
    np.testing.assert_allclose(scene.jaw_poses["Open"].rotation, R, rtol=0, atol=1e-12)
    far = Jaw("plane", np.array([0.0, -0.5, 0.0]), np.array([0.0, -1.0, 0.0]), "teeth")
    scene = scene_from_arrays("arrays", a["vertices"], a["triangles"], {"Open": a["jawOpen"]}, teeth=teeth, jaw=far,
                              thickness=0.01, mesh_size=0.01, skin_tolerance=0.005)
    with pytest.raises(InputError, match=r"^arrays: \[jaw\] mandible: the plane .* selects none of the \d+ skull-side"):
        build_scene_mesh(scene)
    with pytest.raises(InputError, match=r"^arrays: \[targets\] Open: pose = \"teeth\" needs this target's"):
        scene_from_arrays("arrays", a["vertices"], a["triangles"], {"Open": a["jawOpen"]}, jaw=jaw)
