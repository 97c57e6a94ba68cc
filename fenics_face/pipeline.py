"""The steps from a scene file to optimized, reported results, as small functions.

``fenics-face optimize`` calls them in order; ``demos/smile.py`` spells out setup_face's
pieces (as a tutorial) and calls the rest, so both run the same code. On one process or
under mpirun (the model distributed, docs/mpi.md).
"""
from __future__ import annotations

import dataclasses
import inspect
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mpi4py import MPI

from .errors import InputError
from .fem.model import FleshModel, Material
from .fem.skin_sampling import build_sampling_operator
from .optimize.formulation import Formulation
from .optimize.forward_maps import FaceProblem
from .optimize.observations import SkinObservation
from .optimize.optimizer import OptimizationResult, Optimizer
from .optimize.target_groups import TargetGroups
from .scene.scene_file import Scene, SceneMesh, build_scene_mesh
from .shaded_render import write_sculpt_beside_simulation
from .solvers.quasi_static import QuasiStaticSolver


@dataclass
class FaceSetup:
    """Everything built from a scene before optimizing."""

    scene: Scene
    scene_mesh: SceneMesh
    model: FleshModel             # of the degree the scene's [flesh] degree says
    solver: QuasiStaticSolver
    observation: SkinObservation
    problem: FaceProblem
    groups: TargetGroups | None = None   # the targets over groups of ranks (None: every target here)

    @property
    def control_candidates(self) -> np.ndarray:
        return self.scene_mesh.node_classes["control_candidates"]


def formulation_from_scene(scene: Scene, **overrides) -> Formulation:
    """The scene's formulation (its ``[optimization]``: a preset and what differs) with
    flat overrides (e.g. ``--quick``'s ``outer_iterations=2``).

    Parameters
    ----------
    scene : Scene
    **overrides
        Flat keys of the formulation (fenics_face.optimize.formulation).

    Returns
    -------
    Formulation

    Raises
    ------
    InputError
        Naming the scene's [optimization] and the key.
    """
    return scene.formulation.replace(f"{scene.source}: [optimization]", **overrides)


def setup_face(scene: Scene, formulation: Formulation | None = None, *, mesh_size: float | None = None,
               skin_tolerance: float | None = None, log=print, comm=None,
               groups: TargetGroups | None = None) -> FaceSetup:
    """Mesh the flesh, build the FE model at the initial material, locate the skin, and
    the FaceProblem of ``formulation`` (default: the scene's, ``formulation_from_scene``).

    ``mesh_size`` (m) and ``skin_tolerance`` (m) override the scene's: a coarser mesh
    follows the curved skin less closely, so it needs a larger tolerance. ``comm`` (default
    COMM_WORLD): the ranks of the model (collective): rank 0 meshes, the mesh goes to every
    rank, and the model is distributed over them (docs/mpi.md). ``groups``: the targets split
    over groups of ranks (``TargetGroups.split``): the model lives on this rank's group
    (``groups.comm``) and the problem holds the group's targets (``groups.mine``).
    """
    if groups is not None:
        comm = groups.comm
    comm = MPI.COMM_WORLD if comm is None else comm
    if mesh_size is not None:
        scene = dataclasses.replace(scene, mesh_size=mesh_size)
    if skin_tolerance is not None:
        scene = dataclasses.replace(scene, skin_tolerance=skin_tolerance)
    t0 = time.perf_counter()
    scene_mesh = _on_rank_zero(comm, lambda: build_scene_mesh(scene))
    mesh = scene_mesh.mesh
    origin = f"stored {scene_mesh.stored.name}" if scene_mesh.stored is not None else "meshed now"
    log(f"flesh mesh ({origin}): {len(mesh.points)} nodes, {len(mesh.tets)} tets "
        f"({scene_mesh.counts['optimized_tets']} optimized), {time.perf_counter() - t0:.1f} s")
    material = Material.uniform(len(mesh.tets), scene.youngs_modulus, scene.poisson_ratio)
    model = FleshModel(mesh.points, mesh.tets, material, degree=scene.degree, comm=comm)
    sampler = build_sampling_operator(model, scene.skin_vertices, tolerance=scene.skin_tolerance,
                                      source=scene.where("nodes", "skin_tolerance_m"))
    jaw = _jaw_setup(scene, scene_mesh)
    contact = surface_contact(scene, model, sampler)
    solver = _solver(scene, model, np.concatenate([np.flatnonzero(scene_mesh.node_classes["fixed"]),
                                                   jaw["mandible_nodes"]]), contact)
    observation = SkinObservation(sampler, scene.skin_triangles, scene.normal_weight, scene.laplacian_weight)
    targets = scene.targets if groups is None else {name: scene.targets[name] for name in groups.mine}
    jaw_args = {} if jaw["mandible_nodes"].size == 0 else jaw
    problem = FaceProblem(model, solver, observation, targets, optimized_tets=scene_mesh.optimized,
                          formulation=scene.formulation if formulation is None else formulation, **jaw_args)
    ranks = f" on {model.comm.size} ranks" if model.comm.size > 1 else ""
    log(f"model ready: P{model.degree}, {model.num_dofs} dofs{ranks}, skin sampled at {observation.num_vertices} "
        f"vertices (largest distance outside the tets {sampler.max_outside_distance * 1e3:.2f} mm), "
        f"{time.perf_counter() - t0:.1f} s")
    return FaceSetup(scene, scene_mesh, model, solver, observation, problem,
                     TargetGroups.single(comm, list(scene.targets)) if groups is None else groups)


