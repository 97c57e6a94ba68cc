"""Scene TOML validation and scene meshing (the ICT patch at Table-1 size)."""
import time
from pathlib import Path

import numpy as np
import pytest

from fenics_face.cli import main as cli_main
from fenics_face.errors import InputError
from fenics_face.scene.analytic_scene import analytic_target, shell_patch
from fenics_face.scene.obj_io import write_obj
from fenics_face.scene.scene_file import build_scene_mesh, load_scene, scene_from_arrays

MESHES = Path(__file__).resolve().parents[2] / "meshes"
ICT_TOML = MESHES / "ict_mouth.toml"
TABLE1 = {"surface_vertices": 3288, "nodes": 3591, "tets": 12762, "optimized_tets": 6455, "size_cm": 13.0}

SHELL_TOML = """name = "shell"
[skin]
file = "shell.npz"
[targets]
Bump = "bump"
[flesh]
thickness_m = 0.01
mesh_size_m = 0.01
[nodes]
optimized_distance_m = 0.01
[material]
youngs_modulus_pa = 60000
poisson_ratio = 0.4
"""


@pytest.fixture
def shell_dir(tmp_path):
    v, t = shell_patch()
    np.savez(tmp_path / "shell.npz", vertices=v, triangles=t, bump=analytic_target(v))
    (tmp_path / "scene.toml").write_text(SHELL_TOML)
    return tmp_path


def edit(d, old, new):
    p = d / "scene.toml"
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new))
    return p


def scene_error(path):
    with pytest.raises(InputError) as ei:
        load_scene(path)
    return str(ei.value)


# ----------------------------------------------------------------------------- the ICT scene


@pytest.fixture(scope="module")
def ict():
    t0 = time.perf_counter()
    scene = load_scene(ICT_TOML)
    sm = build_scene_mesh(scene)
    return scene, sm, time.perf_counter() - t0


def test_ict_scene_loads_in_metres(ict):
    scene, _, _ = ict
    assert scene.name == "ict_mouth"
    assert set(scene.targets) == {"Smile", "Frown"}
    size = np.ptp(scene.skin_vertices, axis=0).max()
    assert 0.11 < size < 0.14  # metres, not centimetres
    smile = np.linalg.norm(scene.targets["Smile"] - scene.skin_vertices, axis=1).max()
    assert smile == pytest.approx(0.0158, abs=5e-4)  # SOURCE.md: max smile move 1.58 cm
    assert scene.youngs_modulus == 60000.0 and scene.poisson_ratio == 0.4
    # [optimization]: the sound formulation (the default) with the paper's control-node counts
    f = scene.formulation
    assert f.preset == "sound" and f.differences() == {"max_control_nodes": 130,
                                                       "max_control_nodes_by_target": (("Frown", 53),)}
    assert f.search.budget("Smile") == 130 and f.search.budget("Frown") == 53   # the paper's counts
    assert scene.laplacian_weight == 15.0


#: what each shipped scene's [optimization] said before the formulation had a name: the
#: sound preset must be exactly this (the Table 1 digits depend on every value and type)
SHIPPED_BEFORE = dict(
    force_threshold_n=0.01, max_control_nodes=130, control_mode="displacement", control_load="kernel",
    control_radius_m=0.01, reaction_weight=0.1, search_batch=1, search_ridge=1e-3, joint_fit=True, gamma_f=1e-3,
    gamma_m=1e-5, gamma_decay=0.3, outer_iterations=10, material_iterations=10,
    material_parameterization="soft_tissue", material_bound=10.0, poisson_min=0.3, poisson_max=0.49,
    material_step_limit=1.0, barrier_weight=1.0, stable_only=True, max_control_nodes_by_target=(("Frown", 53),),
    # and the defaults they left alone
    control_search="greedy", search_normalized=True, sparsity=0.02, sparsity_rounds=6, force_iterations=8,
    optimize_materials=True, balance_targets=False, min_relative_progress=1e-3, patience=1, barrier_j_active=0.5,
    barrier_j_floor=0.3, barrier_stretch_active=2.0, barrier_stretch_limit=3.0, control_step_limit=None,
    min_volume_ratio=None, trial_load_steps=False)


