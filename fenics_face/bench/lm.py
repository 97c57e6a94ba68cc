"""LM benchmark: our Levenberg–Marquardt against SciPy's trust-region reflective solver.

    python -m fenics_face.bench.lm [--out DIR] [--max-evals N] [...]
    fenics-face bench lm [...]

Both solvers minimize the same regularized cost on the ICT mouth scene at the quick mesh
(8 mm tets, 4 mm skin tolerance, as ``demos/smile.py --quick``), from the same point,
with the same Jacobian and the same budget of residual evaluations (``--max-evals``,
the starting point included; each is one full nonlinear equilibrium per target):

* forces: E_f(z) = 1/2 ||r(z)||^2 + 1/2 gamma_f ||z||^2 for one target (default Smile),
  z the scaled forces on its control nodes, started from the control search's linear fit
  (the state at outer iteration 0 of the optimizer). The Jacobian is the dense
  ``FaceProblem.force_map`` one; ours solves each damped step from one eigendecomposition
  of the Gram matrix J^T J + Gamma^T Gamma per Jacobian (``_DenseModel``), SciPy by its
  ``tr_solver="exact"`` (an SVD per Jacobian).
* materials: E_m(p) = 1/2 ||r(p)||^2 + 1/2 gamma_m ||L p||^2 over every target, p the
  log-materials on the optimized tets, started from p = 0 with each target's forces
  fitted as the optimizer does at outer iteration 0 (``Optimizer.fit_forces``). The
  Jacobian is the matrix-free ``FaceProblem.material_map`` operator; ours runs CGLS
  (at most 60 inner iterations, as the optimizer), SciPy gets it as a
  ``scipy.sparse.linalg.LinearOperator`` with ``tr_solver="lsmr"`` (LSMR capped at
  ``--lsmr-maxiter`` iterations, by default the same 60). The bound
  |p| <= log(material_bound) is a step clip for ours (as in the optimizer) and
  ``bounds=`` for SciPy.

SciPy has no Tikhonov term, so it gets the regularization as extra residual rows:
[r; Gamma z] with Jacobian [J; Gamma], Gamma = sqrt(gamma) I or sqrt(gamma) L. Neither
solver scales the variables (ours has no column scaling, SciPy gets ``x_scale=1``).
Tolerances are tight (``--rtol``) so both normally spend the whole budget.

Every residual evaluation is timed (seconds since that solver started) with the cost of
its point; the best cost so far against time is the history. The speed ratio is
time_scipy / time_ours to *first reach a common level*: the headline level is the best
cost either solver found times (1 + ``--level``), default within 1 % of it; since a
subproblem may lower the cost by much less than 1 % (the material one does), the table
also gives the levels C0 - q (C0 - C_best) at which a fraction q = 50 %, 90 %, 99 % of
the largest reduction either solver found is achieved. The machine may be shared, so
the table gives process CPU times next to the wall times (one thread: set
OMP_NUM_THREADS=1). Writes ``DIR/bench_lm.csv`` (one row per residual evaluation:
subproblem, solver, wall_seconds, cost, best_cost, evaluation, forward_solves,
cpu_seconds) and ``DIR/bench_lm.png`` (best cost against time, and its
excess over the best cost found, log y).
"""
from __future__ import annotations

import argparse
import csv
import io
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import scipy.sparse
from scipy.sparse.linalg import LinearOperator

from ..solvers.levenberg_marquardt import levenberg_marquardt

REPO = Path(__file__).resolve().parents[2]
DEFAULT_SCENE = REPO / "meshes" / "ict_mouth.toml"
QUICK_MESH_SIZE_M = 0.008
QUICK_SKIN_TOLERANCE_M = 0.004
CSV_COLUMNS = ("subproblem", "solver", "wall_seconds", "cost", "best_cost", "evaluation", "forward_solves",
               "cpu_seconds")
SOLVERS = ("ours", "scipy-trf")


# ----------------------------------------------------------------------------- records


