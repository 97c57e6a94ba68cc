"""The scaling benchmark's core on the small analytic shell scene at two coarse sizes."""
from __future__ import annotations

import csv

import numpy as np
import pytest

from fenics_face.bench import scale as bench_scale
from fenics_face.errors import InputError
from fenics_face.scene.analytic_scene import analytic_target, shell_patch
from fenics_face.scene.scene_file import scene_from_arrays


@pytest.fixture(scope="module")
def shell():
    v, t = shell_patch()
    return scene_from_arrays("shell", v, t, {"Bump": analytic_target(v), "Flat": v.copy()},
                             thickness=0.01, mesh_size=0.01, optimized_distance=0.01)


@pytest.fixture(scope="module")
def rows(shell):
    return bench_scale.run_scale(shell, [0.014, 0.01], target="Bump", outer_iterations=1,
                                 overrides=dict(force_iterations=2, material_iterations=1), log=lambda s: None)


def test_rows_cover_each_size_and_reduce_the_error(rows, shell):
    initial_cm = 100 * np.linalg.norm(shell.targets["Bump"] - shell.skin_vertices, axis=1)
    assert [r.mesh_size_m for r in rows] == [0.014, 0.01]
    assert [r.skin_tolerance_m for r in rows] == [pytest.approx(0.007), pytest.approx(0.005)]
    assert rows[0].tets < rows[1].tets          # finer mesh, more tets
    for r in rows:
        assert not r.status.startswith("error"), r.status
        assert r.control_nodes > 0 and r.optimized_tets > 0
        assert r.mean_error_cm < 0.5 * initial_cm.mean()
        assert r.max_error_cm >= r.mean_error_cm
        assert r.setup_seconds > 0 and r.optimize_seconds > 0 and r.forward_solves > 0


def test_single_target_scene_drops_the_others(shell):
    one = bench_scale.single_target_scene(shell, "Bump")
    assert list(one.targets) == ["Bump"] and list(shell.targets) == ["Bump", "Flat"]
    with pytest.raises(InputError, match="Nope"):
        bench_scale.single_target_scene(shell, "Nope")


def test_csv_and_plot(rows, tmp_path):
    csv_path, png_path = bench_scale.write_outputs(tmp_path, rows, "shell")
    with open(csv_path, newline="") as fh:
        got = list(csv.DictReader(fh))
    assert tuple(got[0]) == bench_scale.CSV_COLUMNS
    assert [int(r["tets"]) for r in got] == [r.tets for r in rows]
    assert [float(r["mean_error_cm"]) for r in got] == pytest.approx([r.mean_error_cm for r in rows])
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "mean err (cm)" in bench_scale.to_text(rows)
