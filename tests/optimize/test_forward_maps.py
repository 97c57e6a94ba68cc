"""Taylor tests of the scaled forward maps of fenics_face.optimize.forward_maps (the optimizer's r, J).

Scene: the default 2 x 2 x 1 cm box (75 nodes, 192 tets), bottom clamped, E = 60 kPa,
nu = 0.4; the skin is a 5 x 5 grid 0.1 mm below the top face, triangulated, observed with
normal_weight_m = 0.002 so that the normals block of obs and of its Jacobian is used.

Why the eps ranges below are what they are. Each residual evaluation re-solves Newton to
||R|| <= 1e-10 * scale; the solution error is then at most ~1e-10 relative to the
displacement (Newton converges quadratically, so it is usually far smaller). The Taylor
remainder is ~ eps^2 * (nonlinearity) * ||J v||, with a nonlinearity of a few % (force map,
strains of a few %) or O(1) (material map: u scales like exp(-p)). Stopping at eps ~ 8e-4
keeps the smallest remainder (measured ~4e-10 force map, ~1e-8 material map) well above
even the worst-case solver floor (~1e-11 here), so the observed order is the true one. The
tests assert that margin against the floor actually measured at x0 (the last Newton
residual mapped through residual_scale * D K^-1; ~1e-13 .. 1e-11).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.sparse.linalg import LinearOperator

import fenics_face.solvers.linear_solver as linear_solver
from box_face_problem import held_floor, load_targets, max_strain, pushed_start, smooth_log_material, solver_floor
from fenics_face.errors import SolverError
from fenics_face.optimize.forward_maps import FaceProblem, _Trials
from taylor import assert_adjoint, assert_taylor_order_two


class CountFactorizations:
    """Counts Factorization constructions and refactorizations (monkeypatched methods)."""

    def __init__(self, monkeypatch):
        self.constructed = 0
        self.refactored = 0
        init, refactor = linear_solver.Factorization.__init__, linear_solver.Factorization.refactor

        def counting_init(obj, *a, **k):
            self.constructed += 1
            init(obj, *a, **k)

        def counting_refactor(obj, *a, **k):
            self.refactored += 1
            refactor(obj, *a, **k)

        monkeypatch.setattr(linear_solver.Factorization, "__init__", counting_init)
        monkeypatch.setattr(linear_solver.Factorization, "refactor", counting_refactor)


# =============================================================================== force map


def test_force_map_taylor_order_two(scene, monkeypatch):
    problem, top = scene
    target = problem.targets["raise"]
    nodes = top[[2, 6, 12, 18, 22]]
    residual, jacobian, forces_of = problem.force_map(target, nodes)
    rng = np.random.default_rng(10)
    z0 = 0.12 * (np.tile([0.0, 0.0, 1.0], len(nodes)) + 0.3 * rng.standard_normal(3 * len(nodes)))

    counter = CountFactorizations(monkeypatch)
    r0 = residual(z0)
    constructed_by_newton = counter.constructed
    J = jacobian(z0)
    # one factorization of K(u*) for the whole dense Jacobian, and one solve per column
    assert counter.constructed - constructed_by_newton == 1
    fact = target.result.factorization()
    assert fact.solves == 3 * len(nodes)
    assert counter.constructed - constructed_by_newton == 1   # kept, not rebuilt

    assert isinstance(J, np.ndarray) and J.shape == (problem.obs.size, 3 * len(nodes))
    assert r0.shape == (problem.obs.size,)
    n_pos = 3 * problem.obs.num_vertices
    assert np.abs(J[n_pos:]).max() > 0          # the normals block is exercised
    # the state the optimizer keeps: equilibrium and forces at z0
    np.testing.assert_array_equal(target.forces, forces_of(z0))
    dofs = problem.control_dofs(nodes)
    np.testing.assert_array_equal(target.forces[dofs], problem.force_scale * z0)
    assert np.count_nonzero(target.forces) == len(dofs)
    # a nonlinear operating point: strains of a few %
    strain = max_strain(problem.model, target.u)
    assert 0.01 < strain < 0.1, strain

    floor = solver_floor(problem, target.result, target.forces)

    v = np.abs(z0).mean() * rng.standard_normal(z0.size)
    Jv = J @ v
    assert_taylor_order_two(residual, z0, r0, v, Jv, floor)


def test_force_map_residual_definition(scene):
    problem, top = scene
    target = problem.targets["shear"]
    nodes = top[[6, 12]]
    residual, jacobian, forces_of = problem.force_map(target, nodes)
    # at z = 0 nothing moves: r = scale * (obs(rest) - y)
    r = residual(np.zeros(6))
    np.testing.assert_allclose(r, problem.residual_scale * (problem.rest_obs - target.y), rtol=0, atol=1e-12)
    # residual_scale = 1 / (length_scale * sqrt(n_skin)): 0.5 |r|^2 = 0.5 mean squared error / mm^2
    assert problem.residual_scale == pytest.approx(1.0 / (1e-3 * np.sqrt(25)), rel=1e-15)
    # at z != 0: r = scale * (obs(u(f)) - y) with u the equilibrium for f = force_scale * z
    z = np.array([0.1, -0.2, 0.3, 0.0, 0.1, 0.4])
    r = residual(z)
    result = problem.solver.solve(forces_of(z), rtol=1e-12)
    # both solves converge far below the 1e-10 tolerance: agree to ~1e-10 of |r|
    np.testing.assert_allclose(r, problem.residual_scale * (problem.obs(result.u) - target.y),
                               rtol=0, atol=1e-9 * np.abs(r).max())


# =============================================================================== material map


def test_material_map_taylor_order_two_and_adjoint(loaded_scene, monkeypatch):
    problem, _ = loaded_scene
    targets = list(problem.targets.values())
    residual, jacobian = problem.material_map()
    p0 = smooth_log_material(problem)
    k = len(problem.optimized_tets)
    assert p0.shape == (2 * k,) and 0 < k < problem.model.num_tets

    counter = CountFactorizations(monkeypatch)
    r0 = residual(p0)
    before = counter.constructed
    J = jacobian(p0)
    assert isinstance(J, LinearOperator)
    m = problem.obs.size * len(targets)
    assert J.shape == (m, 2 * k) and r0.shape == (m,)
    # one factorization per target, made when the Jacobian is formed
    assert counter.constructed - before == len(targets)
    # the model now holds the material of p0 and the equilibria at p0
    np.testing.assert_allclose(problem.material_parameters(), p0, rtol=0, atol=1e-14)
    for t in targets:
        strain = max_strain(problem.model, t.u)
        assert 0.02 < strain < 0.1, (t.name, strain)

    rng = np.random.default_rng(21)
    q = 0.5 * rng.standard_normal(2 * k)
    w = rng.standard_normal(m)
    # products: no construction, no refactorization, exactly one solve per target each
    constructed, refactored = counter.constructed, counter.refactored
    facts = [t.result.factorization() for t in targets]
    solves = [f.solves for f in facts]
    Jq = J.matvec(q)
    Jtw = J.rmatvec(w)
    for _ in range(4):
        J.matvec(rng.standard_normal(2 * k))
        J.rmatvec(rng.standard_normal(m))
    assert counter.constructed == constructed and counter.refactored == refactored
    assert [f.solves - s for f, s in zip(facts, solves)] == [10] * len(targets)
    assert Jq.shape == (m,) and Jtw.shape == (2 * k,)

    # adjoint: w.(J q) = (J^T w).q; the same symmetric LDL^T factors serve both, so they
    # agree to round-off times cond(K) (~1e5 here), far inside 1e-10 relative
    lhs, rhs = w @ Jq, Jtw @ q
    assert abs(lhs - rhs) <= 1e-10 * abs(lhs), (lhs, rhs)
    # ... and the product is not small by cancellation (so "relative" means something)
    assert abs(lhs) > 1e-3 * np.linalg.norm(w) * np.linalg.norm(Jq)

    # both targets contribute (stacked blocks)
    n_obs = problem.obs.size
    assert all(np.abs(Jq[i * n_obs:(i + 1) * n_obs]).max() > 0 for i in range(len(targets)))
    assert np.abs(Jq[3 * problem.obs.num_vertices:n_obs]).max() > 0   # normals block used

    floor = max(solver_floor(problem, t.result, t.forces) for t in targets)

    assert_taylor_order_two(residual, p0, r0, q, Jq, floor)

    # J stays valid after later residual evaluations (LM's CGLS reuses it at trial points)
    np.testing.assert_allclose(J.matvec(q), Jq, rtol=0, atol=1e-14 * np.abs(Jq).max())


def test_material_map_zero_at_initial_material(loaded_scene):
    problem, _ = loaded_scene
    residual, jacobian = problem.material_map()
    k = len(problem.optimized_tets)
    assert np.array_equal(problem.material_parameters(), np.zeros(2 * k))
    r = residual(np.zeros(2 * k))
    J = jacobian(np.zeros(2 * k))
    # mu and lambda at p = 0 are the initial ones; the Jacobian is not identically zero
    np.testing.assert_array_equal(problem.model.material.mu, problem.initial_material.mu)
    assert np.all(np.isfinite(r))
    # uniform stiffening of the optimized tets moves the loaded skin: non-zero derivative
    # in both the mu part and the lambda part
    for part in (np.r_[np.ones(k), np.zeros(k)], np.r_[np.zeros(k), np.ones(k)]):
        assert np.linalg.norm(J.matvec(part)) > 1e-6 * np.linalg.norm(r)


def test_optimized_tets_mask_or_indices_and_untouched_tets(scene):
    problem, _ = scene
    mask = np.zeros(problem.model.num_tets, dtype=bool)
    mask[problem.optimized_tets] = True
    from_indices = FaceProblem(problem.model, problem.solver, problem.obs,
                               {n: t.positions for n, t in problem.targets.items()},
                               optimized_tets=list(problem.optimized_tets))
    np.testing.assert_array_equal(from_indices.optimized_tets, problem.optimized_tets)
    k = len(problem.optimized_tets)
    p = np.concatenate([np.full(k, 0.5), np.full(k, -0.25)])
    mat = problem.material_from_parameters(p)
    m0 = problem.initial_material
    # optimized tets scaled by exp(p) (one rounding), the others exactly unchanged
    np.testing.assert_allclose(mat.mu[mask], m0.mu[mask] * np.exp(0.5), rtol=4e-16)
    np.testing.assert_allclose(mat.lam[mask], m0.lam[mask] * np.exp(-0.25), rtol=4e-16)
    np.testing.assert_array_equal(mat.mu[~mask], m0.mu[~mask])
    np.testing.assert_array_equal(mat.lam[~mask], m0.lam[~mask])
    problem.model.set_material(mat)
    np.testing.assert_allclose(problem.material_parameters(), p, rtol=0, atol=1e-15)


# =============================================================================== displacement control


def test_displacement_map_taylor_order_two_and_reactions(scene):
    problem, top = scene
    target = problem.targets["raise"]
    nodes = top[[2, 6, 12, 18, 22]]
    dofs = problem.control_dofs(nodes)
    rng = np.random.default_rng(30)
    # hold the nodes where forces of a few % strain put them
    f, pushed, z0 = pushed_start(problem, nodes, rng)
    gamma_f = 0.3
    target.control_nodes, target.held = nodes, True
    residual, jacobian, held_of = problem.displacement_map(target, nodes, gamma_f)

    r0 = residual(z0)
    J = jacobian(z0)
    m_obs = problem.obs.size
    assert r0.shape == (m_obs + len(dofs),) and J.shape == (m_obs + len(dofs), len(dofs))
    # held where the forces put them: the same equilibrium, and the reactions are the forces
    np.testing.assert_allclose(target.u, pushed.u, rtol=0, atol=1e-9 * np.abs(pushed.u).max())
    np.testing.assert_allclose(target.forces, f, rtol=0, atol=1e-8 * np.abs(f).max())
    np.testing.assert_allclose(r0[:m_obs], problem.scaled_residual(target, pushed.u), rtol=0,
                               atol=1e-8 * np.abs(r0[:m_obs]).max())
    np.testing.assert_allclose(r0[m_obs:], np.sqrt(gamma_f) * f[dofs] / problem.force_scale, rtol=0,
                               atol=1e-8 * np.abs(r0[m_obs:]).max())
    np.testing.assert_array_equal(held_of(z0)[dofs], problem.length_scale * z0)
    # both blocks of J are exercised
    assert np.abs(J[:m_obs]).max() > 0 and np.abs(J[m_obs:]).max() > 0
    assert 0.01 < max_strain(problem.model, target.u) < 0.1

    floor = held_floor(problem, nodes, target.result)
    v = np.abs(z0).mean() * rng.standard_normal(z0.size)
    Jv = J @ v
    assert_taylor_order_two(residual, z0, r0, v, Jv, floor)


def test_material_map_with_a_held_target_taylor_and_adjoint(loaded_scene):
    """One target held at its control nodes (its reactions join the residual, weighted by
    sqrt(gamma_f)), the other pushed by fixed forces."""
    problem, top = loaded_scene
    held = problem.targets["raise"]
    nodes = top[[2, 6, 8, 12, 16, 18, 22]]
    dofs = problem.control_dofs(nodes)
    held.control_nodes = nodes
    held.u = problem.solver.solve(held.forces).u
    held.held = True
    u_start, f_start = held.u.copy(), held.forces.copy()
    gamma_f = 0.5
    residual, jacobian = problem.material_map(gamma_f)
    p0 = smooth_log_material(problem)
    k = len(problem.optimized_tets)
    r0 = residual(p0)
    J = jacobian(p0)
    m_obs = problem.obs.size
    m = 2 * m_obs + len(dofs)
    assert J.shape == (m, 2 * k) and r0.shape == (m,)
    # the held nodes stay put; their forces are the new material's reactions
    np.testing.assert_array_equal(held.u[dofs], u_start[dofs])
    np.testing.assert_allclose(held.forces, problem.reaction_forces(held.u, dofs), rtol=0, atol=1e-14)
    assert np.abs(held.forces[dofs] - f_start[dofs]).max() > 1e-3 * np.abs(f_start).max()
    np.testing.assert_allclose(r0[m_obs:m_obs + len(dofs)],
                               np.sqrt(gamma_f) * held.forces[dofs] / problem.force_scale, rtol=0, atol=1e-12)

    q, Jq = assert_adjoint(J, seed=31)
    assert np.abs(Jq[m_obs:m_obs + len(dofs)]).max() > 0      # the reaction block is used

    floor = max(held_floor(problem, nodes, held.result),
                solver_floor(problem, problem.targets["shear"].result, problem.targets["shear"].forces))
    assert_taylor_order_two(residual, p0, r0, q, Jq, floor)


# =============================================================================== joint map


def subtler_raise(problem, factor=0.2):
    """The "raise" target with its skin displacement scaled by ``factor``."""
    t = problem.targets["raise"]
    rest = problem.obs.sampler.rest_positions
    t.positions = rest + factor * (t.positions - rest)
    t.y = problem.obs.of_positions(t.positions)


def test_balanced_targets_start_at_the_same_fit_cost(scene):
    """balance_targets: the broadest target keeps weight 1, every other target's rest fit cost
    is raised to its; the residual rows carry the weight; unbalanced, every weight is 1."""
    problem, _ = scene
    subtler_raise(problem)
    zero = np.zeros(problem.model.num_dofs)
    plain = {n: problem.scaled_residual(t, zero) for n, t in problem.targets.items()}
    costs = {n: float(r @ r) for n, r in plain.items()}
    assert max(costs.values()) > 10 * min(costs.values())     # the "raise" bump is the subtler target
    problem.balance_targets()
    broadest = max(costs, key=costs.get)
    assert problem.targets[broadest].weight == 1.0
    for n, t in problem.targets.items():
        r = problem.scaled_residual(t, zero)
        np.testing.assert_allclose(float(r @ r), costs[broadest], rtol=1e-12)
        np.testing.assert_allclose(r, t.weight * plain[n], rtol=1e-13, atol=0)
    problem.balance_targets(False)
    assert all(t.weight == 1.0 for t in problem.targets.values())


@pytest.mark.parametrize("balanced", [False, True], ids=["plain_sum", "balanced_targets"])
def test_joint_map_taylor_order_two_and_adjoint(loaded_scene, balanced):
    """Forces (kernel loads) and materials as one unknown vector x = [z per target; p];
    with balanced targets (weights != 1) the Jacobian must carry each target's weight."""
    from fenics_face.optimize.control_loads import ControlLoads

    problem, top = loaded_scene
    subtler_raise(problem)
    problem.balance_targets(balanced)
    assert balanced == (problem.targets["raise"].weight > 2.0)
    problem.loads = ControlLoads(problem.model, problem.solver.constrained_dofs, 0.006)
    nodes = top[[6, 12, 18]]
    rng = np.random.default_rng(41)
    zs = []
    for t, direction in zip(problem.targets.values(), ([0.0, 0.0, 1.0], [1.0, -0.5, -0.5])):
        t.control_nodes = nodes
        zs.append(0.3 * (np.tile(direction, len(nodes)) + 0.3 * rng.standard_normal(3 * len(nodes))))
    residual, jacobian = problem.material_map(with_forces=True)
    x0 = np.concatenate(zs + [smooth_log_material(problem)])
    r0 = residual(x0)
    J = jacobian(x0)
    assert J.shape == (2 * problem.obs.size, len(x0))
    # the state the optimizer keeps: each target's loads are its sites' forces at x0
    for t, z in zip(problem.targets.values(), zs):
        np.testing.assert_allclose(t.forces, problem.loads.loads(nodes, problem.force_scale * z.reshape(-1, 3)),
                                   rtol=1e-14, atol=1e-16)
    q, Jq = assert_adjoint(J, 42)
    v = np.concatenate([0.1 * rng.standard_normal(sum(len(z) for z in zs)),
                        0.2 * rng.standard_normal(len(x0) - sum(len(z) for z in zs))])
    floor = max(solver_floor(problem, t.result, t.forces) for t in problem.targets.values())
    assert_taylor_order_two(residual, x0, r0, v, J.matvec(v), floor)