@dataclass
class Trace:
    """One solver's run on one subproblem: every residual evaluation, timed."""

    subproblem: str
    solver: str
    wall_seconds: list[float] = field(default_factory=list)  # since the solver started
    cpu_seconds: list[float] = field(default_factory=list)   # process CPU time since then
    costs: list[float] = field(default_factory=list)         # C at that point (inf if not finite)
    forward_solves_at: list[int] = field(default_factory=list)  # cumulative, at that evaluation
    total_seconds: float = 0.0
    total_cpu_seconds: float = 0.0
    final_cost: float = math.nan
    jacobian_evaluations: int = 0
    jacobian_products: int = 0     # J v and J^T w (regularization rows not counted)
    forward_solves: int = 0
    newton_iterations: int = 0
    status: str = ""
    x: np.ndarray | None = None    # the solver's final point

    @property
    def residual_evaluations(self) -> int:
        return len(self.costs)

    def best_costs(self) -> np.ndarray:
        return np.minimum.accumulate(np.asarray(self.costs, dtype=float))

    def time_to(self, level: float, clock: str = "wall") -> float:
        """Seconds (``clock`` "wall" or "cpu") until an evaluated point first had cost <= level
        (inf: never)."""
        hit = np.flatnonzero(np.asarray(self.costs) <= level)
        times = self.wall_seconds if clock == "wall" else self.cpu_seconds
        return float(times[hit[0]]) if len(hit) else math.inf


def _gamma_matrix(regularization: Any, n: int) -> scipy.sparse.csr_matrix:
    """Gamma as a sparse (p, n) matrix from what ``levenberg_marquardt`` accepts."""
    if regularization is None:
        return scipy.sparse.csr_matrix((0, n))
    if np.ndim(regularization) == 0:
        s = float(regularization)
        return scipy.sparse.identity(n, format="csr") * s if s != 0.0 else scipy.sparse.csr_matrix((0, n))
    return scipy.sparse.csr_matrix(regularization)


class _Recorder:
    """Wraps residual(x): times each evaluation and records C(x) = 1/2|r|^2 + 1/2|Gamma x|^2."""

    def __init__(self, trace: Trace, residual: Callable, gamma: scipy.sparse.csr_matrix,
                 solves: Callable[[], int]):
        self.trace, self.residual, self.gamma, self.solves = trace, residual, gamma, solves
        self.start = time.perf_counter()
        self.cpu_start = time.process_time()
        self.solves0 = solves()

    def __call__(self, x: np.ndarray) -> np.ndarray:
        r = np.asarray(self.residual(x), dtype=float)
        gx = self.gamma @ x
        cost = 0.5 * float(r @ r + gx @ gx)
        t = self.trace
        t.wall_seconds.append(time.perf_counter() - self.start)
        t.cpu_seconds.append(time.process_time() - self.cpu_start)
        t.costs.append(cost if math.isfinite(cost) else math.inf)
        t.forward_solves_at.append(self.solves() - self.solves0)
        return r


class _CountedJacobian:
    """Wraps jacobian(x): counts evaluations and, for an operator, every product."""

    def __init__(self, trace: Trace, jacobian: Callable):
        self.trace, self.jacobian = trace, jacobian

    def __call__(self, x: np.ndarray):
        jac = self.jacobian(x)
        self.trace.jacobian_evaluations += 1
        if not isinstance(jac, LinearOperator):
            return jac
        trace = self.trace

        def matvec(v):
            trace.jacobian_products += 1
            return jac.matvec(v)

        def rmatvec(w):
            trace.jacobian_products += 1
            return jac.rmatvec(w)

        return LinearOperator(tuple(jac.shape), matvec=matvec, rmatvec=rmatvec, dtype=float)


def _augmented_operator(op: LinearOperator, gamma: scipy.sparse.csr_matrix):
    """[J; Gamma] as a SciPy LinearOperator (only products, like ours)."""

    m, n = op.shape

    def matvec(v):
        v = np.ravel(v)
        return np.concatenate([np.asarray(op.matvec(v), dtype=float), gamma @ v])

    def rmatvec(w):
        w = np.ravel(w)
        return np.asarray(op.rmatvec(w[:m]), dtype=float) + gamma.T @ w[m:]

    return LinearOperator((m + gamma.shape[0], n), matvec=matvec, rmatvec=rmatvec, dtype=float)


# ----------------------------------------------------------------------------- the core


