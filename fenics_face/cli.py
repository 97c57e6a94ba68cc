"""The ``fenics-face`` command line.

    fenics-face solve MESH ...          one quasi-static solve on a tet mesh
    fenics-face mesh SCENE.toml ...     build the flesh mesh of a scene, print Table 1 counts
    fenics-face optimize SCENE.toml ... the paper's optimization, with its reports
    fenics-face bench forward|...       benchmarks that print their figures

Errors a user can cause (bad files, bad settings, a solve that cannot converge) print one
line naming the file and the problem and exit with status 2; no traceback.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .errors import FenicsFaceError, InputError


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
    import meshio

    from .atomic_io import atomic_path
    from .model import FleshModel, Material
    from .quasi_static import QuasiStaticSolver

    points, tets = _read_tet_mesh(Path(args.mesh))
    axis = "xyz".index(args.fix_below[0])
    level = float(args.fix_below[1])
    fixed = np.flatnonzero(points[:, axis] <= level)
    if len(fixed) == 0:
        raise InputError("--fix-below", f"no node has {args.fix_below[0]} <= {level} m; nothing is fixed")
    model = FleshModel(points, tets, Material.uniform(len(tets), args.youngs_modulus_pa, args.poisson_ratio))
    forces = np.zeros((len(points), 3))
    for x, y, z, fx, fy, fz in args.force or []:
        node = int(np.argmin(np.linalg.norm(points - [x, y, z], axis=1)))
        forces[node] += [fx, fy, fz]
    solver = QuasiStaticSolver(model, fixed)
    result = solver.solve(model.to_dofs(forces), rtol=args.rtol, max_iterations=args.max_iterations)
    u = model.to_nodal(result.u)
    print(f"converged in {result.iterations} Newton iterations, residual {result.residual_history[-1]:.3e} N, "
          f"{result.wall_seconds:.2f} s")
    print(f"largest displacement: {1e3 * np.linalg.norm(u, axis=1).max():.4f} mm")
    if args.out:
        out = Path(args.out)
        with atomic_path(out) as tmp:
            meshio.write(tmp, meshio.Mesh(points, [("tetra", tets)], point_data={"displacement_m": u}),
                         file_format=meshio.extension_to_filetypes[out.suffix][0] if out.suffix in
                         meshio.extension_to_filetypes else None)
        print(f"wrote {out}")
    return 0


def cmd_bench(args) -> int:
    if args.which == "forward":
        from . import bench_forward

        return bench_forward.main(args.rest)
    if args.which == "stability":
        from . import bench_stability

        return bench_stability.main(args.rest)
    raise InputError("bench", f"unknown benchmark {args.which!r}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fenics-face", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("solve", help="one quasi-static Neo-Hookean solve on a tet mesh",
                       description="Quasi-static equilibrium of a tet mesh (any format meshio reads, "
                                   "coordinates in m) with nodes below a plane fixed and point forces.")
    p.add_argument("mesh", help="tet mesh file (.msh, .xdmf, .vtu, ...), metres")
    p.add_argument("--fix-below", nargs=2, metavar=("AXIS", "VALUE_M"), default=("z", "0.0"),
                   help="fix nodes whose AXIS coordinate is <= VALUE_M (default: z 0.0)")
    p.add_argument("--force", nargs=6, type=float, action="append", metavar=("X", "Y", "Z", "FX", "FY", "FZ"),
                   help="point force (N) on the node nearest to (X, Y, Z) m; repeatable")
    p.add_argument("--youngs-modulus-pa", type=float, default=60e3, help="Young's modulus, Pa (default 60000)")
    p.add_argument("--poisson-ratio", type=float, default=0.4, help="Poisson's ratio (default 0.4)")
    p.add_argument("--rtol", type=float, default=1e-10, help="relative residual tolerance (default 1e-10)")
    p.add_argument("--max-iterations", type=int, default=50, help="Newton iteration cap (default 50)")
    p.add_argument("--out", help="write the displacement (point data displacement_m) to this mesh file")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("bench", help="benchmarks that print their figures",
                       description="Benchmarks: forward (fenics-face vs the scikit-fem reference), "
                                   "stability (stiff and extreme cases, writes DIR/stability.csv).")
    p.add_argument("which", choices=["forward", "stability"], help="which benchmark")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options of the benchmark (see its --help)")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except FenicsFaceError as exc:
        print(f"fenics-face: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # settings rejected by a constructor (e.g. a Poisson ratio of 0.5)
        print(f"fenics-face: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