# ---------------------------------------------------------------- the jaw and contact (issue 21)
# The glue that reads the scene's [jaw], [teeth] and [contact] (Scene.jaw, .jaw_poses, .teeth,
# .contact; SceneMesh.node_classes["mandible"]): a scene without them gets none of it.


def _jaw_setup(scene: Scene, scene_mesh: SceneMesh) -> dict:
    """FaceProblem's jaw arguments: mandible_nodes (empty without a [jaw]), jaw_poses and
    fit_jaw_pose (the scene's [jaw] pose = "fitted")."""
    mandible = scene_mesh.node_classes.get("mandible")
    jaw = getattr(scene, "jaw", None)
    if mandible is None or jaw is None:
        return {"mandible_nodes": np.zeros(0, dtype=np.int64)}
    return {"mandible_nodes": np.flatnonzero(mandible), "jaw_poses": dict(getattr(scene, "jaw_poses", None) or {}),
            "fit_jaw_pose": getattr(jaw, "pose", "teeth") == "fitted"}


def surface_contact(scene: Scene, model: FleshModel, sampler):
    """The scene's contact (its [contact]), or None: the skin's barrier against itself and, with
    [contact] teeth, the upper (obstacle 0, identity pose) and lower teeth (obstacle 1, posed per
    target by FaceProblem), kappa = barrier_stiffness(E, kappa_scale), dhat from the scene.

    Parameters
    ----------
    scene : Scene
    model : FleshModel
    sampler : SamplingOperator
        The skin's embedding (its B is the contact's).

    Returns
    -------
    SurfaceContact or None

    Raises
    ------
    InputError
        Under mpirun (contact runs on one rank), or [contact] teeth without [teeth].
    """
    settings = getattr(scene, "contact", None)
    with_self = getattr(settings, "self_contact", getattr(settings, "self", True))
    if settings is None or not (with_self or getattr(settings, "teeth", False)):
        return None
    from .fem.surface_contact import Obstacle, SurfaceContact, barrier_stiffness

    if model.comm.size > 1:
        raise InputError(f"{scene.source}: [contact]", "contact runs on one rank; run without mpirun")
    if not with_self:
        raise InputError(f"{scene.source}: [contact] self", "the teeth's contact comes with the skin's "
                                                            "self-contact (SurfaceContact): self = false is not "
                                                            "supported with teeth = true")
    obstacles = []
    if getattr(settings, "teeth", False):
        teeth = getattr(scene, "teeth", None)
        if teeth is None:
            raise InputError(f"{scene.source}: [contact] teeth", "needs the scene's [teeth]")
        obstacles = [Obstacle(teeth.upper_vertices, teeth.upper_triangles, "upper teeth"),
                     Obstacle(teeth.lower_vertices, teeth.lower_triangles, "lower teeth")]
    kappa = barrier_stiffness(scene.youngs_modulus, getattr(settings, "kappa_scale", 1.0))
    return SurfaceContact(scene.skin_vertices, scene.skin_triangles, sampler.global_matrix,
                          dhat_m=settings.dhat_m, kappa_pa=kappa, obstacles=obstacles)


