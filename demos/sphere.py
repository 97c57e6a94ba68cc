"""Demo: a smile ramps in, then a rigid sphere presses into the cheek and leaves.

Two faces:

* the ICT face (``meshes/ict_mouth.toml``): give an optimization result of it,
  ``--result DIR`` (``python demos/smile.py --out DIR``; ``--quick`` gives one in about a
  minute). The scene's ``[playback]`` (the Smile ramps 0 -> 1 over half a second) and
  ``[collider]`` (a 1.2 cm sphere comes onto the left cheek along the skin normal, presses
  4 mm in and leaves; 36 frames at 24 fps) are played on the mesh the result was optimized
  on -- the same code as ``fenics-face play meshes/ict_mouth.toml --result DIR``
  (``fenics_face.playback.play_scene``). ``--scene`` plays another scene's result.
* without ``--result`` (or with a folder this demo wrote, holding ``scene_arrays.npz``): a
  small synthetic "cheek", a 6 x 6 x 1.5 cm flesh slab (tets, clamped at the bottom =
  skull) with an embedded skin grid 0.1 mm under its top and a "Smile" target sculpted by
  simulating known forces; the optimizer, in the shipped scenes' formulation (the sound
  preset, one outer iteration), finds the control sites, their displacements and kernel
  loads, and mu, lambda. The Smile weight ramps 0 -> 1 over frames
  1-12, a 1 cm sphere comes down on the cheek (off the control nodes) at frames 12-20,
  presses 4 mm in, and leaves by frame 28.

Playback with dynamics (backward Euler, automatic substeps, penalty contact on the
embedded skin), then the exports: XDMF time series, one OBJ per frame, USD (cm), a PNG
strip (with sections through the dent) and playback.json, all in ``--out`` (default
results/sphere).

    python demos/sphere.py --result DIR [--scene SCENE.toml] [--out DIR] [--mode ...] [--fps F]
    python demos/sphere.py [--out DIR] [--quick] [--mode dynamic|dynamic_midpoint|quasi_static]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
ICT_SCENE = REPO / "meshes" / "ict_mouth.toml"
EXTENT = ((0.0, 0.0, 0.0), (0.06, 0.06, 0.015))    # m
YOUNGS_PA, POISSON = 6.0e4, 0.4


def make_cheek(cells=(10, 10, 3), skin_n=24, seed=0):
    """(points, tets, skin, triangles, fixed, target): the synthetic cheek and its Smile."""
    import dolfinx.mesh
    from mpi4py import MPI

    from fenics_face.fem.model import FleshModel, Material
    from fenics_face.fem.skin_sampling import build_sampling_operator
    from fenics_face.solvers.quasi_static import QuasiStaticSolver

    mesh = dolfinx.mesh.create_box(MPI.COMM_SELF, [list(EXTENT[0]), list(EXTENT[1])], list(cells),
                                   dolfinx.mesh.CellType.tetrahedron)
    points = np.array(mesh.geometry.x[:, :3], dtype=np.float64)
    tets = np.array(mesh.geometry.dofmap.array.reshape(-1, 4), dtype=np.int64)
    (x0, y0, _), (x1, y1, z1) = EXTENT
    gx, gy = np.meshgrid(np.linspace(x0 + 1e-3, x1 - 1e-3, skin_n), np.linspace(y0 + 1e-3, y1 - 1e-3, skin_n))
    skin = np.column_stack([gx.ravel(), gy.ravel(), np.full(skin_n**2, z1 - 1e-4)])
    tri = []
    for i in range(skin_n - 1):
        for j in range(skin_n - 1):
            a = i * skin_n + j
            tri += [[a, a + 1, a + skin_n + 1], [a, a + skin_n + 1, a + skin_n]]
    tri = np.array(tri, dtype=np.int64)
    fixed = np.flatnonzero(points[:, 2] < 1e-9)
    # the "sculpted" smile: pull the mouth corner region up and sideways
    model = FleshModel(points, tets, Material.uniform(len(tets), YOUNGS_PA, POISSON))
    rng = np.random.default_rng(seed)
    top = np.flatnonzero((points[:, 2] > z1 - 1e-9) & (np.abs(points[:, 0] - 0.03) < 0.015)
                         & (np.abs(points[:, 1] - 0.025) < 0.012))
    nodes = rng.choice(top, 4, replace=False)
    f = np.zeros((len(points), 3))
    f[nodes] = [0.15, 0.25, 0.1] + 0.05 * rng.normal(size=(4, 3))
    u = QuasiStaticSolver(model, fixed).solve(model.to_dofs(f)).u
    target = build_sampling_operator(model, skin).positions(u)
    return points, tets, skin, tri, fixed, target


def optimize_cheek(out: Path):
    from fenics_face.fem.model import FleshModel, Material
    from fenics_face.fem.skin_sampling import build_sampling_operator
    from fenics_face.io.result_files import save_result
    from fenics_face.optimize.formulation import SOUND
    from fenics_face.optimize.forward_maps import FaceProblem
    from fenics_face.optimize.observations import SkinObservation
    from fenics_face.optimize.optimizer import Optimizer
    from fenics_face.solvers.quasi_static import QuasiStaticSolver

    points, tets, skin, tri, fixed, target = make_cheek()
    model = FleshModel(points, tets, Material.uniform(len(tets), YOUNGS_PA, POISSON))
    obs = SkinObservation(build_sampling_operator(model, skin), tri, 0.002)
    problem = FaceProblem(model, QuasiStaticSolver(model, fixed), obs, {"Smile": target},
                          optimized_tets=np.ones(len(tets), dtype=bool),
                          formulation=SOUND.replace(outer_iterations=1))
    candidates = np.ones(len(points), dtype=bool)
    candidates[fixed] = False
    result = Optimizer(problem, candidates, log=lambda s: None).run()
    o = result.targets["Smile"]
    print(f"  optimized Smile: {len(o.control_nodes)} control nodes, max/mean error "
          f"{o.max_error_cm:.4f}/{o.mean_error_cm:.5f} cm, {result.wall_seconds:.1f} s")
    save_result(out / "result.npz", model, result, "synthetic cheek")
    from fenics_face.atomic_files import atomic_path
    with atomic_path(out / "scene_arrays.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, skin=skin, triangles=tri, fixed=fixed)
    return out


def _progress(k, n, row):
    w = ", ".join(f"{name} {x:.2f}" for name, x in row["weights"].items())
    print(f"  frame {k:3d}/{n}: {w}, substeps {row['substeps']}, "
          f"penetration {row['max_penetration_mm']:.3f} mm, {row['wall_seconds']:.2f} s", flush=True)


def play_scene_result(scene_path, result_dir, out: Path, mode=None, fps=None):
    """The scene path (e.g. the ICT face): the scene's [collider] and [playback] played on
    its optimization result, through the code `fenics-face play` runs."""
    from fenics_face.playback.play_scene import prepare_playback
    from fenics_face.scene.scene_file import load_scene

    print(f"1. the face: {scene_path} and the result in {result_dir}")
    scene = load_scene(scene_path)
    if scene.collider is None:
        print("  (the scene has no [collider]: no sphere, the weights only)")
    plan = prepare_playback(scene, result_dir, mode=mode, fps=fps)
    print(f"2. the animation: {plan.describe()}")
    print(f"3. playback ({plan.mode}, {plan.num_frames} frames at {plan.fps:g} fps)")
    setup = plan.build(log=lambda line: print(f"  {line}"))
    res = plan.run(out, progress=_progress, setup=setup)
    # 4. does playback reproduce the fit? each target at weight 1, quasi-static, against the
    #    skin the optimizer reported for it
    from fenics_face.playback.player import weight_one_gap

    fixed = np.flatnonzero(setup.scene_mesh.node_classes["fixed"])
    for name in plan.result["targets"]:
        if "skin_m" in plan.result["targets"][name]:
            gap = weight_one_gap(setup.model, setup.observation.sampler, plan.result, fixed, name)
            print(f"4. {name} at weight 1 against the optimized equilibrium: max skin difference {gap * 1e3:.2e} mm")
    print(f"   largest number of substeps in a frame: {max(r['substeps'] for r in res.frames)}")
    return res


def play_cheek(result_dir, out: Path, quick: bool, mode=None, fps=None):
    """The synthetic cheek: optimized here (or reused from ``result_dir``), its own tracks."""
    from fenics_face.fem.model import FleshModel, Material
    from fenics_face.fem.skin_sampling import build_sampling_operator
    from fenics_face.io.result_files import load_result
    from fenics_face.playback.dynamics import Sphere
    from fenics_face.playback.player import play

    mode, fps = mode or "dynamic", fps or 24.0
    print("1. the face (the synthetic cheek)")
    src = Path(result_dir) if result_dir else optimize_cheek(out)
    result = load_result(src / "result.npz")
    arrays = np.load(src / "scene_arrays.npz")
    model = FleshModel(result["points"], result["tets"], Material(result["mu"], result["lam"]))
    sampler = build_sampling_operator(model, arrays["skin"])

    print("2. the animation")
    s = 2 if quick else 1                            # --quick: half the frames
    r, top = 0.01, EXTENT[1][2]
    cx, cy = 0.03, 0.052                             # the cheek, clear of the smile's control nodes
    up, down = top + r + 0.008, top + r - 0.004
    last = 28 // s
    weights = {"Smile": [(1, 0.0), (12 // s, 1.0)]}
    sphere = Sphere(r, [(1, (cx, cy, up)), (12 // s, (cx, cy, up)), (16 // s, (cx, cy, down)),
                        (20 // s, (cx, cy, down)), (last, (cx, cy, up))])

    print(f"3. playback ({mode}, {last} frames at {fps:g} fps)")
    return play(model, sampler, arrays["triangles"], result, weights, fixed_nodes=arrays["fixed"],
                fps=fps, mode=mode, sphere=sphere, num_frames=last, out_dir=out, progress=_progress)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="results/sphere", help="output folder (default results/sphere)")
    ap.add_argument("--quick", action="store_true", help="synthetic cheek: fewer frames (a smoke run)")
    ap.add_argument("--result", help="folder with result.npz: with scene_arrays.npz (written by this demo) the "
                                     "synthetic cheek is replayed; otherwise an optimization result of --scene "
                                     "(e.g. from `python demos/smile.py --out DIR`)")
    ap.add_argument("--scene", help="scene TOML whose [collider] and [playback] are played on --result "
                                    f"(default with a scene result: {ICT_SCENE.relative_to(REPO)})")
    ap.add_argument("--mode", choices=["dynamic", "dynamic_midpoint", "quasi_static"],
                    help="default: the scene's [playback] mode, else dynamic")
    ap.add_argument("--fps", type=float, help="default: the scene's [playback] fps, else 24")
    args = ap.parse_args(argv)

    from fenics_face.errors import FenicsFaceError

    out = Path(args.out)
    t0 = time.perf_counter()
    cheek = args.scene is None and (args.result is None or (Path(args.result) / "scene_arrays.npz").is_file())
    try:
        if args.scene is not None and args.result is None:
            ap.error("--scene needs --result DIR (an optimization result of that scene)")
        if cheek:
            res = play_cheek(args.result, out, args.quick, args.mode, args.fps)
        else:
            res = play_scene_result(args.scene or ICT_SCENE, args.result, out, args.mode, args.fps)
    except FenicsFaceError as exc:
        print(f"sphere demo: error: {exc}", file=sys.stderr)
        return 2
    stiffness = f"{res.penalty_stiffness_n_m3:.3g} N/m^3" if res.penalty_stiffness_n_m3 else "none (no sphere)"
    print(f"{len(res.frames)} frames, max penetration {res.max_penetration_mm:.3f} mm (frames), "
          f"{res.max_substep_penetration_mm:.3f} mm (substeps); penalty stiffness {stiffness}; "
          f"playback {res.wall_seconds:.1f} s, total {time.perf_counter() - t0:.1f} s")
    print(f"wrote {out}/playback.xdmf, frames/frame_*.obj, playback.usda, playback_strip.png, playback.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