def test_joint_map_with_held_kernel_sites_taylor_order_two_and_adjoint(loaded_scene):
    """Held kernel sites: one target's sites are held at displacements d and carry kernel
    loads a, x = [a, d (that target); a (the other); p]; the held sites' reactions beyond
    their own load rows join the residual, weighted by sqrt(reaction_weight)."""
    from fenics_face.optimize.control_loads import ControlLoads

    problem, top = loaded_scene
    problem.loads = ControlLoads(problem.model, problem.solver.constrained_dofs, 0.006)
    problem.reaction_weight = 0.7
    nodes = top[[6, 12, 18]]
    dofs = problem.control_dofs(nodes)
    rng = np.random.default_rng(43)
    zs = []
    for t, direction in zip(problem.targets.values(), ([0.0, 0.0, 1.0], [1.0, -0.5, -0.5])):
        t.control_nodes = nodes
        zs.append(0.3 * (np.tile(direction, len(nodes)) + 0.3 * rng.standard_normal(3 * len(nodes))))
    held = problem.targets["raise"]
    forces = problem.loads.loads(nodes, problem.force_scale * zs[0].reshape(-1, 3))
    pushed = problem.solver.solve(forces, rtol=1e-12)
    held.held, held.u = True, pushed.u
    # the held displacements: the pushed state's, moved a little (non-zero reactions at x0)
    d0 = pushed.u[dofs] / problem.length_scale + 0.05 * rng.standard_normal(len(dofs))
    zs[0] = np.concatenate([zs[0], d0])
    residual, jacobian = problem.material_map(with_forces=True)
    x0 = np.concatenate(zs + [smooth_log_material(problem)])
    r0 = residual(x0)
    J = jacobian(x0)
    m_obs = problem.obs.size
    assert J.shape == (2 * m_obs + len(dofs), len(x0))
    # the held sites sit at d0, and the reaction rows are their forces beyond the kernel loads
    np.testing.assert_allclose(held.u[dofs], problem.length_scale * d0, rtol=0, atol=1e-15)
    reactions = problem.site_reactions(held, held.u, held.forces)
    assert np.abs(reactions).max() > 1e-3 * problem.force_scale
    np.testing.assert_allclose(r0[m_obs:m_obs + len(dofs)], np.sqrt(0.7) * reactions / problem.force_scale,
                               rtol=0, atol=1e-12)
    q, Jq = assert_adjoint(J, 44)
    n_z = sum(len(z) for z in zs)
    v = np.concatenate([0.1 * rng.standard_normal(n_z), 0.2 * rng.standard_normal(len(x0) - n_z)])
    Jv = J.matvec(v)
    assert np.abs(Jv[m_obs:m_obs + len(dofs)]).max() > 0
    # the held target's Newton floor: its residual beyond the loads, on the free dofs
    model = problem.model
    model.set_displacement(held.u)
    left = model.internal_force() - held.forces
    left[problem.held_solver(nodes).constrained_dofs] = 0.0
    du = held.result.factorization().solve(left)
    floor = max(float(np.linalg.norm(problem.residual_scale * (problem.obs.jacobian(held.u) @ du))),
                solver_floor(problem, problem.targets["shear"].result, problem.targets["shear"].forces))
    assert_taylor_order_two(residual, x0, r0, v, Jv, floor)


