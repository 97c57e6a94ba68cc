"""The optimization pipeline on a synthetic scene with a known answer, and its bad input."""
from __future__ import annotations

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.optimize import formulation as formulations
from fenics_face.optimize.optimizer import Optimizer
from slab_scene import make_problem, make_slab_scene
from small_fit import small_fit


@pytest.fixture(scope="module")
def scene():
    return make_slab_scene()


@pytest.fixture(scope="module", params=["force", "displacement"])
def recovered(scene, request):
    """The recovery run, with the paper's force unknowns and with held control nodes."""
    problem, candidates = make_problem(scene, formulation=small_fit(force_threshold_n=0.01, outer_iterations=4,
                                                                    control_mode=request.param))
    result = Optimizer(problem, candidates, log=lambda s: None).run()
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
                                         ("control_mode", "torque"), ("outer_iterations", 2.5)])
def test_bad_settings_are_rejected_with_their_name(field, value):
    """Through the flat keys (as a scene gives them) and where the group is built."""
    with pytest.raises(InputError, match=f"scene.toml: \\[optimization\\] {field}"):
        formulations.SOUND.replace("scene.toml: [optimization]", **{field: value})
    group = formulations.GROUPS[formulations.GROUP_OF[field]]
    if field != "outer_iterations":      # (the flat keys are typed; in code a float count is accepted)
        with pytest.raises(InputError, match=field):
            group(**{field: value})


def test_threshold_above_every_force_says_so(scene):
    problem, candidates = make_problem(scene, formulation=small_fit(force_threshold_n=1e6, outer_iterations=1))
    with pytest.raises(InputError, match="force_threshold_n"):
        Optimizer(problem, candidates, log=lambda s: None).run()


def test_a_failed_solve_mid_run_keeps_the_previous_iteration(scene):
    """A forward solve that fails beyond recovery (simulated here from the second outer
    iteration on) stops the run with a status that says so, and the result is the state
    at the end of the last completed iteration, not a traceback."""
    from fenics_face.errors import MaxIterationsReached

    problem, candidates = make_problem(scene, formulation=small_fit(force_threshold_n=0.01, outer_iterations=3,
                                                                    min_relative_progress=0.0))
    lines = []
    optimizer = Optimizer(problem, candidates, log=lines.append)
    real_solve = problem.solve_target

    def failing(target, forces, predictor=None, **options):
        if any(line.startswith("outer iteration 1/") for line in lines):
            raise MaxIterationsReached("simulated failure", [1.0])
        return real_solve(target, forces, predictor, **options)

    problem.solve_target = failing
    result = optimizer.run()
    assert result.status.startswith("solver_failed") and "simulated failure" in result.status
    assert any("stopping with the result of the previous iteration" in line for line in lines)
    out = result.targets["T"]
    # the state after outer iteration 1: finite, much better than the rest shape
    assert np.all(np.isfinite(out.errors_cm))
    initial = next(r for r in result.progress if r["stage"] == "initial")
    assert out.mean_error_cm < 0.1 * initial["mean_error_cm"]


def test_a_start_newton_cannot_reach_is_scaled_down(scene):
    """The linear fit's forces start the nonlinear fit; when Newton cannot bring them to an
    equilibrium (simulated: the first two start solves stall) they are scaled down by 0.7 per
    failure, as a start past the tet barrier is, and the fit goes on from the reachable one."""
    from fenics_face.errors import NewtonStalled

    problem, candidates = make_problem(scene, formulation=small_fit(force_threshold_n=0.01, outer_iterations=1))
    lines, starts = [], []
    optimizer = Optimizer(problem, candidates, log=lines.append)
    real_solve = problem.solve_target

    def stalling(target, forces, predictor=None, **options):
        if options.get("robust") and not any(line.startswith("outer iteration") for line in lines):
            starts.append(np.abs(forces).max())
            if len(starts) <= 2:
                raise NewtonStalled("simulated stall", [1.0])
        return real_solve(target, forces, predictor, **options)

    problem.solve_target = stalling
    result = optimizer.run()
    assert "  T: start forces scaled by 0.7^2 to reach their equilibrium" in lines
    assert starts[1:3] == pytest.approx([0.7 * starts[0], 0.49 * starts[0]], rel=1e-12)
    assert not result.status.startswith("solver_failed") and np.all(np.isfinite(result.targets["T"].errors_cm))
    initial = next(r for r in result.progress if r["stage"] == "initial")
    assert result.targets["T"].mean_error_cm < 0.5 * initial["mean_error_cm"]


