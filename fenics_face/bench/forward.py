"""Forward benchmark: one Newton equilibrium solve, fenics-face against the scikit-fem reference.

    python -m fenics_face.bench.forward [--size-m H] [--repeats N] [--columns K] [--snes]
    fenics-face bench forward [...]
    fenics-face bench forward --scene meshes/ict_face.toml [--repeats N]   # a scene's row

On a gmsh box of 0.1 x 0.1 x 0.02 m (default mesh size 4.3 mm: ~3,200 nodes, ~13,700 tets),
clamped at z = 0, uniform E = 60 kPa, nu = 0.4, with a point load of (0.3, 0.2, -1.0) N on
the node nearest the centre of the top face, both implementations solve the same
Neo-Hookean equilibrium from rest to the same relative residual tolerance (1e-10):

* fenics-face: ``QuasiStaticSolver.solve`` (DOLFINx assembly, CHOLMOD LL^T on one rank, MUMPS LDL^T on several; inexact
  Newton: CG preconditioned by the factorization kept from an earlier iterate, see
  fenics_face/solvers/quasi_static.py). The model is built once (its forms are JIT-compiled
  then) and one untimed warm-up solve is made; each timed run then builds a fresh solver
  (so the symbolic analysis and the first factorization are included) and solves from
  zero displacement. The same solver with every direction exact (plain Newton, one
  factorization per iteration) is timed too, for comparison.
  With ``--snes``, the same two solves by PETSc's SNES (``QuasiStaticSolver(...,
  nonlinear="snes")``: newtonls, backtracking on the energy, KSP CG preconditioned by a
  lagged factorization with Eisenstat-Walker tolerances, or KSP preonly + cholesky) are
  timed interleaved with the hand-written ones and printed with their time ratios.
* reference: ``fenics_face/bench/skfem_reference.py``, ``NeoHookeanReference.solve`` (NumPy
  assembly, SuperLU), its set-up likewise made once outside the timing.

Every timed quantity is the best of ``--repeats`` runs (default 5; the machine may be shared). Then,
at the fenics-face solution: one back-substitution with the kept factorization, a batched
solve of ``--columns`` right-hand sides (cost per column), and the material sensitivity
dR/dmu (its assembly, then one product G @ v followed by one back-substitution).

The reference needs scikit-fem (the ``test`` extra).

``--scene SCENE.toml`` times the same quantities on a scene's flesh mesh instead (its
stored mesh, or a new one), without the reference: the skull nodes clamped, the scene's
material, and a 0.5 N point load on the free node nearest the skin vertex that the
scene's first target moves most, along that move. It prints one row (nodes, tets, dofs,
solve, back-substitution, one sensitivity product) and the process's peak memory.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from ..errors import InputError

BOX_M = (0.1, 0.1, 0.02)
DEFAULT_SIZE_M = 0.0043
YOUNGS_PA = 60e3
POISSON = 0.4
LOAD_N = np.array([0.3, 0.2, -1.0])
RTOL = 1e-10


def load_reference():
    """The scikit-fem reference (``fenics_face.bench.skfem_reference``), or an InputError
    saying how to install scikit-fem (the ``test`` extra)."""
    try:
        from . import skfem_reference
    except ImportError as exc:
        if exc.name != "skfem":
            raise
        raise InputError("scikit-fem", "not installed: the forward benchmark needs it, from the test "
                                       "extras (pip install -e '.[test]')") from None
    return skfem_reference


def best_of(repeats: int, fn):
    """(best wall time in s, result of the last call) over ``repeats`` calls of fn()."""
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog or "fenics-face bench forward",
        description="Time one Newton equilibrium solve (rtol 1e-10) with fenics-face and with the "
                    "scikit-fem reference on the same gmsh box (0.1 x 0.1 x 0.02 m, clamped at z = 0, "
                    "E = 60 kPa, nu = 0.4, a (0.3, 0.2, -1.0) N point load on the top centre node), "
                    "plus back-substitution and material-sensitivity costs. Needs scikit-fem "
                    "(test extras).")
    p.add_argument("--size-m", type=float, default=DEFAULT_SIZE_M,
                   help=f"gmsh mesh size h in m (default {DEFAULT_SIZE_M}: ~13,700 tets)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per quantity, best kept (default 5)")
    p.add_argument("--columns", type=int, default=100,
                   help="right-hand sides in the batched solve (default 100)")
    p.add_argument("--snes", action="store_true",
                   help="also time PETSc's SNES newtonls with KSP (QuasiStaticSolver(nonlinear='snes')), "
                        "interleaved with the hand-written Newton, and print their ratio")
    p.add_argument("--scene", default=None, metavar="TOML",
                   help="time a scene's flesh mesh instead (no reference): its forward solve, one "
                        "sensitivity product and the peak memory, e.g. meshes/ict_face.toml")
    return p


def run_scene(scene_path, repeats: int) -> int:
    """The forward row of a scene (module docstring)."""
    import resource

    from ..fem.model import FleshModel, Material
    from ..scene.scene_file import build_scene_mesh, load_scene
    from ..solvers.quasi_static import QuasiStaticSolver

    scene = load_scene(scene_path)
    t0 = time.perf_counter()
    sm = build_scene_mesh(scene)
    mesh_s = time.perf_counter() - t0
    points, tets = sm.mesh.points, sm.mesh.tets
    fixed = np.flatnonzero(sm.node_classes["fixed"])
    name, target = next(iter(scene.targets.items()))
    move = target - scene.skin_vertices
    k = int(np.argmax(np.linalg.norm(move, axis=1)))
    free = np.flatnonzero(~sm.node_classes["fixed"])
    node = int(free[np.argmin(np.linalg.norm(points[free] - scene.skin_vertices[k], axis=1))])
    forces = np.zeros((len(points), 3))
    forces[node] = 0.5 * move[k] / np.linalg.norm(move[k])
    model = FleshModel(points, tets, Material.uniform(len(tets), scene.youngs_modulus, scene.poisson_ratio))
    f_dofs = model.to_dofs(forces)
    QuasiStaticSolver(model, fixed).solve(f_dofs, rtol=RTOL)          # warm-up (JIT), untimed
    solve_s, res = best_of(repeats, lambda: QuasiStaticSolver(model, fixed).solve(f_dofs, rtol=RTOL))
    fact = res.factorization()
    rng = np.random.default_rng(0)
    mask = np.ones(model.num_dofs, dtype=bool)
    mask[model.node_dofs(fixed)] = False
    rhs = rng.standard_normal(model.num_dofs) * mask
    back_s, _ = best_of(repeats, lambda: fact.solve(rhs))
    model.set_displacement(res.u)
    model.material_sensitivities()                                     # JIT warm-up
    sens_s, (G_mu, _) = best_of(repeats, model.material_sensitivities)
    v = rng.standard_normal(len(tets))

    def product():
        r = G_mu @ v
        r[~mask] = 0.0
        return -fact.solve(r)

    prod_s, _ = best_of(repeats, product)
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2
    where = f"stored mesh {sm.stored.name}" if sm.stored is not None else "meshed now"
    print(f"scene {scene.name}: {len(scene.skin_vertices)} skin vertices, {len(points)} nodes, {len(tets)} tets, "
          f"{model.num_dofs} dofs ({where}, {mesh_s:.1f} s); 0.5 N on node {node}, along {name}'s largest move")
    print(f"timings: best of {repeats} runs each")
    print(f"forward solve: {solve_s:.3f} s, {res.iterations} Newton iterations ({res.factorizations} "
          f"factorization(s), {res.cg_iterations} CG iterations), largest displacement "
          f"{1e3 * np.linalg.norm(model.to_nodal(res.u), axis=1).max():.3f} mm")
    print(f"one back-substitution: {back_s * 1e3:.3f} ms; dR/dmu, dR/dlam assembly {sens_s * 1e3:.1f} ms; "
          f"one sensitivity product (G @ v, then one back-substitution) {prod_s * 1e3:.3f} ms")
    print(f"peak memory of the process: {peak_gb:.2f} GB")
    print(f"row: | {scene.name} | {len(points):,} nodes, {len(tets):,} tets | solve {solve_s:.3f} s | "
          f"sensitivity product {prod_s * 1e3:.2f} ms | peak {peak_gb:.2f} GB |")
    return 0


def parse_args(argv=None, prog: str | None = None) -> argparse.Namespace:
    """The benchmark's arguments, checked (argparse's one-line error, exit 2, otherwise)."""
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    if args.scene is not None:
        return args
    if not (args.size_m > 0.0 and np.isfinite(args.size_m)):
        parser.error("--size-m must be a positive length in m")
    if args.columns < 1:
        parser.error("--columns must be at least 1")
    return args


def main(argv=None, prog: str | None = None) -> int:
    """Run the benchmark (module docstring) and print its figures; 0 on success."""
    args = parse_args(argv, prog)
    if args.scene is not None:
        return run_scene(args.scene, args.repeats)
    ref_mod = load_reference()
    box = box_problem(ref_mod, args.size_m)
    print(f"timings: best of {args.repeats} runs each")
    model, bottom, ff = time_fenics_face(box, args.repeats, args.snes)
    ref_s = time_reference(ref_mod, box, model, ff[("hand", True)][1], args.repeats)
    fact = time_linear_solves(model, bottom, ff[("hand", True)][1], args.repeats, args.columns)
    time_sensitivity(model, bottom, fact, ff[("hand", True)][1], args.repeats)
    print(f"speedup vs scikit-fem: {ref_s / ff[('hand', True)][0]:.1f}x")
    return 0


def box_problem(ref_mod, size_m: float) -> dict:
    """The gmsh box, its clamped nodes and its point load (module docstring), printed."""
    lx, ly, lz = BOX_M
    points, tets = ref_mod.gmsh_box_mesh(lx, ly, lz, size_m)
    n_nodes = len(points)
    bottom = np.flatnonzero(np.abs(points[:, 2]) < 1e-9 * lz)
    top = np.flatnonzero(np.abs(points[:, 2] - lz) < 1e-9 * lz)
    load_node = int(top[np.argmin(np.hypot(points[top, 0] - lx / 2, points[top, 1] - ly / 2))])
    forces = np.zeros((n_nodes, 3))
    forces[load_node] = LOAD_N
    print(f"mesh: gmsh box {lx} x {ly} x {lz} m, size h = {size_m * 1e3:.2f} mm: "
          f"{n_nodes} nodes, {len(tets)} tets, {3 * n_nodes} dofs ({3 * len(bottom)} clamped at z = 0)")
    print(f"material: E = {YOUNGS_PA / 1e3:.0f} kPa, nu = {POISSON}; load: ({LOAD_N[0]}, {LOAD_N[1]}, "
          f"{LOAD_N[2]}) N on node {load_node} at ({points[load_node, 0]:.4f}, {points[load_node, 1]:.4f}, "
          f"{points[load_node, 2]:.4f}) m; Newton rtol {RTOL:.0e}")
    return {"points": points, "tets": tets, "bottom": bottom, "forces": forces}


def best_of_interleaved(repeats: int, fns: dict) -> dict:
    """{key: (best wall time in s, result of the last call)} over ``repeats`` rounds, each
    round calling every fn() once in turn (so that a shared machine's slow spells fall on
    all of them alike)."""
    best = {key: (np.inf, None) for key in fns}
    for _ in range(repeats):
        for key, fn in fns.items():
            t0 = time.perf_counter()
            out = fn()
            best[key] = (min(best[key][0], time.perf_counter() - t0), out)
    return best


def time_fenics_face(box: dict, repeats: int, snes: bool):
    """(model, clamped nodes, {(nonlinear, inexact): (best s, NewtonResult)}): the model
    built once (JIT), one untimed warm-up solve per variant, then fresh solvers timed, the
    hand-written Newton (inexact, then plain) and, with ``snes``, PETSc's SNES alike,
    interleaved."""
    from ..fem.model import FleshModel, Material
    from ..solvers.quasi_static import QuasiStaticSolver

    points, tets, bottom = box["points"], box["tets"], box["bottom"]
    t0 = time.perf_counter()
    model = FleshModel(points, tets, Material.uniform(len(tets), YOUNGS_PA, POISSON))
    build_s = time.perf_counter() - t0
    f_dofs = model.to_dofs(box["forces"])

    def ff_solve(nonlinear="hand", inexact=True):
        solver = QuasiStaticSolver(model, bottom, nonlinear=nonlinear)
        solver.inexact_directions = inexact
        return solver.solve(f_dofs, rtol=RTOL)

    variants = [(n, e) for n in (("hand", "snes") if snes else ("hand",)) for e in (True, False)]
    for nonlinear, _ in variants[::2]:
        ff_solve(nonlinear)                                  # warm-up, untimed
    timed = best_of_interleaved(repeats, {v: (lambda v=v: ff_solve(*v)) for v in variants})
    print(f"fenics-face: model build {build_s:.2f} s (forms JIT-compiled, or loaded from the FFCx "
          f"cache; excluded below), then one untimed warm-up solve")
    ff_s, ff_res = timed[("hand", True)]
    plain_s, plain_res = timed[("hand", False)]
    print(f"fenics-face solve: {ff_s:.3f} s, {ff_res.iterations} Newton iterations "
          f"({ff_res.factorizations} factorization(s), {ff_res.cg_iterations} preconditioned CG iterations), "
          f"final residual {ff_res.residual_history[-1]:.2e} N")
    print(f"fenics-face plain Newton (every direction exact): {plain_s:.3f} s, {plain_res.iterations} "
          f"iterations, {plain_res.factorizations} factorizations ({plain_s / ff_s:.2f}x the inexact time)")
    if snes:
        print_snes_rows(timed)
    return model, bottom, timed


def print_snes_rows(timed: dict) -> None:
    """The SNES/KSP rows beside the hand-written ones, with their time ratios and how far
    their solutions are from the hand-written ones."""
    for inexact, what in ((True, "inexact: KSP cg, lagged cholesky PC, Eisenstat-Walker"),
                          (False, "plain: KSP preonly + cholesky")):
        hand_s, hand_res = timed[("hand", inexact)]
        s, res = timed[("snes", inexact)]
        diff = np.linalg.norm(res.u - hand_res.u) / np.linalg.norm(hand_res.u)
        print(f"PETSc SNES newtonls + bt on the energy ({what}): {s:.3f} s, {res.iterations} Newton "
              f"iterations ({res.factorizations} factorization(s), {res.cg_iterations} CG iterations), "
              f"final residual {res.residual_history[-1]:.2e} N; {s / hand_s:.2f}x the hand-written "
              f"time; solutions differ by {diff:.1e} (relative)")


def time_reference(ref_mod, box: dict, model, ff_res, repeats: int) -> float:
    """The scikit-fem reference's solve time (s), its set-up excluded, and its agreement
    with fenics-face's solution, printed."""
    points, tets, bottom, forces = box["points"], box["tets"], box["bottom"], box["forces"]
    mu, lam = ref_mod.lame_from_young_poisson(YOUNGS_PA, POISSON)
    t0 = time.perf_counter()
    ref = ref_mod.NeoHookeanReference(points, tets, mu, lam)
    ref_setup_s = time.perf_counter() - t0
    fixed_dofs = (3 * bottom[:, None] + np.arange(3)).ravel()
    ref_s, (u_ref, ref_its, _) = best_of(repeats, lambda: ref.solve(fixed_dofs, 0.0, forces.ravel(), rtol=RTOL))
    perm = model.node_dofs(np.arange(len(points)))  # DOLFINx dof array [perm] -> 3 * node + component
    rel = float(np.linalg.norm(ff_res.u[perm] - u_ref) / np.linalg.norm(u_ref))
    print(f"scikit-fem reference: set-up {ref_setup_s:.2f} s (excluded below)")
    print(f"scikit-fem solve: {ref_s:.3f} s, {ref_its} Newton iterations")
    print(f"solutions agree: relative L2 difference {rel:.2e} (max |u| = "
          f"{1e3 * np.linalg.norm(u_ref.reshape(-1, 3), axis=1).max():.3f} mm)")
    return ref_s


