"""The figures of docs/contact.md's contact solve: two flesh blocks pressed together through
QuasiStaticSolver(..., contact=SurfaceContact) (tests/contact_blocks.py), in load steps.

    .venv/bin/python tests/solvers/contact_solve_figures.py --lower 16 --upper 12 --steps 4

prints per load step the Newton iterations, factorizations, CG products, active pairs and
the gap, then the contact term's costs (pattern growths, CCD, contact Hessians) and the cost
of a new factorization (symbolic analysis + numeric, what a pattern growth asks) against a
refactorization of the same matrix (numeric only). ``--jump``: start each step with the held
top moved alone (the solver's own start) instead of the upper block's ramp.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from contact_blocks import UPPER, two_blocks  # noqa: E402
from fenics_face.solvers.linear_solver import Factorization  # noqa: E402
from fenics_face.solvers.quasi_static import QuasiStaticSolver  # noqa: E402

PUSH_M = 2e-3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lower", type=int, default=16, help="hexes along x and y of the lower block")
    parser.add_argument("--upper", type=int, default=12, help="hexes along x and y of the upper block")
    parser.add_argument("--steps", type=int, default=4, help="load steps of the 2 mm push")
    parser.add_argument("--jump", action="store_true", help="start from the held top's jump alone")
    parser.add_argument("--max-iterations", type=int, default=50, help="Newton's cap per load step")
    args = parser.parse_args()
    n, m = args.lower, args.upper
    model, contact, bottom, top, upper = two_blocks(1, (n, n, max(n // 2, 2)), (m, m, max(m // 2, 2)))
    print(f"{model.num_nodes} nodes, {len(model.tets)} tets, {contact.num_skin} skin vertices, {model.num_dofs} dofs")
    solver = QuasiStaticSolver(model, np.concatenate([bottom, top]), contact=contact)
    ramp = (model.points[upper, 2] - UPPER[0][2]) / (UPPER[1][2] - UPPER[0][2])
    u, totals, t0 = np.zeros(model.num_dofs), np.zeros(3, dtype=int), time.perf_counter()
    for k in range(1, args.steps + 1):
        prescribed = np.zeros(model.num_dofs)
        prescribed[model.node_dofs(top)[2::3]] = -PUSH_M * k / args.steps
        u0 = u.copy()
        if not args.jump:
            u0[model.node_dofs(upper)[2::3]] -= PUSH_M / args.steps * ramp
        r = solver.solve(prescribed=prescribed, u0=u0, rtol=1e-10, max_iterations=args.max_iterations)
        u = r.u
        totals += (r.iterations, r.factorizations, r.cg_iterations)
        print(f"step {k}: {r.iterations} Newton iterations, {r.factorizations} factorizations, "
              f"{r.cg_iterations} CG, {r.wall_seconds:.2f} s; {contact.num_active(u)} active pairs, "
              f"gap {1e3 * contact.minimum_distance(u):.4f} mm, intersections: {contact.has_intersections(u)}")
    s = solver.contact_term.stats
    print(f"total: {totals[0]} iterations, {totals[1]} factorizations, {totals[2]} CG "
          f"in {time.perf_counter() - t0:.2f} s")
    print(f"pattern builds {s.pattern_builds} ({1e3 * s.pattern_seconds / max(s.pattern_builds, 1):.1f} ms each "
          f"to remake the matrix); CCD {s.steps} calls, {s.step_seconds:.2f} s; contact Hessians {s.hessians}, "
          f"{s.hessian_seconds:.2f} s")
    K = solver.assemble_tangent()
    times = []
    for _ in range(3):
        a = time.perf_counter()
        F = Factorization(K, copy=False)
        b = time.perf_counter()
        F.refactor()
        times.append((b - a, time.perf_counter() - b))
        F.destroy()
    new, again = np.median(np.array(times), axis=0)
    print(f"final tangent ({F.method}): new factorization {1e3 * new:.0f} ms, refactorization {1e3 * again:.0f} ms "
          f"(ratio {new / again:.2f})")


if __name__ == "__main__":
    main()
