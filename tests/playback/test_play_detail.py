"""Playback with the sculpt's detail (fenics_face.playback.detail_frames), the blendshape mix in
the USD, and the contact sheet.

At weight 1 of a target, quasi-static without a collider, the played displacement equals the
fitted one to the Newton tolerance (~1e-9 m on mm motion, test_player); the detailed skin is
then the sculpt to that, far inside the issue's 1e-6 m.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.fem.model import FleshModel
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.io.result_files import load_result, save_result
from fenics_face.optimize.optimizer import Optimizer
from fenics_face.optimize.surface_laplacian import laplacian_error_ratio
from fenics_face.playback.export import default_sheet_frames, write_sheet
from fenics_face.playback.player import play
from slab_scene import make_problem, make_slab_scene
from small_fit import small_fit

FPS = 24.0
SCULPT_M = 1e-6            # the bar: the played skin is the sculpt to 1e-6 m
ROWS_WITHOUT_DETAIL = {"frame", "time_s", "weights", "substeps", "newton_iterations", "max_penetration_mm",
                       "wall_seconds"}


@pytest.fixture(scope="module")
def setup():
    scene = make_slab_scene()
    problem, candidates = make_problem(scene, formulation=small_fit(force_threshold_n=0.01, outer_iterations=1))
    opt = Optimizer(problem, candidates, log=lambda s: None).run()
    model = FleshModel(scene.points, scene.tets, opt.material)
    sampler = build_sampling_operator(model, scene.skin)
    return scene, opt, model, sampler


def _play(setup, weights, result=None, **kw):
    scene, opt, model, sampler = setup
    if result is None:
        result, kw["sculpts"] = opt, {"T": scene.target}
    return play(model, sampler, scene.triangles, result, weights, fixed_nodes=scene.fixed, fps=FPS,
                mode="quasi_static", **kw)


def test_weight_one_plays_the_sculpt(setup):
    scene, opt, model, sampler = setup
    res = _play(setup, {"T": [0.0, 0.5, 1.0]}, detail="residual")
    gap = np.linalg.norm(res.physics_skin[2] - scene.target, axis=1).max()
    assert gap > 1e-5                     # the physics alone misses the sculpt: the test can fail
    assert np.linalg.norm(res.skin_positions[2] - scene.target, axis=1).max() < SCULPT_M
    assert np.array_equal(res.skin_positions[0], res.physics_skin[0])      # weight 0: no detail
    row = res.frames[2]
    assert row["physics_to_mix_max_cm"] == pytest.approx(100 * gap)
    assert row["detailed_to_mix_max_cm"] < 100 * SCULPT_M
    assert row["detailed_laplacian_ratio"] < 1e-3 < row["physics_laplacian_ratio"]
    rest = sampler.rest_positions
    assert row["physics_laplacian_ratio"] == laplacian_error_ratio(rest, scene.target, res.physics_skin[2],
                                                                   scene.triangles)
    assert res.frames[0]["physics_laplacian_ratio"] is None           # the mix at weight 0 is the rest
    mix = rest + 0.5 * (scene.target - rest)
    assert np.abs(res.blendshape_mix[1] - mix).max() < 1e-15
    d = 100 * np.linalg.norm(res.skin_positions[1] - mix, axis=1)
    assert res.frames[1]["detailed_to_mix_mean_cm"] == pytest.approx(d.mean(), rel=1e-12)


def test_a_saved_result_carries_its_sculpts(setup, tmp_path):
    scene, opt, model, sampler = setup
    save_result(tmp_path / "result.npz", model, opt, "slab",
                skin=(sampler.rest_positions, scene.triangles, {"T": scene.target}))
    res = _play(setup, {"T": [1.0]}, result=load_result(tmp_path / "result.npz"), detail="residual")
    assert np.linalg.norm(res.skin_positions[0] - scene.target, axis=1).max() < SCULPT_M


def test_without_detail_nothing_changes(setup):
    scene, opt, model, sampler = setup
    plain = play(model, sampler, scene.triangles, opt, {"T": [0.0, 1.0]}, fixed_nodes=scene.fixed, fps=FPS,
                 mode="quasi_static")
    res = _play(setup, {"T": [0.0, 1.0]})
    assert res.detail == "none" and res.physics_skin is None and res.blendshape_mix is not None
    assert plain.blendshape_mix is None                   # no sculpts: no mix
    assert np.array_equal(res.skin_positions, plain.skin_positions)
    for row in res.frames + plain.frames:
        assert set(row) == ROWS_WITHOUT_DETAIL
    assert set(res.summary()) == set(plain.summary()) and "detail" not in res.summary()


def test_detail_needs_the_sculpts_and_a_known_name(setup):
    scene, opt, model, sampler = setup
    with pytest.raises(InputError, match="sculpt"):
        play(model, sampler, scene.triangles, opt, {"T": [1.0]}, fixed_nodes=scene.fixed, mode="quasi_static",
             detail="residual")
    with pytest.raises(InputError, match="playback detail"):
        _play(setup, {"T": [1.0]}, detail="fine")
    with pytest.raises(InputError, match="contact sheet frames"):
        _play(setup, {"T": [1.0]}, sheet_frames=[2])


def test_exports_carry_the_mix_and_the_contact_sheet(setup, tmp_path):
    from pxr import Usd, UsdGeom

    res = _play(setup, {"T": [0.0, 0.5, 1.0]}, detail="residual", out_dir=tmp_path)
    stage = Usd.Stage.Open(str(tmp_path / "playback.usda"))
    meshes = {p: UsdGeom.Mesh(stage.GetPrimAtPath(p)) for p in ("/Face/Skin", "/Face/BlendshapeMix",
                                                               "/Face/SkinPhysicsOnly")}
    for path, expected in zip(meshes, (res.skin_positions, res.blendshape_mix, res.physics_skin)):
        pts = meshes[path].GetPointsAttr()
        assert pts.GetTimeSamples() == [1.0, 2.0, 3.0], path
        assert np.allclose(np.array(pts.Get(3)), 100 * expected[2], atol=1e-4), path    # cm, float32
    assert "detail" in meshes["/Face/Skin"].GetPrim().GetDocumentation()
    assert meshes["/Face/SkinPhysicsOnly"].ComputeVisibility() == UsdGeom.Tokens.invisible
    summary = json.loads((tmp_path / "playback.json").read_text())
    assert summary["detail"] == "residual" and summary["frames"][2]["detailed_to_mix_max_cm"] < 100 * SCULPT_M
    assert summary["max_detailed_to_mix_max_cm"] == max(r["detailed_to_mix_max_cm"] for r in res.frames)
    assert "detailed_laplacian_ratio" in summary["frames"][2]
    assert (tmp_path / "contact_sheet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".*"))                 # no temporary files left behind


def test_contact_sheet_frames_and_no_half_written_sheet(setup, tmp_path, monkeypatch):
    import matplotlib.figure

    res = _play(setup, {"T": list(np.linspace(0.0, 1.0, 12))})
    assert list(default_sheet_frames(res)) == [0, 2, 3, 5, 6, 8, 9, 11]
    titles = []
    monkeypatch.setattr("fenics_face.shaded_render.write_contact_sheet",
                        lambda path, tri, frames, **kw: titles.extend(t for t, _ in frames))
    write_sheet(tmp_path / "sheet.png", res, setup[0].triangles, frames=[1, 12])
    assert titles == ["frame 1, t = 0.000 s", "frame 12, t = 0.458 s"]
    monkeypatch.undo()

    def broken(self, fname, **kw):
        with open(fname, "wb") as fh:
            fh.write(b"\x89PNG half")
        raise OSError("disk full")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", broken)
    with pytest.raises(OSError, match="disk full"):
        write_sheet(tmp_path / "sheet.png", res, setup[0].triangles)
    assert list(tmp_path.iterdir()) == []               # neither the sheet nor a temporary file


def test_frame_tets_pick_the_lowest_tet_holding_a_vertex():
    from box_meshes import make_box_mesh
    from fenics_face.playback.detail_frames import frame_tets

    points, tets = make_box_mesh()
    corners = points[tets]
    face_point = corners[7, [0, 1, 2]].mean(axis=0)               # on a face of tet 7 (inside the box or on it)
    inside = corners[11].mean(axis=0)                             # strictly inside tet 11 only
    outside = np.array([-1.0, -1.0, -1.0])                        # far outside: the hint is kept
    holders = [t for t in range(len(tets)) if np.all(np.linalg.solve(
        np.column_stack([np.ones(4), corners[t]]).T, np.r_[1.0, face_point]) >= -1e-12)]
    assert 7 in holders and len(holders) >= 2           # a shared face: the sampler could pick either
    for hint in holders:
        got = frame_tets(points, tets, np.array([face_point, inside, outside]), np.array([hint, 11, 5]))
        assert list(got) == [min(holders), 11, 5]
