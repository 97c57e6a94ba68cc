"""The ``fenics-face`` command line end to end: help, mesh, optimize, play, and bad input.

The commands run in-process through ``fenics_face.cli.main(argv)`` (one subprocess test
runs the installed console script). The scene is a small spherical cap (127 skin
vertices, about 200 nodes / 600 tets: 1 cm tets in 1 cm of flesh; at 1.2 cm the
mesher gives 155 nodes, one tet through, on which the fit inverts tets and the P2
playback test finds another equilibrium) with an analytic bump target, optimized with a
handful of iterations, so the whole file takes well under a minute with a warm JIT cache.
Bad input must give exit status 2, one line on stderr naming the file or setting and the
problem, no traceback, and leave the output folder as it was.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fenics_face.cli import main
from fenics_face.scene.analytic_scene import shell_patch
from fenics_face.scene.scene_file import load_scene
from shell_scenes import collider_sections, make_scene, user_error


@pytest.fixture(scope="module")
def optimized(tmp_path_factory):
    """(scene.toml, result folder, stdout) of one `fenics-face optimize` run on the small shell."""
    base = tmp_path_factory.mktemp("optimized")
    scene = make_scene(base / "scene")
    out = base / "result"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["optimize", str(scene), "--out", str(out), "--outer-iterations", "1"])
    assert rc == 0
    return scene, out, buf.getvalue()


# ----------------------------------------------------------------------------- help


@pytest.mark.parametrize("command, option", [
    (None, "optimize"), ("solve", "--fix-below"), ("mesh", "--mesh-size-m"), ("optimize", "--outer-iterations"),
    ("play", "--weights"), ("bench", "stability"), ("bench lm", "--out"), ("bench scale", "--out")])
def test_help_for_every_subcommand(capsys, command, option):
    with pytest.raises(SystemExit) as exc:
        main((command.split() if command else []) + ["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: fenics-face" + (f" {command}" if command else "")) and option in out


def test_play_offers_the_players_modes(capsys):
    from fenics_face.playback.player import MODES

    with pytest.raises(SystemExit):
        main(["play", "--help"])
    out = capsys.readouterr().out
    assert "{" + ",".join(MODES) + "}" in out.replace("\n", "").replace(" ", "")


# ----------------------------------------------------------------------------- the commands


def test_mesh_options_precedence():
    """--mesh-size-m / --skin-tolerance-m > --quick > the result's recorded mesh > the scene's."""
    from types import SimpleNamespace

    from fenics_face.presets import QUICK_MESH, mesh_overrides

    scene = SimpleNamespace(mesh_size=0.005, skin_tolerance=0.002)
    recorded = {"mesh_size": 0.006, "skin_tolerance": 0.003}
    assert mesh_overrides(scene) == {}
    assert mesh_overrides(scene, recorded=recorded) == recorded
    assert mesh_overrides(scene, quick=True, recorded=recorded) == QUICK_MESH
    assert mesh_overrides(scene, quick=True, mesh_size_m=0.01) == {**QUICK_MESH, "mesh_size": 0.01}
    assert mesh_overrides(scene, skin_tolerance_m=0.005, recorded=recorded) == {"mesh_size": 0.006,
                                                                                 "skin_tolerance": 0.005}
    coarse = SimpleNamespace(mesh_size=0.012, skin_tolerance=0.006)      # --quick never refines
    assert mesh_overrides(coarse, quick=True) == {"mesh_size": 0.012, "skin_tolerance": 0.006}


def test_mesh_writes_json_and_png(tmp_path, capsys):
    scene = make_scene(tmp_path / "scene")
    assert main(["mesh", str(scene), "--out", str(tmp_path / "mesh"), "--mesh-size-m", "0.014"]) == 0
    info = json.loads((tmp_path / "mesh" / "mesh.json").read_text())
    assert {"surface_vertices", "nodes", "tets", "optimized_tets", "size_cm"} <= set(info["counts"])
    assert info["counts"]["surface_vertices"] == 127 and info["counts"]["tets"] > 100
    assert info["mesh_size_m"] == 0.014                      # the override reached the mesher
    assert (tmp_path / "mesh" / "mesh.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = capsys.readouterr().out
    assert out.splitlines()[0].split() == ["#Verts", "#Nodes", "#Tetras", "#OT", "Size(cm)"]


def test_optimize_writes_the_reports(optimized):
    _, out, stdout = optimized
    summary = json.loads((out / "summary.json").read_text())
    assert [t["name"] for t in summary["targets"]] == ["Bump"]
    assert summary["targets"][0]["control_nodes"] > 0 and summary["mesh"]["surface_vertices"] == 127
    rows = (out / "error_vs_time.csv").read_text().splitlines()
    assert rows[0].startswith("wall_seconds,stage,target") and len(rows) > 1
    assert set(np.load(out / "result.npz").files) >= {"points", "tets", "mu", "lam", "fingerprint"}
    assert "#CN" in stdout and "Bump" in stdout            # the Table 1 row was printed
    memory = summary["peak_memory_mb"]                     # each rank's peak (MB), printed too
    assert memory["total"] == pytest.approx(sum(memory["per_rank"]), abs=0.2) and min(memory["per_rank"]) > 50
    assert "peak memory:" in stdout and " MB " in stdout


def test_optimize_targets_that_the_scene_lacks(tmp_path, capsys):
    scene = make_scene(tmp_path / "scene")
    out = tmp_path / "out"
    user_error(capsys, ["optimize", scene, "--out", out, "--targets", "Bump", "Smirk"], out, "--targets",
               "'Smirk': not a target of", "(targets: Bump")


def test_play_default_tracks(optimized, tmp_path, capsys):
    import fenics_face.playback.dynamics as dynamics

    scene, result, _ = optimized
    out = tmp_path / "play"
    before = dynamics.CONTACT_BUILDS
    assert main(["play", str(scene), "--result", str(result), "--out", str(out), "--quick",
                 "--mode", "quasi_static"]) == 0
    assert dynamics.CONTACT_BUILDS == before        # the scene has no [collider]: no contact built
    summary = json.loads((out / "playback.json").read_text())
    assert summary["contact"] is False and summary["penalty_stiffness_n_m3"] is None
    assert {"frames", "max_penetration_mm", "wall_seconds"} <= set(summary)
    # --quick: 3-frame ramps, 0 -> 1 -> 0: 7 frames, the middle one at full weight
    assert [f["weights"]["Bump"] for f in summary["frames"]] == pytest.approx([0, 1 / 3, 2 / 3, 1, 2 / 3, 1 / 3, 0])
    assert summary["mode"] == "quasi_static" and summary["max_penetration_mm"] == 0.0
    assert len(list((out / "frames").glob("frame_*.obj"))) == 7
    for name in ("playback.xdmf", "playback.h5", "playback.usda", "playback_strip.png"):
        assert (out / name).stat().st_size > 0, name
    assert "7 frames" in capsys.readouterr().out


def test_play_detail_residual(optimized, tmp_path):
    scene, result, _ = optimized
    out = tmp_path / "play"
    assert main(["play", str(scene), "--result", str(result), "--out", str(out), "--quick", "--mode",
                 "quasi_static", "--detail", "residual"]) == 0
    summary = json.loads((out / "playback.json").read_text())
    full = summary["frames"][3]                    # Bump at weight 1: the detailed skin is the sculpt
    assert summary["detail"] == "residual" and full["weights"]["Bump"] == 1.0
    assert full["detailed_to_mix_max_cm"] < 1e-4 < full["physics_to_mix_max_cm"]
    assert (out / "contact_sheet.png").stat().st_size > 0
    with pytest.raises(SystemExit):                # argparse: not one of none, residual
        main(["play", str(scene), "--result", str(result), "--out", str(tmp_path / "bad"), "--detail", "fine"])
    assert not (tmp_path / "bad").exists()


def test_play_weights_csv(optimized, tmp_path):
    scene, result, _ = optimized
    csv = tmp_path / "w.csv"
    csv.write_text("frame,Bump\n1,0\n4,0.6\n")
    out = tmp_path / "play"
    assert main(["play", str(scene), "--result", str(result), "--out", str(out), "--weights", str(csv),
                 "--fps", "30"]) == 0
    summary = json.loads((out / "playback.json").read_text())
    assert [f["weights"]["Bump"] for f in summary["frames"]] == pytest.approx([0, 0.2, 0.4, 0.6])
    assert summary["mode"] == "dynamic" and summary["fps"] == 30.0
    assert all(np.isfinite(f["energy_j"]) for f in summary["frames"][1:])


def test_play_with_a_collider(optimized, tmp_path, capsys):
    import fenics_face.playback.dynamics as dynamics
    from fenics_face.scene.obj_io import read_obj

    scene, result, _ = optimized
    toml = scene.with_name("collider.toml")           # next to shell.npz: the same mesh as the result
    toml.write_text(scene.read_text() + collider_sections())
    out = tmp_path / "play"
    before = dynamics.CONTACT_BUILDS
    assert main(["play", str(toml), "--result", str(result), "--out", str(out)]) == 0
    assert dynamics.CONTACT_BUILDS == before + 1
    summary = json.loads((out / "playback.json").read_text())
    assert {"frames", "max_penetration_mm", "wall_seconds"} <= set(summary)
    assert len(summary["frames"]) == 10 and summary["contact"] is True     # the path's last keyframe
    assert [f["weights"]["Bump"] for f in summary["frames"][:4]] == pytest.approx([0, 0.5, 1, 1])
    assert summary["max_penetration_mm"] < 0.5                   # the bar, at the defaults
    assert summary["max_substep_penetration_mm"] < 0.5
    assert "sphere of radius 1 cm" in capsys.readouterr().out
    # the sphere really pushed the skin in: at frame 7 (pressed) the skin under it has moved
    # more than 2 mm from where the Bump put it (frame 3); it comes back when the sphere has gone
    pressed, before_press = (read_obj(out / "frames" / f"frame_{k:04d}.obj")[0] for k in (7, 3))
    centre = np.array(summary["frames"][6]["sphere_centre_m"])
    near = np.linalg.norm(before_press - centre, axis=1) < 0.01
    assert np.linalg.norm(pressed - before_press, axis=1)[near].max() > 2e-3
    assert np.all(np.isfinite(pressed))
    # --no-collider: the same scene without the sphere, nothing built
    out2 = tmp_path / "play2"
    before = dynamics.CONTACT_BUILDS
    assert main(["play", str(toml), "--result", str(result), "--out", str(out2), "--no-collider",
                 "--frames", "4", "--mode", "quasi_static"]) == 0
    assert dynamics.CONTACT_BUILDS == before
    summary = json.loads((out2 / "playback.json").read_text())
    assert len(summary["frames"]) == 4 and summary["contact"] is False and summary["mode"] == "quasi_static"


def test_play_bad_collider(optimized, tmp_path, capsys):
    scene, result, _ = optimized
    toml = scene.with_name("bad_collider.toml")
    toml.write_text(scene.read_text() + collider_sections().replace("[3, 1.0]", "[3, 1.5]"))
    out = tmp_path / "play"
    user_error(capsys, ["play", toml, "--result", result, "--out", out], out, toml, "[playback] weights.Bump",
               "outside [0, 1]")


def test_console_script_reports_a_missing_scene(tmp_path):
    exe = Path(sys.executable).with_name("fenics-face")
    assert exe.is_file(), "the fenics-face console script is not installed in this environment"
    proc = subprocess.run([str(exe), "optimize", str(tmp_path / "none.toml"), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"fenics-face: error: {tmp_path / 'none.toml'}: scene file not found"]
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("command, edits, where, problem", [
    ("optimize", [("thickness_m = 0.01", "thickness_m = 0.01\nthicknes_m = 0.02")], "[flesh] thicknes_m",
     "unknown key"),
    ("mesh", [("thickness_m = 0.01", 'thickness_m = "thick"')], "[flesh] thickness_m", "must be a number"),
    ("optimize", [('file = "shell.npz"', 'file = "nothere.npz"')], "[skin] file", "file not found"),
    ("optimize", [("outer_iterations = 1", "outer_iterations = 1\nforce_threshold_n = 0.0")],
     "[optimization] force_threshold_n", "must be > 0"),
    ("optimize", [("outer_iterations = 1", "outer_iterations = 1\ngamma_f = -1e-4")],
     "[optimization] gamma_f", "must be >= 0"),
] + [("optimize", [("outer_iterations = 1", f'outer_iterations = 1\ncontrol_load = "kernel"\n'
                                            f'control_radius_m = {radius}')],
      "[optimization] control_radius_m", problem)
     for radius, problem in (("0.0", "must be a positive length"), ("-0.01", "must be a positive length"),
                             ("nan", "must be finite"), ("1.0", "larger than the skin patch"))
] + [("optimize", [("outer_iterations = 1", f"outer_iterations = 1\nbarrier_weight = 1.0\n{edit}")], key, problem)
     for edit, key, problem in (
         ("barrier_j_floor = 0.6", "[optimization] barrier_j_floor", "must lie in [0, barrier_j_active)"),
         ("barrier_j_floor = -0.1", "[optimization] barrier_j_floor", "must lie in [0, barrier_j_active)"),
         ("barrier_j_active = 1.5", "[optimization] barrier_j_active", "must lie in (barrier_j_floor, 1)"),
         ("barrier_j_active = nan", "[optimization] barrier_j_active", "must be finite"))
])
def test_bad_scene_files(tmp_path, capsys, command, edits, where, problem):
    scene = make_scene(tmp_path / "scene", edits=edits)
    out = tmp_path / "out"
    line = user_error(capsys, [command, scene, "--out", out], out, scene, where, problem)
    if "nothere" in line:
        assert "nothere.npz" in line


@pytest.mark.parametrize("degenerate, where", [("skin", "[skin] file"), ("target", "[targets] Bump")])
def test_degenerate_triangle_with_normals(tmp_path, capsys, degenerate, where):
    scene = make_scene(tmp_path / "scene", degenerate=degenerate)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("an earlier run")
    line = user_error(capsys, ["optimize", scene, "--out", out], out, scene, where,
                      "degenerate (zero-area)", "triangle 0 ")
    assert "nan" not in line.lower()


def test_degenerate_target_triangle_without_normals_is_fine(tmp_path):
    # positions only: the target's collapsed triangle has no normal, but none is needed
    scene = make_scene(tmp_path, degenerate="target", edits=[("normal_weight_m = 0.002", "normal_weight_m = 0")])
    assert load_scene(scene).normal_weight == 0


@pytest.mark.parametrize("text, problem", [
    ("frame,Bump\n1,0\n3,nan\n", ["track 'Bump', line 3", "NaN"]),
    ("frame,Bump\n1,0\n3,1.5\n", ["track 'Bump', line 3", "outside [0, 1]"]),
    ("frame,Bump\n1,0\n3,0.5,1\n", ["line 3", "expected 2 columns, got 3"]),
    ("frame,Smirk\n1,0\n3,1\n", ["track 'Smirk'", "unknown target", "Bump"]),
])
def test_bad_weights_csv(optimized, tmp_path, capsys, text, problem):
    scene, result, _ = optimized
    csv = tmp_path / "weights.csv"
    csv.write_text(text)
    out = tmp_path / "play"
    user_error(capsys, ["play", scene, "--result", result, "--out", out, "--weights", csv], out, csv, *problem)


def test_result_from_another_scene(optimized, tmp_path, capsys):
    _, result, _ = optimized
    other = make_scene(tmp_path / "other", name="other", rings=5)
    out = tmp_path / "play"
    out.mkdir()
    (out / "keep.txt").write_text("an earlier playback")
    user_error(capsys, ["play", other, "--result", result, "--out", out, "--mode", "quasi_static"], out,
               result / "result.npz", "another scene or mesh", "'shell'")


def test_missing_result(tmp_path, capsys):
    scene = make_scene(tmp_path / "scene")
    out = tmp_path / "play"
    user_error(capsys, ["play", scene, "--result", tmp_path / "nothing", "--out", out], out,
               tmp_path / "nothing" / "result.npz", "no optimization result")


# ----------------------------------------------------------------------------- a bug is not bad input


def _break(monkeypatch, target, error):
    """Make the function ``target`` ("module.name"), which a command calls, raise ``error``."""
    import importlib

    module, _, name = target.rpartition(".")

    def broken(*args, **kwargs):
        raise error

    monkeypatch.setattr(importlib.import_module(module), name, broken)


#: per command: its arguments and a function it calls (looked up when the command runs)
BREAKABLE = {
    "check": (lambda scene, out: ["check", out], "fenics_face.io.result_files.load_result"),
    "mesh": (lambda scene, out: ["mesh", scene, "--out", out], "fenics_face.io.mesh_report.run_mesh"),
    "optimize": (lambda scene, out: ["optimize", scene, "--out", out], "fenics_face.pipeline.setup_face"),
    "play": (lambda scene, out: ["play", scene, "--result", out.parent / "result", "--out", out],
             "fenics_face.playback.play_scene.prepare_playback"),
}


@pytest.mark.parametrize("error", [ValueError("the damped step is non-finite; check the Jacobian"),
                                   RuntimeError("an internal assumption failed")], ids=["ValueError", "RuntimeError"])
@pytest.mark.parametrize("command", sorted(BREAKABLE))
def test_a_programming_error_shows_its_traceback(tmp_path, capsys, monkeypatch, command, error):
    """Exit status 1 and the traceback, not the one-line bad-input report (status 2)."""
    scene = make_scene(tmp_path / "scene")
    argv, target = BREAKABLE[command]
    _break(monkeypatch, target, error)
    capsys.readouterr()
    assert main([str(a) for a in argv(scene, tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and f"{type(error).__name__}: {error}" in err, err
    assert "fenics-face: error:" not in err


@pytest.mark.parametrize("command", sorted(BREAKABLE))
def test_an_input_error_from_deep_inside_stays_one_line(tmp_path, capsys, monkeypatch, command):
    from fenics_face.errors import InputError

    scene = make_scene(tmp_path / "scene")
    argv, target = BREAKABLE[command]
    _break(monkeypatch, target, InputError("some.toml: [flesh] key", "is wrong"))
    out = tmp_path / "out"
    user_error(capsys, argv(scene, out), out, "some.toml: [flesh] key: is wrong")


def test_cli_solve_degree_2(tmp_path, capsys):
    """`fenics-face solve MESH --degree 2` runs the P2 model and writes vertex displacements
    that are much larger than P1's at nu = 0.49 (less locking)."""
    import meshio

    from fenics_face.bench import stability as bs

    points, tets, fixed, tip = bs._cantilever(2)
    mesh = tmp_path / "cantilever.vtu"
    meshio.write(mesh, meshio.Mesh(points, [("tetra", tets)]))
    tips = {}
    for degree in (1, 2):
        out = tmp_path / f"u{degree}.vtu"
        argv = ["solve", str(mesh), "--fix-below", "x", "0.0", "--force", "0.1", "0.0125", "0.0125",
                "0", "0", "-0.01", "--poisson-ratio", "0.49", "--degree", str(degree), "--out", str(out)]
        assert main(argv) == 0
        u = meshio.read(out).point_data["displacement_m"]
        assert np.all(u[fixed] == 0.0)
        tips[degree] = np.abs(u[:, 2]).max()
    assert tips[2] > 3 * tips[1]
    assert "converged" in capsys.readouterr().out


