"""Demo: a smile ramps in, then a rigid sphere presses into the cheek and leaves.

Steps:
 1. The face. With ``--result DIR`` (a folder holding ``result.npz`` and the
    ``scene_arrays.npz`` this demo writes next to it) the optimization result is reused.
    Otherwise a small synthetic "cheek" is made here: a 6 x 6 x 1.5 cm flesh slab (tets,
    clamped at the bottom = skull) with an embedded skin grid 0.1 mm under its top, and a
    "Smile" target sculpted by simulating known forces; the paper's optimizer then finds
    the control nodes, their displacements and mu, lambda (about 2 s).
    (The shipped-scene path, ``fenics_face.scene.load_scene``, is wired by
    ``fenics-face play``; this demo does not depend on it.)
 2. The animation (24 fps): the Smile weight ramps 0 -> 1 over frames 1-12 (keyframes), a
    1 cm sphere comes down on the cheek (off the control nodes) at frames 12-20, presses
    4 mm in, and leaves by frame 28.
 3. Playback with dynamics (backward Euler, automatic substeps, penalty contact on the
    embedded skin), then the exports: XDMF time series, one OBJ per frame, USD (cm),
    a PNG strip and playback.json, all in ``--out`` (default results/sphere).

    python demos/sphere.py [--out DIR] [--quick] [--result DIR] [--mode dynamic|dynamic_midpoint|quasi_static]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

EXTENT = ((0.0, 0.0, 0.0), (0.06, 0.06, 0.015))    # m
YOUNGS_PA, POISSON = 6.0e4, 0.4


def make_cheek(cells=(10, 10, 3), skin_n=24, seed=0):
    """(points, tets, skin, triangles, fixed, target): the synthetic cheek and its Smile."""
    from mpi4py import MPI
    import dolfinx.mesh

    from fenics_face.model import FleshModel, Material
    from fenics_face.quasi_static import QuasiStaticSolver
    from fenics_face.skin import build_sampling_operator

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
    from fenics_face.forward_maps import FaceProblem
    from fenics_face.model import FleshModel, Material
    from fenics_face.observations import SkinObservation
    from fenics_face.optimize import OptimizationSettings, Optimizer
    from fenics_face.quasi_static import QuasiStaticSolver
    from fenics_face.result_io import save_result
    from fenics_face.skin import build_sampling_operator

    points, tets, skin, tri, fixed, target = make_cheek()
    model = FleshModel(points, tets, Material.uniform(len(tets), YOUNGS_PA, POISSON))
    obs = SkinObservation(build_sampling_operator(model, skin), tri, 0.002)
    problem = FaceProblem(model, QuasiStaticSolver(model, fixed), obs, {"Smile": target},
                          optimized_tets=np.ones(len(tets), dtype=bool))
    candidates = np.ones(len(points), dtype=bool)
    candidates[fixed] = False
    result = Optimizer(problem, OptimizationSettings(force_threshold_n=0.01, outer_iterations=1),
                       candidates, log=lambda s: None).run()
    o = result.targets["Smile"]
    print(f"  optimized Smile: {len(o.control_nodes)} control nodes, max/mean error "
          f"{o.max_error_cm:.4f}/{o.mean_error_cm:.5f} cm, {result.wall_seconds:.1f} s")
    save_result(out / "result.npz", model, result, "synthetic cheek")
    from fenics_face.atomic_io import atomic_path
    with atomic_path(out / "scene_arrays.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, skin=skin, triangles=tri, fixed=fixed)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="results/sphere", help="output folder (default results/sphere)")
    ap.add_argument("--quick", action="store_true", help="fewer frames (a smoke run)")
    ap.add_argument("--result", help="folder with result.npz + scene_arrays.npz to reuse")
    ap.add_argument("--mode", default="dynamic", choices=["dynamic", "dynamic_midpoint", "quasi_static"])
    ap.add_argument("--fps", type=float, default=24.0)
    args = ap.parse_args(argv)

    from fenics_face.dynamics import Sphere
    from fenics_face.errors import FenicsFaceError
    from fenics_face.model import FleshModel, Material
    from fenics_face.playback import play
    from fenics_face.result_io import load_result
    from fenics_face.skin import build_sampling_operator

    out = Path(args.out)
    t0 = time.perf_counter()
    try:
        print("1. the face")
        src = Path(args.result) if args.result else optimize_cheek(out)
        result = load_result(src / "result.npz")
        arrays = np.load(src / "scene_arrays.npz")
        model = FleshModel(result["points"], result["tets"], Material(result["mu"], result["lam"]))
        sampler = build_sampling_operator(model, arrays["skin"])

        print("2. the animation")
        s = 2 if args.quick else 1                       # --quick: half the frames
        r, top = 0.01, EXTENT[1][2]
        cx, cy = 0.03, 0.052                             # the cheek, clear of the smile's control nodes
        up, down = top + r + 0.008, top + r - 0.004
        last = 28 // s
        weights = {"Smile": [(1, 0.0), (12 // s, 1.0)]}
        sphere = Sphere(r, [(1, (cx, cy, up)), (12 // s, (cx, cy, up)), (16 // s, (cx, cy, down)),
                            (20 // s, (cx, cy, down)), (last, (cx, cy, up))])

        print(f"3. playback ({args.mode}, {last} frames at {args.fps:g} fps)")
        def progress(k, n, row):
            print(f"  frame {k:3d}/{n}: smile {row['weights']['Smile']:.2f}, substeps {row['substeps']}, "
                  f"penetration {row['max_penetration_mm']:.3f} mm, {row['wall_seconds']:.2f} s")
        res = play(model, sampler, arrays["triangles"], result, weights, fixed_nodes=arrays["fixed"],
                   fps=args.fps, mode=args.mode, sphere=sphere, num_frames=last, out_dir=out, progress=progress)
    except FenicsFaceError as exc:
        print(f"sphere demo: error: {exc}", file=sys.stderr)
        return 2
    print(f"max penetration {res.max_penetration_mm:.3f} mm (frames), {res.max_substep_penetration_mm:.3f} mm "
          f"(substeps); penalty stiffness {res.penalty_stiffness_n_m3:.3g} N/m^3; playback {res.wall_seconds:.1f} s, "
          f"total {time.perf_counter() - t0:.1f} s")
    print(f"wrote {out}/playback.xdmf, frames/frame_*.obj, playback.usda, playback_strip.png, playback.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
