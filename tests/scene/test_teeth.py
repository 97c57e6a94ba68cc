"""The scene's teeth (fenics_face.scene.teeth) and [contact]: reading the rows and each target's
lower teeth, teeth that cross the rest skin, the ICT lower teeth through the scene path.

References: ICT FaceKit's jawOpen carries the lower teeth by a 25.3 degree rotation, leaving
0.023 cm (tests/data/ict_lower_teeth.npz, test_rigid_fit): the scene's pose of a target
``["jawOpen"]`` is that fit, and a 0.1 mm tolerance refuses it naming the file and target.
A box straddling the skin (vertices inside it), and a thin one the skin's triangles pass
through with no skin vertex inside, are both refused naming [teeth] file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.scene.scene_file import load_scene
from fenics_face.scene.teeth import check_clear_of_skin
from jaw_scenes import box, make_mouth_scene, mouth_arrays
from shell_scenes import user_error

DATA = Path(__file__).resolve().parents[1] / "data"


def test_rows_and_units(tmp_path):
    scene = load_scene(make_mouth_scene(tmp_path))
    a = mouth_arrays()
    t = scene.teeth
    assert np.array_equal(t.upper_vertices, a["upper_teeth_vertices"])
    assert np.array_equal(t.lower_triangles, a["lower_teeth_triangles"]) and t.lower_triangles.dtype == np.int64
    assert t.rigid_tolerance_m == 0.0005 and t.file == tmp_path / "mouth.npz"
    assert set(t.lower_by_target) == set(scene.targets)
    # the same scene in centimetres: every length scaled, the poses' rotations unchanged
    cm = {k: (v * 100.0 if k not in ("triangles", "upper_teeth_triangles", "lower_teeth_triangles") else v)
          for k, v in a.items()}
    sc = load_scene(make_mouth_scene(tmp_path / "cm", arrays=cm, edits=[("file = \"mouth.npz\"\n[targets]",
                                                                         "file = \"mouth.npz\"\nunits = \"cm\"\n"
                                                                         "[targets]")]))
    np.testing.assert_allclose(sc.teeth.lower_vertices, t.lower_vertices, rtol=1e-15, atol=0)
    np.testing.assert_allclose(sc.jaw_poses["Open"].rotation, scene.jaw_poses["Open"].rotation, atol=1e-12)
    np.testing.assert_allclose(sc.jaw_poses["Open"].translation, scene.jaw_poses["Open"].translation, atol=1e-14)


def test_contact_section(tmp_path):
    scene = load_scene(make_mouth_scene(tmp_path))
    c = scene.contact
    assert (c.self_contact, c.teeth, c.dhat_m, c.kappa_scale) == (True, True, 2e-4, 1.0)
    from fenics_face.fem.surface_contact import DEFAULT_DHAT_M, DEFAULT_KAPPA_SCALE

    text = (tmp_path / "scene.toml").read_text()
    start = text.index("[contact]")
    (tmp_path / "scene.toml").write_text(text[:start] + "[contact]\n")
    c = load_scene(tmp_path / "scene.toml").contact
    assert (c.self_contact, c.teeth, c.dhat_m, c.kappa_scale) == (True, True, DEFAULT_DHAT_M, DEFAULT_KAPPA_SCALE)


def test_clear_skin_passes_and_crossings_are_found():
    a = mouth_arrays()
    v, t = a["vertices"], a["triangles"]
    scene = load_scene_free_teeth(a)
    check_clear_of_skin(v, t, scene, "s: [teeth] file")             # the scene's boxes: clear
    inside = scene.__class__(*box((0.0, 0.0, 0.08), (0.01, 0.01, 0.003)), scene.lower_vertices,
                             scene.lower_triangles)
    with pytest.raises(InputError, match=r"^s: \[teeth\] file: the rest skin crosses the upper teeth: \d+ skin "
                                         r"vertices inside them, deepest"):
        check_clear_of_skin(v, t, inside, "s: [teeth] file")
    # a thin plate through the skin between its vertices: no vertex inside, triangles through it
    d = np.linalg.norm(v[:, :2] - [0.004, 0.004], axis=1).min()
    assert d > 0.002
    z = np.sqrt(0.08 ** 2 - 2 * 0.004 ** 2)
    plate = scene.__class__(scene.upper_vertices, scene.upper_triangles,
                            *box((0.004, 0.004, z), (0.0008, 0.0008, 0.0004)))
    with pytest.raises(InputError, match=r"the rest skin crosses the lower teeth: skin triangles at \d+ skin "
                                         r"vertices pass through them"):
        check_clear_of_skin(v, t, plate, "s: [teeth] file")


def load_scene_free_teeth(a):
    from fenics_face.scene.teeth import Teeth

    return Teeth(a["upper_teeth_vertices"], a["upper_teeth_triangles"], a["lower_teeth_vertices"],
                 a["lower_teeth_triangles"])


TEETH_BAD = [
    ({"lower_teeth_vertices": box((0.0, -0.01, 0.08), (0.006, 0.003, 0.003))[0]}, [], "[teeth] file",
     "crosses the lower teeth"),
    ({"lower_teeth_jawOpen": None}, [], "[teeth] file (lower teeth of target Open)", "lower_teeth_jawOpen"),
    ({"lower_teeth_neutral": None}, [], "[teeth] file (lower teeth of target Bump)", "lower_teeth_neutral"),
    ({"upper_teeth_triangles": None}, [], "[teeth] file", "upper_teeth_triangles"),
    ({"lower_teeth_jawOpen": np.zeros((5, 3))}, [], "[teeth] file (lower teeth of target Open)", "shape"),
    ({}, [("rigid_tolerance_m = 0.0005", "rigid_tolerance_m = -1")], "[teeth] rigid_tolerance_m", "positive"),
    ({}, [("[teeth]\nfile = \"mouth.npz\"", "[teeth]\nfile = \"none.npz\"")], "[teeth] file", "not found"),
    ({}, [("[teeth]\nfile = \"mouth.npz\"\n", "[teeth]\n")], "[teeth] file", "missing"),
    ({}, [("dhat_m = 0.0002", "dhat_m = 0")], "[contact] dhat_m", "positive"),
    ({}, [("kappa_scale = 1.0", "kappa_scale = -2")], "[contact] kappa_scale", "positive"),
    ({}, [("self = true", "self = 1")], "[contact] self", "true or false"),
    ({}, [("self = true", "self = false"), ("teeth = true", "teeth = false")], "[contact] self", "both false"),
    ({}, [("[teeth]\nfile = \"mouth.npz\"\nrigid_tolerance_m = 0.0005\n", ""),
          ("pose = \"teeth\"", "pose = \"fitted\"")],
     "[contact] teeth", "no [teeth]"),
]


@pytest.mark.parametrize("arrays, edits, key, words", TEETH_BAD, ids=[f"{b[2]}-{b[3]}" for b in TEETH_BAD])
def test_bad_teeth_input_is_one_line_exit_2(tmp_path, capsys, arrays, edits, key, words):
    toml = make_mouth_scene(tmp_path / "scene", edits=edits, arrays=arrays)
    out = tmp_path / "out"
    user_error(capsys, ["mesh", toml, "--out", out], out, toml, key, words)
    assert not out.exists()


def test_ict_lower_teeth_through_the_scene(tmp_path):
    ict = np.load(DATA / "ict_lower_teeth.npz")
    a = mouth_arrays()
    a.update(lower_teeth_vertices=ict["rest"], lower_teeth_triangles=ict["triangles"],
             lower_teeth_neutral=ict["rest"], lower_teeth_bump=ict["rest"], lower_teeth_jawOpen=ict["jaw_open"])
    a.pop("lower_teeth_jawLeft")
    shift = np.array([0.3, 0.0, 0.0])                    # the shell's skin away from ICT's teeth
    for k in ("vertices", "neutral", "bump", "jawOpen", "jawLeft"):
        a[k] = a[k] + shift
    toml = make_mouth_scene(tmp_path, arrays=a)
    pose = load_scene(toml).jaw_poses["Open"]
    angle = np.degrees(np.arccos(0.5 * (np.trace(pose.rotation) - 1.0)))
    assert abs(angle - 25.3) < 0.05
    assert 0.0225e-2 < pose.teeth_residual_m < 0.0235e-2                 # 0.023 cm, as test_rigid_fit
    toml = make_mouth_scene(tmp_path / "tight", arrays=a,
                            edits=[("rigid_tolerance_m = 0.0005", "rigid_tolerance_m = 0.0001")])
    with pytest.raises(InputError, match=r"scene.toml: \[targets\] Open: lower teeth: does not move rigidly"):
        load_scene(toml)


def test_obj_skin_refuses_a_list(tmp_path):
    from fenics_face.scene.obj_io import write_obj

    a = mouth_arrays()
    write_obj(tmp_path / "neutral.obj", a["vertices"], a["triangles"])
    (tmp_path / "scene.toml").write_text("name = \"o\"\n[skin]\nobj = \"neutral.obj\"\n[targets]\nB = [\"bump\"]\n")
    with pytest.raises(InputError, match=r"scene.toml: \[targets\] B: a list of source shapes needs \[skin\] file"):
        load_scene(tmp_path / "scene.toml")


def test_rest_contact_checks(tmp_path, capsys):
    """The ICT neutral's mouth patch passes through itself (its lips overlap by 0.14 mm,
    issue 21); the shell's rest is 8 mm from the teeth and has edges of 8 mm, so a dhat of 1 cm
    finds pairs closer than it, skin-skin (self) and skin-teeth (self = false)."""
    from fenics_face.scene.contact_spec import Contact, check_rest

    ict = np.load(Path(__file__).resolve().parents[2] / "meshes" / "ict_mouth.npz")
    with pytest.raises(InputError, match=r"^ict: \[contact\] self: the rest skin passes through itself"):
        check_rest(Contact(True, False, 2e-4, 1.0), ict["vertices"], ict["triangles"], None,
                   lambda key: f"ict: [contact] {key}")
    out = tmp_path / "out"
    toml = make_mouth_scene(tmp_path / "a", edits=[("dhat_m = 0.0002", "dhat_m = 0.01")])
    user_error(capsys, ["mesh", toml, "--out", out], out, toml, "[contact] dhat_m", "pairs of the rest skin are closer")
    toml = make_mouth_scene(tmp_path / "b", edits=[("dhat_m = 0.0002", "dhat_m = 0.01"),
                                                    ("self = true", "self = false")])
    user_error(capsys, ["mesh", toml, "--out", out], out, toml, "[contact] dhat_m", "skin-teeth pairs are closer")
    toml = make_mouth_scene(tmp_path / "c", edits=[("dhat_m = 0.0002", "dhat_m = 0.002")])
    assert load_scene(toml).contact.dhat_m == 0.002
