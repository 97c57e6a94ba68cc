# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # A mouth rig: every shape fitted on one flesh, then played by a captured performance
#
# This demo illustrates how to:
#
# - take a rig scene: one flesh (with a jaw, teeth and lip contact) and many sculpted
#   shapes, each a target with its own control sites, loads and jaw pose,
# - fit all the targets together, split over groups of MPI ranks (one material field: the
#   material step sums every target's part across the groups),
# - check that every fitted state is plausible flesh,
# - play a Live Link Face capture (ARKit names) through the fitted rig, with dynamics, lip
#   and teeth contact, and the sculpts' residual detail carried on the simulated skin.
#
# Run it with
#
# ```
# mpirun -n 2 python demos/rig.py          # the rig's 15 targets (see meshes/ict_rig.toml)
# python demos/rig.py --quick              # three targets, short fit and 1 s of the performance
# python demos/rig.py --resume             # continue an interrupted fit from its checkpoint
# mpirun -n 2 python demos/rig.py --scene meshes/ict_face_rig.toml   # the whole face: 26 shapes
# ```
#
# Under mpirun the fit runs on every rank; the playback (contact runs on one rank) is then
# the printed `fenics-face play` command.

# %%
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mpi4py import MPI

from fenics_face import formulation_from_scene, load_scene, optimize_face, play_scene, setup_face, write_outputs
from fenics_face.errors import FenicsFaceError
from fenics_face.io.health import format_health, from_summary
from fenics_face.io.report import table1
from fenics_face.optimize.target_groups import TargetGroups
from fenics_face.presets import QUICK_SETTINGS
from fenics_face.scene.scene_file import with_targets

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "meshes" / "ict_rig.toml"
PERFORMANCE = REPO / "meshes" / "performances" / "mouth_rig_livelink.csv"
#: ``--quick``: the neutral (what all weights 0 play), a smile half and the funnel
QUICK_TARGETS = ("neutral", "mouthSmile_L", "mouthFunnel")
#: ``--quick``: the first second of the performance (its smile)
QUICK_FRAMES = 24

# %% [markdown]
# ## The rig
#
# `meshes/ict_rig.toml` is the mouth scene of `meshes/ict_lips.toml` (the lips apart at rest,
# the inner lip surface, rigid teeth, a mandible) with every shape that moves this skin and
# that the scene can pose. Its rest is the neutral with the jaw 0.3 open, so the neutral is
# a target too, and `[playback] base = "neutral"` makes all weights 0 play it. `--quick`
# keeps three targets (`with_targets`: the scene as if it listed only them) and shortens the
# fit (`fenics_face.presets.QUICK_SETTINGS`); the stored flesh mesh is the same.
# `--scene meshes/ict_face_rig.toml` takes the whole face instead (the brows, cheeks and nose
# too, with jawOpen and jawOpen + mouthClose: all 26 of ICT's shapes, L and R apart).


# %%
def read_rig(quick: bool, path: Path = SCENE):
    scene = load_scene(path)
    if quick:
        scene = with_targets(scene, QUICK_TARGETS)
    formulation = formulation_from_scene(scene, **(QUICK_SETTINGS if quick else {}))
    return scene, formulation


# %% [markdown]
# ## The fit, in target groups
#
# `TargetGroups.of_scene` puts each rank in a group with its share of the targets (one group
# per rank, at most one per target), the shares balanced by each target's estimated cost
# (the square of its sculpt's largest skin move: a jaw opening costs several smiles). Each
# group fits its targets' control sites and loads on its own copy of the model; the shared
# material step sums every target's residual and Jacobian across the groups, so one rank
# and K ranks fit the same rig. The checkpoint
# (after the control search and each outer iteration, one file per group) lets `--resume`
# continue without redoing a finished target's work.


# %%
def fit(scene, formulation, out: Path, resume: bool, log):
    world = MPI.COMM_WORLD
    groups = TargetGroups.of_scene(world, scene)
    log(f"{len(scene.targets)} targets on {world.size} rank(s) in {groups.count} group(s)")
    setup = setup_face(scene, formulation, log=log, groups=groups)
    say = print if groups.comm.rank == 0 else (lambda *a, **k: None)     # each group reports its own targets
    result = optimize_face(setup, checkpoint=out / "checkpoint.npz", resume=resume, log=say)
    return setup, result, groups