def compare_solvers(
    subproblem: str,
    residual: Callable[[np.ndarray], np.ndarray],
    jacobian: Callable,
    x0: np.ndarray,
    *,
    regularization: Any = None,
    bound: float | None = None,
    matrix_free: bool = False,
    max_evals: int = 15,
    rtol: float = 1e-10,
    inner_rtol: float = 1e-1,
    max_inner_iterations: int = 100,
    lsmr_maxiter: int | None = None,
    reset: Callable[[], None] | None = None,
    problem=None,
    log=print,
) -> list[Trace]:
    """Run our LM, then SciPy's trf, on one subproblem with the same budget; one Trace each.

    ``residual``/``jacobian`` follow ``levenberg_marquardt``'s contract (SciPy's trf keeps
    it too: it asks for J only at accepted points, right after evaluating them).
    ``regularization`` is ours (None, a scalar sqrt(gamma), or a matrix Gamma); SciPy gets
    it as extra rows. ``bound`` boxes every variable in [-bound, bound]: a step clip for
    ours, ``bounds=`` for SciPy. ``matrix_free``: the Jacobian is a LinearOperator
    (SciPy then uses LSMR, at most ``lsmr_maxiter`` iterations; None: SciPy's default).
    ``reset()`` is called before each run to restore the problem's state (warm starts);
    ``problem`` (a FaceProblem) supplies forward-solve and Newton counts.
    """
    if max_evals < 2:
        raise ValueError(f"max_evals must be at least 2 (the start and one trial), got {max_evals!r}")
    x0 = np.asarray(x0, dtype=float)
    n = x0.size
    gamma = _gamma_matrix(regularization, n)

    def solves() -> int:
        return int(problem.forward_solves) if problem is not None else 0

    def newton() -> int:
        return int(problem.newton_iterations) if problem is not None else 0

    traces = []
    for solver in SOLVERS:
        if reset is not None:
            reset()
        trace = Trace(subproblem, solver)
        jac = _CountedJacobian(trace, jacobian)
        newton0 = newton()
        rec = _Recorder(trace, residual, gamma, solves)
        run = _run_ours if solver == "ours" else _run_scipy
        run(trace, rec, jac, x0, gamma, regularization=regularization, bound=bound, matrix_free=matrix_free,
            max_evals=max_evals, rtol=rtol, inner_rtol=inner_rtol, max_inner_iterations=max_inner_iterations,
            lsmr_maxiter=lsmr_maxiter)
        trace.total_seconds = time.perf_counter() - rec.start
        trace.total_cpu_seconds = time.process_time() - rec.cpu_start
        trace.forward_solves = solves() - rec.solves0
        trace.newton_iterations = newton() - newton0
        log(f"  {subproblem} / {solver}: cost {trace.costs[0]:.6g} -> {trace.final_cost:.6g} in "
            f"{trace.total_seconds:.2f} s ({trace.total_cpu_seconds:.2f} s CPU), "
            f"{trace.residual_evaluations} residual evaluations "
            f"({trace.forward_solves} forward solves), {trace.jacobian_evaluations} Jacobians ({trace.status})")
        traces.append(trace)
    return traces


def _run_ours(trace: Trace, rec: _Recorder, jac: _CountedJacobian, x0: np.ndarray, gamma, *, regularization,
              bound, max_evals: int, rtol: float, inner_rtol: float, max_inner_iterations: int, **_) -> None:
    """Our LM on the recorded residual: its final cost, status and x into ``trace``."""
    step_filter = None
    if bound is not None:
        def step_filter(x, step):
            return np.clip(x + step, -bound, bound) - x
    res = levenberg_marquardt(rec, jac, x0, rtol=rtol, atol=0.0, regularization=regularization,
                              max_iterations=max_evals - 1, step_filter=step_filter,
                              inner_rtol=inner_rtol, max_inner_iterations=max_inner_iterations)
    trace.final_cost, trace.status, trace.x = float(res.cost), res.status, res.x