@pytest.mark.parametrize("name", ["ict_mouth", "ict_face", "ict_mouth_skull"])
def test_shipped_scenes_are_the_sound_formulation_in_a_few_keys(name):
    import tomllib

    with open(MESHES / f"{name}.toml", "rb") as fh:
        table = tomllib.load(fh)["optimization"]
    assert len(table) <= 6, sorted(table)
    flat = load_scene(MESHES / f"{name}.toml", stored_meshes=False).formulation.flat()
    assert flat == SHIPPED_BEFORE
    assert all(type(flat[k]) is type(v) for k, v in SHIPPED_BEFORE.items()), \
        {k: type(flat[k]) for k in SHIPPED_BEFORE}


TABLE1_KEYS = ("surface_vertices", "nodes", "tets", "size_cm")   # the bars: 10 % on these four


def test_ict_uses_its_stored_mesh_within_table1(ict):
    scene, sm, seconds = ict
    assert sm.stored == MESHES / "ict_mouth_flesh_4.8mm.npz"
    for key in TABLE1_KEYS:
        assert abs(sm.counts[key] - TABLE1[key]) <= 0.10 * TABLE1[key], (key, sm.counts[key], TABLE1[key])
    assert seconds < 10       # loading, not meshing


def test_ict_quality_and_skin_embedding(ict):
    scene, sm, _ = ict
    q = sm.mesh.quality
    assert q["num_inverted"] == 0 and q["min_volume_m3"] > 0
    assert q["min_dihedral_deg"] >= 5.0 and q["min_radius_ratio"] >= 0.1 and q["meets_quality_bars"]
    assert sm.skin_outside_m.max() <= scene.skin_tolerance
    c = sm.node_classes
    assert np.array_equal(c["fixed"], sm.mesh.skull_nodes)
    assert np.all(c["fixed"].astype(int) + c["control_candidates"] + c["free"] == 1)


def test_regenerated_ict_mesh_is_within_table1_and_the_quality_bars(ict):
    """The stored mesh can be made again (on another machine gmsh's nodes differ a little, so
    the bars, not the arrays, are what must hold)."""
    scene, _, _ = ict
    sm = build_scene_mesh(scene, remesh=True)
    assert sm.stored is None
    for key in TABLE1_KEYS:
        assert abs(sm.counts[key] - TABLE1[key]) <= 0.10 * TABLE1[key], (key, sm.counts[key], TABLE1[key])
    assert sm.mesh.quality["meets_quality_bars"]
    assert sm.skin_outside_m.max() <= scene.skin_tolerance


@pytest.mark.parametrize("toml, size_m", [("ict_mouth.toml", 0.008), ("ict_face.toml", 0.008),
                                          ("ict_mouth_skull.toml", 0.008), ("ict_face_rig.toml", 0.008)])
def test_every_shipped_scene_has_a_stored_mesh_of_the_quality_bars(toml, size_m):
    import dataclasses

    scene = load_scene(MESHES / toml)
    sm = build_scene_mesh(dataclasses.replace(scene, mesh_size=size_m,
                                              skin_tolerance=max(scene.skin_tolerance, 0.5 * size_m)))
    assert sm.stored is not None and sm.stored.parent == MESHES
    assert sm.mesh.quality["meets_quality_bars"]
    assert sm.mesh.skull_nodes.any() and sm.mesh.skin_side_nodes.any()


# ----------------------------------------------------------------------------- the shell scene


