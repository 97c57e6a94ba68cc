"""The ``fenics-face`` command line.

    fenics-face solve MESH ...                           one quasi-static solve on a tet mesh
    fenics-face mesh SCENE.toml --out DIR                the flesh mesh of a scene, made anew (mesh.json/
                                                         .xdmf/.png, flesh.npz), its Table 1 counts
    fenics-face optimize SCENE.toml --out DIR            the paper's optimization (the steps of
                                                         demos/smile.py): Table 1 row, error maps,
                                                         error_vs_time.csv, result.npz/.xdmf
    fenics-face play SCENE.toml --result DIR --out DIR   weight tracks played through an optimized face
                                                         (and the scene's [collider] sphere, if any):
                                                         playback.xdmf, frames/*.obj, playback.usda,
                                                         playback_strip.png, playback.json
    fenics-face check RESULT_DIR                         the health report of a result: min J, inverted
                                                         and crushed tets, forces, materials
    fenics-face bench forward|stability|lm|scale|rig ... benchmarks that print their figures

``--help`` on each subcommand lists its options. Errors a user can cause (bad files, bad
settings, a result from another scene, a solve that cannot converge: ``FenicsFaceError``,
and bad options) print one line naming the file (or setting) and the problem and exit with
status 2; no traceback. Such errors are found before anything is written, so the output
folder is left as it was. Any other exception is a bug, not bad input: its traceback is
printed and the exit status is 1.
"""
from __future__ import annotations

import argparse
import importlib
import math
import sys
import traceback
from pathlib import Path

import numpy as np

from . import presets
from .errors import FenicsFaceError, InputError
from .playback.play_scene import QUICK_RAMP_FRAMES  # frames per 0 -> 1 ramp of --quick's default tracks
from .scene.scene_file import PLAYBACK_DETAILS, PLAYBACK_MODES  # what a scene, --detail and --mode accept

BENCHMARKS = {
    "forward": "fenics-face against the scikit-fem reference",
    "stability": "stiff and extreme cases (writes DIR/stability.csv)",
    "lm": "the Levenberg-Marquardt solvers (fenics_face.bench.lm)",
    "scale": "run time against mesh size (fenics_face.bench.scale)",
    "rig": "fit time and peak memory against targets and ranks (fenics_face.bench.rig)",
}


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def _positive_int(text: str) -> int:
    value = _non_negative_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 1")
    return value


