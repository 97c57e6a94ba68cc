"""Smile and Frown on a real face: the paper's optimization, end to end.

This demo reproduces Table 1 of "Example-based Data Optimization for Facial Simulation"
on the ICT FaceKit mouth patch shipped in ``meshes/`` (2,553 skin vertices in a 13 cm
box; the paper's has 3,288), with two sculpted targets, Smile and Frown. Run it with

    python demos/smile.py            # the full run (about 4 minutes on 2 cores)
    python demos/smile.py --quick    # a coarse, short version (about 20 s)
    python demos/smile.py --resume   # continue an interrupted run from its checkpoint

The steps:

1. Read the scene (``meshes/ict_mouth.toml``): the neutral skin patch, the sculpted
   targets, the tissue thickness, the node rules and the initial material (E = 60 kPa,
   nu = 0.4).
2. Build the flesh: gmsh tetrahedralizes the layer between the skin and an inward offset
   (the skull), coarser than the skin. The skin is *embedded*: each skin vertex is
   located in a tet and follows it by its barycentric weights. Nodes on the skull side
   are fixed; every other node is a control candidate.
3. Find the control nodes: on the model linearized at rest, a greedy search adds, a few
   at a time, the nodes whose force would lower the fit the most (up to the scene's
   budget: 130 for Smile, 53 for Frown, the paper's counts); of those, the control
   nodes are the ones whose force exceeds a threshold (the paper's rule).
4. Alternate Levenberg–Marquardt over the forces (per target, E_f) and over the per-tet
   materials (both targets together, E_m, with the paper's tet-neighbour Laplacian),
   relaxing the regularization each outer iteration. Each evaluation is a full
   nonlinear quasi-static equilibrium; Jacobians reuse the factorized tangent. The
   scene asks for displacement control: E_f is minimized over where the control nodes
   are held, their forces being the reactions there (the same E_f, but every
   equilibrium stays stable, and playback holds exactly these displacements).
5. Report: the Table 1 row, error maps (cm), error against run time, and a result
   folder (``--out``, default ``results/``) that playback (``demos/sphere.py --result``,
   ``fenics-face play``) and ParaView read.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default=str(REPO / "meshes" / "ict_mouth.toml"), help="scene TOML")
    parser.add_argument("--out", default="results", help="output folder (default: results/)")
    parser.add_argument("--quick", action="store_true", help="coarse mesh, few iterations (< 1 min)")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run from OUT/checkpoint.npz")
    args = parser.parse_args(argv)

    from fenics_face.errors import FenicsFaceError
    from fenics_face.io.health import format_health, from_summary
    from fenics_face.pipeline import optimize_face, settings_from_scene, setup_face, write_outputs
    from fenics_face.presets import QUICK_SETTINGS, quick_mesh
    from fenics_face.io.report import table1
    from fenics_face.scene.scene_file import load_scene

    t0 = time.perf_counter()

    def log(line: str) -> None:        # progress lines, stamped with the elapsed wall time
        print(f"[{time.perf_counter() - t0:6.1f} s] {line}", flush=True)

    try:
        # 1. the scene: skin, targets, flesh and material settings
        scene = load_scene(args.scene)
        print(f"scene {scene.name}: {len(scene.skin_vertices)} skin vertices, targets {', '.join(scene.targets)}")

        # 2. flesh mesh, FE model and embedded skin. Quick mode uses 8 mm tets, which
        #    follow the curved skin less closely: skin vertices may then lie up to 4 mm
        #    outside the tets (their barycentric weights are extrapolated).
        setup = setup_face(scene, **(quick_mesh(scene) if args.quick else {}), log=log)

        # 3 + 4. control nodes, then alternating force / material optimization
        #    (a checkpoint after each outer iteration: --resume continues an interrupted run)
        settings = settings_from_scene(scene, **(QUICK_SETTINGS if args.quick else {}))
        out = Path(args.out)
        result = optimize_face(setup, settings, checkpoint=out / "checkpoint.npz", resume=args.resume, log=log)

        # 5. reports
        summary = write_outputs(out, setup, result)
    except FenicsFaceError as exc:
        print(f"smile.py: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nsmile.py: interrupted; run again with --resume to continue from {args.out}/checkpoint.npz",
              file=sys.stderr)
        return 130
    print()
    print(table1(summary))
    print(format_health(from_summary(summary)))    # min J, crushed tets, forces, materials: is it flesh?
    print("paper (Table 1): Smile 130 CN 0.34/0.06 cm, Frown 53 CN 0.26/0.03 cm, about 1.5 h")
    print(f"results written to {Path(args.out).resolve()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