def test_shell_scene_builds(shell_dir):
    scene = load_scene(shell_dir / "scene.toml")
    assert scene.mesh_size == 0.01 and scene.moving_threshold == 1e-4  # default
    sm = build_scene_mesh(scene)
    assert sm.counts["surface_vertices"] == 469
    assert 0 < sm.counts["optimized_tets"] < sm.counts["tets"]
    assert sm.counts["size_cm"] == pytest.approx(100 * 2 * 0.08 * np.sin(np.radians(35)), abs=0.1)


def test_scene_from_arrays():
    v, t = shell_patch()
    s = scene_from_arrays("shell", v, t, {"Bump": analytic_target(v)}, thickness=0.01, mesh_size=0.01)
    assert build_scene_mesh(s).counts["tets"] > 100


def test_obj_scene_in_centimetres(tmp_path):
    v, t = shell_patch()
    write_obj(tmp_path / "neutral.obj", v * 100, t)
    write_obj(tmp_path / "bump.obj", analytic_target(v) * 100, t)
    (tmp_path / "scene.toml").write_text(
        'name = "obj"\n[skin]\nobj = "neutral.obj"\nunits = "cm"\n[targets]\nBump = "bump.obj"\n')
    s = load_scene(tmp_path / "scene.toml")
    np.testing.assert_allclose(s.skin_vertices, v, atol=1e-15)
    np.testing.assert_allclose(s.targets["Bump"], analytic_target(v), atol=1e-15)


def test_skin_outside_the_tets_is_reported(shell_dir):
    p = edit(shell_dir, "optimized_distance_m = 0.01", "optimized_distance_m = 0.01\nskin_tolerance_m = 1e-9")
    with pytest.raises(InputError) as ei:
        build_scene_mesh(load_scene(p))
    assert "[nodes] skin_tolerance_m" in ei.value.source and "mm" in ei.value.problem


def test_skull_surface_in_a_scene(shell_dir):
    """[flesh] skull: an OBJ in the [skin] units (here cm), normals towards the skin."""
    kv, kt = shell_patch(radius=0.07, half_angle_deg=45.0, n=10)
    write_obj(shell_dir / "skull.obj", kv * 100.0, kt)
    p = edit(shell_dir, 'file = "shell.npz"', 'file = "shell.npz"\nunits = "m"')
    text = p.read_text().replace("units = \"m\"", "units = \"m\"")
    p.write_text(text.replace("mesh_size_m = 0.01", 'mesh_size_m = 0.01\nskull = "skull.obj"'))
    with pytest.raises(InputError, match="scene.toml: \\[flesh\\] skull"):
        build_scene_mesh(load_scene(p))           # a skull 100x too large (cm read as m) lies outside
    (shell_dir / "skull.obj").unlink()
    write_obj(shell_dir / "skull.obj", kv, kt)
    scene = load_scene(p)
    assert scene.skull == shell_dir / "skull.obj"
    np.testing.assert_allclose(scene.skull_surface[0], kv, atol=1e-12)
    sm = build_scene_mesh(scene)
    assert sm.mesh.settings["skull"] and sm.mesh.quality["meets_quality_bars"]
    r = np.linalg.norm(sm.mesh.points[sm.mesh.skull_nodes], axis=1)
    assert np.all(r <= 0.07 + 1e-9)     # on the skull cap (its triangles lie inside the sphere)


def _stored(shell_dir, tmp_path):
    """The shell scene meshed by `fenics-face mesh`; its flesh.npz copied next to the scene and listed."""
    import shutil

    assert cli_main(["mesh", str(shell_dir / "scene.toml"), "--out", str(tmp_path / "m")]) == 0
    shutil.copy(tmp_path / "m" / "flesh.npz", shell_dir / "flesh.npz")
    return edit(shell_dir, "mesh_size_m = 0.01", 'mesh_size_m = 0.01\nmeshes = ["flesh.npz"]')