def _poisson_ratio(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not -1.0 < value < 0.5:
        raise argparse.ArgumentTypeError(f"{text!r} must lie in (-1, 0.5)")
    return value


def _fix_below(values) -> tuple[int, float]:
    """--fix-below AXIS VALUE_M as (axis index, level m), or an InputError."""
    axis, level = values
    if axis not in ("x", "y", "z"):
        raise InputError("--fix-below", f"the axis must be x, y or z, got {axis!r}")
    try:
        value = float(level)
    except ValueError:
        raise InputError("--fix-below", f"the level {level!r} is not a number (m)") from None
    if not math.isfinite(value):
        raise InputError("--fix-below", f"the level {level!r} must be finite")
    return "xyz".index(axis), value


def _check_out_dir(out: Path) -> None:
    """Refuse an --out that cannot be a folder, before any work is done (nothing is created)."""
    if out.exists() and not out.is_dir():
        raise InputError(out, "the output path exists and is not a folder")


def _mesh_overrides(args, scene) -> dict:
    """setup_face's mesh_size / skin_tolerance from --quick, --mesh-size-m, --skin-tolerance-m."""
    return presets.mesh_overrides(scene, quick=getattr(args, "quick", False), mesh_size_m=args.mesh_size_m,
                                  skin_tolerance_m=args.skin_tolerance_m)


def _add_mesh_size_options(p) -> None:
    p.add_argument("--mesh-size-m", type=_positive_float, metavar="X",
                   help="tet size (m) instead of the scene's [flesh] mesh_size_m")
    p.add_argument("--skin-tolerance-m", type=_positive_float, metavar="X",
                   help="largest distance (m) a skin vertex may lie outside the tets, instead of the "
                        "scene's [nodes] skin_tolerance_m (a coarser mesh needs a larger one)")


def _read_tet_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import meshio

    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        mesh = meshio.read(path)
    except Exception as exc:
        raise InputError(path, f"cannot be read as a mesh ({exc})") from None
    tets = [c.data for c in mesh.cells if c.type == "tetra"]
    if not tets:
        raise InputError(path, "contains no tetrahedra")
    tets = np.concatenate(tets).astype(np.int64)
    used = np.unique(tets)
    remap = np.full(len(mesh.points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(mesh.points, dtype=np.float64)[used], remap[tets]


def cmd_solve(args) -> int:
    """One equilibrium of a tet mesh file; under mpirun, on the mesh distributed over the
    ranks (rank 0 prints and writes)."""
    import meshio

    from .atomic_files import atomic_path
    from .fem.model import FleshModel, Material
    from .solvers.quasi_static import QuasiStaticSolver

    axis, level = _fix_below(args.fix_below)
    if args.out and Path(args.out).suffix not in meshio.extension_to_filetypes:
        raise InputError(args.out, f"meshio cannot write a {Path(args.out).suffix or 'suffix-less'} file "
                                   f"(use .vtu, .xdmf, .msh, ...)")
    points, tets = _read_tet_mesh(Path(args.mesh))
    fixed = np.flatnonzero(points[:, axis] <= level)
    if len(fixed) == 0:
        raise InputError("--fix-below", f"no node has {args.fix_below[0]} <= {level} m; nothing is fixed")
    material = Material.uniform(len(tets), args.youngs_modulus_pa, args.poisson_ratio)
    forces = np.zeros((len(points), 3))
    for x, y, z, fx, fy, fz in args.force or []:
        node = int(np.argmin(np.linalg.norm(points - [x, y, z], axis=1)))
        forces[node] += [fx, fy, fz]
    # P2 displacement on the same tets (against P1 locking); u is reported at the vertices
    model = FleshModel(points, tets, material, degree=args.degree)
    result = QuasiStaticSolver(model, fixed).solve(model.to_dofs(forces), rtol=args.rtol,
                                                   max_iterations=args.max_iterations)
    u = model.to_nodal(result.u)
    if model.comm.rank != 0:
        return 0
    ranks = f" on {model.comm.size} ranks" if model.comm.size > 1 else ""
    print(f"converged in {result.iterations} Newton iterations{ranks}, residual "
          f"{result.residual_history[-1]:.3e} N, {result.wall_seconds:.2f} s")
    print(f"largest displacement: {1e3 * np.linalg.norm(u, axis=1).max():.4f} mm")
    if args.out:
        out = Path(args.out)
        with atomic_path(out) as tmp:
            meshio.write(tmp, meshio.Mesh(points, [("tetra", tets)], point_data={"displacement_m": u}),
                         file_format=meshio.extension_to_filetypes[out.suffix][0] if out.suffix in
                         meshio.extension_to_filetypes else None)
        print(f"wrote {out}")
    return 0


def cmd_mesh(args) -> int:
    """The flesh mesh of a scene made anew, its outputs and Table 1 counts (io.mesh_report)."""
    from .io.mesh_report import run_mesh

    _check_out_dir(Path(args.out))
    return run_mesh(args.scene, args.out, mesh_size_m=args.mesh_size_m, skin_tolerance_m=args.skin_tolerance_m)


def cmd_optimize(args) -> int:
    """The steps of demos/smile.py: scene -> flesh + model -> settings -> optimization -> reports;
    under mpirun the targets split over groups of ranks (``--target-groups``; 1: the model
    distributed over every rank); rank 0 prints the summary and its group writes."""
    from mpi4py import MPI

    from .io.health import format_health, from_summary
    from .io.report import table1
    from .optimize.target_groups import TargetGroups
    from .pipeline import formulation_from_scene, optimize_face, setup_face, write_outputs
    from .scene.scene_file import load_scene, with_targets

    say = _rank_zero_print()
    out = Path(args.out)
    _check_out_dir(out)
    scene = load_scene(args.scene)
    if args.targets:
        scene = with_targets(scene, args.targets)
    say(f"scene {scene.name}: {len(scene.skin_vertices)} skin vertices, targets {', '.join(scene.targets)}")
    overrides = dict(presets.QUICK_SETTINGS) if args.quick else {}
    if args.outer_iterations is not None:
        overrides["outer_iterations"] = args.outer_iterations
    formulation = formulation_from_scene(scene, **overrides)     # checked before the (slow) meshing
    groups = TargetGroups.of_scene(MPI.COMM_WORLD, scene, args.target_groups, rebalance=not args.fixed_groups)
    if groups.is_grouped:
        say(f"{groups.count} target groups of {MPI.COMM_WORLD.size // groups.count} rank(s)")
    setup = setup_face(scene, formulation, **_mesh_overrides(args, scene), log=say, groups=groups)
    # each group's first rank reports its own targets' progress
    group_say = print if groups.is_grouped and groups.comm.rank == 0 else say
    result = optimize_face(setup, checkpoint=out / "checkpoint.npz", resume=args.resume, log=group_say)
    if groups.index != 0:
        return 0                     # the first group writes every target's results
    summary = write_outputs(out, setup, result)
    say()
    say(table1(summary))
    say(format_health(from_summary(summary)))
    say(f"results written to {out}")
    return 0


def _rank_zero_print():
    """``print`` on rank 0, nothing on the other ranks of mpirun."""
    from mpi4py import MPI

    return print if MPI.COMM_WORLD.rank == 0 else (lambda *args, **kwargs: None)


def cmd_check(args) -> int:
    """The health report of a result folder; exit status 1 when the state is not plausible flesh."""
    from .io.health import format_health, problems, result_file_health
    from .io.result_files import load_result
    from .playback.play_scene import result_file

    path = result_file(args.result)
    report = result_file_health(load_result(path), source=path)
    print(f"{path}:")
    print(format_health(report))
    return 1 if problems(report) else 0


def cmd_play(args) -> int:
    """Load scene + result, rebuild the mesh, check it is the result's, play the tracks, export
    (fenics_face.playback.play_scene, shared with demos/sphere.py)."""
    from .playback.play_scene import prepare_playback
    from .scene.scene_file import load_scene

    say = _rank_zero_print()
    out = Path(args.out)
    _check_out_dir(out)
    scene = load_scene(args.scene)
    # everything is checked before the (slow) meshing
    plan = prepare_playback(scene, args.result, weights=args.weights, fps=args.fps, mode=args.mode,
                            frames=args.frames, quick=args.quick, mesh_size_m=args.mesh_size_m,
                            skin_tolerance_m=args.skin_tolerance_m, use_collider=not args.no_collider,
                            detail=args.detail)
    say(plan.describe())
    setup = plan.build(log=say)         # the mesh, checked against the result's, before anything is written

    from tqdm import tqdm

    bar = tqdm(total=plan.num_frames, unit="frame", desc="playback", file=sys.stderr, dynamic_ncols=True,
               disable=say is not print)

    def progress(k, n, row):
        post = {"substeps": row.get("substeps")}
        if plan.sphere is not None:
            post["pen_mm"] = f"{row['max_penetration_mm']:.3f}"
        bar.set_postfix(post, refresh=False)
        bar.update(1)

    try:
        res = plan.run(out, progress=progress, setup=setup, log=say)
    finally:
        bar.close()
    say(f"{len(res.frames)} frames, max penetration {res.max_penetration_mm:.3f} mm, "
          f"playback {res.wall_seconds:.1f} s")
    say(f"wrote {out}/playback.xdmf (+ .h5), frames/frame_*.obj, playback.usda, playback_strip.png, "
          f"contact_sheet.png, playback.json")
    return 0


def cmd_bench(args) -> int:
    return importlib.import_module(f"fenics_face.bench.{args.which}").main(args.rest)


def _add_solve(sub) -> None:
    p = sub.add_parser("solve", help="one quasi-static Neo-Hookean solve on a tet mesh",
                       description="Quasi-static equilibrium of a tet mesh (any format meshio reads, "
                                   "coordinates in m) with nodes below a plane fixed and point forces.")
    p.add_argument("mesh", help="tet mesh file (.msh, .xdmf, .vtu, ...), metres")
    p.add_argument("--fix-below", nargs=2, metavar=("AXIS", "VALUE_M"), default=("z", "0.0"),
                   help="fix nodes whose AXIS coordinate is <= VALUE_M (default: z 0.0)")
    p.add_argument("--force", nargs=6, type=float, action="append", metavar=("X", "Y", "Z", "FX", "FY", "FZ"),
                   help="point force (N) on the node nearest to (X, Y, Z) m; repeatable")
    p.add_argument("--youngs-modulus-pa", type=_positive_float, default=60e3,
                   help="Young's modulus, Pa (default 60000)")
    p.add_argument("--poisson-ratio", type=_poisson_ratio, default=0.4, help="Poisson's ratio (default 0.4)")
    p.add_argument("--rtol", type=_positive_float, default=1e-10, help="relative residual tolerance (default 1e-10)")
    p.add_argument("--max-iterations", type=int, default=50, help="Newton iteration cap (default 50)")
    p.add_argument("--degree", type=int, choices=(1, 2), default=1,
                   help="polynomial degree of the displacement: 1 (P1, default) or 2 (P2 on the same tets, "
                        "far less volumetric locking for nu near 0.5; slower; the output holds the vertex "
                        "displacements)")
    p.add_argument("--out", help="write the displacement (point data displacement_m) to this mesh file")
    p.set_defaults(func=cmd_solve)


def _add_mesh(sub) -> None:
    p = sub.add_parser("mesh", help="build the flesh mesh of a scene, print its Table 1 counts",
                       description="Tetrahedralize the flesh under a scene's skin anew (gmsh; the stored meshes "
                                   "of [flesh] meshes are not used, but compared with), classify the nodes, "
                                   "write DIR/mesh.json (counts, quality and its histogram), mesh.xdmf/.h5, "
                                   "mesh.png and flesh.npz (the mesh in the stored format), and print the "
                                   "Table 1 counts.")
    p.add_argument("scene", help="scene TOML file")
    p.add_argument("--out", required=True, help="output folder (mesh.json, mesh.xdmf/.h5, mesh.png, flesh.npz)")
    _add_mesh_size_options(p)
    p.set_defaults(func=cmd_mesh)


def _add_optimize(sub) -> None:
    p = sub.add_parser("optimize", help="the paper's optimization of a scene, with its reports",
                       description="Mesh the flesh, find the control nodes, alternate force / material "
                                   "Levenberg-Marquardt (the steps of demos/smile.py) and write DIR/summary.json, "
                                   "error_vs_time.csv/.png, error_map_*.png, result.npz and result.xdmf; print "
                                   "the Table 1 row.")
    p.add_argument("scene", help="scene TOML file")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quick", action="store_true",
                   help="a coarse, short run: tets of at least 8 mm (skin tolerance at least 4 mm), "
                        f"{presets.QUICK_SETTINGS['outer_iterations']} outer iteration, "
                        f"{presets.QUICK_SETTINGS['force_iterations']} force and "
                        f"{presets.QUICK_SETTINGS['material_iterations']} "
                        "material LM iterations")
    _add_mesh_size_options(p)
    p.add_argument("--outer-iterations", type=_non_negative_int, metavar="N",
                   help="outer force/material iterations instead of the scene's [optimization] outer_iterations")
    p.add_argument("--targets", nargs="+", metavar="NAME",
                   help="fit only these of the scene's targets (as if its [targets] listed only them)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run from DIR/checkpoint.npz (written after the control-node "
                        "search and after each outer iteration); same scene and options required")
    p.add_argument("--target-groups", type=_positive_int, metavar="G",
                   help="under mpirun: split the ranks into G groups, each fitting its share of the targets "
                        "(the shared material step sums over them); G divides the ranks; default: as many "
                        "groups as divide the ranks, at most one per target; 1: every target on the model "
                        "distributed over all ranks")
    p.add_argument("--fixed-groups", action="store_true",
                   help="keep the target groups' first shares (by the sculpts' skin moves) instead of moving "
                        "targets between groups by the solver work each outer iteration measured")
    p.set_defaults(func=cmd_optimize)


def _add_play(sub) -> None:
    p = sub.add_parser("play", help="play weight tracks through an optimized face and export the animation",
                       description="Rebuild the scene's mesh, check that the result was made on it, play the "
                                   "weight tracks (control nodes held at sum_i w_i u_i, the weighted sum of the "
                                   "targets' fitted states; with the scene's [collider], a rigid sphere "
                                   "pressing on the skin) and write DIR/"
                                   "playback.xdmf/.h5, frames/frame_NNNN.obj, playback.usda (cm), "
                                   "playback_strip.png, contact_sheet.png and playback.json.")
    p.add_argument("scene", help="scene TOML file the result was optimized on")
    p.add_argument("--result", required=True, help="folder holding result.npz (from `fenics-face optimize`)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--weights", metavar="CSV",
                   help="weight tracks: a keyframe CSV (header frame,<target1>,...; weights in [0, 1], "
                        "frames from 1), a timed CSV (time_s,<target or ICT shape>,...) or a Live Link "
                        "Face capture (Timecode, BlendShapeCount, ARKit names; resampled to --fps); "
                        "default: the scene's [playback.weights], else each target ramps 0 -> 1 -> 0 in "
                        "turn, half a second each way")
    p.add_argument("--mode", choices=PLAYBACK_MODES, default=None,
                   help="dynamic (backward Euler), dynamic_midpoint or quasi_static (default: the scene's "
                        "[playback] mode, else dynamic)")
    p.add_argument("--fps", type=_positive_float, default=None,
                   help="frames per second (default: the scene's [playback] fps, else 24)")
    p.add_argument("--frames", type=_positive_int, metavar="N",
                   help="number of frames (default: the scene's [playback] frames, else up to the last "
                        "keyframe of the weights and of the [collider] path)")
    p.add_argument("--detail", choices=PLAYBACK_DETAILS, default=None,
                   help="residual: add each sculpt's residual (sculpt - fitted skin), carried by the flesh's "
                        "local rotations, to the simulated skin (default: the scene's [playback] detail, "
                        "else none)")
    p.add_argument("--no-collider", action="store_true",
                   help="leave out the scene's [collider] sphere (no contact is built)")
    p.add_argument("--quick", action="store_true",
                   help="the coarse mesh of `optimize --quick` (needed to replay its result) and "
                        f"{QUICK_RAMP_FRAMES}-frame ramps in the default tracks")
    _add_mesh_size_options(p)
    p.set_defaults(func=cmd_play)


def _add_check_and_bench(sub) -> None:
    p = sub.add_parser("check", help="the health report of an optimization result",
                       description="Is the result a plausible piece of flesh? Prints per target the smallest "
                                   "tet volume ratio J, the inverted (J <= 0) and crushed (J < 0.3) tets, the "
                                   "largest control force (N), the skin's Laplacian error ratio, and the "
                                   "material ranges (Pa); exit status 1 when something is not plausible.")
    p.add_argument("result", help="a result folder (or its result.npz)")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("bench", help="benchmarks that print their figures",
                       description="Benchmarks: " + "; ".join(f"{k} ({v})" for k, v in BENCHMARKS.items()) + ".")
    p.add_argument("which", choices=list(BENCHMARKS), help="which benchmark")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options of the benchmark (see its --help)")
    p.set_defaults(func=cmd_bench)


def build_parser() -> argparse.ArgumentParser:
    """The one parser of ``fenics-face`` and its subcommands.

    Returns
    -------
    argparse.ArgumentParser
        Each subcommand sets ``func``, the ``cmd_*`` function that runs it.
    """
    parser = argparse.ArgumentParser(prog="fenics-face", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_solve, _add_mesh, _add_optimize, _add_play, _add_check_and_bench):
        add(sub)
    return parser


def main(argv=None) -> int:
    """Run the ``fenics-face`` command line.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status: 0 done; 1 ``check`` found a problem, or a bug (traceback printed);
        2 bad input (one line on stderr, nothing written); 130 interrupted. Bad options
        exit through argparse (status 2, one line after the usage).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except FenicsFaceError as exc:                # bad input, or a solve that cannot converge
        message = " ".join(str(exc).split())      # one line, whatever the message holds
        _rank_zero_print()(f"fenics-face: error: {message}", file=sys.stderr)   # every rank raises it
        return 2
    except KeyboardInterrupt:
        hint = " (`fenics-face optimize ... --resume` continues from the last checkpoint)" \
            if args.command == "optimize" else ""
        print(f"\nfenics-face: interrupted{hint}", file=sys.stderr)
        return 130
    except Exception as exc:                      # a bug, not bad input: show where it happened
        traceback.print_exc(file=sys.stderr)
        print(f"fenics-face: internal error ({type(exc).__name__}); this is a bug, not bad input",
              file=sys.stderr)
        from mpi4py import MPI

        if MPI.COMM_WORLD.size > 1:               # it may be this rank's alone: end the others too
            sys.stderr.flush()
            MPI.COMM_WORLD.Abort(1)
        return 1


if __name__ == "__main__":
    sys.exit(main())
