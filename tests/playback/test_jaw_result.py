"""The jaw poses a fit stores in result.npz, and the poses playback plays (issue 21).

References used:

* ``[jaw] pose = "teeth"``: the fit keeps each target's pose, the rigid fit of its sculpted
  teeth, so the stored pose is the scene's to round-off (1e-15 rad and m; two log maps of the
  same matrix), and playback plays the scene's;
* ``pose = "fitted"``: the pose exists only in the result; at weight 1 of one target the
  played jaw is that stored pose (playback.json's ``jaw_pose``, to round-off);
* a fitted scene with a result that stores no pose (written before poses were stored), and
  teeth that no longer give the stored pose, are one-line errors (exit 2, nothing written);
  such a result still loads, and a teeth scene still plays it (the scene's poses).
"""
from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from mpi4py import MPI

from fenics_face.cli import main
from fenics_face.errors import InputError
from fenics_face.fem.model import FleshModel, Material
from fenics_face.io.result_files import load_result, save_result
from fenics_face.playback.jaw_blend import rotation_vector
from fenics_face.playback.play_scene import jaw_poses_to_play, play_scene, prepare_playback
from fenics_face.scene.scene_file import load_scene
from jaw_scenes import make_mouth_scene
from shell_scenes import user_error

JAW_KEYS = ("jaw_rotation_vector_rad", "jaw_translation_m")


def _fit(folder: Path, pose: str) -> tuple[Path, Path]:
    """(scene.toml, result folder) of a one-iteration quick fit of the synthetic mouth."""
    toml = make_mouth_scene(folder / "scene", edits=[("pose = \"teeth\"", f"pose = \"{pose}\"")])
    out = folder / "fit"
    assert main(["optimize", str(toml), "--out", str(out), "--quick", "--outer-iterations", "1"]) == 0
    return toml, out


@pytest.fixture(scope="module")
def teeth_fit(tmp_path_factory):
    return _fit(tmp_path_factory.mktemp("teeth"), "teeth")


@pytest.fixture(scope="module")
def fitted_fit(tmp_path_factory):
    return _fit(tmp_path_factory.mktemp("fitted"), "fitted")


def _without_poses(result_dir: Path, folder: Path) -> Path:
    """A copy of result.npz as written before the poses were stored."""
    data = dict(np.load(result_dir / "result.npz", allow_pickle=False))
    folder.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(folder / "result.npz", **{k: v for k, v in data.items() if not k.endswith(JAW_KEYS)})
    return folder


def test_teeth_poses_are_stored_and_are_the_scenes(teeth_fit):
    toml, out = teeth_fit
    scene, result = load_scene(toml), load_result(out / "result.npz")
    assert set(result["targets"]) == set(scene.jaw_poses)
    for name, target in result["targets"].items():
        pose = scene.jaw_poses[name]
        assert np.abs(target["jaw_rotation_vector_rad"] - rotation_vector(pose.rotation)).max() < 1e-15
        assert np.abs(target["jaw_translation_m"] - pose.translation).max() < 1e-15
    assert np.linalg.norm(result["targets"]["Open"]["jaw_rotation_vector_rad"]) > 0.1      # 8 degrees
    played = jaw_poses_to_play(scene, result, out)
    for name, (R, t) in played.items():
        pose = scene.jaw_poses[name]
        assert np.array_equal(R, pose.rotation) and np.array_equal(t, pose.translation)


def test_fitted_poses_play(fitted_fit, tmp_path):
    toml, out = fitted_fit
    result = load_result(out / "result.npz")
    play_scene(toml, out, tmp_path / "play", quick=True, log=lambda *a: None)
    frames = json.loads((tmp_path / "play" / "playback.json").read_text())["frames"]
    checked = set()
    for row in frames:
        at_one = [n for n, w in row["weights"].items() if w == 1.0]
        if len(at_one) == 1 and all(w == 0.0 for n, w in row["weights"].items() if n != at_one[0]):
            stored = result["targets"][at_one[0]]
            angle = np.degrees(np.linalg.norm(stored["jaw_rotation_vector_rad"]))
            assert row["jaw_pose"]["rotation_deg"] == pytest.approx(angle, rel=1e-12, abs=1e-12)
            assert np.abs(np.array(row["jaw_pose"]["translation_m"]) - stored["jaw_translation_m"]).max() < 1e-15
            checked.add(at_one[0])
        assert row["skin_self_intersections"] == 0 and row["teeth_penetration_mm"] == 0.0
    assert checked == set(result["targets"])
    # the fitted poses are not the scene's (identity) ones
    assert min(np.linalg.norm(t["jaw_translation_m"]) for t in result["targets"].values()) > 1e-5


def test_a_fitted_scene_refuses_a_result_without_poses(fitted_fit, tmp_path, capsys):
    toml, out = fitted_fit
    old = _without_poses(out, tmp_path / "old")
    assert "jaw_rotation_vector_rad" not in load_result(old / "result.npz")["targets"]["Open"]   # it loads
    with pytest.raises(InputError, match="result.npz.*no jaw pose for Bump, Open, OpenBump.*optimize again"):
        prepare_playback(load_scene(toml), old)
    user_error(capsys, ["play", toml, "--result", old, "--out", tmp_path / "play"], tmp_path / "play",
               "result.npz", "no jaw pose")


def test_a_teeth_scene_plays_an_old_result_and_checks_a_stored_pose(teeth_fit, tmp_path, capsys):
    toml, out = teeth_fit
    scene = load_scene(toml)
    old = _without_poses(out, tmp_path / "old")
    plan = prepare_playback(scene, old)
    assert set(plan.jaw_poses) == set(scene.jaw_poses)
    data = dict(np.load(out / "result.npz", allow_pickle=False))
    index = list(data["target_names"]).index("Open")
    data[f"target{index}_jaw_translation_m"] = data[f"target{index}_jaw_translation_m"] + 1e-6
    moved = tmp_path / "moved"
    moved.mkdir()
    np.savez_compressed(moved / "result.npz", **data)
    with pytest.raises(InputError, match="target 'Open'.*differs from the fitted one by 1e-06"):
        prepare_playback(scene, moved)
    user_error(capsys, ["play", toml, "--result", moved, "--out", tmp_path / "play"], tmp_path / "play",
               "result.npz", "'Open'", "differs")


def test_a_scene_without_a_jaw_stores_no_pose(tmp_path):
    from box_meshes import make_box_mesh

    points, tets = make_box_mesh(((0, 0, 0), (0.01, 0.01, 0.01)), (1, 1, 1))
    model = FleshModel(points, tets, Material.uniform(len(tets), 3e4, 0.45), comm=MPI.COMM_SELF)
    target = SimpleNamespace(name="A", control_nodes=np.array([0]), forces=np.zeros((1, 3)),
                             control_displacements=np.zeros((1, 3)), u=np.zeros(model.num_dofs),
                             skin_positions=np.zeros((2, 3)), jaw=None)
    save_result(tmp_path / "result.npz", model, SimpleNamespace(targets={"A": target}, material=model.material), "box")
    assert not any(k.startswith("target0_jaw") for k in np.load(tmp_path / "result.npz").files)
    assert set(load_result(tmp_path / "result.npz")["targets"]["A"]).isdisjoint(JAW_KEYS)
    assert jaw_poses_to_play(SimpleNamespace(jaw=None), load_result(tmp_path / "result.npz"), "r") is None