def _solver(scene: Scene, model: FleshModel, constrained: np.ndarray, contact) -> QuasiStaticSolver:
    """The quasi-static solver of the constrained nodes (cranium and mandible), with ``contact``."""
    if contact is None:
        return QuasiStaticSolver(model, constrained)
    if "contact" not in inspect.signature(QuasiStaticSolver).parameters:
        raise InputError(f"{scene.source}: [contact]", "this build's quasi-static solver takes no contact")
    return QuasiStaticSolver(model, constrained, contact=contact)


def contact_figures(setup: "FaceSetup", skin_positions: np.ndarray, jaw) -> dict:
    """A fitted target's skin_self_intersections and teeth_penetration_mm (io.health.contact_health)
    for a scene with [contact] or [teeth]; {} for one without."""
    from .io.health import contact_health
    from .optimize.jaw_pose import rotation_matrix

    scene = setup.scene
    teeth = getattr(scene, "teeth", None)
    if getattr(scene, "contact", None) is None and teeth is None:
        return {}
    surfaces = None
    if teeth is not None:
        lower = np.asarray(teeth.lower_vertices, dtype=np.float64)
        if jaw is not None:
            lower = lower @ rotation_matrix(jaw.rotation_vector).T + jaw.translation
        surfaces = [(teeth.upper_vertices, teeth.upper_triangles), (lower, teeth.lower_triangles)]
    return contact_health(skin_positions, scene.skin_triangles, surfaces)


def _on_rank_zero(comm, make):
    """``make()`` on rank 0 and its result on every rank of ``comm``; an InputError it
    raises is raised on every rank (one rank: ``make()``)."""
    if comm.size == 1:
        return make()
    result = error = None
    if comm.rank == 0:
        try:
            result = make()
        except InputError as exc:
            error = (exc.source, exc.problem)
    result, error = comm.bcast((result, error), root=0)
    if error is not None:
        raise InputError(*error)
    return result


def optimize_face(setup: FaceSetup, *, log=print, checkpoint: Path | None = None,
                  resume: bool = False) -> OptimizationResult:
    """Control-node search, then the force / material fits of the setup's formulation
    (``setup.problem.formulation``), from the problem's initial material and fresh target
    states: two calls on one setup give the same result.

    With ``checkpoint`` (a file, e.g. ``OUT/checkpoint.npz``) the state is saved after the
    search and after each outer iteration; ``resume`` continues from it. With the setup's
    targets in several groups (``setup_face(groups=...)``) each group fits its share, one
    checkpoint file per group, and the result holds every target, on every rank.
    """
    groups = setup.groups or TargetGroups.single(setup.model.comm, list(setup.problem.targets))
    if groups.is_grouped:
        log = _group_log(log, groups)
    result = Optimizer(setup.problem, setup.control_candidates, log=log, checkpoint=checkpoint, resume=resume,
                       groups=groups).run()
    split = {}
    if groups.is_grouped:
        result = _gathered(setup, result)
        waited = groups.gather(groups.comm.allgather(round(groups.waited_seconds, 1)))
        split = dict(target_groups=tuple(groups.gather(groups.mine)),
                     waited_seconds=tuple(s for part in waited for s in part))
    return dataclasses.replace(result, peak_memory_mb=_peak_memory_mb(groups), **split)


