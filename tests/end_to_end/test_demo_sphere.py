"""``demos/sphere.py``: the synthetic cheek (its own optimization) and a scene's result
played with the scene's [collider] / [playback] (the code path of ``fenics-face play``)."""
from __future__ import annotations

import contextlib
import io
import json

from demo_scripts import load_demo
from fenics_face.cli import main as cli_main
from shell_scenes import collider_sections, make_scene


def test_synthetic_cheek_quick(tmp_path, capsys):
    assert load_demo("sphere").main(["--quick", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "playback.json").read_text())
    assert len(summary["frames"]) == 14 and summary["contact"] is True
    assert summary["max_penetration_mm"] < 0.5
    for name in ("playback.xdmf", "playback.usda", "playback_strip.png", "result.npz", "scene_arrays.npz"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert "14 frames, max penetration" in capsys.readouterr().out


def test_scene_result_uses_the_scene_collider(tmp_path, capsys):
    scene = make_scene(tmp_path / "scene")
    scene.write_text(scene.read_text() + collider_sections())
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli_main(["optimize", str(scene), "--out", str(tmp_path / "result"), "--outer-iterations", "1"]) == 0
    out = tmp_path / "play"
    argv = ["--scene", str(scene), "--result", str(tmp_path / "result"), "--out", str(out)]
    assert load_demo("sphere").main(argv) == 0
    summary = json.loads((out / "playback.json").read_text())
    assert len(summary["frames"]) == 10 and summary["contact"] is True and summary["max_penetration_mm"] < 0.5
    assert len(list((out / "frames").glob("frame_*.obj"))) == 10
    assert "sphere of radius 1 cm" in capsys.readouterr().out