# =============================================================================== the trial rule


class _StubProblem:
    """What _Trials uses of a FaceProblem: solve_target, rejects, the kept evaluation."""

    def __init__(self):
        self.outcome = "ok"          # "ok", "fail" (SolverError) or "reject"
        self.calls = []
        self._last_evaluation = {}
        self.accepted = []

    def solve_target(self, target, forces, predictor, *, robust, **held):
        self.calls.append((robust, held))
        if self.outcome == "fail":
            raise SolverError("no equilibrium")
        return f"result {len(self.calls)}"

    def rejects(self, target, result):
        return self.outcome == "reject"

    def accept_last_evaluation(self, target=None):
        self.accepted.append(target)


def test_trials_start_robustly_then_reject_failures_with_nan():
    problem = _StubProblem()
    trials = _Trials(problem, "T", 4)
    problem.outcome = "reject"           # the start point is never rejected by rejects()...
    assert trials.solve("target", None, None) == "result 1"
    problem.outcome = "fail"             # ...but a failed solve there raises: nothing to fall back on
    with pytest.raises(SolverError):
        trials.solve("target", None, None)
    problem.outcome = "ok"
    trials.remember("result 3", "forces")
    assert problem._last_evaluation["T"] == ("result 3", "forces")
    assert [robust for robust, _ in problem.calls] == [True, True]
    # after the start: warm (not robust) solves; a failed or rejected trial gives None ...
    problem.outcome = "fail"
    assert trials.solve("target", None, None) is None
    problem.outcome = "reject"
    assert trials.solve("target", None, None, held=np.zeros(2)) is None
    assert problem.calls[-1][0] is False and "held" in problem.calls[-1][1]
    assert "held" not in problem.calls[-2][1]      # a free target's solve gets no held argument
    # ... a NaN residual of the map's size, and the kept evaluation is still the last good one
    rejected = trials.rejected()
    assert rejected.shape == (4,) and np.all(np.isnan(rejected))
    assert problem._last_evaluation["T"] == ("result 3", "forces")
    assert trials.adopt("target") == "result 3" and problem.accepted == ["target"]