# ----------------------------------------------------------------------------- the sound formulation

SOUND = ('outer_iterations = 1\ncontrol_load = "kernel"\ncontrol_radius_m = 0.015\n'
         'control_mode = "displacement"\njoint_fit = true\nreaction_weight = 0.1\n'
         'material_parameterization = "soft_tissue"\nmaterial_bound = 10.0\nbarrier_weight = 1.0')


@pytest.fixture(scope="module")
def optimized_kernel(tmp_path_factory):
    """(scene.toml, result folder, stdout) of `fenics-face optimize` with held kernel sites
    (the shipped formulation), the soft-tissue material map, the tet barriers and the
    Laplacian term."""
    base = tmp_path_factory.mktemp("kernel")
    scene = make_scene(base / "scene", edits=[("outer_iterations = 1", SOUND),
                                               ("normal_weight_m = 0.002", "normal_weight_m = 0.002\n"
                                                                           "laplacian_weight = 5.0")])
    out = base / "result"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["optimize", str(scene), "--out", str(out)])
    assert rc == 0
    return scene, out, buf.getvalue()


def test_optimize_reports_the_health_of_its_states(optimized_kernel, capsys):
    _, out, stdout = optimized_kernel
    summary = json.loads((out / "summary.json").read_text())
    t = summary["targets"][0]
    assert {"min_J", "inverted_tets", "tets_below_J_0_3", "largest_control_force_n",
            "laplacian_error_ratio"} <= set(t)
    assert t["inverted_tets"] == 0 and t["tets_below_J_0_3"] == 0 and t["min_J"] > 0.3
    assert 0.0 < t["laplacian_error_ratio"] < 1.0 and t["largest_control_force_n"] > 0.0
    assert t["unstable_modes_sites_held"] == 0          # a state playback, holding the sites, stays at
    assert "unstable modes with the sites held 0" in stdout
    # held kernel sites: the hold needs little force beyond the kernel loads
    assert 0.0 < t["largest_site_reaction_n"] < 0.1 * t["largest_control_force_n"]
    assert "largest site reaction" in stdout
    assert summary["health_problems"] == []
    assert 0.3 <= summary["nu"][0] <= summary["nu"][1] <= 0.49
    assert 0.1 <= summary["mu_over_start"][0] <= summary["mu_over_start"][1] <= 10.0
    assert "min J" in stdout and "healthy" in stdout
    # `check` prints the same from the folder alone, exit status 0 for a healthy state
    capsys.readouterr()
    assert main(["check", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"min J {t['min_J']:.3f}" in printed and "healthy" in printed


def test_check_says_loudly_that_a_state_is_inverted(optimized_kernel, tmp_path, capsys):
    _, out, _ = optimized_kernel
    data = dict(np.load(out / "result.npz"))
    u = data["target0_vertex_displacements_m"].copy()
    tet = data["tets"][0]
    p = data["points"]
    # move one corner through the opposite face: the tet turns inside out
    face = p[tet[1:]].mean(axis=0)
    u[tet[0]] = 2.0 * (face - p[tet[0]]) + u[tet[1:]].mean(axis=0)
    data["target0_vertex_displacements_m"] = u
    bad = tmp_path / "bad"
    bad.mkdir()
    np.savez(bad / "result.npz", **data)
    capsys.readouterr()
    assert main(["check", str(bad)]) == 1
    printed = capsys.readouterr().out
    assert "WARNING" in printed and "INVERTED" in printed


def test_an_unstable_state_is_a_health_problem(optimized_kernel):
    from fenics_face.io.health import from_summary, problems

    _, out, _ = optimized_kernel
    report = from_summary(json.loads((out / "summary.json").read_text()))
    assert problems(report) == []
    name = next(iter(report["targets"]))
    report["targets"][name]["unstable_modes_sites_held"] = 2
    found = problems(report)
    assert len(found) == 1 and "UNSTABLE" in found[0] and "2 negative tangent eigenvalues" in found[0]


def test_check_refuses_a_folder_without_a_result(tmp_path, capsys):
    user_error(capsys, ["check", tmp_path], tmp_path, tmp_path / "result.npz", "no optimization result")


def test_play_a_kernel_result_reproduces_the_optimized_equilibrium(optimized_kernel, tmp_path):
    """Kernel sites are played as loads: at weight 1 the quasi-static state is the one the
    optimizer accepted (Newton's tolerance apart)."""
    from fenics_face.playback.play_scene import play_scene

    scene, result, _ = optimized_kernel
    data = np.load(result / "result.npz")
    res = play_scene(scene, result, weights={"Bump": [(1, 0.0), (3, 1.0)]}, mode="quasi_static", frames=3,
                     use_collider=False, log=lambda s: None)
    skin = res.skin_positions[-1]
    gap = np.linalg.norm(skin - data["target0_skin_m"], axis=1).max()
    assert gap < 1e-8, gap           # m: far below 0.01 mm


# ---------------------------------------------------------------------------- skull surfaces and the mesher's bad input


def skull_scene(folder: Path, *, radius=0.07, shift=(0.0, 0.0, 0.0), flip=False, edits=()) -> Path:
    """The shell scene over an explicit skull: a concentric cap (radius m, wider than the skin's)."""
    scene = make_scene(folder, edits=[("thickness_m = 0.01", 'skull = "skull.npz"'), *edits])
    kv, kt = shell_patch(radius=radius, half_angle_deg=45.0, n=8)
    np.savez(folder / "skull.npz", vertices=kv + np.asarray(shift), triangles=kt[:, ::-1] if flip else kt)
    return scene


def test_explicit_skull_scene_end_to_end(tmp_path, capsys):
    scene = skull_scene(tmp_path / "scene")
    out = tmp_path / "result"
    assert main(["optimize", str(scene), "--out", str(out), "--outer-iterations", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mesh"]["tets"] > 100
    play = tmp_path / "play"
    assert main(["play", str(scene), "--result", str(out), "--out", str(play), "--mode", "quasi_static",
                 "--frames", "3"]) == 0
    assert len(json.loads((play / "playback.json").read_text())["frames"]) == 3


def _edit_skin(folder: Path, how: str) -> None:
    with np.load(folder / "shell.npz") as z:
        arrays = {k: z[k] for k in z.files}
    t = arrays["triangles"]
    if how == "hole":              # one triangle at the pole left out: a hole narrower than a tet
        arrays["triangles"] = np.delete(t, np.flatnonzero((t == 0).any(axis=1))[0], axis=0)
    elif how == "flipped":         # one triangle wound the other way
        t = t.copy()
        t[3] = t[3][::-1]
        arrays["triangles"] = t
    elif how == "nonmanifold":     # a third triangle on the edge of triangle 0
        v = arrays["vertices"]
        arrays["vertices"] = np.vstack([v, v[t[0]].mean(axis=0) + [0, 0, 0.01]])
        for k in ("bump",):
            arrays[k] = np.vstack([arrays[k], arrays["vertices"][-1]])
        arrays["triangles"] = np.vstack([t, [t[0, 0], t[0, 1], len(v)]])
    elif how == "crossing":        # a rim vertex pulled across the cap to 2 mm in front of the pole
        v = arrays["vertices"].copy()
        a = int(np.argmax(v[:, 0]))
        v[a] = [0.0, 0.0, 0.082]
        arrays["vertices"] = v
        arrays["bump"] = arrays["bump"].copy()
        arrays["bump"][a] = v[a]
    np.savez(folder / "shell.npz", **arrays)


@pytest.mark.parametrize("case, needles", [
    ("skull_crossing", ["[flesh] skull", "the skull crosses the skin"]),
    ("skull_outside", ["[flesh] skull", "the skull lies outside the skin"]),
    ("skull_inward", ["[flesh] skull", "the skull lies outside the skin"]),
    ("self_intersecting", ["[flesh]", "the skin intersects itself"]),
    ("nonmanifold", ["[flesh]", "non-manifold"]),
    ("flipped", ["[flesh]", "not consistently oriented"]),
    ("thick", ["[flesh]", "thickness 60.0 mm is larger than the patch allows"]),
    ("too_many_tets", ["[flesh]", "would give about", "more than the limit of 50 ([flesh] max_tets)"]),
    ("hole", ["[flesh]", "the skin has a hole", "needs a closed rim"]),
])
def test_mesher_bad_input(tmp_path, capsys, case, needles):
    folder = tmp_path / "scene"
    if case == "skull_crossing":
        scene = skull_scene(folder, shift=(0.03, 0.0, 0.0))
    elif case == "skull_outside":
        scene = skull_scene(folder, radius=0.09)
    elif case == "skull_inward":
        scene = skull_scene(folder, flip=True)
    else:
        edits = {"thick": [("thickness_m = 0.01", "thickness_m = 0.06")],
                 "too_many_tets": [("mesh_size_m = 0.01", "mesh_size_m = 0.01\nmax_tets = 50")]}.get(case, [])
        scene = make_scene(folder, edits=edits, rings=8)
        if case in ("hole", "flipped", "nonmanifold"):
            _edit_skin(folder, case)
        elif case == "self_intersecting":
            _edit_skin(folder, "crossing")
    out = tmp_path / "out"
    user_error(capsys, ["mesh", scene, "--out", out], out, scene, *needles)


def test_bench_forward_on_a_scene(tmp_path, capsys):
    scene = make_scene(tmp_path / "scene")
    assert main(["bench", "forward", "--scene", str(scene), "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "forward solve:" in out and "one sensitivity product" in out and "peak memory" in out
    assert out.strip().splitlines()[-1].startswith("row: | shell |")
