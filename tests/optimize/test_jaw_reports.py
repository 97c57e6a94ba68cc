"""The mouth's figures in the reports: skin self-intersections, teeth penetration, jaw_pose
(fenics_face.io.health.contact_health, io.report.summary_dict) and the pipeline's jaw glue."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from fenics_face.io import health, report
from fenics_face.optimize.jaw_pose import JawState
from fenics_face.optimize.optimizer import OptimizationResult, TargetOutcome
from fenics_face.pipeline import _jaw_setup, surface_contact


def two_sheets(offset_z: float):
    """Two unit-ish triangles (m): a flat one at z = 0 and a vertical one through it when
    offset_z < 0.5 cm (it spans z = offset_z - 0.5 cm .. offset_z + 0.5 cm)."""
    V = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0],
                  [0.002, 0.002, offset_z - 0.005], [0.002, 0.002, offset_z + 0.005], [0.003, 0.003, offset_z]])
    return V, np.array([[0, 1, 2], [3, 4, 5]])


def cube(centre, half):
    """A closed, outward cube surface (8 vertices, 12 triangles)."""
    c = np.asarray(centre, float)
    V = c + half * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, F


def test_skin_self_intersections_counts_crossing_pairs():
    V, F = two_sheets(0.0)
    assert health.skin_self_intersections(V, F) >= 1
    V, F = two_sheets(0.01)          # lifted clear of the flat one
    assert health.skin_self_intersections(V, F) == 0


def test_contact_health_and_its_problems():
    V, F = two_sheets(0.01)
    teeth = [cube([0.0, 0.0, 0.0], 0.0005), cube([0.05, 0, 0], 0.001)]   # vertex 0 is 0.5 mm inside the first
    figures = health.contact_health(V, F, teeth)
    assert figures["skin_self_intersections"] == 0
    assert abs(figures["teeth_penetration_mm"] - 0.5) < 1e-9
    assert "teeth_penetration_mm" not in health.contact_health(V, F, None)
    target = {"inverted_tets": 0, "tets_below_J_0_3": 0, "tets_above_stretch_3": 0, "min_J": 0.9, "max_stretch": 1.1,
              "max_flesh_displacement_m": 0.001, "max_sculpt_displacement_m": 0.001}
    material = {"nu": [0.4, 0.4], "mu_over_start": [1.0, 1.0]}
    assert health.problems({"targets": {"a": {**target, "skin_self_intersections": 0, "teeth_penetration_mm": 0.0}},
                            "material": material}) == []
    found = health.problems({"targets": {"a": {**target, "skin_self_intersections": 3, "teeth_penetration_mm": 0.5}},
                             "material": material})
    assert len(found) == 2 and "ITSELF" in found[0] and "TEETH" in found[1]


def outcome(name, jaw=None):
    return TargetOutcome(name, np.arange(2), np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(6), np.zeros((3, 3)),
                         np.array([0.1, 0.2, 0.3]), jaw)


def test_summary_jaw_pose_only_with_a_jaw():
    counts = {"surface_vertices": 3, "nodes": 2, "tets": 1, "optimized_tets": 1, "size_cm": 1.0}
    jaw = JawState(np.radians([0.0, 0.0, 12.0]), np.array([0.0, -0.004, 0.001]), teeth_residual_m=2e-5)
    summary = report.summary_dict(counts, OptimizationResult({"a": outcome("a", jaw), "b": outcome("b")},
                                                             material=None))
    pose = summary["targets"][0]["jaw_pose"]
    assert set(pose) == {"rotation_deg", "axis", "translation_m", "teeth_residual_cm"}
    assert abs(pose["rotation_deg"] - 12.0) < 1e-12 and np.allclose(pose["axis"], [0, 0, 1])
    assert pose["translation_m"] == [0.0, -0.004, 0.001] and abs(pose["teeth_residual_cm"] - 2e-3) < 1e-15
    assert "jaw_pose" not in summary["targets"][1]


def test_pipeline_glue_without_a_jaw_builds_nothing():
    scene = SimpleNamespace(source="table1.toml")        # no jaw, teeth or contact fields at all
    mesh = SimpleNamespace(node_classes={"fixed": np.array([True, False])})
    assert _jaw_setup(scene, mesh)["mandible_nodes"].size == 0
    assert surface_contact(scene, None, None) is None
    mesh.node_classes["mandible"] = np.array([False, True])
    scene.jaw, scene.jaw_poses = SimpleNamespace(pose="fitted"), {}
    jaw = _jaw_setup(scene, mesh)
    assert list(jaw["mandible_nodes"]) == [1] and jaw["fit_jaw_pose"] and jaw["jaw_poses"] == {}