# %% [markdown]
# ## The report and the health of every state
#
# `write_outputs` writes the Table 1 rows (one per target: control nodes, max / mean error in
# cm, the jaw pose and its teeth residual), the health of every fitted state (min J,
# inverted, crushed and torn tets, skin self-intersections, teeth penetration, materials),
# the error maps, the sculpt beside the simulation and `result.npz`, which playback reads.


# %%
def report(setup, result, out: Path, log) -> dict:
    summary = write_outputs(out, setup, result)
    log("\n" + table1(summary))
    log(format_health(from_summary(summary)))
    return summary


# %% [markdown]
# ## Playback of a captured performance
#
# The Live Link Face CSV names ARKit's shapes (`MouthSmileLeft`, `JawLeft`, ...); they map to
# the rig's targets (`mouthSmile_L`, `jawLeft`, ...), the columns the rig lacks are listed in
# one warning, and the capture's timecodes are resampled to the playback's 24 fps. Each
# frame holds every target's control sites at its weight times their fitted displacement,
# the jaw at the blend of the targets' poses, and the skin out of itself and the teeth;
# `detail = "residual"` adds each sculpt's residual, carried by the flesh's rotations.


# %%
def play(scene: Path, out: Path, quick: bool, log):
    played = play_scene(scene, out, out / "playback", weights=str(PERFORMANCE), detail="residual",
                        frames=QUICK_FRAMES if quick else None, log=log,
                        progress=lambda k, n, row: log(f"frame {k}/{n}: {row.get('substeps', 1)} substep(s)"))
    s = played.summary()
    log(f"played {len(s['frames'])} frames in {s['wall_seconds']:.0f} s: at most {s.get('max_substeps', 1)} "
        f"substeps a frame; lips {s.get('max_lip_penetration_mm', 0.0):.3f} mm and teeth "
        f"{s.get('max_teeth_penetration_mm', 0.0):.3f} mm deep at worst; the detailed skin "
        f"{s.get('max_detailed_to_mix_max_cm', 0.0):.3f} cm and the physics alone "
        f"{s.get('max_physics_to_mix_max_cm', 0.0):.3f} cm from the plain blendshape mix")
    return played


# %%
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="A mouth rig fitted on one flesh and played by a performance")
    parser.add_argument("--out", default="results_rig", help="output folder (default: results_rig/)")
    parser.add_argument("--quick", action="store_true", help="three targets, a short fit, 1 s of playback")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted fit from OUT/checkpoint.npz")
    parser.add_argument("--scene", type=Path, default=SCENE,
                        help="the rig scene (default: meshes/ict_rig.toml; meshes/ict_face_rig.toml: the whole face)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    t0 = time.perf_counter()
    first = MPI.COMM_WORLD.rank == 0

    def log(line: str = "") -> None:
        if first:
            print(f"[{time.perf_counter() - t0:7.1f} s] {line}", flush=True)

    try:
        scene, formulation = read_rig(args.quick, args.scene)
        setup, result, groups = fit(scene, formulation, out, args.resume, log)
        if groups.index == 0:                  # the first group writes every target's results
            report(setup, result, out, log)
    except FenicsFaceError as exc:
        print(f"demos/rig.py: error: {exc}", file=sys.stderr)
        return 2
    if MPI.COMM_WORLD.size > 1:
        log(f"playback (one rank): fenics-face play {args.scene} --result {out} --out {out / 'playback'} "
            f"--weights {PERFORMANCE} --detail residual")
    else:
        try:
            play(args.scene, out, args.quick, log)
        except FenicsFaceError as exc:     # the fit's results stay in OUT (README: known limitations)
            print(f"demos/rig.py: playback stopped: {exc}; the fit's results are in {out}", file=sys.stderr)
            return 1
    log(f"done in {time.perf_counter() - t0:.0f} s; results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