@pytest.mark.parametrize("on", [False, True])
def test_a_failed_trial_is_stepped_from_the_accepted_load(scene, on):
    """trial_load_steps: a trial whose warm solve fails (simulated: the first solve stalls) is
    solved again from the accepted state, its change of forces applied in increments (the
    first at half of it); off, the failure goes to LM as before. The stepped equilibrium is
    the trial load's, as a solve from rest finds it (the box's equilibrium is unique here:
    both within rtol 1e-10 of ~0.2 N, far below 1e-12 m apart)."""
    from fenics_face.errors import NewtonStalled

    problem, top = scene
    load_targets(problem, top)
    problem.trial_load_steps = on
    target = problem.targets["raise"]
    accepted = problem.solve_target(target, target.forces, robust=True)
    target.u = accepted.u
    trial_forces = 2.5 * target.forces
    calls, real = [], problem.solver.solve

    def stalling_once(forces, **kw):
        calls.append(np.array(forces, copy=True))
        if len(calls) == 1:
            raise NewtonStalled("simulated stall", [1.0])
        return real(forces, **kw)

    problem.solver.solve = stalling_once
    if not on:
        with pytest.raises(SolverError, match="simulated stall"):
            problem.solve_target(target, trial_forces)
        return
    result = problem.solve_target(target, trial_forces)
    np.testing.assert_array_equal(calls[1], target.forces + 0.5 * (trial_forces - target.forces))
    np.testing.assert_array_equal(calls[-1], trial_forces)
    problem.solver.solve = real
    direct = problem.solve_target(dataclasses.replace(target, u=None), trial_forces, robust=True)
    np.testing.assert_allclose(result.u, direct.u, rtol=0, atol=1e-12)