def test_stored_mesh_is_used_and_equals_the_one_written(shell_dir, tmp_path):
    p = _stored(shell_dir, tmp_path)
    fresh = build_scene_mesh(load_scene(p), remesh=True)
    sm = build_scene_mesh(load_scene(p))
    assert sm.stored == shell_dir / "flesh.npz"
    np.testing.assert_array_equal(sm.mesh.tets, fresh.mesh.tets)
    np.testing.assert_array_equal(sm.mesh.points, fresh.mesh.points)
    np.testing.assert_array_equal(sm.mesh.skull_nodes, fresh.mesh.skull_nodes)
    assert sm.counts == fresh.counts
    # another mesh size: no stored mesh for it, so the scene is meshed
    import dataclasses

    other = build_scene_mesh(dataclasses.replace(load_scene(p), mesh_size=0.012, skin_tolerance=0.004))
    assert other.stored is None and len(other.mesh.tets) < len(sm.mesh.tets)


def _corrupt(path, **changes):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(path, **arrays)
    return arrays


@pytest.mark.parametrize("change, problem", [
    ("nan", "points are NaN or infinite"),
    ("inverted", "zero or negative volume"),
    ("mask", "skull_nodes must be a boolean array of length"),
    ("index", "tets index nodes outside"),
    ("missing", "not a stored flesh mesh: no array 'tets'"),
    ("no_skull_nodes", "no node is marked as a skull node"),
])
def test_stored_mesh_is_validated(shell_dir, tmp_path, change, problem):
    p = _stored(shell_dir, tmp_path)
    f = shell_dir / "flesh.npz"
    with np.load(f) as z:
        pts, tets, skull = z["points"].copy(), z["tets"].copy(), z["skull_nodes"].copy()
    if change == "nan":
        pts[3, 1] = np.nan
        _corrupt(f, points=pts)
    elif change == "inverted":
        tets[5] = tets[5][[0, 2, 1, 3]]
        _corrupt(f, tets=tets)
    elif change == "mask":
        _corrupt(f, skull_nodes=skull[:-1])
    elif change == "index":
        tets[0, 0] = len(pts)
        _corrupt(f, tets=tets)
    elif change == "no_skull_nodes":
        _corrupt(f, skull_nodes=np.zeros_like(skull))
    else:
        with np.load(f) as z:
            arrays = {k: z[k] for k in z.files if k != "tets"}
        np.savez(f, **arrays)
    with pytest.raises(InputError) as ei:
        build_scene_mesh(load_scene(p))
    assert ei.value.source == str(f) and problem in ei.value.problem


