"""The forward maps x(f) and x(p) of the paper and their exact Jacobians.

For one target, x(f) solves the quasi-static equilibrium R(u) = dPi/du(u) - E f = 0 with
forces f (N) on the control nodes (E injects them into the dof vector), then observes the
embedded skin: x = obs(u). Differentiating the equilibrium,

    dx/df = D K^-1 E,            dx/dp = -D K^-1 dR/dp,

with K the tangent at the converged u, D = d obs/du (sampling operator B and, when used,
the normals' Jacobian) and dR/dp from the UFL material derivative. Both reuse the MUMPS
factorization of K kept from the converged solve: no refactorization per product.

Displacement control (``displacement_map``; the optimizer's ``control_mode =
"displacement"``): the control nodes are held at displacements d instead of pushed by
forces; the free nodes find their equilibrium, and the forces are the reactions at the
control nodes, f(d) = R_c(u(d)). With K_ff, K_fc the free/control blocks of the tangent,

    du_f/dd = -K_ff^-1 K_fc,     df/dd = K_cc + K_cf du_f/dd,

from the same kept factorization. It reaches the same equilibria as force control (each
d has its f), but a point force that drives a node towards collapse is a limit point for
force control (a small change of f, a large change of u: Newton fails, LM stalls) and
not for displacement control; and playback drives exactly these displacements.

The optimizer works in scaled, dimensionless variables: residuals are divided by
``length_scale * sqrt(n_skin_vertices)`` (so half the squared norm is half the mean
squared error in units of length_scale^2), forces by ``force_scale`` (N), held
displacements by ``length_scale`` (m), and materials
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
from .newton import NewtonResult
from .observations import SkinObservation
from .quasi_static import QuasiStaticSolver
from .tet_geometry import shortest_edges, volume_ratios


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
    result: NewtonResult | None = None     # solve at the current parameters
    held: bool = False                    # control nodes held at u (displacement control), forces their reactions


class FaceProblem:
    """Model + solver + skin observation + targets, with the scaled forward maps."""

    def __init__(self, model: FleshModel, solver: QuasiStaticSolver, observation: SkinObservation,
                 targets: dict[str, np.ndarray], *, optimized_tets: np.ndarray,
                 length_scale: float = 1e-3, force_scale: float | None = None,
                 newton_rtol: float = 1e-10, newton_max_iterations: int = 25,
                 trial_stall_window: int = 8, min_volume_ratio: float | None = None):
        self.model = model
        # A trial equilibrium with a tet whose volume ratio J falls below this (and below
        # the accepted state's smallest J) is rejected like a failed solve: None, no floor.
        self.min_volume_ratio = min_volume_ratio
        self._geometry = None
        self.solver = solver
        self.obs = observation
        self.newton_rtol = newton_rtol
        self.newton_max_iterations = int(newton_max_iterations)
        # An optimizer's trial point that is a good step converges from its predictor in a
        # few quadratic Newton iterations; near collapse Newton wanders for its whole cap
        # instead. A trial solve whose residual has not halved over this many iterations
        # is a step too long: it is rejected at once, and LM takes a shorter one.
        self.trial_stall_window = int(trial_stall_window)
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
        self._held_solvers: dict[bytes, QuasiStaticSolver] = {}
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
            self._adopt(t, result)

    def _adopt(self, target: TargetState, result: NewtonResult) -> None:
        """``result`` becomes the target's state at unchanged forces (or, held, unchanged
        control displacements: then the forces are the new reactions)."""
        target.u, target.result = result.u, result
        if target.held:
            target.forces = self.reaction_forces(result.u, self.control_dofs(target.control_nodes))

    # ------------------------------------------------------------------ basics
    def solve_target(self, target: TargetState, forces: np.ndarray | None,
                     predictor: np.ndarray | None = None, *, robust: bool = False,
                     held: np.ndarray | None = None) -> NewtonResult:
        """Equilibrium for ``forces`` (dof array, N), warm-started from the target's last u.

        ``held``: a dof array (m) of the displacements at which the target's control nodes
        are held (displacement control; ``forces`` is then None).

        ``predictor``: a first-order guess of the change from the last u (the tangent's
        response to the change of forces or materials, from the kept factorization); Newton
        then starts at u + predictor, and from u alone if that start fails.

        From a warm start a failed Newton solve raises (an optimizer's trial point far from
        the last one: the optimizer rejects it and takes a shorter step), unless
        ``robust``; such a trial solve gives up as soon as it stalls (``trial_stall_window``).
        From rest (no last u), or with ``robust``, where large point forces or a
        changed material can take Newton out of its basin, the load is applied in
        increments from rest instead (adaptive: an increment that fails is halved, down
        to 1/2^MAX_LOAD_HALVINGS of the load, each warm-started from the last
        equilibrium): an equilibrium reached along a load path. Near collapse the problem
        can have several, and the load path may find another than a warm start would;
        that is why the optimizer keeps the states LM accepted instead of re-solving them.
        """
        self.forward_solves += 1
        solver = self.solver if held is None else self.held_solver(target.control_nodes)
        result = None
        stall = None if robust or target.u is None else self.trial_stall_window
        if predictor is not None and target.u is not None:
            try:
                result = solver.solve(forces, u0=target.u + predictor, prescribed=held,
                                      rtol=self.newton_rtol, max_iterations=self.newton_max_iterations,
                                      stall_window=stall)
            except (SolverError, InputError):   # InputError: a non-finite predictor
                result = None
        if result is None:
            try:
                result = solver.solve(forces, u0=target.u, prescribed=held, rtol=self.newton_rtol,
                                      max_iterations=self.newton_max_iterations, stall_window=stall)
            except SolverError:
                if target.u is not None and not robust:
                    raise
                result = self._solve_by_load_steps(solver, forces, held)
        self.newton_iterations += result.iterations
        return result

    MAX_LOAD_HALVINGS = 6

    def _solve_by_load_steps(self, solver: QuasiStaticSolver, forces: np.ndarray | None,
                             held: np.ndarray | None) -> NewtonResult:
        """The load (forces and held displacements together) in increments from rest."""
        done, step, u = 0.0, 0.5, None
        iterations = 0
        while True:
            trial = min(1.0, done + step)
            try:
                result = solver.solve(None if forces is None else trial * forces, u0=u,
                                      prescribed=None if held is None else trial * held,
                                      rtol=self.newton_rtol, max_iterations=self.newton_max_iterations)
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

    def smallest_volume_ratio(self, u: np.ndarray) -> float:
        """The smallest tet volume ratio J = det F in state u (dof array, m)."""
        return float(volume_ratios(self.model.points, self.model.tets, self.model.to_nodal(u)).min())

    def collapses(self, target: TargetState, u: np.ndarray) -> bool:
        """True when the trial state u would collapse a tet further than allowed: its
        smallest J lies below ``min_volume_ratio`` and below that of the target's accepted
        state (so a state already below the floor may still improve, never worsen)."""
        if self.min_volume_ratio is None or target.u is None:
            return False
        j_trial = self.smallest_volume_ratio(u)
        if j_trial >= self.min_volume_ratio:
            return False
        return j_trial < self.smallest_volume_ratio(target.u)

    def node_lengths(self, nodes: np.ndarray) -> np.ndarray:
        """(k,) m: the shortest rest edge of the tets around each of ``nodes``."""
        if self._geometry is None:
            self._geometry = shortest_edges(self.model.points, self.model.tets)
        return self._geometry[np.asarray(nodes, dtype=np.int64)]

    def scaled_residual(self, target: TargetState, u: np.ndarray) -> np.ndarray:
        return self.residual_scale * (self.obs(u) - target.y)

    def skin_positions(self, u: np.ndarray) -> np.ndarray:
        return self.obs.sampler.positions(u)

    def control_dofs(self, nodes: np.ndarray) -> np.ndarray:
        return self.model.node_dofs(nodes)

    def held_solver(self, nodes: np.ndarray) -> QuasiStaticSolver:
        """The solver with ``nodes`` held (prescribed) besides the fixed ones (cached)."""
        nodes = np.unique(np.asarray(nodes, dtype=np.int64))
        key = nodes.tobytes()
        if key not in self._held_solvers:
            if np.any(~self.solver.free_mask[self.control_dofs(nodes)]):
                raise InputError("control nodes", "a control node is also fixed")
            # (P2: the edge nodes next to held control nodes stay free, as in playback)
            self._held_solvers[key] = QuasiStaticSolver(
                self.model, np.concatenate([self.solver.constrained_nodes, nodes]),
                clamped_nodes=self.solver.constrained_nodes)
        return self._held_solvers[key]

    def held_displacements(self, target: TargetState) -> np.ndarray:
        """Dof array (m): the target's current u on its control nodes, zero elsewhere."""
        dofs = self.control_dofs(target.control_nodes)
        d = np.zeros(self.model.num_dofs)
        d[dofs] = target.u[dofs]
        return d

    def reaction_forces(self, u: np.ndarray, dofs: np.ndarray) -> np.ndarray:
        """Dof array (N): the internal forces at ``dofs`` in state u, zero elsewhere: the
        forces that hold nodes there (at an equilibrium of the other nodes)."""
        self.model.set_displacement(u)
        r = self.model.assemble_residual().getArray()
        f = np.zeros(self.model.num_dofs)
        f[dofs] = r[dofs]
        return f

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
            if "result" in state and self.collapses(target, result.u):
                return np.full(self.obs.size, np.nan)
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

    # ------------------------------------------------------------------ displacement map
    def displacement_map(self, target: TargetState, nodes: np.ndarray, gamma_f: float):
        """(residual, jacobian) of z = d / length_scale, the held displacements of ``nodes``,
        for LM (dense J). The residual is [scaled skin residual; sqrt(gamma_f) f(z) /
        force_scale] with f the reactions, so that half its squared norm is the paper's E_f."""
        dofs = self.control_dofs(nodes)
        solver = self.held_solver(nodes)
        weight = float(np.sqrt(gamma_f))
        state = {}

        def held_of(z):
            d = np.zeros(self.model.num_dofs)
            d[dofs] = self.length_scale * np.asarray(z, dtype=float)
            return d

        def residual(z):
            predictor = state["X"] @ (z - state["z"]) if "X" in state else None
            try:
                result = self.solve_target(target, None, predictor, robust="result" not in state,
                                           held=held_of(z))
            except SolverError:
                if "result" not in state:     # the start point itself: nothing to fall back on
                    raise
                return np.full(self.obs.size + len(dofs), np.nan)   # LM rejects the step
            if "result" in state and self.collapses(target, result.u):
                return np.full(self.obs.size + len(dofs), np.nan)
            f = self.reaction_forces(result.u, dofs)
            state["result"] = result
            self._last_evaluation[target.name] = (result, f)
            return np.concatenate([self.scaled_residual(target, result.u), weight * f[dofs] / self.force_scale])

        def jacobian(z):
            result = state["result"]
            target.u, target.result, target.forces = result.u, result, self._last_evaluation[target.name][1]
            self.model.set_displacement(result.u)
            K = self.model.tangent_scipy()
            K_c = K[dofs].toarray()                     # rows of the held dofs = columns (K symmetric)
            rhs = -K_c.T
            rhs[solver.constrained_dofs] = 0.0
            X = result.factorization().solve_many(rhs)  # du/dd: -K_ff^-1 K_fc on the free dofs
            X[dofs, np.arange(len(dofs))] = 1.0
            X *= self.length_scale
            state["X"], state["z"] = X, np.array(z, dtype=float)
            D = self.obs.jacobian(result.u)
            return np.vstack([self.residual_scale * np.asarray(D @ X),
                              (weight / self.force_scale) * (K_c @ X)])

        return residual, jacobian, held_of

    # ------------------------------------------------------------------ material map
    def material_map(self, gamma_f: float = 0.0):
        """(residual, jacobian) callables of p (all targets stacked) for LM (operator J).

        Per target the residual is its scaled skin residual, followed for a held target by
        sqrt(gamma_f) f(p) / force_scale: its reactions change with the material, and they
        are part of E_f, so the material step must see them (a free target's forces are
        fixed here)."""
        targets = list(self.targets.values())
        weight = float(np.sqrt(gamma_f))
        state = {}

        def part(t, u):
            r = self.scaled_residual(t, u)
            if not t.held:
                return r
            dofs = self.control_dofs(t.control_nodes)
            return np.concatenate([r, (weight / self.force_scale) * self.reaction_forces(u, dofs)[dofs]])

        sizes = [self.obs.size + (len(t.control_nodes) * 3 if t.held else 0) for t in targets]

        def residual(p):
            self.model.set_material(self.material_from_parameters(p))
            parts, results = [], []
            blocks = state.get("blocks")
            for i, t in enumerate(targets):
                # first-order predictor from the last Jacobian: du = -K^-1 dR/dp (p - p_accepted)
                predictor = None if blocks is None else blocks[i].response(p - state["p"])
                try:
                    if t.held:
                        result = self.solve_target(t, None, predictor, robust="results" not in state,
                                                   held=self.held_displacements(t))
                    else:
                        result = self.solve_target(t, t.forces, predictor, robust="results" not in state)
                except SolverError:
                    if "results" not in state:     # the start point itself: nothing to fall back on
                        raise
                    return np.full(sum(sizes), np.nan)   # LM rejects the step
                if "results" in state and self.collapses(t, result.u):
                    return np.full(sum(sizes), np.nan)
                results.append(result)
                parts.append(part(t, result.u))
            state["results"] = results
            self._last_evaluation[MATERIALS] = results
            return np.concatenate(parts)

        def jacobian(p):
            ot = self.optimized_tets
            mu, lam = self.model.material.mu[ot], self.model.material.lam[ot]
            blocks = []
            for t, result in zip(targets, state["results"]):
                self._adopt(t, result)
                solver = self.held_solver(t.control_nodes) if t.held else self.solver
                self.model.set_displacement(result.u)
                dmu, dlam = self.model.material_sensitivities()
                G = scipy.sparse.hstack([dmu[:, ot] @ scipy.sparse.diags(mu),
                                         dlam[:, ot] @ scipy.sparse.diags(lam)]).tocsr()
                D = (self.residual_scale * self.obs.jacobian(result.u)).tocsr()
                held = None
                if t.held:
                    dofs = self.control_dofs(t.control_nodes)
                    held = (self.model.tangent_scipy()[dofs].tocsr(), G[dofs], weight / self.force_scale)
                blocks.append(_MaterialLinearization(result.factorization(), _zero_rows(G, solver.constrained_dofs),
                                                     D, solver.constrained_dofs, held))
            state["blocks"], state["p"] = blocks, np.array(p, dtype=float)
            offsets = np.concatenate([[0], np.cumsum(sizes)])

            def matvec(v):
                return np.concatenate([b.matvec(v) for b in blocks])

            def rmatvec(w):
                return sum(b.rmatvec(w[offsets[i]:offsets[i + 1]]) for i, b in enumerate(blocks))

            return JacobianOperator((int(offsets[-1]), len(p)), matvec, rmatvec)

        return residual, jacobian


