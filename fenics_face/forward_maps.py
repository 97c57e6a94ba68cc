"""The forward maps x(f) and x(p) of the paper and their exact Jacobians.

For one target, x(f) solves the quasi-static equilibrium R(u) = dPi/du(u) - E f = 0 with
forces f (N) on the control nodes (E injects them into the dof vector), then observes the
embedded skin: x = obs(u). Differentiating the equilibrium,

    dx/df = D K^-1 E,            dx/dp = -D K^-1 dR/dp,

with K the tangent at the converged u, D = d obs/du (sampling operator B and, when used,
the normals' Jacobian) and dR/dp from the UFL material derivative. Both reuse the MUMPS
factorization of K kept from the converged solve: no refactorization per product.

The optimizer works in scaled, dimensionless variables: residuals are divided by
``length_scale * sqrt(n_skin_vertices)`` (so half the squared norm is half the mean
squared error in units of length_scale^2), forces by ``force_scale`` (N), and materials
are p = (log(mu / mu_0), log(lambda / lambda_0)) on the optimized tets (mu_0, lambda_0
the initial material), which keeps them positive and is zero at the start.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse

from .errors import InputError, SolverError
from .levenberg_marquardt import JacobianOperator
from .model import FleshModel, Material
from .observations import SkinObservation
from .quasi_static import QuasiStaticSolver, SolveResult


MATERIALS = "materials"    # key of the material map's last evaluation (targets use their names)


@dataclass
class TargetState:
    """One sculpted target and the simulation that tries to reach it."""

    name: str
    positions: np.ndarray                 # (n, 3) target skin positions, m
    y: np.ndarray                         # stacked target observation
    forces: np.ndarray                    # dof array, N (non-zero on control nodes only)
    control_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    u: np.ndarray | None = None           # last equilibrium (dof array, m)
    result: SolveResult | None = None     # solve at the current parameters


class FaceProblem:
    """Model + solver + skin observation + targets, with the scaled forward maps."""

    def __init__(self, model: FleshModel, solver: QuasiStaticSolver, observation: SkinObservation,
                 targets: dict[str, np.ndarray], *, optimized_tets: np.ndarray,
                 length_scale: float = 1e-3, force_scale: float | None = None,
                 newton_rtol: float = 1e-10, newton_max_iterations: int = 25):
        self.model = model
        self.solver = solver
        self.obs = observation
        self.newton_rtol = newton_rtol
        self.newton_max_iterations = int(newton_max_iterations)
        self.length_scale = float(length_scale)
        self.residual_scale = 1.0 / (self.length_scale * np.sqrt(observation.num_vertices))
        if force_scale is None:
            # The force that moves a node of a typical tet by length_scale: E * h * length.
            edges = model.points[model.tets[:, 1]] - model.points[model.tets[:, 0]]
            h = float(np.mean(np.linalg.norm(edges, axis=1)))
            mu, lam = float(np.mean(model.material.mu)), float(np.mean(model.material.lam))
            E = mu * (3.0 * lam + 2.0 * mu) / (lam + mu)
            force_scale = E * h * self.length_scale
        self.force_scale = float(force_scale)
        self.optimized_tets = np.flatnonzero(np.asarray(optimized_tets, dtype=bool)) \
            if np.asarray(optimized_tets).dtype == bool else np.asarray(optimized_tets, dtype=np.int64)
        self.initial_material = model.material
        self.rest_obs = observation(np.zeros(model.num_dofs))
        self.targets = {
            name: TargetState(name, np.asarray(pos, float), observation.of_positions(np.asarray(pos, float)),
                              np.zeros(model.num_dofs))
            for name, pos in targets.items()}
        self.newton_iterations = 0
        self.forward_solves = 0
        self._last_evaluation: dict = {}

    def accept_last_evaluation(self, target: TargetState | None = None) -> None:
        """Make the last point a map evaluated the targets' current state: for ``target``
        its forces and equilibrium (force map), or with None every target's equilibrium
        (material map; the model already holds that point's material). The optimizer calls
        it when LM accepts a point, so the state is the equilibrium LM judged, never a
        re-solve that might land on another branch of the nonlinear problem."""
        if target is not None:
            result, forces = self._last_evaluation[target.name]
            target.u, target.result, target.forces = result.u, result, forces
            return
        for t, result in zip(self.targets.values(), self._last_evaluation[MATERIALS]):
            t.u, t.result = result.u, result

    # ------------------------------------------------------------------ basics
    def solve_target(self, target: TargetState, forces: np.ndarray,
                     predictor: np.ndarray | None = None, *, robust: bool = False) -> SolveResult:
        """Equilibrium for ``forces`` (dof array, N), warm-started from the target's last u.

        ``predictor``: a first-order guess of the change from the last u (the tangent's
        response to the change of forces or materials, from the kept factorization); Newton
        then starts at u + predictor, and from u alone if that start fails.

        From a warm start a failed Newton solve raises (an optimizer's trial point far from
        the last one: the optimizer rejects it and takes a shorter step), unless
        ``robust``. From rest (no last u), or with ``robust``, where large point forces or a
        changed material can take Newton out of its basin, the load is applied in
        increments from rest instead (adaptive: an increment that fails is halved, down
        to 1/2^MAX_LOAD_HALVINGS of the load, each warm-started from the last
        equilibrium): an equilibrium reached along a load path. Near collapse the problem
        can have several, and the load path may find another than a warm start would;
        that is why the optimizer keeps the states LM accepted instead of re-solving them.
        """
        self.forward_solves += 1
        result = None
        if predictor is not None and target.u is not None:
            try:
                result = self.solver.solve(forces, u0=target.u + predictor, rtol=self.newton_rtol,
                                           max_iterations=self.newton_max_iterations)
            except (SolverError, InputError):   # InputError: a non-finite predictor
                result = None
        if result is None:
            try:
                result = self.solver.solve(forces, u0=target.u, rtol=self.newton_rtol,
                                           max_iterations=self.newton_max_iterations)
            except SolverError:
                if target.u is not None and not robust:
                    raise
                result = self._solve_by_load_steps(forces)
        self.newton_iterations += result.iterations
        return result

    MAX_LOAD_HALVINGS = 6

    def _solve_by_load_steps(self, forces: np.ndarray) -> SolveResult:
        done, step, u = 0.0, 0.5, None
        iterations = 0
        while True:
            trial = min(1.0, done + step)
            try:
                result = self.solver.solve(trial * forces, u0=u, rtol=self.newton_rtol,
                                           max_iterations=self.newton_max_iterations)
            except SolverError:
                step *= 0.5
                if step < 0.5 ** self.MAX_LOAD_HALVINGS:
                    raise
                continue
            iterations += result.iterations
            done, u = trial, result.u
            if done >= 1.0:
                result.iterations = iterations
                return result
            step = min(2.0 * step, 1.0 - done)

    def scaled_residual(self, target: TargetState, u: np.ndarray) -> np.ndarray:
        return self.residual_scale * (self.obs(u) - target.y)

    def skin_positions(self, u: np.ndarray) -> np.ndarray:
        return self.obs.sampler.positions(u)

    def control_dofs(self, nodes: np.ndarray) -> np.ndarray:
        return self.model.node_dofs(nodes)

    # ------------------------------------------------------------------ materials
    def material_parameters(self) -> np.ndarray:
        """p = [log(mu / mu_0); log(lambda / lambda_0)] on the optimized tets."""
        m, m0 = self.model.material, self.initial_material
        ot = self.optimized_tets
        return np.concatenate([np.log(m.mu[ot] / m0.mu[ot]), np.log(m.lam[ot] / m0.lam[ot])])

    def material_from_parameters(self, p: np.ndarray) -> Material:
        ot = self.optimized_tets
        k = len(ot)
        mu = self.initial_material.mu.copy()
        lam = self.initial_material.lam.copy()
        mu[ot] *= np.exp(p[:k])
        lam[ot] *= np.exp(p[k:])
        return Material(mu, lam)

    # ------------------------------------------------------------------ force map
    def force_map(self, target: TargetState, nodes: np.ndarray):
        """(residual, jacobian) callables of z = f / force_scale on ``nodes`` for LM (dense J)."""
        dofs = self.control_dofs(nodes)
        if np.any(~self.solver.free_mask[dofs]):
            raise InputError("control nodes", "a control node is also fixed; forces there would do nothing")
        state = {}

        def forces_of(z):
            f = np.zeros(self.model.num_dofs)
            f[dofs] = self.force_scale * z
            return f

        def residual(z):
            # first-order predictor from the last Jacobian: du = K^-1 E (z - z_accepted) F0
            predictor = state["X"] @ (z - state["z"]) if "X" in state else None
            try:
                result = self.solve_target(target, forces_of(z), predictor, robust="result" not in state)
            except SolverError:
                if "result" not in state:     # the start point itself: nothing to fall back on
                    raise
                return np.full(self.obs.size, np.nan)   # LM rejects the step
            state["result"] = result
            self._last_evaluation[target.name] = (result, forces_of(z))
            return self.scaled_residual(target, result.u)

        def jacobian(z):
            result = state["result"]
            target.u, target.result, target.forces = result.u, result, forces_of(z)
            X = result.factorization().solve_many(_unit_columns(self.model.num_dofs, dofs, self.force_scale))
            state["X"], state["z"] = X, np.array(z, dtype=float)
            D = self.obs.jacobian(result.u)
            return self.residual_scale * np.asarray(D @ X)

        return residual, jacobian, forces_of

    # ------------------------------------------------------------------ material map
    def material_map(self):
        """(residual, jacobian) callables of p (all targets stacked) for LM (operator J)."""
        targets = list(self.targets.values())
        state = {}
        constrained = self.solver.constrained_dofs

        def residual(p):
            self.model.set_material(self.material_from_parameters(p))
            parts, results = [], []
            blocks = state.get("blocks")
            for i, t in enumerate(targets):
                # first-order predictor from the last Jacobian: du = -K^-1 dR/dp (p - p_accepted)
                predictor = None if blocks is None else -blocks[i][0].solve(blocks[i][1] @ (p - state["p"]))
                try:
                    result = self.solve_target(t, t.forces, predictor, robust="results" not in state)
                except SolverError:
                    if "results" not in state:     # the start point itself: nothing to fall back on
                        raise
                    return np.full(self.obs.size * len(targets), np.nan)   # LM rejects the step
                results.append(result)
                parts.append(self.scaled_residual(t, result.u))
            state["results"] = results
            self._last_evaluation[MATERIALS] = results
            return np.concatenate(parts)

        def jacobian(p):
            ot = self.optimized_tets
            mu, lam = self.model.material.mu[ot], self.model.material.lam[ot]
            blocks = []
            for t, result in zip(targets, state["results"]):
                t.u, t.result = result.u, result
                self.model.set_displacement(result.u)
                dmu, dlam = self.model.material_sensitivities()
                G = scipy.sparse.hstack([dmu[:, ot] @ scipy.sparse.diags(mu),
                                         dlam[:, ot] @ scipy.sparse.diags(lam)]).tocsr()
                G = _zero_rows(G, constrained)
                D = (self.residual_scale * self.obs.jacobian(result.u)).tocsr()
                blocks.append((result.factorization(), G, D))
            state["blocks"], state["p"] = blocks, np.array(p, dtype=float)
            m_each = self.obs.size

            def matvec(v):
                return np.concatenate([-(D @ fact.solve(G @ v)) for fact, G, D in blocks])

            def rmatvec(w):
                out = np.zeros(len(p))
                for i, (fact, G, D) in enumerate(blocks):
                    out -= G.T @ fact.solve(D.T @ w[i * m_each:(i + 1) * m_each])
                return out

            return JacobianOperator((m_each * len(blocks), len(p)), matvec, rmatvec)

        return residual, jacobian


def _unit_columns(n: int, dofs: np.ndarray, scale: float) -> np.ndarray:
    E = np.zeros((n, len(dofs)))
    E[dofs, np.arange(len(dofs))] = scale
    return E


def _zero_rows(A: scipy.sparse.csr_matrix, rows: np.ndarray) -> scipy.sparse.csr_matrix:
    keep = np.ones(A.shape[0])
    keep[rows] = 0.0
    return (scipy.sparse.diags(keep) @ A).tocsr()
