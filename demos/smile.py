# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Smile and Frown on a real face: the paper's optimization, end to end
#
# This demo illustrates how to:
#
# - read a scene: a sculpted skin patch, its target shapes and the flesh settings,
# - build the flesh under the skin as tetrahedra, the Neo-Hookean model on them and the
#   embedded skin,
# - solve one quasi-static equilibrium,
# - find sparse control nodes and fit their loads and the per-tet materials so that the
#   simulated skin matches each sculpt (the alternation of the paper),
# - write the report (Table 1, error maps, error against time, the result playback reads)
#   and check that the fitted flesh is healthy.
#
# It reproduces Table 1 of "Example-based Data Optimization for Facial Simulation"
# (Schwartzman & Romeo) on the ICT FaceKit mouth patch shipped in `meshes/`, with two
# sculpted targets, Smile and Frown. Run it with
#
# ```
# python demos/smile.py            # the full run (several minutes on 2 cores)
# python demos/smile.py --quick    # a coarse, short version (about 20 s)
# python demos/smile.py --resume   # continue an interrupted run from its checkpoint
# python demos/smile.py --scene S  # another scene file (default meshes/ict_mouth.toml)
# ```
#
# Every step below is a function; `main` at the end runs them in order.

# %%
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from fenics_face import (
    FaceProblem,
    FaceSetup,
    FleshModel,
    Material,
    Optimizer,
    QuasiStaticSolver,
    SkinObservation,
    build_sampling_operator,
    build_scene_mesh,
    formulation_from_scene,
    load_scene,
    write_outputs,
)
from fenics_face.errors import FenicsFaceError
from fenics_face.io import health
from fenics_face.io.report import table1
from fenics_face.presets import QUICK_SETTINGS, quick_mesh

REPO = Path(__file__).resolve().parents[1]

# %% [markdown]
# ## The scene
#
# A scene file (TOML) names the neutral skin and its sculpted targets, the tissue
# thickness (the skull is the skin's inward offset by it), the mesh size, which nodes are
# fixed (the skull layer) and which may carry control loads, and the initial material
# (E = 60 kPa, nu = 0.4: the paper's flesh). `--quick` coarsens the mesh to 8 mm tets, which
# follow the curved skin less closely: skin vertices may then lie up to 4 mm outside the
# tets (their weights are extrapolated).
#
# Its `[optimization]` table is the fit's *formulation*: the sound preset (held control
# sites with kernel loads, fitted jointly with soft-tissue materials inside tet barriers)
# and what this scene changes (its control-node budgets); `formulation = "paper"` would
# fit the poster's way. `--quick` also shortens the fit (fewer, shorter outer iterations:
# `fenics_face.presets.QUICK_SETTINGS`).


# %%
def read_scene(path, quick: bool):
    scene = load_scene(path)
    print(f"scene {scene.name}: {len(scene.skin_vertices)} skin vertices, targets {', '.join(scene.targets)}")
    print(scene.formulation.describe())
    if quick:
        scene = dataclasses.replace(scene, **quick_mesh(scene),
                                    formulation=formulation_from_scene(scene, **QUICK_SETTINGS))
    return scene


# %% [markdown]
# ## The flesh mesh, the model and the embedded skin
#
# The flesh is the layer between the skin and the skull, tetrahedralized coarser than the
# skin (the shipped scene uses a stored mesh, the same on every machine). Its nodes come
# classified: the skull-side nodes are fixed, every other node is a control candidate, and
# the tets near moving skin are the ones whose material is optimized.
#
# `FleshModel` is the finite-element model: a P1 (or, with `[flesh] degree = 2`, P2)
# displacement on the tets and per-tet Lamé fields, with every form derived from the one
# Neo-Hookean energy in `fenics_face.forms`. `QuasiStaticSolver` holds the fixed nodes and
# solves the equilibrium by Newton's method. The skin is *embedded*: each skin vertex is
# located in a tet and follows it through the sampling operator B (x = X + B u), and
# `SkinObservation` stacks what the fit compares with the sculpt (positions and, with
# `normal_weight_m`, face normals). `FaceProblem` puts them together with the targets.


# %%
def build_face(scene, log) -> FaceSetup:
    t0 = time.perf_counter()
    scene_mesh = build_scene_mesh(scene)
    mesh = scene_mesh.mesh
    log(f"flesh mesh: {len(mesh.points)} nodes, {len(mesh.tets)} tets ({scene_mesh.counts['optimized_tets']} "
        f"optimized), {time.perf_counter() - t0:.1f} s")
    material = Material.uniform(len(mesh.tets), scene.youngs_modulus, scene.poisson_ratio)
    model = FleshModel(mesh.points, mesh.tets, material, degree=scene.degree)
    solver = QuasiStaticSolver(model, np.flatnonzero(scene_mesh.node_classes["fixed"]))
    sampler = build_sampling_operator(model, scene.skin_vertices, tolerance=scene.skin_tolerance,
                                      source=scene.where("nodes", "skin_tolerance_m"))
    observation = SkinObservation(sampler, scene.skin_triangles, scene.normal_weight, scene.laplacian_weight)
    problem = FaceProblem(model, solver, observation, scene.targets, optimized_tets=scene_mesh.optimized,
                          formulation=scene.formulation)
    log(f"model: P{model.degree}, {model.num_dofs} dofs, skin sampled at {observation.num_vertices} vertices")
    return FaceSetup(scene, scene_mesh, model, solver, observation, problem)