def _run_scipy(trace: Trace, rec: _Recorder, jac: _CountedJacobian, x0: np.ndarray, gamma, *, bound,
               matrix_free: bool, max_evals: int, rtol: float, lsmr_maxiter: int | None, **_) -> None:
    """SciPy's trf on [r; Gamma x]: its final cost, status and x into ``trace``."""
    from scipy.optimize import least_squares

    dense_gamma = gamma.toarray() if not matrix_free else None

    def fun(x):
        return np.concatenate([rec(x), gamma @ x])

    def sp_jac(x, *_):
        J = jac(x)
        if isinstance(J, LinearOperator):
            return _augmented_operator(J, gamma)
        return np.vstack([np.asarray(J, dtype=float), dense_gamma])

    kwargs = dict(method="trf", jac=sp_jac, x_scale=1.0, ftol=rtol, xtol=rtol, gtol=rtol,
                  max_nfev=max_evals, verbose=0)
    if bound is not None:
        kwargs["bounds"] = (-bound, bound)
    if matrix_free:
        kwargs["tr_solver"] = "lsmr"
        if lsmr_maxiter:
            kwargs["tr_options"] = {"maxiter": int(lsmr_maxiter)}
    res = least_squares(fun, x0, **kwargs)
    trace.final_cost, trace.x = float(res.cost), res.x
    trace.status = {-1: "improper_input", 0: "max_nfev", 1: "converged_gtol", 2: "converged_ftol",
                    3: "converged_xtol", 4: "converged_ftol_xtol"}.get(res.status, str(res.status))


REDUCTION_FRACTIONS = (0.5, 0.9, 0.99)


def _ratio_at(traces: list[Trace], level_cost: float, clock: str = "wall") -> dict:
    """Each solver's time to first reach ``level_cost`` and time_scipy / time_ours (NaN if
    either never reached it; None if the common start already meets it)."""
    times = {t.solver: t.time_to(level_cost, clock) for t in traces}
    ours, sp = times.get("ours", math.inf), times.get("scipy-trf", math.inf)
    if traces and traces[0].costs[0] <= level_cost:
        ratio = None
    elif math.isfinite(ours) and math.isfinite(sp):
        ratio = sp / ours if ours > 0 else math.inf
    else:
        ratio = math.nan
    totals = {t.solver: (t.total_seconds if clock == "wall" else t.total_cpu_seconds) for t in traces}
    return {"level_cost": level_cost, "seconds": times, "ratio": ratio, "totals": totals}


def speed_ratio(traces: list[Trace], level: float = 0.01, clock: str = "wall") -> dict:
    """The headline level, best cost either solver found x (1 + level), and each solver's time to it."""
    best = min(min(t.costs) for t in traces)
    return _ratio_at(traces, best * (1.0 + level) if best > 0 else best, clock) | {"best_cost": best}


def level_table(traces: list[Trace], level: float = 0.01) -> list[dict]:
    """Wall and CPU time of each solver to common cost levels, per subproblem.

    Levels: the headline one (best cost either found x (1 + level)), then the costs at
    which a fraction q of the largest reduction either solver found is achieved,
    C0 - q (C0 - C_best) for q in REDUCTION_FRACTIONS (C0 the common start cost).
    """
    rows = []
    for sub in dict.fromkeys(t.subproblem for t in traces):
        group = [t for t in traces if t.subproblem == sub]
        best = min(min(t.costs) for t in group)
        c0 = group[0].costs[0]
        levels = [(f"best + {100 * level:g}%", best * (1.0 + level) if best > 0 else best)]
        levels += [(f"{100 * q:g}% of best reduction", c0 - q * (c0 - best)) for q in REDUCTION_FRACTIONS]
        for name, cost in levels:
            rows.append({"subproblem": sub, "level": name, "level_cost": cost,
                         "wall": _ratio_at(group, cost, "wall"), "cpu": _ratio_at(group, cost, "cpu")})
    return rows


def to_csv(traces: list[Trace]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for t in traces:
        rows = zip(t.wall_seconds, t.costs, t.best_costs(), t.forward_solves_at, t.cpu_seconds)
        for i, (s, c, b, fs, cpu) in enumerate(rows):
            w.writerow([t.subproblem, t.solver, f"{s:.6f}", repr(float(c)), repr(float(b)), i, fs, f"{cpu:.6f}"])
    return buf.getvalue()


def _ratio_text(info: dict) -> str:
    s = info["seconds"]
    to, ts = s.get("ours", math.inf), s.get("scipy-trf", math.inf)
    if info["ratio"] is None:
        return "n/a (start meets it)"
    if math.isfinite(info["ratio"]):
        return f"{info['ratio']:.2f}"
    if math.isfinite(to):
        return f"> {info['totals']['scipy-trf'] / max(to, 1e-12):.2f} (scipy never)"
    if math.isfinite(ts):
        return f"< {ts / info['totals']['ours']:.2f} (ours never)"
    return "n/a (neither)"


def _seconds(value: float) -> str:
    return f"{value:.2f}" if math.isfinite(value) else "never"


def _format(head: list[str], table: list[list[str]]) -> str:
    widths = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip()]
    lines += ["  ".join(v.ljust(w) for v, w in zip(t, widths)).rstrip() for t in table]
    return "\n".join(lines)


