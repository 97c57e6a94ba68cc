"""The optimization pipeline on a synthetic scene with a known answer, and its bad input."""
from __future__ import annotations

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.optimize.optimizer import OptimizationSettings, Optimizer
from slab_scene import make_problem, make_slab_scene


@pytest.fixture(scope="module")
def scene():
    return make_slab_scene()


@pytest.fixture(scope="module", params=["force", "displacement"])
def recovered(scene, request):
    """The recovery run, with the paper's force unknowns and with held control nodes."""
    problem, candidates = make_problem(scene)
    settings = OptimizationSettings(force_threshold_n=0.01, outer_iterations=4, control_mode=request.param)
    result = Optimizer(problem, settings, candidates, log=lambda s: None).run()
    result.problem = problem
    return result


def test_recovery_reaches_the_target(recovered, scene):
    out = recovered.targets["T"]
    # The target is exactly reachable (made by this model); 1e-3 cm = 10 um mean is the
    # issue's bar, ~1 % of the 1 mm-scale target motion.
    assert out.mean_error_cm < 1e-3
    assert out.max_error_cm < 1e-2


def test_recovery_finds_most_true_control_nodes(recovered, scene):
    found = set(recovered.targets["T"].control_nodes.tolist())
    hits = sum(int(n in found) for n in scene.true_nodes)
    # "most": more than half of the true nodes must be among the chosen control nodes,
    # and the selection must stay sparse (not every candidate).
    assert hits > len(scene.true_nodes) // 2
    assert len(found) < 0.2 * (len(scene.points) - len(scene.fixed))


def test_progress_log_is_monotone_within_each_lm_stage(recovered):
    rows = recovered.progress
    assert {"initial", "control_search"} <= {r["stage"] for r in rows}
    times = [r["wall_seconds"] for r in rows]
    assert times == sorted(times)
    for stage in {r["stage"] for r in rows if r["stage"].startswith(("forces", "materials"))}:
        costs = [r["objective"] for r in rows if r["stage"] == stage]
        # LM accepts only steps that lower its cost; allow round-off in the last digits.
        assert all(b <= a * (1 + 1e-12) for a, b in zip(costs, costs[1:]))


def test_reported_forces_hold_the_reported_equilibrium(recovered):
    """In either mode the result is an equilibrium: the reported control forces (the
    held nodes' reactions in displacement mode), applied as forces, give back the same u,
    and the control displacements (what playback prescribes) are u at the control nodes."""
    problem = recovered.problem
    out = recovered.targets["T"]
    dofs = problem.control_dofs(out.control_nodes)
    f = np.zeros(problem.model.num_dofs)
    f[dofs] = out.forces.reshape(-1)
    u = problem.solver.solve(f, u0=out.u, rtol=1e-12).u
    # Newton's relative tolerance 1e-10 on the forces: u agrees to ~1e-9 of its size
    np.testing.assert_allclose(u, out.u, rtol=0, atol=1e-8 * np.abs(out.u).max())
    np.testing.assert_array_equal(out.control_displacements, out.u[dofs].reshape(-1, 3))
    assert np.abs(out.forces).max() > 0.0


def test_materials_stay_physical(recovered):
    m = recovered.material
    assert np.all(np.isfinite(m.mu)) and np.all(m.mu > 0) and np.all(m.lam > 0)
    mu0 = m.mu.min()  # bounded by material_bound around the start
    assert m.mu.max() / mu0 < 50.0**2


@pytest.mark.parametrize("field,value", [("force_threshold_n", 0.0), ("gamma_f", -1.0), ("gamma_m", -0.1),
                                         ("gamma_decay", 0.0), ("sparsity", float("nan")),
                                         ("control_mode", "torque")])
def test_bad_settings_are_rejected_with_their_name(field, value):
    settings = OptimizationSettings(**{field: value})
    with pytest.raises(InputError, match=field):
        settings.validate()


def test_threshold_above_every_force_says_so(scene):
    problem, candidates = make_problem(scene)
    settings = OptimizationSettings(force_threshold_n=1e6, outer_iterations=1)
    with pytest.raises(InputError, match="force_threshold_n"):
        Optimizer(problem, settings, candidates, log=lambda s: None).run()


def test_a_failed_solve_mid_run_keeps_the_previous_iteration(scene):
    """A forward solve that fails beyond recovery (simulated here from the second outer
    iteration on) stops the run with a status that says so, and the result is the state
    at the end of the last completed iteration, not a traceback."""
    from fenics_face.errors import MaxIterationsReached

    problem, candidates = make_problem(scene)
    lines = []
    settings = OptimizationSettings(force_threshold_n=0.01, outer_iterations=3, min_relative_progress=0.0)
    optimizer = Optimizer(problem, settings, candidates, log=lines.append)
    real_solve = problem.solve_target

    def failing(target, forces, predictor=None, *, robust=False):
        if any(line.startswith("outer iteration 1/") for line in lines):
            raise MaxIterationsReached("simulated failure", [1.0])
        return real_solve(target, forces, predictor, robust=robust)

    problem.solve_target = failing
    result = optimizer.run()
    assert result.status.startswith("solver_failed") and "simulated failure" in result.status
    assert any("stopping with the result of the previous iteration" in line for line in lines)
    out = result.targets["T"]
    # the state after outer iteration 1: finite, much better than the rest shape
    assert np.all(np.isfinite(out.errors_cm))
    initial = next(r for r in result.progress if r["stage"] == "initial")
    assert out.mean_error_cm < 0.1 * initial["mean_error_cm"]