def free_mask(model, bottom: np.ndarray) -> np.ndarray:
    """True on the dofs that are not clamped."""
    free = np.ones(model.num_dofs, dtype=bool)
    free[model.node_dofs(bottom)] = False
    return free


def time_linear_solves(model, bottom, ff_res, repeats: int, columns: int):
    """The kept factorization at the solution: its cost, one back-substitution and a batched
    solve of ``columns`` right-hand sides, printed; returns the factorization."""
    t0 = time.perf_counter()
    fact = ff_res.factorization()
    fact_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    free = free_mask(model, bottom)
    rhs = rng.standard_normal(model.num_dofs) * free
    per_run = 10
    one_s, _ = best_of(repeats, lambda: [fact.solve(rhs) for _ in range(per_run)])
    B = rng.standard_normal((model.num_dofs, columns)) * free[:, None]
    many_s, X = best_of(repeats, lambda: fact.solve_many(B))
    x_check = fact.solve(B[:, 0])
    print(f"factorization at the solution (tangent assembly + factorization): {fact_s * 1e3:.1f} ms")
    print(f"one back-substitution (Factorization.solve): {one_s / per_run * 1e3:.3f} ms "
          f"(mean of {per_run} per run)")
    print(f"batched solve (solve_many, {columns} columns): {many_s * 1e3:.1f} ms total, "
          f"{many_s / columns * 1e3:.3f} ms per column "
          f"(matches solve to {np.linalg.norm(X[:, 0] - x_check) / np.linalg.norm(x_check):.1e})")
    return fact


def time_sensitivity(model, bottom, fact, ff_res, repeats: int) -> None:
    """Assembling dR/dmu, dR/dlam at the solution and one sensitivity product, printed."""
    rng = np.random.default_rng(1)
    free = free_mask(model, bottom)
    model.set_displacement(ff_res.u)
    model.material_sensitivities()  # first call JIT-compiles the sensitivity forms: untimed
    sens_s, (G_mu, _) = best_of(repeats, model.material_sensitivities)
    v = rng.standard_normal(G_mu.shape[1])

    def product():
        r = G_mu @ v
        r[~free] = 0.0
        return -fact.solve(r)

    prod_s, _ = best_of(repeats, product)
    print(f"material sensitivities at the solution: assembling dR/dmu and dR/dlam ({G_mu.shape[0]} x "
          f"{G_mu.shape[1]} each, one call) {sens_s * 1e3:.1f} ms (after an untimed JIT warm-up)")
    print(f"one sensitivity product (G @ v, then one back-substitution): {prod_s * 1e3:.3f} ms")


if __name__ == "__main__":
    sys.exit(main(prog="python -m fenics_face.bench.forward"))