def format_levels(rows: list[dict]) -> str:
    """Wall and CPU time of each solver to each common level, and time_scipy / time_ours."""
    head = ["subproblem", "level", "cost level", "wall ours (s)", "wall scipy (s)", "wall scipy/ours",
            "CPU ours (s)", "CPU scipy (s)", "CPU scipy/ours"]
    table = []
    for r in rows:
        w, c = r["wall"], r["cpu"]
        table.append([r["subproblem"], r["level"], f"{r['level_cost']:.6g}",
                      _seconds(w["seconds"].get("ours", math.inf)), _seconds(w["seconds"].get("scipy-trf", math.inf)),
                      _ratio_text(w),
                      _seconds(c["seconds"].get("ours", math.inf)), _seconds(c["seconds"].get("scipy-trf", math.inf)),
                      _ratio_text(c)])
    return _format(head, table)


def summary_table(traces: list[Trace], level: float = 0.01) -> str:
    head = ["subproblem", "solver", "start cost", "final cost", "wall (s)", "CPU (s)", "evals", "fwd solves",
            "Newton its", "Jacobians", "J products", "status"]
    table = [[t.subproblem, t.solver, f"{t.costs[0]:.6g}", f"{t.final_cost:.6g}", f"{t.total_seconds:.2f}",
              f"{t.total_cpu_seconds:.2f}", str(t.residual_evaluations), str(t.forward_solves),
              str(t.newton_iterations), str(t.jacobian_evaluations), str(t.jacobian_products), t.status]
             for t in traces]
    return _format(head, table) + "\n\n" + format_levels(level_table(traces, level))


def write_plot(path: Path, traces: list[Trace], level: float = 0.01) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic_files import atomic_path

    subs = list(dict.fromkeys(t.subproblem for t in traces))
    fig, axes = plt.subplots(2, len(subs), figsize=(5.5 * len(subs), 7.6), squeeze=False)
    styles = {"ours": dict(color="tab:blue", marker="o"), "scipy-trf": dict(color="tab:orange", marker="s")}
    for col, sub in enumerate(subs):
        group = [t for t in traces if t.subproblem == sub]
        info = speed_ratio(group, level)
        top, bottom = axes[0][col], axes[1][col]
        for t in group:
            best = t.best_costs()
            ok = np.isfinite(best)
            secs = np.asarray(t.wall_seconds)[ok]
            label = f"{t.solver} ({t.forward_solves} forward solves)"
            top.step(secs, best[ok], where="post", ms=3, label=label, **styles.get(t.solver, {}))
            excess = best[ok] - info["best_cost"]
            pos = excess > 0
            bottom.step(secs[pos], excess[pos], where="post", ms=3, label=label, **styles.get(t.solver, {}))
        top.axhline(info["level_cost"], color="grey", lw=0.8, ls="--", label=f"best + {100 * level:g}%")
        title = f"{sub}"
        if info["ratio"] is not None and math.isfinite(info["ratio"]):
            title += f": t_scipy / t_ours = {info['ratio']:.2f} (to best + {100 * level:g}%)"
        top.set_title(title, fontsize=10)
        top.set_ylabel("best cost so far (scaled, dimensionless)")
        bottom.set_ylabel("best cost so far - best cost found")
        for ax in (top, bottom):
            ax.set_yscale("log")
            ax.set_xlabel("wall time since the solver started (s)")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def write_outputs(out: Path, traces: list[Trace], level: float = 0.01) -> tuple[Path, Path]:
    from ..atomic_files import write_text

    out = Path(out)
    csv_path, png_path = out / "bench_lm.csv", out / "bench_lm.png"
    write_text(csv_path, to_csv(traces))
    write_plot(png_path, traces, level)
    return csv_path, png_path


# ----------------------------------------------------------------------------- the ICT set-up