def test_unreachable_target_still_gives_a_finite_best_result(scene):
    """A target far outside what the flesh can do (the skin lifted 5 cm off a 1.5 cm slab):
    the run ends with a status instead of a traceback, every accepted step lowers the
    cost, and the result it returns is finite, physical and no worse than the rest shape."""
    import dataclasses

    far = dataclasses.replace(scene, target=scene.skin + np.array([0.0, 0.0, 0.05]))
    problem, candidates = make_problem(far)
    settings = OptimizationSettings(force_threshold_n=0.01, outer_iterations=2, force_iterations=4,
                                    material_iterations=2)
    result = Optimizer(problem, settings, candidates, log=lambda s: None).run()
    out = result.targets["T"]
    assert result.status in {"max_outer_iterations", "no_progress"} or result.status.startswith("solver_failed")
    assert np.all(np.isfinite(out.errors_cm)) and np.all(np.isfinite(out.forces))
    assert np.all(result.material.mu > 0) and np.all(result.material.lam > 0)
    initial = next(r for r in result.progress if r["stage"] == "initial")
    assert out.mean_error_cm <= initial["mean_error_cm"]


@pytest.mark.parametrize("load", ["point", "kernel"])
def test_response_norm_estimate_is_within_its_statistical_error(scene, load):
    """The randomized response norms against the exact ones (3 solves per candidate): the
    estimator's relative standard deviation is about sqrt(2 / (3 probes)) ~ 6 % here, so
    the mean error stays under 2 sigma and no candidate is off by more than 5 sigma."""
    problem, candidates = make_problem(scene)
    settings = OptimizationSettings(force_threshold_n=0.01, control_load=load, control_radius_m=0.01)
    opt = Optimizer(problem, settings, candidates, log=lambda s: None)
    fact = problem.solver.solve(None).factorization()
    D0 = (problem.residual_scale * problem.obs.sampler.matrix).tocsr()
    estimate = opt._response_norms(D0, fact)
    idx = np.arange(len(opt.candidates))
    exact = np.sqrt(np.sum((D0 @ fact.solve_many(opt._load_columns(idx))).reshape(D0.shape[0], -1, 3) ** 2,
                           axis=(0, 2)))
    rel = np.abs(estimate / exact - 1.0)
    sigma = np.sqrt(2.0 / (3 * Optimizer.NORM_PROBES))
    assert rel.mean() < 2 * sigma and rel.max() < 5 * sigma, (rel.mean(), rel.max(), sigma)


def test_held_kernel_sites_fit_and_hold_playbacks_equilibrium(scene):
    """Held kernel sites (control_mode = "displacement", control_load = "kernel"): the fit
    lowers the error like the force fit; its state is the equilibrium playback drives
    (sites held at their displacements, the kernel loads on the other nodes); the sites'
    reactions (the point forces beyond the kernel loads) are small against those loads."""
    problem, candidates = make_problem(scene)
    settings = OptimizationSettings(force_threshold_n=0.01, outer_iterations=4, control_mode="displacement",
                                    control_load="kernel", control_radius_m=0.006, joint_fit=True,
                                    reaction_weight=0.1)
    result = Optimizer(problem, settings, candidates, log=lambda s: None).run()
    out = result.targets["T"]
    initial = next(r for r in result.progress if r["stage"] == "initial")
    assert out.mean_error_cm < 0.1 * initial["mean_error_cm"]
    target = problem.targets["T"]
    assert target.held and problem.holds_kernel_sites(target)
    dofs = problem.control_dofs(out.control_nodes)
    np.testing.assert_array_equal(out.control_displacements, out.u[dofs].reshape(-1, 3))
    # playback's drive: the sites held, their kernel loads (out.forces, N) on the other nodes
    loads = problem.loads.loads(out.control_nodes, out.forces)
    held = np.zeros(problem.model.num_dofs)
    held[dofs] = out.u[dofs]
    u = problem.held_solver(out.control_nodes).solve(loads, u0=out.u, prescribed=held, rtol=1e-12).u
    np.testing.assert_allclose(u, out.u, rtol=0, atol=1e-8 * np.abs(out.u).max())
    reactions = np.linalg.norm(problem.site_reactions(target, out.u, loads).reshape(-1, 3), axis=1)
    assert reactions.sum() < 0.1 * np.linalg.norm(out.forces, axis=1).sum(), (reactions.sum(), out.forces)


def test_held_kernel_sites_need_the_joint_fit():
    settings = OptimizationSettings(control_mode="displacement", control_load="kernel", joint_fit=False)
    with pytest.raises(InputError, match="joint_fit"):
        settings.validate()
