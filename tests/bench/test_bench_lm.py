"""The LM benchmark's core (ours against SciPy's trf) on the small slab scene, and its outputs."""
from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from fenics_face.bench import lm as bench_lm
from fenics_face.bench.lm import Trace, compare_solvers, level_table, speed_ratio, summary_table
from fenics_face.optimize.tet_laplacian import material_smoothness
from slab_scene import make_problem, make_slab_scene

GAMMA_F = 1e-4
GAMMA_M = 1e-4   # weaker than the optimizer default, so 3 steps visibly lower the cost


@pytest.fixture(scope="module")
def slab():
    return make_slab_scene()


@pytest.fixture(scope="module")
def force_traces(slab):
    problem, _ = make_problem(slab)
    target = problem.targets["T"]
    nodes = slab.true_nodes   # the true control nodes: no search needed
    residual, jacobian, _ = problem.force_map(target, nodes)

    def reset():
        target.u, target.result = None, None

    return compare_solvers("forces", residual, jacobian, np.zeros(3 * len(nodes)),
                           regularization=math.sqrt(GAMMA_F), max_evals=5, reset=reset,
                           problem=problem, log=lambda s: None)


BOUND = 0.05   # tight, so that it binds


@pytest.fixture(scope="module")
def material_traces(slab):
    problem, _ = make_problem(slab)
    target = problem.targets["T"]
    # the true forces, so only the (heterogeneous) material is left to fit
    target.forces = np.zeros(problem.model.num_dofs)
    target.forces[problem.control_dofs(slab.true_nodes)] = slab.true_forces.ravel()
    start = problem.solve_target(target, target.forces)
    initial = problem.initial_material

    def reset():
        problem.model.set_material(initial)
        target.u, target.result = start.u.copy(), start

    L = material_smoothness(problem.model.tets[problem.optimized_tets])
    residual, jacobian = problem.material_map()
    return compare_solvers("materials", residual, jacobian, problem.material_parameters(),
                           regularization=math.sqrt(GAMMA_M) * L, bound=BOUND, matrix_free=True,
                           inner_rtol=1e-2, max_inner_iterations=30, lsmr_maxiter=30, max_evals=4,
                           reset=reset, problem=problem, log=lambda s: None)


@pytest.mark.parametrize("which", ["force_traces", "material_traces"])
def test_both_solvers_lower_the_cost_from_the_same_start(which, request):
    traces = request.getfixturevalue(which)
    assert [t.solver for t in traces] == ["ours", "scipy-trf"]
    ours, sp = traces
    # same start, same cost function: the regularization rows given to SciPy add up the same
    assert sp.costs[0] == pytest.approx(ours.costs[0], rel=1e-12)
    for t in traces:
        assert t.final_cost < 0.9 * t.costs[0], t.solver
        # what the solver reports is the best point it evaluated (accepted steps only go down)
        assert t.final_cost == pytest.approx(min(t.costs), rel=1e-9), t.solver
        assert 2 <= t.residual_evaluations <= (5 if which == "force_traces" else 4)
        assert t.jacobian_evaluations >= 1
        assert t.forward_solves == t.residual_evaluations   # one target: one solve per evaluation
        assert t.wall_seconds == sorted(t.wall_seconds) and t.total_seconds >= t.wall_seconds[-1]


def test_material_bound_is_kept_by_both(material_traces):
    for t in material_traces:
        assert t.jacobian_products > 0, t.solver   # the operator path, products counted
        assert np.all(np.abs(t.x) <= BOUND + 1e-12), t.solver
    # the bound binds: the unbounded step would leave it (else this test shows nothing)
    assert max(np.abs(t.x).max() for t in material_traces) > 0.5 * BOUND


def test_csv_and_plot(force_traces, material_traces, tmp_path):
    traces = force_traces + material_traces
    csv_path, png_path = bench_lm.write_outputs(tmp_path / "out", traces)
    assert csv_path.name == "bench_lm.csv" and png_path.name == "bench_lm.png"
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    with open(csv_path, newline="") as fh:
        header = next(csv.reader(fh))
    assert header[:4] == ["subproblem", "solver", "wall_seconds", "cost"]
    assert len(rows) == sum(t.residual_evaluations for t in traces)
    assert {(r["subproblem"], r["solver"]) for r in rows} == {
        (s, v) for s in ("forces", "materials") for v in ("ours", "scipy-trf")}
    for t in traces:
        mine = [r for r in rows if r["subproblem"] == t.subproblem and r["solver"] == t.solver]
        assert [float(r["cost"]) for r in mine] == pytest.approx(t.costs, rel=1e-12)
        best = [float(r["best_cost"]) for r in mine]
        assert best == sorted(best, reverse=True)
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = summary_table(traces)
    assert "scipy-trf" in text and "best + 1%" in text


def _trace(solver, times, costs):
    t = Trace("p", solver, wall_seconds=list(times), cpu_seconds=list(times), costs=list(costs))
    t.total_seconds = t.total_cpu_seconds = times[-1]
    return t


def test_speed_ratio_is_time_to_the_common_level():
    ours = _trace("ours", [0.0, 1.0, 2.0, 3.0], [10.0, 5.0, 2.0, 1.0])
    sp = _trace("scipy-trf", [0.0, 2.0, 4.0, 6.0], [10.0, 4.0, 1.005, 1.001])
    info = speed_ratio([ours, sp], level=0.01)      # best 1.0 -> level 1.01
    assert info["seconds"] == {"ours": 3.0, "scipy-trf": 4.0}
    assert info["ratio"] == pytest.approx(4.0 / 3.0)
    rows = {r["level"]: r for r in level_table([ours, sp], level=0.01)}
    half = rows["50% of best reduction"]["wall"]     # cost 5.5: ours at 1 s, scipy at 2 s
    assert half["ratio"] == pytest.approx(2.0)
    # a solver that never reaches the level gives no finite ratio
    slow = _trace("scipy-trf", [0.0, 5.0], [10.0, 3.0])
    assert math.isnan(speed_ratio([ours, slow])["ratio"])