def face_subproblems(setup, *, target_name: str, log=print):
    """Yield (name, kwargs for compare_solvers) for the force and material subproblems.

    A generator, so the material start (force fits for every target) is made only after
    the force subproblem has been benchmarked. ``setup`` is a pipeline FaceSetup; the
    subproblems are those of its problem's formulation at outer iteration 0.
    """
    from ..errors import InputError
    from ..optimize.optimizer import Optimizer
    from ..optimize.tet_laplacian import material_smoothness

    p = setup.problem
    formulation = p.formulation
    if target_name not in p.targets:
        raise InputError("--target", f"{target_name!r} is not a target of the scene (targets: {', '.join(p.targets)})")
    opt = Optimizer(p, setup.control_candidates, log=lambda s: None)
    # control nodes and the linear force fit for every target, as Optimizer.run does (from
    # the problem's initial state)
    t0 = time.perf_counter()
    p.reset()
    rest = p.solver.solve(None)
    rest_fact = rest.factorization()
    z0 = {}
    for t in p.targets.values():
        t.control_nodes, z0[t.name] = opt.find_control_nodes(t, rest_fact)
        t.forces = np.zeros(p.model.num_dofs)
        t.forces[p.control_dofs(t.control_nodes)] = p.force_scale * z0[t.name]
        t.u, t.result = None, None
    log(f"control search: {', '.join(f'{t.name} {len(t.control_nodes)} nodes' for t in p.targets.values())}, "
        f"{time.perf_counter() - t0:.1f} s")
    gamma_f = formulation.fit.gamma_f     # outer iteration 0
    gamma_m = formulation.fit.gamma_m

    # ---- (a) forces of one target
    target = p.targets[target_name]
    forces0 = target.forces.copy()
    residual, jacobian, _ = p.force_map(target, target.control_nodes)

    def reset_forces():
        target.u, target.result, target.forces = None, None, forces0.copy()

    log(f"forces ({target_name}): {len(z0[target_name])} unknowns, {p.obs.size} residuals, "
        f"gamma_f = {gamma_f:g}")
    yield "forces", dict(residual=residual, jacobian=jacobian, x0=z0[target_name],
                         regularization=math.sqrt(gamma_f) if gamma_f > 0 else None,
                         matrix_free=False, reset=reset_forces, problem=p)
    reset_forces()

    # ---- (b) materials of every target, after the outer-0 force fits
    t0 = time.perf_counter()
    for t in p.targets.values():
        t.u, t.result = None, None
        opt.fit_forces(t, z0[t.name], gamma_f, 0)
    log(f"material start: forces fitted by the optimizer's force LM (outer iteration 0, "
        f"{formulation.fit.force_iterations} iterations each), {time.perf_counter() - t0:.1f} s")
    saved = {t.name: (t.control_nodes, t.u.copy(), t.result, t.forces.copy()) for t in p.targets.values()}
    # the sensitivity forms are JIT-compiled (or loaded) on first use: warm up, untimed
    p.model.set_displacement(target.u)
    p.model.material_sensitivities()

    def reset_materials():      # the problem's initial material, the force fits' states
        p.reset()
        for t in p.targets.values():
            nodes, u, result, forces = saved[t.name]
            t.control_nodes, t.u, t.result, t.forces = nodes, u.copy(), result, forces.copy()

    reset_materials()
    L = material_smoothness(p.model.tets[p.optimized_tets])
    residual, jacobian = p.material_map()
    x0 = p.material_parameters()
    log(f"materials: {len(x0)} unknowns ({len(p.optimized_tets)} optimized tets), "
        f"{p.obs.size * len(p.targets)} residuals, gamma_m = {gamma_m:g}, "
        f"bound |p| <= log({formulation.materials.material_bound:g})")
    yield "materials", dict(residual=residual, jacobian=jacobian, x0=x0,
                            regularization=math.sqrt(gamma_m) * L if gamma_m > 0 else None,
                            bound=math.log(formulation.materials.material_bound), matrix_free=True,
                            inner_rtol=1e-2, max_inner_iterations=60, reset=reset_materials, problem=p)
    reset_materials()