def test_stored_mesh_of_another_skin_or_thickness(shell_dir, tmp_path):
    p = _stored(shell_dir, tmp_path)
    with np.load(shell_dir / "shell.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["vertices"] = arrays["vertices"].copy()
    arrays["vertices"][0, 2] += 1e-4                     # the skin was edited after meshing
    np.savez(shell_dir / "shell.npz", **arrays)
    with pytest.raises(InputError) as ei:
        build_scene_mesh(load_scene(p))
    assert ei.value.source == str(shell_dir / "flesh.npz") and "another skin" in ei.value.problem
    arrays["vertices"][0, 2] -= 1e-4
    np.savez(shell_dir / "shell.npz", **arrays)
    edit(shell_dir, "thickness_m = 0.01", "thickness_m = 0.012")
    with pytest.raises(InputError) as ei:
        build_scene_mesh(load_scene(p))
    assert "[flesh] meshes" in ei.value.source and "thickness 10.00 mm" in ei.value.problem


@pytest.mark.parametrize("old, new, where, problem", [
    ('name = "shell"', 'name = "shell"\ncolour = "red"', "scene.toml: colour", "unknown key"),
    ("thickness_m = 0.01", "thickness_m = 0.01\nthicknes_m = 0.02", "[flesh] thicknes_m", "unknown key"),
    ("thickness_m = 0.01", 'thickness_m = "thick"', "[flesh] thickness_m", "must be a number"),
    ("thickness_m = 0.01", "thickness_m = true", "[flesh] thickness_m", "must be a number"),
    ("thickness_m = 0.01", "thickness_m = -0.01", "[flesh] thickness_m", "must be positive"),
    ("thickness_m = 0.01", "thickness_m = 0", "[flesh] thickness_m", "must be positive"),
    ("mesh_size_m = 0.01", "mesh_size_m = 0.0", "[flesh] mesh_size_m", "must be positive"),
    ("mesh_size_m = 0.01", "mesh_size_m = 0.01\ndegree = 3", "[flesh] degree", "must be 1 (P1"),
    ("mesh_size_m = 0.01", "mesh_size_m = 0.01\ndegree = 0", "[flesh] degree", "or 2 (P2"),
    ("mesh_size_m = 0.01", "mesh_size_m = 0.01\ndegree = 2.0", "[flesh] degree", "must be an integer"),
    ("mesh_size_m = 0.01", 'mesh_size_m = 0.01\ndegree = "2"', "[flesh] degree", "must be an integer"),
    ("mesh_size_m = 0.01", "mesh_size_m = 0.01\ndegree = true", "[flesh] degree", "must be an integer"),
    ("mesh_size_m = 0.01", "mesh_size_m = 0.01\ndegre = 2", "[flesh] degre", "unknown key"),
    ("poisson_ratio = 0.4", "poisson_ratio = 0.5", "[material] poisson_ratio", "(-1, 0.5)"),
    ("poisson_ratio = 0.4", "poisson_ratio = -1.0", "[material] poisson_ratio", "(-1, 0.5)"),
    ("youngs_modulus_pa = 60000", "youngs_modulus_pa = 0", "[material] youngs_modulus_pa", "must be positive"),
    ("youngs_modulus_pa = 60000", "youngs_modulus_pa = -5.0", "[material] youngs_modulus_pa", "must be positive"),
    ('file = "shell.npz"', 'file = "nothere.npz"', "[skin] file", "file not found"),
    ('file = "shell.npz"', 'file = "shell.npz"\nunits = "inch"', "[skin] units", "must be one of"),
    ('Bump = "bump"', 'Bump = "smile"', "[targets] Bump", "has no array 'smile'"),
    ('Bump = "bump"', "Bump = 3", "[targets] Bump", "must be a string"),
    ("[nodes]", '[nodes]\ncontrol = "skin_side"', "[nodes] control_distance_m", "required"),
    ("[nodes]", '[nodes]\ncontrol = "some"', "[nodes] control", "unknown rule"),
    ("[nodes]", '[nodes]\nfixed = "rim"', "[nodes] fixed", "unknown rule"),
    ("[material]", "[optimization]\nforce_iterations = 2.5\n[material]", "[optimization] force_iterations",
     "must be an integer"),
    ("[material]", "[optimization]\ngamma_decay = 0.0\n[material]", "[optimization] gamma_decay", "(0, 1]"),
    ("[material]", '[optimization]\ncontrol_step_limit = "half"\n[material]', "[optimization] control_step_limit",
     "must be a number"),
    ("[material]", "[optimization]\nmaterial_step_limit = -1\n[material]", "[optimization] material_step_limit",
     "must be > 0"),
    ("[material]", "[objective]\nnormal_weight_m = -1\n[material]", "[objective] normal_weight_m", "negative"),
    ("[material]", '[optimization]\nformulation = "fast"\n[material]', "[optimization] formulation",
     "not a known formulation (known: 'sound', 'paper')"),
    ("[material]", "[optimization]\nformulation = 2\n[material]", "[optimization] formulation", "must be a string"),
    ("[material]", "[optimization]\ngama_f = 1e-3\n[material]", "[optimization] gama_f", "unknown key"),
    ("[material]", '[optimization]\ncontrol_load = "point"\n[material]', "[optimization] joint_fit",
     "needs control_mode"),
])
def test_bad_settings_name_file_section_key(shell_dir, old, new, where, problem):
    msg = scene_error(edit(shell_dir, old, new))
    assert str(shell_dir / "scene.toml") in msg
    assert where in msg and problem in msg


def test_optimization_names_a_preset_and_what_differs(shell_dir):
    """[optimization]: nothing is the sound formulation; formulation = "paper" the paper's,
    and any flat key changes its group."""
    from fenics_face.optimize.formulation import PAPER, SOUND

    assert load_scene(shell_dir / "scene.toml").formulation == SOUND
    paper = load_scene(edit(shell_dir, "[material]", '[optimization]\nformulation = "paper"\ngamma_f = 2\n'
                                                     "[optimization.max_control_nodes_by_target]\nBump = 7\n"
                                                     "[material]")).formulation
    assert paper == PAPER.replace(gamma_f=2.0, max_control_nodes_by_target={"Bump": 7})
    assert paper.describe() == "formulation 'paper' with max_control_nodes_by_target = (('Bump', 7),), gamma_f = 2.0"


def test_displacement_degree(shell_dir):
    """[flesh] degree: 1 (P1) by default, 2 (P2) when asked; scene_from_arrays checks it too."""
    assert load_scene(shell_dir / "scene.toml").degree == 1
    assert load_scene(edit(shell_dir, "mesh_size_m = 0.01", "mesh_size_m = 0.01\ndegree = 2")).degree == 2
    assert load_scene(edit(shell_dir, "degree = 2", "degree = 1")).degree == 1
    v, t = shell_patch(n=4)
    assert scene_from_arrays("arrays", v, t, {"B": analytic_target(v)}, degree=2).degree == 2
    with pytest.raises(InputError, match=r"arrays: \[flesh\] degree"):
        scene_from_arrays("arrays", v, t, {"B": analytic_target(v)}, degree=3)


def _rewrite_npz(d, **changes):
    z = dict(np.load(d / "shell.npz"))
    z.update(changes)
    np.savez(d / "shell.npz", **z)
    return d / "scene.toml"


def test_target_vertex_count_differs(shell_dir):
    v, _ = shell_patch()
    msg = scene_error(_rewrite_npz(shell_dir, bump=v[:-5]))
    assert "[targets] Bump" in msg and "vertex count differs" in msg


def test_target_vertex_order_differs(shell_dir):
    v, _ = shell_patch()
    perm = np.random.default_rng(1).permutation(len(v))
    msg = scene_error(_rewrite_npz(shell_dir, bump=analytic_target(v)[perm]))
    assert "[targets] Bump" in msg and "vertex order differs from the neutral?" in msg


def test_target_with_nan(shell_dir):
    v, _ = shell_patch()
    b = analytic_target(v)
    b[7, 2] = np.nan
    msg = scene_error(_rewrite_npz(shell_dir, bump=b))
    assert "[targets] Bump" in msg and "NaN" in msg


def test_missing_and_invalid_scene_files(tmp_path, shell_dir):
    assert "scene file not found" in scene_error(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    assert "not valid TOML" in scene_error(bad)
    msg = scene_error(edit(shell_dir, '[targets]\nBump = "bump"\n', ""))
    assert "[targets]" in msg and "missing or empty" in msg
    msg = scene_error(edit(shell_dir, 'name = "shell"\n', ""))
    assert "scene.toml: name" in msg and "missing" in msg


# ----------------------------------------------------------------------------- [collider] and [playback]

COLLIDER = """
[collider]
radius_m = 0.01
path = [[1, 0.0, 0.0, 0.095], [5, 0.0, 0.0, 0.087], [9, 0.0, 0.0, 0.095]]
[playback]
fps = 30
mode = "quasi_static"
[playback.weights]
Bump = [[1, 0.0], [4, 1.0]]
"""


def with_sections(d, text=COLLIDER, old=None, new=None):
    p = d / "scene.toml"
    text = text if old is None else text.replace(old, new)
    p.write_text(SHELL_TOML + text)
    return p


def test_collider_and_playback_sections(shell_dir):
    s = load_scene(with_sections(shell_dir))
    assert s.collider.radius_m == 0.01 and s.collider.shape == "sphere" and s.collider.stiffness_n_m3 is None
    assert s.collider.path == ((1.0, (0.0, 0.0, 0.095)), (5.0, (0.0, 0.0, 0.087)), (9.0, (0.0, 0.0, 0.095)))
    assert s.collider.last_frame == 9
    assert s.playback.fps == 30.0 and s.playback.mode == "quasi_static" and s.playback.frames is None
    assert s.playback.weights == {"Bump": [(1.0, 0.0), (4.0, 1.0)]} and s.playback.last_frame == 4
    s = load_scene(with_sections(shell_dir, old="radius_m = 0.01", new="radius_m = 0.01\nstiffness_n_m3 = 1e9"))
    assert s.collider.stiffness_n_m3 == 1e9


def test_playback_base_and_a_subset_of_the_targets(shell_dir):
    from fenics_face.scene.scene_file import with_targets

    with_sections(shell_dir, old='mode = "quasi_static"', new='mode = "quasi_static"\nbase = "Flat"')
    s = load_scene(edit(shell_dir, 'Bump = "bump"\n', 'Bump = "bump"\nFlat = "vertices"\n'))
    assert s.playback.base == "Flat" and list(s.targets) == ["Bump", "Flat"]
    bump = with_targets(s, ["Bump"])
    # as if the file listed Bump alone: Flat's base and settings go with it
    assert list(bump.targets) == ["Bump"] and bump.playback.base is None
    assert bump.playback.weights == s.playback.weights and bump.source == s.source
    flat = with_targets(s, ["Flat", "Flat"])
    assert list(flat.targets) == ["Flat"] and flat.playback.weights == {} and flat.playback.base == "Flat"
    assert list(with_targets(s, ["Flat", "Bump"]).targets) == ["Bump", "Flat"]      # the scene's order
    for names, problem in ((["Smirk"], "'Smirk': not a target"), ([], "names no target")):
        with pytest.raises(InputError, match=problem):
            with_targets(s, names)


def test_no_collider_section_builds_no_contact(shell_dir):
    from fenics_face.playback.play_scene import sphere_from_scene

    s = load_scene(shell_dir / "scene.toml")
    assert s.collider is None and s.playback is None and sphere_from_scene(s) is None
    s = load_scene(with_sections(shell_dir, text=COLLIDER.split("[playback]")[0]))
    assert s.collider is not None and s.playback is None
    assert sphere_from_scene(s).centre_at(4 / 30, 30.0) == pytest.approx([0.0, 0.0, 0.087])


@pytest.mark.parametrize("old, new, where, problem", [
    ("radius_m = 0.01", "radius_m = 0.01\ncolour = 1", "[collider] colour", "unknown key"),
    ("fps = 30", "fps = 30\nspeed = 2", "[playback] speed", "unknown key"),
    ("radius_m = 0.01", 'radius_m = "big"', "[collider] radius_m", "must be a number"),
    ("radius_m = 0.01", "radius_m = -0.01", "[collider] radius_m", "must be positive"),
    ("radius_m = 0.01\n", "", "[collider] radius_m", "missing"),
    ("radius_m = 0.01", 'radius_m = 0.01\nshape = "cube"', "[collider] shape", "unknown shape"),
    ("radius_m = 0.01", "radius_m = 0.01\nstiffness_n_m3 = 0", "[collider] stiffness_n_m3", "must be positive"),
    ("[5, 0.0, 0.0, 0.087]", "[1, 0.0, 0.0, 0.087]", "[collider] path", "keyframe 2: frame 1 does not come after"),
    ("[9, 0.0, 0.0, 0.095]", "[4, 0.0, 0.0, 0.095]", "[collider] path", "must increase strictly"),
    ("[5, 0.0, 0.0, 0.087]", "[5, 0.0, 0.087]", "[collider] path", "keyframe 2: must be [frame, x, y, z]"),
    ("[5, 0.0, 0.0, 0.087]", '[5, 0.0, "a", 0.087]', "[collider] path", "finite numbers"),
    ("[1, 0.0, 0.0, 0.095]", "[0, 0.0, 0.0, 0.095]", "[collider] path", "must be >= 1"),
    ("path = [[1, 0.0, 0.0, 0.095], [5, 0.0, 0.0, 0.087], [9, 0.0, 0.0, 0.095]]", "path = 3", "[collider] path",
     "non-empty list"),
    ("fps = 30", "fps = 0", "[playback] fps", "must be positive"),
    ("fps = 30", 'fps = "fast"', "[playback] fps", "must be a number"),
    ('mode = "quasi_static"', 'mode = "slow"', "[playback] mode", "unknown mode"),
    ('mode = "quasi_static"', "frames = 2.5", "[playback] frames", "must be an integer"),
    ('mode = "quasi_static"', "frames = 0", "[playback] frames", "must be >= 1"),
    ("[4, 1.0]", "[4, 1.5]", "[playback] weights.Bump", "weight 1.5 lies outside [0, 1]"),
    ("[1, 0.0]", "[1, -0.1]", "[playback] weights.Bump", "outside [0, 1]"),
    ("[4, 1.0]", "[1, 1.0]", "[playback] weights.Bump", "must increase strictly"),
    ("Bump = [[", "Smirk = [[", "[playback] weights.Smirk", "names no target"),
    ("Bump = [[1, 0.0], [4, 1.0]]", "Bump = 1.0", "[playback] weights.Bump", "non-empty list"),
    ('mode = "quasi_static"', 'mode = "quasi_static"\nbase = "Smirk"', "[playback] base", "names no target"),
    ('mode = "quasi_static"', 'mode = "quasi_static"\nbase = "Bump"', "[playback] weights.Bump",
     "the base takes no track"),
])
def test_bad_collider_and_playback(shell_dir, old, new, where, problem):
    assert old in COLLIDER, old
    msg = scene_error(with_sections(shell_dir, old=old, new=new))
    assert str(shell_dir / "scene.toml") in msg
    assert where in msg and problem in msg, msg


def test_collider_must_be_a_table(shell_dir):
    (shell_dir / "scene.toml").write_text('collider = "sphere"\n' + SHELL_TOML)
    assert "scene.toml: collider" in scene_error(shell_dir / "scene.toml")


def test_ict_scene_has_a_sphere_on_the_cheek(ict):
    scene, _, _ = ict
    c, pb = scene.collider, scene.playback
    assert 0.01 <= c.radius_m <= 0.015 and pb.fps == 24.0 and 30 <= pb.frames <= 40
    assert pb.weights["Smile"][-1] == (13.0, 1.0)                  # the smile ramps in over 0.5 s
    centres = np.array([xyz for _, xyz in c.path])
    smile = scene.targets["Smile"]
    gaps = [np.linalg.norm(smile - x, axis=1).min() - c.radius_m for x in centres]
    assert min(gaps) == pytest.approx(-0.004, abs=2e-4)             # presses 4 mm into the smiled skin
    assert gaps[0] > 0.005 and gaps[-1] > 0.005                     # starts and ends clear of it
    assert np.linalg.norm(scene.skin_vertices - centres[0], axis=1).min() > c.radius_m
    assert np.all(centres[:, 0] > 0.04)                             # on the cheek, not the mouth


def test_playback_detail_key(shell_dir):
    assert load_scene(with_sections(shell_dir)).playback.detail is None
    mode = 'mode = "quasi_static"'
    s = load_scene(with_sections(shell_dir, old=mode, new=mode + '\ndetail = "residual"'))
    assert s.playback.detail == "residual"
    msg = scene_error(with_sections(shell_dir, old=mode, new=mode + '\ndetail = "fine"'))
    assert "[playback] detail" in msg and "unknown detail 'fine'" in msg