def test_unreachable_target_still_gives_a_finite_best_result(scene):
    """A target far outside what the flesh can do (the skin lifted 5 cm off a 1.5 cm slab):
    the run ends with a status instead of a traceback, every accepted step lowers the
    cost, and the result it returns is finite, physical and no worse than the rest shape."""
    import dataclasses

    far = dataclasses.replace(scene, target=scene.skin + np.array([0.0, 0.0, 0.05]))
    problem, candidates = make_problem(far, formulation=small_fit(force_threshold_n=0.01, outer_iterations=2,
                                                                  force_iterations=4, material_iterations=2))
    result = Optimizer(problem, candidates, log=lambda s: None).run()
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
    problem, candidates = make_problem(scene, formulation=small_fit(force_threshold_n=0.01, control_load=load,
                                                                    control_radius_m=0.01))
    opt = Optimizer(problem, candidates, log=lambda s: None)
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
    problem, candidates = make_problem(scene, formulation=small_fit(
        force_threshold_n=0.01, outer_iterations=4, control_mode="displacement", control_load="kernel",
        control_radius_m=0.006, joint_fit=True, reaction_weight=0.1))
    result = Optimizer(problem, candidates, log=lambda s: None).run()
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
    with pytest.raises(InputError, match=r"scene.toml: \[optimization\] joint_fit"):
        formulations.PAPER.replace("scene.toml: [optimization]", control_mode="displacement",
                                   control_load="kernel", joint_fit=False)
    with pytest.raises(InputError, match="joint_fit"):     # the sound preset without its joint fit
        formulations.SOUND.replace(joint_fit=False)


@pytest.mark.parametrize("preset", ["sound", "paper"])
def test_two_runs_on_one_setup_give_the_same_summary(tmp_path, preset):
    """A run starts from the problem's initial material and fresh target states: a second
    ``optimize_face`` on the same setup repeats the first (not continuing from its fitted
    materials, held sites or LM damping), to the last digit of every summary figure."""
    import json

    from fenics_face.pipeline import formulation_from_scene, optimize_face, setup_face, write_outputs
    from fenics_face.scene.scene_file import load_scene
    from shell_scenes import make_scene

    scene = load_scene(make_scene(tmp_path / "scene"))
    short = dict(outer_iterations=3, force_iterations=2, material_iterations=4, sparsity_rounds=2)
    formulation = formulations.PRESETS[preset].replace(**short)
    if preset == "paper":      # the shell scene's [optimization] names the paper's
        assert formulation_from_scene(scene, **short) == formulation
    setup = setup_face(scene, formulation, log=lambda s: None)
    summaries = []
    for run in ("first", "second"):
        result = optimize_face(setup, log=lambda s: None)
        summary = write_outputs(tmp_path / run, setup, result)
        results = {k: v for k, v in summary.items() if k not in ("wall_seconds", "peak_memory_mb")}
        summaries.append(json.loads(json.dumps(results)))
    assert summaries[0]["targets"][0]["mean_error_cm"] > 0
    # the fit moved the materials (a second run from them would end elsewhere)
    assert np.abs(result.material.mu / setup.problem.initial_material.mu - 1.0).max() > 0.1
    assert summaries[0] == summaries[1]
    np.testing.assert_array_equal(setup.model.material.mu, result.material.mu)   # the model holds the fit


def test_presets_and_flat_keys():
    """The sound preset is the default; the paper's differs in what the README's comparison
    row says (point forces, free log mu and log lambda, alternation, no barriers); flat
    keys reach their groups, and the value is immutable."""
    import dataclasses

    sound, paper = formulations.SOUND, formulations.PAPER
    assert formulations.formulation_of({}) == sound and formulations.Formulation() == sound
    assert formulations.formulation_of({"formulation": "paper"}) == paper
    assert (paper.control.control_load, paper.control.control_mode) == ("point", "force")
    assert (paper.materials.material_parameterization, paper.materials.material_bound) == ("lame_log", 50.0)
    assert not paper.fit.joint_fit and paper.barriers.barrier_weight == 0.0 and not paper.safeguards.stable_only
    assert (sound.control.control_load, sound.control.control_mode) == ("kernel", "displacement")
    assert sound.holds_kernel_sites and sound.fit.joint_fit and sound.safeguards.stable_only
    f = formulations.formulation_of({"max_control_nodes": 130, "max_control_nodes_by_target": {"Frown": 53},
                                     "gamma_f": 1})
    assert f.search.budget("Frown") == 53 and f.search.budget("Smile") == 130
    assert f.fit.gamma_f == 1.0 and isinstance(f.fit.gamma_f, float)
    assert f.differences() == {"max_control_nodes": 130, "max_control_nodes_by_target": (("Frown", 53),),
                               "gamma_f": 1.0}
    assert set(f.flat()) == set(formulations.GROUP_OF)
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.fit.gamma_f = 2.0
    for table, key, problem in (({"formulation": "fast"}, "formulation", "not a known formulation"),
                                ({"gama_f": 1.0}, "gama_f", "unknown key"),
                                ({"stable_only": 1}, "stable_only", "must be true or false"),
                                ({"max_control_nodes_by_target": {"Frown": 0}},
                                 "max_control_nodes_by_target Frown", "must be an integer >= 1")):
        with pytest.raises(InputError, match=rf"scene.toml: \[optimization\] {key}: .*{problem}"):
            formulations.formulation_of(table, "scene.toml: [optimization]")