# %% [markdown]
# ## One quasi-static solve
#
# Before optimizing, one equilibrium: a 0.1 N point force on the free node nearest the skin
# vertex that the first target moves most, along that move. Forces are *dof arrays*
# (`model.to_dofs` turns (N, 3) nodal vectors into one); Newton converges to a relative
# residual of 1e-10. A separate solver is used so that the optimization below starts as
# it would without this step.


# %%
def solve_once(setup: FaceSetup, log) -> None:
    scene, model = setup.scene, setup.model
    fixed = setup.scene_mesh.node_classes["fixed"]
    move = next(iter(scene.targets.values())) - scene.skin_vertices
    k = int(np.argmax(np.linalg.norm(move, axis=1)))
    free = np.flatnonzero(~fixed)
    node = free[np.argmin(np.linalg.norm(model.points[free] - scene.skin_vertices[k], axis=1))]
    forces = np.zeros((model.num_nodes, 3))
    forces[node] = 0.1 * move[k] / np.linalg.norm(move[k])
    result = QuasiStaticSolver(model, np.flatnonzero(fixed)).solve(model.to_dofs(forces))
    skin = setup.observation.sampler.positions(result.u)
    log(f"one solve: 0.1 N on node {node}, {result.iterations} Newton iterations, skin moved up to "
        f"{1e3 * np.linalg.norm(skin - scene.skin_vertices, axis=1).max():.2f} mm")


# %% [markdown]
# ## The control search and the alternation
#
# `Optimizer.run` does the paper's two stages:
#
# 1. **Control nodes.** On the model linearized at rest, a greedy search adds, one round at
#    a time, the candidate whose nodal force would lower the (ridge-regularized) linear fit
#    the most, up to the scene's budget (130 for Smile, 53 for Frown, the paper's counts);
#    the control nodes are those whose force exceeds a threshold (the paper's rule).
# 2. **The fit.** Per outer iteration, Levenberg–Marquardt over the control sites and the
#    per-tet materials of both targets together (the paper's E_f and E_m, with its
#    tet-neighbour Laplacian), relaxing both regularizations each time. The shipped scene
#    holds each site at a displacement and loads the flesh around it with a kernel force,
#    both unknowns; the force the hold needs beyond that load is penalized, so the fit ends
#    at a kernel-load equilibrium that is stable with the sites held, exactly what playback
#    drives. Every evaluation is a full nonlinear equilibrium; the Jacobians reuse the
#    factorized tangent.
#
# The problem carries the scene's formulation (`--quick`: QUICK_SETTINGS shortens it). A
# checkpoint is written after the search and after each outer iteration; `--resume`
# continues from it.


# %%
def optimize(setup: FaceSetup, out: Path, resume: bool, log):
    optimizer = Optimizer(setup.problem, setup.control_candidates, log=log,
                          checkpoint=out / "checkpoint.npz", resume=resume)
    return optimizer.run()


# %% [markdown]
# ## The report and the health check
#
# `write_outputs` writes `summary.json` (the Table 1 row and the health report),
# `error_vs_time.csv/.png`, an error map per target (target, simulated, error in cm, as the
# paper's Figure 1), `result.npz` (what playback needs: `demos/sphere.py --result`,
# `fenics-face play`) and `result.xdmf` for ParaView. The health report says whether the
# fitted state is a plausible piece of flesh: the smallest tet volume ratio, inverted and
# crushed tets, the largest stretch and control force, the materials.


# %%
def report(setup: FaceSetup, result, out: Path) -> None:
    summary = write_outputs(out, setup, result)
    print()
    print(table1(summary))
    print(health.format_health(health.from_summary(summary)))    # min J, crushed tets, forces, materials
    print("paper (Table 1): Smile 130 CN 0.34/0.06 cm, Frown 53 CN 0.26/0.03 cm, about 1.5 h")
    print(f"results written to {out.resolve()}")


# %% [markdown]
# ## Running the steps

# %%
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Smile and Frown on a real face: the paper's optimization, "
                                                 "end to end.")
    parser.add_argument("--scene", default=str(REPO / "meshes" / "ict_mouth.toml"), help="scene TOML")
    parser.add_argument("--out", default="results", help="output folder (default: results/)")
    parser.add_argument("--quick", action="store_true", help="coarse mesh, few iterations (< 1 min)")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run from OUT/checkpoint.npz")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()

    def log(line: str) -> None:        # progress lines, stamped with the elapsed wall time
        print(f"[{time.perf_counter() - t0:6.1f} s] {line}", flush=True)

    out = Path(args.out)
    try:
        scene = read_scene(args.scene, args.quick)
        setup = build_face(scene, log)
        solve_once(setup, log)
        result = optimize(setup, out, args.resume, log)
        report(setup, result, out)
    except FenicsFaceError as exc:
        print(f"smile.py: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nsmile.py: interrupted; run again with --resume to continue from {args.out}/checkpoint.npz",
              file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