# ----------------------------------------------------------------------------- CLI


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog or "fenics-face bench lm",
        description="Our Levenberg-Marquardt against scipy.optimize.least_squares(method='trf') with the "
                    "same Jacobian, start and budget, on the force and material subproblems of the ICT "
                    "mouth scene at the quick mesh. Prints cost, time and forward solves of each, and "
                    "time_scipy/time_ours to first reach within --level of the best cost found. Writes "
                    "DIR/bench_lm.csv and DIR/bench_lm.png.")
    p.add_argument("--out", default="results/bench_lm", help="output folder (default results/bench_lm)")
    p.add_argument("--max-evals", type=int, default=15,
                   help="residual evaluations per solver and subproblem, the start included (default 15)")
    p.add_argument("--scene", default=str(DEFAULT_SCENE), help="scene TOML (default meshes/ict_mouth.toml)")
    p.add_argument("--target", default="Smile", help="target of the force subproblem (default Smile)")
    p.add_argument("--mesh-size-m", type=float, default=QUICK_MESH_SIZE_M,
                   help=f"flesh mesh size in m (default {QUICK_MESH_SIZE_M}, the quick demo's)")
    p.add_argument("--skin-tolerance-m", type=float, default=QUICK_SKIN_TOLERANCE_M,
                   help=f"skin tolerance in m (default {QUICK_SKIN_TOLERANCE_M})")
    p.add_argument("--rtol", type=float, default=1e-10,
                   help="our rtol and SciPy's ftol = xtol = gtol (default 1e-10: spend the budget)")
    p.add_argument("--lsmr-maxiter", type=int, default=60,
                   help="SciPy's LSMR iteration cap per step on the material subproblem (default 60, ours' "
                        "CGLS cap; 0: SciPy's default)")
    p.add_argument("--level", type=float, default=0.01,
                   help="relative level above the best cost for the time ratio (default 0.01: 1%%)")
    p.add_argument("--gamma-f", type=float, default=None,
                   help="force regularization gamma_f (default: the scene's, as at outer iteration 0)")
    p.add_argument("--gamma-m", type=float, default=None,
                   help="material smoothness gamma_m (default: the scene's, as at outer iteration 0)")
    p.add_argument("--subproblems", default="forces,materials",
                   help="comma-separated subset of forces,materials (default both)")
    return p


def main(argv=None, prog: str | None = None) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    if args.max_evals < 2:
        parser.error("--max-evals must be at least 2")
    if not (args.level >= 0 and math.isfinite(args.level)):
        parser.error("--level must be a number >= 0")
    wanted = [s.strip() for s in args.subproblems.split(",") if s.strip()]
    if not wanted or any(s not in ("forces", "materials") for s in wanted):
        parser.error("--subproblems takes forces, materials or both")

    import os

    from ..errors import FenicsFaceError
    from ..pipeline import formulation_from_scene, setup_face
    from ..scene.scene_file import load_scene

    try:
        t0 = time.perf_counter()
        scene = load_scene(args.scene)
        overrides = {k: v for k, v in (("gamma_f", args.gamma_f), ("gamma_m", args.gamma_m)) if v is not None}
        formulation = formulation_from_scene(scene, **overrides)
        setup = setup_face(scene, formulation, mesh_size=args.mesh_size_m, skin_tolerance=args.skin_tolerance_m)
        threads = os.environ.get("OMP_NUM_THREADS", "unset")
        print(f"set-up: {time.perf_counter() - t0:.1f} s; OMP_NUM_THREADS={threads}; "
              f"budget {args.max_evals} residual evaluations per solver; rtol {args.rtol:g}")
        traces: list[Trace] = []
        remaining = set(wanted)
        for name, kwargs in face_subproblems(setup, target_name=args.target):
            if name in remaining:
                traces += compare_solvers(name, max_evals=args.max_evals, rtol=args.rtol,
                                          lsmr_maxiter=args.lsmr_maxiter or None, **kwargs)
                remaining.discard(name)
            if not remaining:
                break
    except FenicsFaceError as exc:
        print(f"bench lm: error: {exc}", file=sys.stderr)
        return 2
    csv_path, png_path = write_outputs(Path(args.out), traces, args.level)
    print()
    print(summary_table(traces, args.level))
    print("(costs: the optimizer's scaled, dimensionless E_f / E_m; times: seconds since each solver started, "
          "wall and process CPU; evals: residual evaluations, a material one is one forward solve per target)")
    print(f"wrote {csv_path} and {png_path}; total {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m fenics_face.bench.lm"))
