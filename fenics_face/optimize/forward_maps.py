"""The forward maps x(f) and x(p) of the paper and their exact Jacobians.

For one target, x(f) solves the quasi-static equilibrium R(u) = dPi/du(u) - P a = 0 with
forces a (N) at the control sites (P, ``control_loads``: point forces on the sites' nodes,
or kernel body forces around them), then observes the embedded skin: x = obs(u).
Differentiating the equilibrium,

    dx/da = D K^-1 P,            dx/dp = -D K^-1 dR/dp,

with K the tangent at the converged u, D = d obs/du (sampling operator B and, when used,
the normals' and the Laplacian's Jacobians) and dR/dp from the UFL material derivative
chained with the material parameterization (``material_parameters``). Both reuse the
factorization of K kept from the converged solve: no refactorization per product.

The residual the optimizer sees is the scaled observation error followed, when the
formulation asks for it, by the tet barrier's rows (``tet_barrier``: crushed and torn
tets), whose exact Jacobian joins D; trial states with a tet at a barrier's limit are
rejected.

Displacement control (``displacement_map``; the optimizer's ``control_mode =
"displacement"``): the control nodes are held at displacements d instead of pushed by
forces; the free nodes find their equilibrium, and the forces are the reactions at the
control nodes, f(d) = R_c(u(d)). With K_ff, K_fc the free/control blocks of the tangent,

    du_f/dd = -K_ff^-1 K_fc,     df/dd = K_cc + K_cf du_f/dd,

from the same kept factorization. It reaches the same equilibria as point-force control
(each d has its f), but a point force that drives a node towards collapse is a limit point
for force control (a small change of f, a large change of u: Newton fails, LM stalls) and
not for displacement control; and playback drives exactly these displacements.

Held kernel sites (``control_mode = "displacement"`` with kernel loads; the joint map,
``material_map(with_forces=True)``): each site is held at a displacement d and carries a
kernel load a, both unknowns; its reaction beyond its own load rows, r = R_c(u) - (P a)_c
(``site_reactions``), joins the residual weighted by sqrt(reaction_weight), and

    du = K_h^-1 (P_f da - dR/dp dp - K_:c dd) + E dd,    dr = K_c du + dR_c/dp dp - P_c da,

with K_h the held tangent (kept factorization), P_f the load with the held rows zeroed and
E the identity on the sites. The state is playback's: the sites held, the loads around them.

The optimizer works in scaled, dimensionless variables: residuals are divided by
``length_scale * sqrt(n_skin_vertices)`` (so half the squared norm is half the mean
squared error in units of length_scale^2), forces and reactions by ``force_scale`` (N),
held displacements by ``length_scale`` (m); the material unknowns p are those of
``self.materials`` on the optimized tets.

On several ranks (docs/mpi.md) u, forces, P and dR/dp have this rank's dof rows, D this
rank's dof columns of every row; the residuals, Jacobians and products the optimizer sees
are whole on every rank (each product summed over the ranks: ``FleshModel.sum_over_ranks``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse
from scipy.sparse.linalg import LinearOperator

from ..errors import InputError, SolverError
from ..fem.model import FleshModel, Material
from ..fem.tet_geometry import shortest_edges, volume_ratios
from ..solvers.linear_solver import Factorization
from ..solvers.newton import NewtonResult
from ..solvers.quasi_static import QuasiStaticSolver
from .control_loads import ControlLoads
from .formulation import SOUND, Formulation
from .jaw_pose import JawState, MandibleMotion, rigid_derivative, rotation_matrix
from .material_parameters import MaterialParameters
from .observations import SkinObservation
from .stacked_rows import StackedRows
from .tet_barrier import TetBarrier

MATERIALS = "materials"    # key of the material map's last evaluation (targets use their names)
JAW_OBSTACLE = 1           # the contact's obstacle posed with the jaw: the lower teeth (0: the upper)


def _between(start: np.ndarray | None, end: np.ndarray | None, fraction: float) -> np.ndarray | None:
    """start + fraction (end - start), from zero without a start (the end itself at 1); None
    without an end."""
    if end is None or fraction == 1.0:
        return end
    return fraction * end if start is None else start + fraction * (end - start)


#: A target's solver work (``TargetState.work``) is counted in Newton iterations (each
#: assembles and factors a tangent and evaluates residuals), wherever its solves converge
#: or fail; a product of its linearization in a least-squares solver's inner iterations (a
#: back-substitution with the kept factorization and its sparse products) adds this many
#: (measured on the lips scene, docs/mpi.md). A count, not a clock: the groups balanced by
#: it (Optimizer) split the targets alike on every run.
PRODUCT_WORK = 0.03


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
    weight: float = 1.0                   # of its fit rows in E_f and E_m (FaceProblem.balance_targets)
    jaw: JawState | None = None           # its jaw pose (a problem with mandible nodes), jaw_pose
    work: float = 0.0                     # its solves' cost since last set to 0 (PRODUCT_WORK), Newton iterations


class FaceProblem:
    """Model + solver + skin observation + targets + the formulation, with the scaled forward maps.

    Constructed complete: the formulation's control loads, material parameterization, tet
    barriers, trial-state rules and target weights are made here, once; an optimizer reads
    the rest of ``formulation`` (fenics_face.optimize.optimizer). ``reset`` gives the model
    back its initial material and every target a fresh state (each run starts there).

    Parameters
    ----------
    model, solver, observation
        The FE model (at its initial material, unless ``initial_material``), its solver
        with the fixed nodes, and what the skin's state is compared by.
    targets : dict
        Target name -> (n, 3) skin positions, m.
    optimized_tets : array
        Mask or indices of the tets whose materials are fitted.
    formulation : Formulation
        The fit (default: the sound preset, ``fenics_face.optimize.formulation.SOUND``).
    initial_material : Material, optional
        The material runs start from (default: the model's at construction).
    length_scale, force_scale : float
        The optimizer's units (m, N; default force scale: E h length_scale).
    newton_rtol, newton_max_iterations, trial_stall_window
        The equilibrium solves' tolerance and caps (``solve_target``).
    mandible_nodes : array, optional
        The jaw's nodes (constrained nodes of ``solver``): each target prescribes them at its
        jaw pose, R X + t - X (``jaw_pose``), and poses the lower teeth of the solver's
        contact (obstacle JAW_OBSTACLE) alike before each of its solves.
    jaw_poses : dict, optional
        Target name -> pose (``rotation`` (3, 3), ``translation`` (3,) m, ``teeth_residual_m``,
        the scene's JawPose); a target without one starts at the identity.
    fit_jaw_pose : bool
        The poses are unknowns of the force fit (``force_map``), starting at ``jaw_poses``.

    Raises
    ------
    InputError
        A mandible node that the solver does not constrain.
    """

    def __init__(self, model: FleshModel, solver: QuasiStaticSolver, observation: SkinObservation,
                 targets: dict[str, np.ndarray], *, optimized_tets: np.ndarray,
                 formulation: Formulation = SOUND, initial_material: Material | None = None,
                 length_scale: float = 1e-3, force_scale: float | None = None,
                 newton_rtol: float = 1e-10, newton_max_iterations: int = 25,
                 trial_stall_window: int = 8, mandible_nodes: np.ndarray | None = None,
                 jaw_poses: dict | None = None, fit_jaw_pose: bool = False):
        self.model = model
        self.formulation = formulation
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
        self.initial_material = model.material if initial_material is None else initial_material
        if force_scale is None:
            # The force that moves a node of a typical tet by length_scale: E * h * length.
            edges = model.points[model.tets[:, 1]] - model.points[model.tets[:, 0]]
            h = float(np.mean(np.linalg.norm(edges, axis=1)))
            mu, lam = float(np.mean(self.initial_material.mu)), float(np.mean(self.initial_material.lam))
            E = mu * (3.0 * lam + 2.0 * mu) / (lam + mu)
            force_scale = E * h * self.length_scale
        self.force_scale = float(force_scale)
        self.optimized_tets = np.flatnonzero(np.asarray(optimized_tets, dtype=bool)) \
            if np.asarray(optimized_tets).dtype == bool else np.asarray(optimized_tets, dtype=np.int64)
        self.rest_obs = observation(np.zeros(model.num_dofs))
        self.targets = {
            name: TargetState(name, np.asarray(pos, float), observation.of_positions(np.asarray(pos, float)),
                              np.zeros(model.num_dofs))
            for name, pos in targets.items()}
        self.newton_iterations = 0
        self.forward_solves = 0
        self._held_solvers: dict[bytes, QuasiStaticSolver] = {}
        self._last_evaluation: dict = {}
        self._last_jaw: dict = {}
        self._set_up_jaw(mandible_nodes, jaw_poses, fit_jaw_pose)
        self._build_formulation(formulation)

    def _set_up_jaw(self, mandible_nodes, jaw_poses, fit_jaw_pose: bool) -> None:
        """The mandible's motion and each target's starting jaw pose (none without mandible nodes)."""
        self.mandible_nodes, self.jaw_poses, self.fit_jaw_pose = mandible_nodes, dict(jaw_poses or {}), fit_jaw_pose
        self.mandible: MandibleMotion | None = None
        if mandible_nodes is None:
            return
        self.mandible = MandibleMotion(self.model, mandible_nodes, self.length_scale)
        held = self.model.sum_over_ranks(float(np.any(self.solver.free_mask[self.control_dofs(self.mandible.nodes)])))
        if held > 0:
            raise InputError("mandible nodes", "every mandible node must be a constrained node of the solver")
        for name, t in self.targets.items():
            t.jaw = JawState.of_pose(self.jaw_poses.get(name), fitted=bool(fit_jaw_pose))

    @property
    def contact(self):
        """The solver's contact (``QuasiStaticSolver.contact``), or None."""
        return getattr(self.solver, "contact", None)

    def _build_formulation(self, formulation: Formulation) -> None:
        """The parts of the maps the formulation decides (at construction only)."""
        control, materials, barriers = formulation.control, formulation.materials, formulation.barriers
        self.loads = ControlLoads(self.model, self.solver.constrained_dofs, control.radius_m)
        self.materials = MaterialParameters(self.initial_material, self.optimized_tets,
                                            kind=materials.material_parameterization,
                                            bound=materials.material_bound, nu_range=materials.nu_range)
        self.barrier: TetBarrier | None = None
        if barriers.barrier_weight > 0:
            self.barrier = TetBarrier(self.model, weight=barriers.barrier_weight,
                                      j_active=barriers.barrier_j_active, j_floor=barriers.barrier_j_floor,
                                      stretch_active=barriers.barrier_stretch_active,
                                      stretch_limit=barriers.barrier_stretch_limit)
        # A trial equilibrium with a tet whose volume ratio J falls below this (and below
        # the accepted state's smallest J) is rejected like a failed solve: None, no floor.
        self.min_volume_ratio = formulation.safeguards.min_volume_ratio
        # Trial equilibria by Newton on the residual (any equilibrium next to the predictor),
        # kept only when stable with their control sites held (rejects); off: the paper's fit.
        self.stable_only = bool(formulation.safeguards.stable_only)
        self.trial_load_steps = bool(formulation.safeguards.trial_load_steps)
        # held kernel sites (control_mode = "displacement" with kernel loads): the weight of
        # their reactions, the point forces that hold the sites beyond their kernel loads
        self.reaction_weight = float(control.reaction_weight)
        self.balance_targets(formulation.fit.balance_targets)

    def with_formulation(self, formulation: Formulation) -> "FaceProblem":
        """A new problem on the same model, solver, observation, targets, optimized tets,
        initial material and scales, constructed for ``formulation``.

        Parameters
        ----------
        formulation : Formulation

        Returns
        -------
        FaceProblem
            Fresh target states; the model is shared (each run resets its material).
        """
        other = FaceProblem(self.model, self.solver, self.obs, {n: t.positions for n, t in self.targets.items()},
                            optimized_tets=self.optimized_tets, formulation=formulation,
                            initial_material=self.initial_material, length_scale=self.length_scale,
                            force_scale=self.force_scale, newton_rtol=self.newton_rtol,
                            newton_max_iterations=self.newton_max_iterations,
                            trial_stall_window=self.trial_stall_window, mandible_nodes=self.mandible_nodes,
                            jaw_poses=self.jaw_poses, fit_jaw_pose=self.fit_jaw_pose)
        other._held_solvers = self._held_solvers     # they depend on the mesh and nodes only
        return other

    def reset(self) -> None:
        """The state a run starts from: the model at the initial material, every target
        with no control sites, no forces, no equilibrium and no work yet (its weight is kept)."""
        self.model.set_material(self.initial_material)
        for t in self.targets.values():
            t.forces = np.zeros(self.model.num_dofs)
            t.control_nodes = np.zeros(0, dtype=np.int64)
            t.u, t.result, t.held, t.work = None, None, False, 0.0
            if t.jaw is not None:
                t.jaw = JawState.of_pose(self.jaw_poses.get(t.name), fitted=self.fit_jaw_pose)
        self._last_evaluation = {}
        self._last_jaw = {}

    def packed_target(self, target: TargetState) -> dict:
        """The target's state with its dof arrays as whole fields (``FleshModel.gather_dofs``;
        collective over the model's ranks), for a problem on another group of ranks to take
        over (``take_targets``)."""
        model = self.model
        return {"positions": target.positions, "forces": model.gather_dofs(target.forces),
                "u": None if target.u is None else model.gather_dofs(target.u),
                "control_nodes": target.control_nodes, "held": target.held, "weight": target.weight,
                "jaw": target.jaw, "work": target.work}

    def take_targets(self, names, arriving: dict) -> None:
        """Hold the targets ``names``, in that order: those held already keep their state,
        the others are made from their ``packed_target`` in ``arriving``. A taken target's
        next solve starts from its u, as every solve of a target that stayed does (and a
        resumed run's)."""
        model, targets = self.model, {}
        for name in names:
            if name in self.targets:
                targets[name] = self.targets[name]
                continue
            state = arriving[name]
            positions = np.asarray(state["positions"], dtype=float)
            targets[name] = TargetState(
                name, positions, self.obs.of_positions(positions), model.dofs_of(state["forces"]),
                np.asarray(state["control_nodes"], dtype=np.int64),
                None if state["u"] is None else model.dofs_of(state["u"]), None, bool(state["held"]),
                float(state["weight"]), state["jaw"], float(state["work"]))
        self.targets = targets
        self._last_evaluation, self._last_jaw = {}, {}

    def holds_kernel_sites(self, target: TargetState) -> bool:
        """True for a target whose sites are held and also carry kernel loads (module docstring)."""
        return target.held and not self.loads.is_point

    def site_reactions(self, target: TargetState, u: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """(3k,) N, node-major: the point forces at the target's held sites beyond the loads
        ``forces`` (dof array, N) there, R_c(u) - forces_c (collective)."""
        dofs = self.control_dofs(target.control_nodes)
        r = self.reaction_forces(u, dofs)
        r[dofs] -= np.asarray(forces)[dofs]
        return self.model.node_values(r, target.control_nodes)

    def accept_last_evaluation(self, target: TargetState | None = None) -> None:
        """Make the last point a map evaluated the targets' current state: for ``target``
        its forces and equilibrium (force map), or with None every target's equilibrium
        (material map; the model already holds that point's material). The optimizer calls
        it when LM accepts a point, so the state is the equilibrium LM judged, never a
        re-solve that might land on another branch of the nonlinear problem."""
        if target is not None:
            result, forces = self._last_evaluation[target.name]
            target.u, target.result, target.forces = result.u, result, forces
            if self._last_jaw.get(target.name) is not None:
                target.jaw = self._last_jaw[target.name]
            return
        results, forces = self._last_evaluation[MATERIALS]
        jaws = self._last_jaw.get(MATERIALS) or [None] * len(results)
        for i, (t, result) in enumerate(zip(self.targets.values(), results)):
            if jaws[i] is not None:
                t.jaw = jaws[i]
            self._adopt(t, result)
            if forces is not None:
                t.forces = forces[i]

    def _adopt(self, target: TargetState, result: NewtonResult) -> None:
        """``result`` becomes the target's state at unchanged forces (or, held, unchanged
        control displacements: then the forces are the new reactions)."""
        target.u, target.result = result.u, result
        if target.held and not self.holds_kernel_sites(target):
            target.forces = self.reaction_forces(result.u, self.control_dofs(target.control_nodes))

    # ------------------------------------------------------------------ basics
    def solve_target(self, target: TargetState, forces: np.ndarray | None,
                     predictor: np.ndarray | None = None, *, robust: bool = False,
                     held: np.ndarray | None = None, jaw: JawState | None = None,
                     base: np.ndarray | None = None) -> NewtonResult:
        """Equilibrium for ``forces`` (dof array, N), warm-started from the target's last u.

        ``held``: a dof array (m) of the displacements at which the target's control nodes
        are held (displacement control; ``forces`` is then None).

        ``jaw``: the jaw pose of this solve (default: the target's, ``target.jaw``); with
        mandible nodes they are prescribed at it, and the contact's lower teeth placed at it.

        ``predictor``: a first-order guess of the change from the last u (the tangent's
        response to the change of forces or materials, from the kept factorization); Newton
        then starts at u + predictor, and from u alone if that start fails. Without one, a
        jump of the jaw (from rest, or to another pose) starts from its linear response
        (``QuasiStaticSolver.linear_start``).

        From a warm start a failed Newton solve raises (an optimizer's trial point far from
        the last one: the optimizer rejects it and takes a shorter step), unless
        ``robust``; such a trial solve gives up as soon as it stalls (``trial_stall_window``).
        From rest (no last u), or with ``robust``, where large point forces or a
        changed material can take Newton out of its basin, the load is applied in
        increments instead (adaptive: an increment that fails is halved, down to
        1/2^MAX_LOAD_HALVINGS of the load, each warm-started from the last equilibrium),
        from rest, or from ``base`` (the target's equilibrium with its jaw posed and no
        load: the loads alone are then stepped, the jaw held at its pose): an equilibrium
        reached along a load path. Near collapse the problem
        can have several, and the load path may find another than a warm start would;
        that is why the optimizer keeps the states LM accepted instead of re-solving them.
        """
        spent = self.newton_iterations
        try:
            return self._solve_target(target, forces, predictor, robust, held, jaw, base)
        finally:
            target.work += self.newton_iterations - spent

    def _solve_target(self, target, forces, predictor, robust, held, jaw, base) -> NewtonResult:
        """``solve_target``'s solve."""
        self.forward_solves += 1
        self.model.free_petsc_garbage()     # the factorizations of earlier trials
        solver = self.solver if held is None else self.held_solver(target.control_nodes)
        jaw = target.jaw if jaw is None else jaw
        prescribed = self._prescribed(held, jaw)
        self.pose_contact(jaw)
        result = None
        stall = None if robust or target.u is None else self.trial_stall_window
        # a trial point near an accepted state (stable_only): the equilibrium next to the
        # predictor, whatever its stability under force control; rejects() then asks it to be
        # stable with the control sites held, as playback holds them
        any_equilibrium = self.stable_only and stall is not None
        if predictor is not None and target.u is not None:
            try:
                result = self._newton(solver, forces, u0=target.u + predictor, prescribed=prescribed,
                                      rtol=self.newton_rtol, max_iterations=self.newton_max_iterations,
                                      stall_window=stall, any_equilibrium=any_equilibrium)
            except (SolverError, InputError):   # InputError: a non-finite predictor
                result = None
        if result is None:
            try:
                result = self._newton(solver, forces, u0=target.u, prescribed=prescribed, rtol=self.newton_rtol,
                                      max_iterations=self.newton_max_iterations, stall_window=stall,
                                      any_equilibrium=any_equilibrium, linear_start=self.mandible is not None)
            except SolverError:
                if target.u is None or robust:
                    result = self._solve_by_load_steps(solver, forces, held, jaw, base)
                elif self.trial_load_steps:     # from the accepted state, its load changed in steps
                    result = self._solve_by_load_steps(solver, forces, held, jaw, target.u,
                                                       self._accepted_load(target, forces, held),
                                                       self.TRIAL_LOAD_HALVINGS)
                else:
                    raise
        return result

    def _newton(self, solver: QuasiStaticSolver, *args, **kwargs) -> NewtonResult:
        """``solver.solve(*args, **kwargs)``, its Newton iterations counted in
        ``newton_iterations`` whether it converges or not (a failed solve's: the residuals
        it saw)."""
        try:
            result = solver.solve(*args, **kwargs)
        except SolverError as exc:
            self.newton_iterations += max(len(exc.history) - 1, 1)
            raise
        self.newton_iterations += result.iterations
        return result

    def _prescribed(self, held: np.ndarray | None, jaw: JawState | None, fraction: float = 1.0):
        """The constrained nodes' displacements (dof array, m) of a solve: ``held`` on the
        control nodes and the jaw at ``fraction`` of its pose on the mandible (``held`` alone,
        possibly None, without a jaw)."""
        if self.mandible is None or jaw is None:
            return held
        d = self.mandible.prescribed(jaw, fraction)
        return d if held is None else held + d

    def pose_contact(self, jaw: JawState | None, fraction: float = 1.0) -> None:
        """Place the contact's lower teeth at ``fraction`` of the jaw pose ``jaw`` (a target's
        ``jaw``; no contact or no jaw: nothing). Each solve of a target does it; so must a
        caller that evaluates the contact at a target's state after other targets' solves."""
        contact = self.contact
        if contact is None or jaw is None or len(getattr(contact, "obstacles", ())) <= JAW_OBSTACLE:
            return
        contact.set_obstacle_pose(JAW_OBSTACLE, rotation_matrix(fraction * jaw.rotation_vector),
                                  fraction * jaw.translation)

    MAX_LOAD_HALVINGS = 6
    #: Newton's cap in a load increment: while its residual halves every
    #: 2 ``trial_stall_window`` iterations an increment converging slowly goes on (contact
    #: caps the steps of a lip closing in on the teeth: many short steps that converge),
    #: where one stopped at ``newton_max_iterations`` would be halved and solved again.
    LOAD_STEP_ITERATIONS = 100

    #: a trial's load steps from the accepted state (``trial_load_steps``) halve at most this often
    TRIAL_LOAD_HALVINGS = 3

    def _accepted_load(self, target: TargetState, forces: np.ndarray | None,
                       held: np.ndarray | None) -> tuple:
        """(forces, held) of the target's accepted state, where a trial's are given: its
        forces (dof array, N) and its held sites' displacements (dof array, m, on their dofs)."""
        held0 = None
        if held is not None:
            held0 = np.zeros_like(held)
            dofs = self.model.node_dofs(target.control_nodes)
            held0[dofs] = target.u[dofs]
        return (None if forces is None else target.forces), held0

    def _solve_by_load_steps(self, solver: QuasiStaticSolver, forces: np.ndarray | None,
                             held: np.ndarray | None, jaw: JawState | None = None,
                             base: np.ndarray | None = None, start: tuple | None = None,
                             halvings: int | None = None) -> NewtonResult:
        """The load (forces, held displacements and the jaw pose together) in increments from
        rest: at fraction s the jaw (and the lower teeth) at (s r, s t). With a jaw each
        increment starts from the last equilibrium's linear response to the mandible's step
        (``QuasiStaticSolver.linear_start``); the loads of a scene without one are stepped
        from the last equilibrium itself. From ``base`` (the jaw-only equilibrium of ``jaw``)
        the jaw stays at its pose and the loads are stepped from there; with ``start`` (the
        forces and held displacements of ``base``) from those to the solve's, not from zero."""
        forces0, held0 = (None, None) if start is None else start
        halvings = self.MAX_LOAD_HALVINGS if halvings is None else halvings
        done, step, u = 0.0, 0.5, base
        iterations = 0
        while True:
            trial = min(1.0, done + step)
            posed = 1.0 if base is not None else trial
            self.pose_contact(jaw, posed)
            try:
                result = self._newton(solver, _between(forces0, forces, trial), u0=u,
                                      prescribed=self._prescribed(_between(held0, held, trial), jaw, posed),
                                      rtol=self.newton_rtol, max_iterations=self.LOAD_STEP_ITERATIONS,
                                      stall_window=2 * self.trial_stall_window, linear_start=self.mandible is not None)
            except SolverError:
                step *= 0.5
                if step < 0.5 ** halvings:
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

    def rejects(self, target: TargetState, result: NewtonResult) -> bool:
        """True when the trial equilibrium ``result`` is not admissible: a tet at the tet
        barrier's floor (crushed) or limit (torn); with ``stable_only``, a state that is not
        stable with its control sites held, as playback holds them (held_negative_pivots:
        under the loads alone it may be a saddle, which the trial solves then reach by
        Newton on the residual); or (``min_volume_ratio``) a smallest J
        below that floor and below the target's accepted state's (a state already below it
        may improve, never worsen)."""
        u = result.u
        if self.barrier is not None and not self.barrier.admissible(u):
            return True
        if self.stable_only:
            # the trial's own tangent (factored once; the Jacobian reuses it when the trial is
            # accepted); when it has no negative eigenvalue neither has the held one (a
            # restriction of it to fewer dofs), so the held tangent is factored only for a saddle
            unstable = result.factorization().negative_pivots()
            if unstable and not target.held:
                unstable = self.held_negative_pivots(target.control_nodes, u)
            if unstable > 0:
                return True
        if self.min_volume_ratio is None or target.u is None:
            return False
        j_trial = self.smallest_volume_ratio(u)
        if j_trial >= self.min_volume_ratio:
            return False
        return j_trial < self.smallest_volume_ratio(target.u)

    def held_negative_pivots(self, nodes: np.ndarray, u: np.ndarray) -> int:
        """The number of negative eigenvalues of the tangent at u (dof array, m) with
        ``nodes`` held besides the fixed ones: 0 when u is a stable equilibrium of playback,
        which holds the control sites (under their loads alone it may be a saddle, that the
        held sites keep)."""
        solver = self.held_solver(nodes)
        self.model.set_displacement(u)
        factorization = Factorization(solver.assemble_tangent())
        try:
            return factorization.negative_pivots()
        finally:
            factorization.destroy()

    def node_lengths(self, nodes: np.ndarray) -> np.ndarray:
        """(k,) m: the shortest rest edge of the tets around each of ``nodes``."""
        if self._geometry is None:
            self._geometry = shortest_edges(self.model.points, self.model.tets)
        return self._geometry[np.asarray(nodes, dtype=np.int64)]

    def scaled_residual(self, target: TargetState, u: np.ndarray) -> np.ndarray:
        """[weight residual_scale (obs(u) - y) ; tet barrier rows] (the target's weight, 1
        unless balance_targets): half its squared norm is the fit term of E_f and E_m."""
        r = (target.weight * self.residual_scale) * (self.obs(u) - target.y)
        if self.barrier is None:
            return r
        return np.concatenate([r, self.barrier.residual(u)])

    def rest_fit_costs(self) -> dict:
        """name -> the target's rest fit cost ||residual_scale (obs(0) - y)||^2 (dimensionless,
        its weight left out)."""
        return {name: float(np.sum((self.residual_scale * (self.rest_obs - t.y)) ** 2))
                for name, t in self.targets.items()}

    def balance_targets(self, balanced: bool = True, broadest: float | None = None) -> None:
        """Weigh each target's fit rows so that every target's rest fit cost
        (``rest_fit_costs``) is the broadest target's: a subtle expression counts as much as
        a broad one in the fit of the materials they share; the broadest target (and a lone
        one) keeps weight 1, so the regularizations keep their scale. The tet barrier and
        site reaction rows are not weighted. ``balanced=False``: every weight 1 (the paper's
        plain sum). ``broadest``: the broadest target's cost when it may be another
        problem's (the fit's targets split over groups: Optimizer); default the largest of
        this problem's. Called at construction with the formulation's ``fit.balance_targets``."""
        costs = self.rest_fit_costs()
        top = max(costs.values(), default=0.0) if broadest is None else float(broadest)
        for name, t in self.targets.items():
            t.weight = float(np.sqrt(top / costs[name])) if balanced and costs[name] > 0 else 1.0

    @property
    def residual_size(self) -> int:
        return self.obs.size + (0 if self.barrier is None else self.barrier.size)

    def residual_jacobian(self, target: TargetState, u: np.ndarray) -> StackedRows:
        """d scaled_residual / du at u (residual_size x dofs), kept as sparse factors."""
        D = self.obs.jacobian_rows(u, target.weight * self.residual_scale)
        if self.barrier is None:
            return D
        return D.with_rows(self.barrier.jacobian(u))

    def watch_barrier(self, states, combine=None) -> None:
        """Fix the tet barrier's rows for the next least-squares run (TetBarrier.select;
        ``combine``: the union of the watched tets with other target groups')."""
        if self.barrier is not None:
            self.barrier.select(states, combine)

    def skin_positions(self, u: np.ndarray) -> np.ndarray:
        return self.obs.sampler.positions(u)

    def control_dofs(self, nodes: np.ndarray) -> np.ndarray:
        return self.model.node_dofs(nodes)

    def held_solver(self, nodes: np.ndarray) -> QuasiStaticSolver:
        """The solver with ``nodes`` held (prescribed) besides the fixed ones (cached)."""
        nodes = np.unique(np.asarray(nodes, dtype=np.int64))
        key = nodes.tobytes()
        if key not in self._held_solvers:
            if self.model.sum_over_ranks(float(np.any(~self.solver.free_mask[self.control_dofs(nodes)]))) > 0:
                raise InputError("control nodes", "a control node is also fixed")
            # (P2: the edge nodes next to held control nodes stay free, as in playback)
            contact = {} if self.contact is None else {"contact": self.contact}
            self._held_solvers[key] = QuasiStaticSolver(
                self.model, np.concatenate([self.solver.constrained_nodes, nodes]),
                clamped_nodes=self.solver.constrained_nodes, **contact)
        return self._held_solvers[key]

    def held_jump_fraction(self, target: TargetState, held: np.ndarray) -> float:
        """The fraction in [0, 1] of the jump of the target's held control nodes, from its state
        ``target.u`` to the displacements ``held`` (dof array, m), that a contact solve can
        start from: the straight path of the skin and the teeth crosses no surface and moves
        no skin vertex further than the contact's ``max_move_m`` (the check every trial solve
        makes, ``quasi_static.check_contact_start``); 1 without a contact or a state.
        Collective on the model's ranks."""
        if self.contact is None or target.u is None:
            return 1.0
        solver = self.held_solver(target.control_nodes)
        self.pose_contact(target.jaw)
        start = solver.constraints.start(target.u, self._prescribed(held, target.jaw))
        return float(self.contact.collision_free_step(target.u, start - target.u))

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
        if self.contact is not None:      # the contact's forces on the nodes are internal too
            r = r + self.contact.gradient(u)
        f = np.zeros(self.model.num_dofs)
        f[dofs] = r[dofs]
        return f

    def full_tangent(self, u: np.ndarray) -> scipy.sparse.csr_matrix:
        """The tangent (N/m) at u with no constraints, the contact's Hessian included (this
        rank's dof rows, a column per global dof): ``QuasiStaticSolver.full_tangent``."""
        return self.solver.full_tangent(u)

    def jaw_response(self, target: TargetState, result: NewtonResult, solver: QuasiStaticSolver | None = None,
                     with_direct: bool = False):
        """(dofs, 6) m: du/dz of the target's equilibrium ``result`` (solved by ``solver``, default
        ``self.solver``) for its jaw pose unknowns z (``MandibleMotion.derivative``): with c the
        constrained dofs, du_c = dp_c/dz and du_f = -K_ff^-1 (K_fc dp_c/dz + T_f), with
        T = B^T H_skin,teeth dY/dz the change of the contact forces as the lower teeth move,
        from the kept factorization (of the tangent with contact). ``with_direct``: also T
        (dofs, 6) N, which the reactions of held nodes see besides K_c du."""
        if self.model.comm.size > 1:
            raise InputError("jaw pose", "a fitted jaw pose runs on one rank")
        jaw = target.jaw
        constrained = (self.solver if solver is None else solver).constrained_dofs
        dp = np.zeros((self.model.num_dofs, 6))
        dp[constrained] = self.mandible.derivative(jaw)[constrained]
        self.pose_contact(jaw)
        rhs = -(self.full_tangent(result.u) @ dp)
        direct = np.zeros_like(dp)
        contact = self.contact
        if contact is not None and len(getattr(contact, "obstacles", ())) > JAW_OBSTACLE:
            first = contact.num_skin + sum(len(ob.vertices) for ob in contact.obstacles[:JAW_OBSTACLE])
            teeth = contact.obstacles[JAW_OBSTACLE]
            H = contact.vertex_hessian(result.u).tocsr()
            H = H[: 3 * contact.num_skin, 3 * first:3 * (first + len(teeth.vertices))]
            dY = np.column_stack([c.reshape(-1) for c in rigid_derivative(teeth.vertices, jaw)])
            dY = dY * self.mandible.scales
            direct = np.asarray(contact.embedding.T @ (H @ dY))
            rhs -= direct
        rhs[constrained] = 0.0
        X = result.factorization().solve_many(rhs)
        X[constrained] += dp[constrained]
        return (X, direct) if with_direct else X

    # ------------------------------------------------------------------ materials
    def material_parameters(self) -> np.ndarray:
        """The material unknowns p of the current material (``self.materials``)."""
        return self.materials.of_material(self.model.material)

    def material_from_parameters(self, p: np.ndarray) -> Material:
        return self.materials.material(p)

    # ------------------------------------------------------------------ force map
    def force_map(self, target: TargetState, nodes: np.ndarray) -> tuple[Callable, Callable, Callable]:
        """The fit of one target's control loads as LM sees it.

        Parameters
        ----------
        target : TargetState
            The target whose equilibrium the loads move.
        nodes : ndarray
            The control sites (node indices); their loads are point forces or kernel loads
            (``self.loads``).

        Returns
        -------
        residual, jacobian, forces_of : callable
            Of z = a / force_scale, the sites' forces (N): the scaled residual (NaN for a
            rejected trial), its dense Jacobian, and the load dof array (N) of z. A target
            whose jaw pose is fitted (``target.jaw.fitted``) has six more unknowns at the end
            of z, its pose / ``mandible.scales`` (``jaw_of``), with the columns ``jaw_response``.

        Raises
        ------
        InputError
            When a control node is also fixed.
        """
        dofs = self.control_dofs(nodes)
        if self.model.sum_over_ranks(float(np.any(~self.solver.free_mask[dofs]))) > 0:
            raise InputError("control nodes", "a control node is also fixed; forces there would do nothing")
        P = self.loads.operator(nodes)
        trials = _Trials(self, target.name, self.residual_size)
        linear = {}      # the last Jacobian's du/dz ("X") at its z, for the predictor
        fitted = target.jaw is not None and target.jaw.fitted
        m = P.shape[1]

        def forces_of(z):
            z = np.asarray(z, dtype=float)
            return P @ (self.force_scale * (z[:m] if fitted else z))

        def jaw_of(z):
            pose = np.asarray(z, dtype=float)[m:] * self.mandible.scales
            return JawState(pose[:3], pose[3:], True, target.jaw.teeth_residual_m)

        def residual(z):
            # first-order predictor from the last Jacobian: du = K^-1 P (z - z_accepted) F0
            jaw = jaw_of(z) if fitted else None
            result = trials.solve(target, forces_of(z), _predictor(linear, z), jaw=jaw)
            if result is None:
                return trials.rejected()
            trials.remember(result, forces_of(z), jaw)
            return self.scaled_residual(target, result.u)

        def jacobian(z):
            result = trials.adopt(target)
            X = result.factorization().solve_many(self.force_scale * P.toarray())
            if fitted:
                X = np.hstack([X, self.jaw_response(target, result)])
            linear["X"], linear["z"] = X, np.array(z, dtype=float)
            return self.model.sum_over_ranks(np.asarray(self.residual_jacobian(target, result.u) @ X))

        return residual, jacobian, forces_of

    def jaw_unknowns(self, target: TargetState) -> np.ndarray:
        """(6,) the target's jaw pose as the force map's unknowns, [r; t] / mandible.scales."""
        return np.r_[target.jaw.rotation_vector, target.jaw.translation] / self.mandible.scales

    # ------------------------------------------------------------------ displacement map
    def displacement_map(self, target: TargetState, nodes: np.ndarray,
                         gamma_f: float) -> tuple[Callable, Callable, Callable]:
        """The fit of one target's held control displacements as LM sees it.

        Parameters
        ----------
        target : TargetState
            The target whose control nodes are held.
        nodes : ndarray
            The held control nodes (node indices).
        gamma_f : float
            The weight of the reactions' term.

        Returns
        -------
        residual, jacobian, held_of : callable
            Of z = d / length_scale, the held displacements: the residual [scaled residual;
            sqrt(gamma_f) f(z) / force_scale] with f the reactions (N), so that half its
            squared norm is the paper's E_f (NaN for a rejected trial); its dense Jacobian;
            and the held displacement dof array (m) of z.

        Raises
        ------
        InputError
            When a control node is also fixed.
        """
        dofs, positions = self.model.node_dof_positions(nodes)
        solver = self.held_solver(nodes)
        weight = float(np.sqrt(gamma_f))
        trials = _Trials(self, target.name, self.residual_size + 3 * len(nodes))
        linear = {}      # the last Jacobian's du/dz ("X") at its z, for the predictor

        def held_of(z):
            d = np.zeros(self.model.num_dofs)
            d[dofs] = self.length_scale * np.asarray(z, dtype=float)[positions]
            return d

        def residual(z):
            result = trials.solve(target, None, _predictor(linear, z), held_of(z))
            if result is None:
                return trials.rejected()
            f = self.reaction_forces(result.u, dofs)
            trials.remember(result, f)
            return np.concatenate([self.scaled_residual(target, result.u),
                                   weight * self.model.node_values(f, nodes) / self.force_scale])

        def jacobian(z):
            result = trials.adopt(target)
            self.pose_contact(target.jaw)
            # rows of the held dofs = columns (K symmetric), this rank's columns of them
            K_c = self.model.own_columns(self.model.node_rows(self.full_tangent(result.u), nodes).toarray())
            rhs = -K_c.T
            rhs[solver.constrained_dofs] = 0.0
            X = result.factorization().solve_many(rhs)  # du/dd: -K_ff^-1 K_fc on the free dofs
            X[dofs, positions] = 1.0
            X *= self.length_scale
            linear["X"], linear["z"] = X, np.array(z, dtype=float)
            sum_over_ranks = self.model.sum_over_ranks
            return np.vstack([sum_over_ranks(np.asarray(self.residual_jacobian(target, result.u) @ X)),
                              (weight / self.force_scale) * sum_over_ranks(K_c @ X)])

        return residual, jacobian, held_of

    # ------------------------------------------------------------------ material map
    def material_map(self, gamma_f: float = 0.0, *,
                     with_forces: bool = False) -> tuple[Callable, Callable]:
        """The fit of the materials (and with ``with_forces`` the loads) of all targets as LM
        sees it.

        Per target the residual is its scaled residual, followed for a held target by
        sqrt(gamma_f) f(p) / force_scale: its reactions change with the material, and they
        are part of E_f, so the material step must see them (a free target's forces are
        fixed here).

        Parameters
        ----------
        gamma_f : float
            The weight of a held target's reactions (without ``with_forces``).
        with_forces : bool
            The unknowns are x = [z of each target (in target order); p], z the target's
            sites' forces / force_scale, and for a target with held kernel sites also their
            displacements / length_scale, z = [forces; displacements]: forces,
            displacements and materials in one least-squares problem. dx/dz_t = D K^-1 P_t
            force_scale (and the held columns) join the same products, at no extra solve.
            A held kernel target's reactions (site_reactions) are then weighted by
            sqrt(reaction_weight).

        Returns
        -------
        residual, jacobian : callable
            Of x (p, or [z; p]): the stacked residual (NaN for a rejected trial) and its
            Jacobian as a ``scipy.sparse.linalg.LinearOperator``.

        Raises
        ------
        InputError
            ``with_forces`` with a target held under point forces.
        """
        targets = list(self.targets.values())
        layout = _JointLayout(self, targets, with_forces)
        weight = float(np.sqrt(self.reaction_weight if with_forces else gamma_f))
        sizes = [self.residual_size + (len(t.control_nodes) * 3 if t.held else 0) for t in targets]
        trials = _Trials(self, MATERIALS, sum(sizes))
        linear = {}      # the last Jacobian's blocks at its x, for the predictor

        def residual(x):
            self.model.set_material(self.material_from_parameters(x[layout.num_forces:]))
            parts, results, forces, jaws = [], [], [], []
            for i, t in enumerate(targets):
                # first-order predictor from the last Jacobian: du = K^-1 (P dz - dR/dp dp)
                predictor = linear["blocks"][i].response(x - linear["x"]) if linear else None
                f = layout.forces_at(i, x)
                jaws.append(layout.jaw_at(i, x))
                if t.held:
                    result = trials.solve(t, f if self.holds_kernel_sites(t) else None, predictor,
                                          layout.held_at(i, x), jaw=jaws[-1])
                else:
                    result = trials.solve(t, f, predictor, jaw=jaws[-1])
                if result is None:
                    return trials.rejected()
                results.append(result)
                forces.append(f)
                parts.append(_material_rows(self, t, result.u, f, weight))
            trials.remember(results, forces if with_forces else None, jaws if layout.fits_jaw else None)
            return np.concatenate(parts)

        def jacobian(x):
            results = trials.adopt()
            derivatives = self.materials.derivatives(x[layout.num_forces:])
            blocks = [_material_block(self, t, result, layout.entry(i), derivatives, weight, layout.num_forces)
                      for i, (t, result) in enumerate(zip(targets, results))]
            linear["blocks"], linear["x"] = blocks, np.array(x, dtype=float)
            return _stacked(blocks, len(x), targets)

        return residual, jacobian


# ---------------------------------------------------------------------- the maps' helpers


class _Trials:
    """A forward map's trial evaluations for LM, with the one rule they all follow.

    The first evaluation (LM's start point) solves robustly from rest or the last state,
    and a failed solve raises: there is nothing to fall back on. A later trial whose solve
    fails, or whose equilibrium the problem rejects (``FaceProblem.rejects``), gives a NaN
    residual: LM rejects the step and tries a shorter one. An evaluation that succeeded is
    remembered under ``key`` for ``FaceProblem.accept_last_evaluation`` (LM accepted it)
    and for the Jacobian (LM asks for it right after evaluating the point).
    """

    def __init__(self, problem: FaceProblem, key: str, size: int):
        self.problem, self.key, self.size = problem, key, int(size)
        self.started = False     # an evaluation succeeded (the start point)
        self.last = None         # its result(s)

    def solve(self, target: TargetState, forces: np.ndarray | None, predictor: np.ndarray | None,
              held: np.ndarray | None = None, jaw: JawState | None = None) -> NewtonResult | None:
        """The target's trial equilibrium (``FaceProblem.solve_target``; ``jaw``: a trial jaw
        pose), or None when the trial is to be rejected (a failed solve or an inadmissible state)."""
        extra = {} if held is None else {"held": held}     # (a free target: solve_target's default)
        if jaw is not None:
            extra["jaw"] = jaw
        try:
            result = self.problem.solve_target(target, forces, predictor, robust=not self.started, **extra)
        except SolverError:
            if not self.started:     # the start point itself: nothing to fall back on
                raise
            return None
        if self.started and self.problem.rejects(target, result):
            return None
        return result

    def rejected(self) -> np.ndarray:
        """The residual of a rejected trial: NaN (LM rejects the step)."""
        return np.full(self.size, np.nan)

    def remember(self, results, forces, jaw: JawState | None = None) -> None:
        """Keep a successful evaluation: result(s), the forces (dof arrays, N) with them and a
        trial jaw pose (a fitted one; None: the target's)."""
        self.started, self.last = True, results
        self.problem._last_evaluation[self.key] = (results, forces)
        if jaw is not None:          # (a fitted pose's every trial has one)
            self.problem._last_jaw[self.key] = jaw

    def adopt(self, target: TargetState | None = None):
        """Make the last evaluation the targets' state (``accept_last_evaluation``: one target,
        or with None the material map's every target) and return its result(s)."""
        self.problem.accept_last_evaluation(target)
        return self.last


def _predictor(linear: dict, z: np.ndarray) -> np.ndarray | None:
    """du ~ X (z - z_last), X the last Jacobian's du/dz (None before the first Jacobian)."""
    return linear["X"] @ (z - linear["z"]) if linear else None


class _JointLayout:
    """Where each target's unknowns sit in x = [z of each target; p] (``material_map``).

    With ``with_forces``, per target {"a": (first, count, P)}: its loads' z (P the load
    columns times force_scale), held, {"d": (first, count)}: its sites' displacements /
    length_scale, and with a fitted jaw pose {"jaw": (first, 6)}: the pose / mandible.scales;
    without, x = p and the targets keep their forces, held displacements and poses.
    """

    def __init__(self, problem: FaceProblem, targets: list[TargetState], with_forces: bool):
        self.problem, self.targets, self.with_forces = problem, targets, with_forces
        self.loads, offset = [], 0
        if with_forces:
            if any(t.held and not problem.holds_kernel_sites(t) for t in targets):
                raise InputError("optimization settings", "forces and materials are fitted together only "
                                                          "with kernel loads (control_load = \"kernel\") "
                                                          "or with control_mode = \"force\"")
            for t in targets:
                P = (problem.force_scale * problem.loads.operator(t.control_nodes)).tocsr()
                entry = {"a": (offset, P.shape[1], P)}
                offset += P.shape[1]
                if t.held:
                    entry["d"] = (offset, P.shape[1])
                    offset += P.shape[1]
                if t.jaw is not None and t.jaw.fitted:
                    entry["jaw"] = (offset, 6)
                    offset += 6
                self.loads.append(entry)
        self.num_forces = offset
        self.fits_jaw = any("jaw" in entry for entry in self.loads)

    def jaw_at(self, i: int, x: np.ndarray) -> JawState | None:
        """Target i's jaw pose at x (None: its own, not an unknown here)."""
        if not self.with_forces or "jaw" not in self.loads[i]:
            return None
        first, count = self.loads[i]["jaw"]
        pose = x[first:first + count] * self.problem.mandible.scales
        return JawState(pose[:3], pose[3:], True, self.targets[i].jaw.teeth_residual_m)

    def entry(self, i: int) -> dict | None:
        """Target i's places in x (None without ``with_forces``)."""
        return self.loads[i] if self.with_forces else None

    def forces_at(self, i: int, x: np.ndarray) -> np.ndarray:
        """Target i's loads (dof array, N) at x."""
        if not self.with_forces:
            return self.targets[i].forces
        first, count, P = self.loads[i]["a"]
        return P @ x[first:first + count]

    def held_at(self, i: int, x: np.ndarray) -> np.ndarray:
        """Target i's held displacements (dof array, m) at x."""
        t, model = self.targets[i], self.problem.model
        if not self.with_forces or not t.held:
            return self.problem.held_displacements(t)
        first, count = self.loads[i]["d"]
        dofs, positions = model.node_dof_positions(t.control_nodes)
        d = np.zeros(model.num_dofs)
        d[dofs] = self.problem.length_scale * x[first:first + count][positions]
        return d


def _material_rows(problem: FaceProblem, t: TargetState, u: np.ndarray, f: np.ndarray,
                   weight: float) -> np.ndarray:
    """A target's rows of the material map's residual: its scaled residual and, held, its
    weighted reactions (site_reactions beyond its loads f for held kernel sites)."""
    r = problem.scaled_residual(t, u)
    if not t.held:
        return r
    if problem.holds_kernel_sites(t):
        reactions = problem.site_reactions(t, u, f)
    else:
        reactions = problem.model.node_values(problem.reaction_forces(u, problem.control_dofs(t.control_nodes)),
                                              t.control_nodes)
    return np.concatenate([r, (weight / problem.force_scale) * reactions])


def _material_block(problem: FaceProblem, t: TargetState, result: NewtonResult, entry: dict | None,
                    derivatives: tuple, weight: float, num_forces: int) -> "_MaterialLinearization":
    """A target's d(rows)/dx at its equilibrium ``result`` (``entry``: its places in x, or None;
    ``derivatives``: d(mu, lam)/d(a, b) of the material parameters)."""
    model = problem.model
    dmu_da, dlam_da, dmu_db, dlam_db = derivatives
    solver = problem.held_solver(t.control_nodes) if t.held else problem.solver
    problem.pose_contact(t.jaw)      # (the contact's Hessian and forces at this target's pose)
    model.set_displacement(result.u)
    dmu, dlam = (m[:, problem.optimized_tets] for m in model.material_sensitivities())
    G = scipy.sparse.hstack([dmu @ scipy.sparse.diags(dmu_da) + dlam @ scipy.sparse.diags(dlam_da),
                             dmu @ scipy.sparse.diags(dmu_db) + dlam @ scipy.sparse.diags(dlam_db)]
                            ).tocsr()
    D = problem.residual_jacobian(t, result.u)
    held = load = columns = None
    if t.held:
        dofs, positions = model.node_dof_positions(t.control_nodes)
        K_c = model.own_columns(model.node_rows(problem.full_tangent(result.u), t.control_nodes))
        held = (K_c, G[dofs], positions, weight / problem.force_scale)
    if entry is not None:
        first, count, P = entry["a"]
        load = (first, count, _zero_rows(P, solver.constrained_dofs))
        if t.held:     # the sites' own load rows enter their reactions, and their columns
            held = held + (P[dofs],)
            first_d, count_d = entry["d"]
            columns = (first_d, count_d, _zero_rows(K_c.T.tocsr(), solver.constrained_dofs),
                       dofs, positions, problem.length_scale)
    jaw = None
    if entry is not None and "jaw" in entry:     # a fitted jaw pose: du/dz and, held, the reactions' direct term
        X, direct = problem.jaw_response(t, result, solver, with_direct=True)
        reactions = None
        if t.held:
            reactions = np.zeros((held[0].shape[0], 6))
            reactions[positions] = direct[dofs]
        jaw = (entry["jaw"][0], X, reactions)
    return _MaterialLinearization(model, result.factorization(), _zero_rows(G, solver.constrained_dofs), D,
                                  solver.constrained_dofs, held, load, num_forces, columns, jaw)


def _stacked(blocks: list[LinearOperator], n: int, targets: list[TargetState]) -> LinearOperator:
    """[A_1; A_2; ...] of operators with n columns each, as one LinearOperator (the row
    blocks' products summed for the transpose); each product adds PRODUCT_WORK to the work
    of every block's target (``targets``, one per block)."""
    offsets = np.concatenate([[0], np.cumsum([b.shape[0] for b in blocks])]).astype(int)

    def charge():
        for t in targets:
            t.work += PRODUCT_WORK

    def matvec(v):
        charge()
        return np.concatenate([b.matvec(v) for b in blocks])

    def rmatvec(w):
        charge()
        return sum(b.rmatvec(w[offsets[i]:offsets[i + 1]]) for i, b in enumerate(blocks))

    return LinearOperator((int(offsets[-1]), n), matvec=matvec, rmatvec=rmatvec, dtype=float)


class _MaterialLinearization(LinearOperator):
    """One target's d(residual)/dx at an equilibrium, as products, x = [forces z; p].

    du/dp = -K^-1 G (G = dR/dp with the constrained rows zeroed, K the kept factorization),
    du/dz = K^-1 P (P: force_scale times the target's load columns, when its forces are
    unknowns too); the skin part is D du; a held target adds its reactions' derivative
    df_c/dp = G_c + K_c du/dp (rows of dR/dp and of the tangent at the control dofs).
    Held kernel sites (``columns``): their displacements d (length_scale z_d) are unknowns
    too, du/dd = -K^-1 K_:c on the free dofs and the identity on the sites, and the
    reactions lose the sites' own load rows, df_c/dz = K_c du/dz - P_c. A fitted jaw pose
    (``jaw``: first, X = du/dz_jaw (dofs, 6), and for a held target the reactions' direct
    term (3k, 6), the contact forces' change at fixed u) adds X v_jaw to du.

    On several ranks G, P, du are this rank's dof rows, D, K_c this rank's dof columns of
    every row, G_c the rows of the control dofs this rank owns (at ``positions`` of the
    reactions): each product is this rank's part, summed over the ranks."""

    def __init__(self, model, fact, G, D, constrained, held, load=None, num_forces=0, columns=None, jaw=None):
        self.model, self.fact, self.G, self.D, self.constrained, self.held = model, fact, G, D, constrained, held
        self.jaw = jaw
        self.load, self.num_forces = load, num_forces       # (first, count, P) of this target's z
        self.columns = columns     # (first, count, K_hc, dofs, positions, length) of held site displacements
        # the transposes as row-ordered matrices of their own (CGLS applies each hundreds of
        # times; a product with a transposed CSR view runs at less than half the speed)
        self.D_t, self.G_t = _rows_of_transpose(D), _rows_of_transpose(G)
        self.K_c_t = _rows_of_transpose(held[0]) if held is not None else None
        self.P_t = _rows_of_transpose(load[2]) if load is not None else None
        self.K_hc_t = _rows_of_transpose(columns[2]) if columns is not None else None
        rows = D.shape[0] + (0 if held is None else held[0].shape[0])
        super().__init__(np.dtype(float), (int(rows), num_forces + G.shape[1]))

    def _rhs(self, v: np.ndarray) -> np.ndarray:
        """P v_z - G v_p - K_hc v_d: the load change that moves the equilibrium by K^-1 of it."""
        rhs = -(self.G @ v[self.num_forces:])
        if self.load is not None:
            first, count, P = self.load
            rhs = rhs + P @ v[first:first + count]
        if self.columns is not None:
            first, count, K_hc, _, _, length = self.columns
            rhs = rhs - K_hc @ (length * v[first:first + count])
        return rhs

    def response(self, v: np.ndarray) -> np.ndarray:
        """du = (du/dx) v, this rank's dofs (m per unit of x)."""
        du = self.fact.solve(self._rhs(v))
        if self.columns is not None:
            first, count, _, dofs, positions, length = self.columns
            du[dofs] += length * v[first:first + count][positions]
        if self.jaw is not None:
            first, X, _ = self.jaw
            du = du + X @ v[first:first + 6]
        return du

    def _matvec(self, v: np.ndarray) -> np.ndarray:
        du = self.response(v)
        skin = self.D @ du
        if self.held is None:
            return self.model.sum_over_ranks(skin)
        K_c, G_c, positions, w = self.held[:4]
        reactions = K_c @ du
        reactions[positions] += G_c @ v[self.num_forces:]
        if self.jaw is not None and self.jaw[2] is not None:
            reactions = reactions + self.jaw[2] @ v[self.jaw[0]:self.jaw[0] + 6]
        if len(self.held) > 4:
            first, count, _ = self.load
            reactions[positions] -= self.held[4] @ v[first:first + count]
        return self.model.sum_over_ranks(np.concatenate([skin, w * reactions]))

    def _rmatvec(self, w: np.ndarray) -> np.ndarray:
        m = self.D.shape[0]
        rhs = self.D_t @ w[:m]
        out = np.zeros(self.num_forces + self.G.shape[1])
        if self.held is not None:
            _, G_c, positions, weight = self.held[:4]
            a = weight * w[m:]
            out[self.num_forces:] += G_c.T @ a[positions]
            if len(self.held) > 4:
                first, count, _ = self.load
                out[first:first + count] -= self.held[4].T @ a[positions]
            rhs = rhs + self.K_c_t @ a
        if self.columns is not None:
            first, count, _, dofs, positions, length = self.columns
            out[first:first + count][positions] += length * rhs[dofs]
        if self.jaw is not None:
            first, X, direct = self.jaw
            out[first:first + 6] += X.T @ rhs
            if direct is not None:
                out[first:first + 6] += direct.T @ a
        rhs = np.asarray(rhs).copy()
        rhs[self.constrained] = 0.0
        adjoint = self.fact.solve(rhs)
        out[self.num_forces:] -= self.G_t @ adjoint
        if self.load is not None:
            first, count, _ = self.load
            out[first:first + count] += self.P_t @ adjoint
        if self.columns is not None:
            first, count, _, dofs, positions, length = self.columns
            out[first:first + count] -= length * (self.K_hc_t @ adjoint)
        return self.model.sum_over_ranks(out)


def _rows_of_transpose(A):
    """A.T in CSR (row) order for a SciPy sparse A; A.T for anything else."""
    return A.T.tocsr() if scipy.sparse.issparse(A) else A.T


def _zero_rows(A: scipy.sparse.csr_matrix, rows: np.ndarray) -> scipy.sparse.csr_matrix:
    keep = np.ones(A.shape[0])
    keep[rows] = 0.0
    return (scipy.sparse.diags(keep) @ A).tocsr()
