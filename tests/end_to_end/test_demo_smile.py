"""``python demos/smile.py --quick`` end to end on the shipped ICT scene: the outputs the
issue lists exist and say what they should."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from demo_scripts import REPO, load_demo


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("smile")
    assert load_demo("smile").main(["--quick", "--out", str(out)]) == 0
    return out


def test_summary_has_the_table1_fields(demo_out):
    summary = json.loads((demo_out / "summary.json").read_text())
    assert set(summary["mesh"]) == {"surface_vertices", "nodes", "tets", "optimized_tets", "size_cm"}
    assert summary["mesh"]["surface_vertices"] == 3369        # the ICT mouth patch with the nose base
    assert 10.0 < summary["mesh"]["size_cm"] < 16.0            # the patch is about 13 cm across
    names = [t["name"] for t in summary["targets"]]
    assert names == ["Smile", "Frown"]
    # the search must find control nodes, and never more than the scene's budget per target
    from fenics_face.scene.scene_file import load_scene

    search = load_scene(REPO / "meshes" / "ict_mouth.toml").formulation.search
    for t in summary["targets"]:
        cap = search.budget(t["name"])
        assert 1 <= t["control_nodes"] <= cap
        assert 0.0 < t["mean_error_cm"] < t["max_error_cm"]
        # even the quick fit is a plausible piece of flesh (fenics_face.health)
        assert t["inverted_tets"] == 0 and t["tets_below_J_0_3"] == 0 and t["tets_above_stretch_3"] == 0
    assert summary["health_problems"] == []
    assert summary["wall_seconds"] > 0


def test_the_optimization_lowers_the_error(demo_out):
    with open(demo_out / "error_vs_time.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["wall_seconds", "stage", "target", "max_error_cm", "mean_error_cm", "objective"]
    summary = json.loads((demo_out / "summary.json").read_text())
    for t in summary["targets"]:
        initial = next(r for r in rows if r["stage"] == "initial" and r["target"] == t["name"])
        # the rest shape is the error of doing nothing; even the quick run must more than halve it
        assert t["mean_error_cm"] < 0.5 * float(initial["mean_error_cm"])


def test_all_outputs_are_written(demo_out):
    for name in ["summary.json", "error_vs_time.csv", "error_vs_time.png", "error_map_Smile.png",
                 "error_map_Frown.png", "face_Smile.png", "face_Frown.png", "result.npz", "result.xdmf", "result.h5",
                 "checkpoint.npz"]:
        assert (demo_out / name).stat().st_size > 0, name
    assert not list(demo_out.glob(".*")), "a temporary file was left behind"
    with np.load(demo_out / "result.npz") as r:
        assert np.all(r["mu"] > 0) and np.all(np.isfinite(r["lam"]))


def test_resume_of_the_finished_run_gives_the_same_table(demo_out, capsys):
    before = json.loads((demo_out / "summary.json").read_text())
    assert load_demo("smile").main(["--quick", "--out", str(demo_out), "--resume"]) == 0
    assert "resuming from" in capsys.readouterr().out
    after = json.loads((demo_out / "summary.json").read_text())
    for a, b in zip(before["targets"], after["targets"]):
        assert a["control_nodes"] == b["control_nodes"]
        assert b["mean_error_cm"] == pytest.approx(a["mean_error_cm"], rel=1e-9)