class _MaterialLinearization:
    """One target's d(residual)/dp at an equilibrium, as products.

    du/dp = -K^-1 G (G = dR/dp with the constrained rows zeroed, K the kept factorization);
    the skin part is D du/dp; a held target adds its reactions' derivative
    df_c/dp = G_c + K_c du/dp (rows of dR/dp and of the tangent at the control dofs)."""

    def __init__(self, fact, G, D, constrained, held):
        self.fact, self.G, self.D, self.constrained, self.held = fact, G, D, constrained, held

    def response(self, v: np.ndarray) -> np.ndarray:
        return -self.fact.solve(self.G @ v)

    def matvec(self, v: np.ndarray) -> np.ndarray:
        du = self.response(v)
        skin = self.D @ du
        if self.held is None:
            return skin
        K_c, G_c, w = self.held
        return np.concatenate([skin, w * (G_c @ v + K_c @ du)])

    def rmatvec(self, w: np.ndarray) -> np.ndarray:
        m = self.D.shape[0]
        rhs = self.D.T @ w[:m]
        out = np.zeros(self.G.shape[1])
        if self.held is not None:
            K_c, G_c, weight = self.held
            a = weight * w[m:]
            out += G_c.T @ a
            back = K_c.T @ a
            back[self.constrained] = 0.0
            rhs = rhs + back
        return out - self.G.T @ self.fact.solve(rhs)


def _unit_columns(n: int, dofs: np.ndarray, scale: float) -> np.ndarray:
    E = np.zeros((n, len(dofs)))
    E[dofs, np.arange(len(dofs))] = scale
    return E


def _zero_rows(A: scipy.sparse.csr_matrix, rows: np.ndarray) -> scipy.sparse.csr_matrix:
    keep = np.ones(A.shape[0])
    keep[rows] = 0.0
    return (scipy.sparse.diags(keep) @ A).tocsr()
