"""The mesh outputs of a scene (fenics_face.io.mesh_report): mesh.json, mesh.xdmf, mesh.png,
flesh.npz, the Table 1 counts and `fenics-face mesh`, on the ICT patch's stored mesh."""
import json
from pathlib import Path

import pytest

from fenics_face.cli import main
from fenics_face.io.mesh_report import format_counts_table, write_mesh_outputs
from fenics_face.scene.scene_file import build_scene_mesh, load_scene

MESHES = Path(__file__).resolve().parents[2] / "meshes"
ICT_TOML = MESHES / "ict_mouth.toml"


@pytest.fixture(scope="module")
def ict():
    scene = load_scene(ICT_TOML)
    return scene, build_scene_mesh(scene)


def test_mesh_outputs_and_cli(ict, tmp_path, capsys):
    scene, sm = ict
    counts = write_mesh_outputs(scene, sm, tmp_path / "out")
    out = tmp_path / "out"
    assert sorted(f.name for f in out.iterdir()) == ["flesh.npz", "mesh.h5", "mesh.json", "mesh.png", "mesh.xdmf"]
    info = json.loads((out / "mesh.json").read_text())
    assert info["counts"] == counts == sm.counts
    assert info["quality"]["num_inverted"] == 0
    hist = info["quality"]["histogram"]
    assert sum(hist["min_dihedral_deg"]["counts"]) == counts["tets"] == sum(hist["radius_ratio"]["counts"])
    assert info["stored_mesh"] == str(MESHES / "ict_mouth_flesh_4.8mm.npz")
    assert (out / "mesh.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = format_counts_table(counts)
    assert table.splitlines()[0].split() == ["#Verts", "#Nodes", "#Tetras", "#OT", "Size(cm)"]
    assert table.splitlines()[1].split()[:2] == [str(counts["surface_vertices"]), str(counts["nodes"])]
    # the command: good scene -> table, bad scene -> message and exit code 2
    assert main(["mesh", str(ICT_TOML), "--out", str(tmp_path / "cli"), "--mesh-size-m", "0.008",
                 "--skin-tolerance-m", "0.004"]) == 0
    printed = capsys.readouterr().out
    assert "#Verts" in printed and "stored mesh" in printed and "ict_mouth_flesh_8mm.npz" in printed
    assert main(["mesh", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "cli2")]) == 2
    err = capsys.readouterr().err
    assert "missing.toml" in err and "not found" in err and "Traceback" not in err


def test_failed_output_leaves_nothing_half_written(ict, tmp_path, monkeypatch):
    import matplotlib.figure

    scene, sm = ict

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", boom)
    with pytest.raises(RuntimeError):
        write_mesh_outputs(scene, sm, tmp_path)
    names = sorted(f.name for f in tmp_path.iterdir())
    assert "mesh.png" not in names and "mesh.json" not in names
    assert all(not n.startswith(".") for n in names)  # no temporary files left