def _peak_memory_mb(groups: TargetGroups) -> tuple:
    """Every rank's peak resident memory so far (MB), group by group (collective)."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0      # Linux: kB
    return tuple(round(mb, 1) for part in groups.gather(groups.comm.allgather(own)) for mb in part)


def _group_log(log, groups: TargetGroups):
    """``log`` on the first rank of every group, each line prefixed by its group."""
    if groups.comm.rank != 0:
        return lambda *args, **kwargs: None
    return lambda line="", *args, **kwargs: log(f"[targets {', '.join(groups.mine)}] {line}", *args, **kwargs)


def _gathered(setup: FaceSetup, result: OptimizationResult) -> OptimizationResult:
    """Every group's targets, progress and wall time in one result, on every rank (collective):
    targets in scene order, dof arrays in this rank's numbering."""
    model, groups = setup.model, setup.groups
    mine = {name: dataclasses.replace(o, u=model.gather_dofs(o.u)) for name, o in result.targets.items()}
    parts = groups.gather((mine, result.progress, result.wall_seconds))
    outcomes = {name: o for targets, _, _ in parts for name, o in targets.items()}
    targets = {name: dataclasses.replace(outcomes[name], u=model.dofs_of(outcomes[name].u)) for name in groups.names}
    progress = sorted((row for _, rows, _ in parts for row in rows), key=lambda row: row["wall_seconds"])
    return dataclasses.replace(result, targets=targets, progress=progress,
                               wall_seconds=max(seconds for _, _, seconds in parts))


def write_outputs(out: Path, setup: FaceSetup, result: OptimizationResult) -> dict:
    """summary.json (Table 1 row and health report), error_vs_time.csv/png, error maps, shaded
    faces (sculpt beside simulation, face_TARGET.png),
    result.npz and result.xdmf under ``out`` (collective: rank 0 writes all but the XDMF
    files, which the ranks write together)."""
    from .io import health, report, result_files

    out = Path(out)
    scene, model = setup.scene, setup.model
    first = model.comm.rank == 0
    mu_start = setup.problem.initial_material.mu
    state = {name: (model.to_nodal(o.u), o.forces, scene.targets[name], o.skin_positions)
             for name, o in result.targets.items()}
    checked = health.health_report(model.points, model.tets, scene.skin_vertices, scene.skin_triangles, state,
                                   result.material.mu, result.material.lam, mu_start)
    for name, o in result.targets.items():
        checked["targets"][name].update(o.site_checks)     # (Optimizer: the control sites' health)
        checked["targets"][name].update(contact_figures(setup, o.skin_positions, getattr(o, "jaw", None)))
    if first:
        out.mkdir(parents=True, exist_ok=True)
        report.write_progress(out, result.progress)
        for name, o in result.targets.items():
            report.write_error_map(out / f"error_map_{name}.png", name, scene.skin_vertices, scene.skin_triangles,
                                   scene.targets[name], o.skin_positions, o.errors_cm)
            write_sculpt_beside_simulation(out / f"face_{name}.png", name, scene.skin_triangles,
                                           scene.targets[name], o.skin_positions, o.errors_cm)
    result_files.save_result(out / "result.npz", model, result, scene.name,
                             mesh_size=scene.mesh_size, skin_tolerance=scene.skin_tolerance,
                             skin=(scene.skin_vertices, scene.skin_triangles, scene.targets), mu_start=mu_start)
    result_files.write_result_xdmf(out, model, result)
    summary = report.summary_dict(setup.scene_mesh.counts, result, checked)
    if first:
        report.write_summary(out, summary)   # last: its presence means the folder is complete
    return summary
