"""The steps from a scene file to optimized, reported results, as small functions.

``demos/smile.py`` calls them one by one (as a tutorial) and ``fenics-face optimize`` calls
them in the same order, so both run the same code.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .displacement_degree import build_model, build_solver
from .forward_maps import FaceProblem
from .model import CompiledFlesh, Material
from .observations import SkinObservation
from .optimize import OptimizationResult, OptimizationSettings, Optimizer
from .quasi_static import QuasiStaticSolver
from .scene import Scene, SceneMesh, build_scene_mesh
from .skin import build_sampling_operator


@dataclass
class FaceSetup:
    """Everything built from a scene before optimizing."""

    scene: Scene
    scene_mesh: SceneMesh
    model: CompiledFlesh          # FleshModel (P1) or P2FleshModel, as the scene's [flesh] degree says
    solver: QuasiStaticSolver
    observation: SkinObservation
    problem: FaceProblem

    @property
    def control_candidates(self) -> np.ndarray:
        return self.scene_mesh.node_classes["control_candidates"]


def settings_from_scene(scene: Scene, **overrides) -> OptimizationSettings:
    """OptimizationSettings from the scene's [optimization] table, with overrides."""
    settings = OptimizationSettings(**{**scene.optimization, **overrides})
    settings.validate(f"{scene.source}: [optimization]")
    return settings


def setup_face(scene: Scene, *, mesh_size: float | None = None, skin_tolerance: float | None = None,
               log=print) -> FaceSetup:
    """Mesh the flesh, build the FE model at the initial material, locate the skin.

    ``mesh_size`` (m) and ``skin_tolerance`` (m) override the scene's: a coarser mesh
    follows the curved skin less closely, so it needs a larger tolerance.
    """
    if mesh_size is not None:
        scene = dataclasses.replace(scene, mesh_size=mesh_size)
    if skin_tolerance is not None:
        scene = dataclasses.replace(scene, skin_tolerance=skin_tolerance)
    t0 = time.perf_counter()
    scene_mesh = build_scene_mesh(scene)
    mesh = scene_mesh.mesh
    origin = f"stored {scene_mesh.stored.name}" if scene_mesh.stored is not None else "meshed now"
    log(f"flesh mesh ({origin}): {len(mesh.points)} nodes, {len(mesh.tets)} tets "
        f"({scene_mesh.counts['optimized_tets']} optimized), {time.perf_counter() - t0:.1f} s")
    material = Material.uniform(len(mesh.tets), scene.youngs_modulus, scene.poisson_ratio)
    model = build_model(mesh.points, mesh.tets, material, scene.degree)
    solver = build_solver(model, np.flatnonzero(scene_mesh.node_classes["fixed"]))
    sampler = build_sampling_operator(model, scene.skin_vertices, tolerance=scene.skin_tolerance,
                                      source=scene.where("nodes", "skin_tolerance_m"))
    observation = SkinObservation(sampler, scene.skin_triangles, scene.normal_weight)
    problem = FaceProblem(model, solver, observation, scene.targets, optimized_tets=scene_mesh.optimized)
    log(f"model ready: P{model.degree}, {model.num_dofs} dofs, skin sampled at {observation.num_vertices} vertices "
        f"(largest distance outside the tets {sampler.max_outside_distance * 1e3:.2f} mm), "
        f"{time.perf_counter() - t0:.1f} s")
    return FaceSetup(scene, scene_mesh, model, solver, observation, problem)


def optimize_face(setup: FaceSetup, settings: OptimizationSettings, *, log=print,
                  checkpoint: Path | None = None, resume: bool = False) -> OptimizationResult:
    """Control-node search, then alternating force / material LM.

    With ``checkpoint`` (a file, e.g. ``OUT/checkpoint.npz``) the state is saved after the
    search and after each outer iteration; ``resume`` continues from it.
    """
    return Optimizer(setup.problem, settings, setup.control_candidates, log=log,
                     checkpoint=checkpoint, resume=resume).run()


def write_outputs(out: Path, setup: FaceSetup, result: OptimizationResult) -> dict:
    """summary.json, error_vs_time.csv/png, error maps, result.npz and result.xdmf under ``out``."""
    from . import report, result_io

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scene = setup.scene
    report.write_progress(out, result.progress)
    for name, o in result.targets.items():
        report.write_error_map(out / f"error_map_{name}.png", name, scene.skin_vertices, scene.skin_triangles,
                               scene.targets[name], o.skin_positions, o.errors_cm)
    result_io.save_result(out / "result.npz", setup.model, result, scene.name,
                          mesh_size=scene.mesh_size, skin_tolerance=scene.skin_tolerance)
    result_io.write_result_xdmf(out, setup.model, result)
    summary = report.summary_dict(setup.scene_mesh.counts, result)
    report.write_summary(out, summary)   # last: its presence means the folder is complete
    return summary
