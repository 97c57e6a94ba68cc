"""The optimization: sparse control nodes, then the force / material LM fits.

What is fitted and how is the problem's formulation (``FaceProblem.formulation``,
fenics_face.optimize.formulation: its groups ``search``, ``control``, ``materials``,
``barriers``, ``safeguards`` and ``fit`` hold the settings named below); each ``run``
starts from the problem's initial material and fresh target states.

1. Control nodes (per target), on the model linearized at rest (the paper's force
   Jacobian "assuming we start from a rest pose"), J0 = D0 K0^-1 E over all candidates:
   - ``control_search = "greedy"`` (default): group orthogonal matching pursuit. Each
     round adds the ``search_batch`` candidates whose force alone would lower the
     ridge-regularized linear fit the most (|J0_j^T r|^2 / (sigma_j^2 + ridge), sigma_j
     the size of node j's response, so deep nodes with broad, smooth responses compete
     with nodes right under the skin), then refits all chosen forces; up to the target's
     control-node budget;
   - ``"group_lasso"``: iteratively reweighted least squares for
       1/2 ||J0 z - b||^2 + gamma_s sum_j ||z_j||      (z_j: the force on node j).
   The control nodes are then the paper's rule: those whose force magnitude exceeds
   ``force_threshold_n`` (at most the budget, the strongest kept).
2. Alternation, per outer iteration k with gamma_f,k = gamma_f * decay^k and likewise
   gamma_m,k:
     - force LM for each target:    E_f = 1/2 ||y - x(f)||^2 + 1/2 gamma_f ||f||^2;
       with ``control_mode = "displacement"`` the unknowns are the control nodes'
       displacements d instead and f = f(d) their reactions (the same E_f; see
       fenics_face.optimize.forward_maps): the control nodes are held while the materials change,
       as playback holds them; with kernel loads (``control_load = "kernel"``) a site has both,
       a held displacement and a kernel force, fitted with the materials in one LM
       (``joint_fit``), and its reaction beyond the kernel load is penalized
       (``reaction_weight``);
     - material LM, all targets:    E_m = 1/2 ||y - x(p)||^2 + 1/2 gamma_m ||L p||^2,
       p = log of (mu, lambda) relative to the start, E = 60 kPa, nu = 0.4, on the
       optimized tets.
   x(.) is the full nonlinear equilibrium (not one step); the state kept is always the
   equilibrium LM accepted. Stops after ``outer_iterations`` or when ``patience`` outer
   iterations in a row each improve the total cost by less than ``min_relative_progress``
   (the last of them undone when it made it worse). An equilibrium solve that fails beyond
   recovery stops the run with the previous iteration's state and a ``solver_failed`` status.

LM trial points (the formulation's safeguards): ``control_step_limit`` scales a held-
displacement step so that no control node moves by more than that fraction of the
shortest rest edge of its tets; ``material_step_limit`` caps the change of any log mu or
log lambda per step; ``min_volume_ratio`` rejects a trial equilibrium whose smallest tet
volume ratio J falls below it (and below the accepted state's). A rejected trial counts
as a failed evaluation, and LM retries with a shorter step.

Every accepted LM iterate appends a row to the progress log (wall time, stage, target,
max/mean vertex error in cm, objective), which is the error-against-run-time record.
With a checkpoint file, the state is saved after the search and after each outer
iteration, and ``resume`` continues from it (fenics_face.optimize.checkpoint).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.sparse
from scipy.sparse.linalg import LinearOperator

from ..errors import InputError, SolverError
from ..fem.model import Material
from ..fem.tet_geometry import largest_stretches
from ..solvers.blas_threads import single_threaded_blas
from ..solvers.levenberg_marquardt import levenberg_marquardt
from . import checkpoint as checkpoint_io
from .forward_maps import FaceProblem, TargetState
from .jaw_pose import SAME_JAW_POSE_M, JawState
from .jaw_relief import Relief, offending, relieve
from .observations import vertex_errors_cm
from .target_groups import REBALANCE_GAIN, TargetGroups, busiest, shares
from .tet_laplacian import material_smoothness

#: The part of the collision-free fraction of a held-site jump that LM's step is cut to
#: (``Optimizer._contact_step_scale``): the fraction's own end is where a pair has closed to a
#: tenth of its gap or a skin vertex moved exactly the contact's cap, which a trial's start
#: must not reach.
HELD_JUMP_SAFETY = 0.9


@dataclass
class TargetOutcome:
    name: str
    control_nodes: np.ndarray        # input node ids
    forces: np.ndarray               # (k, 3) N at the control sites (point forces, kernel totals or reactions)
    control_displacements: np.ndarray  # (k, 3) m: what playback prescribes at weight 1
    u: np.ndarray                    # dof array, m
    skin_positions: np.ndarray       # (n, 3) m
    errors_cm: np.ndarray            # (n,) per-vertex distance to the target, cm
    jaw: JawState | None = None      # the jaw pose of the fitted state (a scene with a jaw)
    site_checks: dict = field(default_factory=dict)   # the control sites' health (Optimizer._site_checks)

    @property
    def max_error_cm(self) -> float:
        return float(self.errors_cm.max())

    @property
    def mean_error_cm(self) -> float:
        return float(self.errors_cm.mean())


@dataclass
class OptimizationResult:
    targets: dict[str, TargetOutcome]
    material: Material
    progress: list[dict] = field(default_factory=list)
    wall_seconds: float = 0.0
    status: str = ""
    control: dict = field(default_factory=dict)   # how the sites act: control_mode, control_load, control_radius_m
    peak_memory_mb: tuple = ()                    # each rank's peak resident memory (MB) at the fit's end
    target_groups: tuple = ()                     # under mpirun: each group's targets
    waited_seconds: tuple = ()                    # and each rank's time in the groups' exchanges (s)


class Optimizer:
    """Runs the pipeline on a FaceProblem. ``log`` receives one line of text per event."""

    def __init__(self, problem: FaceProblem, control_candidates: np.ndarray, log=print,
                 checkpoint: Path | str | None = None, resume: bool = False, groups: TargetGroups | None = None):
        """The optimizer of ``problem`` with the problem's formulation (``problem.formulation``).

        Parameters
        ----------
        problem : FaceProblem
            Constructed for its formulation; each ``run`` starts from its ``reset`` state.
        control_candidates : array
            Mask or node ids of the nodes that may become control sites.
        log : callable
            Receives one line of text per event.
        checkpoint : path, optional
            A file written after the control search and each outer iteration.
        resume : bool
            Continue from ``checkpoint`` when it exists.
        groups : TargetGroups, optional
            With several groups of ranks, the problem holds this group's targets
            (``groups.mine``) and the material step is shared with the other groups
            (fenics_face.optimize.target_groups); default: one group, every target here.

        Raises
        ------
        InputError
            No candidates, ``resume`` without a checkpoint file, or a fitted jaw pose with
            held control sites.
        """
        self.p = problem
        self.s = problem.formulation
        self.groups = TargetGroups.single(problem.model.comm, list(problem.targets)) if groups is None else groups
        if list(self.groups.mine) != list(problem.targets):
            raise InputError("target groups", f"this group fits {list(self.groups.mine)}, the problem holds "
                                              f"{list(problem.targets)}")
        self.candidates = np.flatnonzero(control_candidates) if np.asarray(control_candidates).dtype == bool \
            else np.asarray(control_candidates, dtype=np.int64)
        if problem.mandible is not None:     # the jaw's nodes are held at its pose: never control sites
            self.candidates = np.setdiff1d(self.candidates, problem.mandible.nodes)
        if len(self.candidates) == 0:
            raise InputError("node classes", "there are no control candidates (every node is fixed)")
        self.log = log
        if any(t.jaw is not None and t.jaw.fitted for t in problem.targets.values()) \
                and self.s.control.control_mode != "force" and problem.loads.is_point:
            raise InputError("[jaw] pose", "a fitted jaw pose is an unknown of the force fit or the joint fit: "
                                           "needs control_mode = \"force\" or kernel loads (held point sites "
                                           "would keep the pose fixed)")
        if self.s.fit.balance_targets and self.groups.is_grouped:
            # the weights are relative to the broadest target of every group, not of this one
            problem.balance_targets(True, broadest=max(self.groups.gather(max(problem.rest_fit_costs().values()))))
        if self.s.fit.balance_targets and len(self.groups.names) > 1:
            log("targets balanced (weights of their fit rows): "
                + ", ".join(f"{t.name} {t.weight:.3g}" for t in problem.targets.values()))
        self.progress: list[dict] = []
        self._t0 = time.perf_counter()
        self._norms = None
        self._loads = None   # the candidates' load operator (_candidate_loads)
        self._jaw_starts: dict = {}   # jaw targets' equilibria with no load (_jaw_start), relieved
        self._jaw_equilibria: dict = {}     # and as solved (before a relief)
        # the damping the last material LM ended with: the next one starts there (the
        # free estimate of a first damping is far too small for this operator: its first
        # steps of norm ~100 in log mu, log lambda all fail)
        self._material_damping: float | None = None
        self._slow = 0     # outer iterations in a row that gained less than min_relative_progress
        self.checkpoint = None if checkpoint is None else Path(checkpoint)
        if self.checkpoint is not None and self.groups.is_grouped:     # one file per group
            c = self.checkpoint
            self.checkpoint = c.with_name(f"{c.stem}.group{self.groups.index + 1}of{self.groups.count}{c.suffix}")
        self.resume = bool(resume)
        if self.resume and self.checkpoint is None:
            raise InputError("resume", "needs a checkpoint file to resume from")
        # of every group's targets: a group's checkpoint holds the share it had when written
        positions = {n: t.positions for n, t in problem.targets.items()}
        if self.groups.is_grouped:
            positions = {n: x for part in self.groups.gather(positions) for n, x in part.items()}
        self._key = checkpoint_io.fingerprint(problem.model, positions, self.s)

    # ----------------------------------------------------------------- progress
    def _record(self, stage: str, target: TargetState, u: np.ndarray, objective: float) -> dict:
        err = vertex_errors_cm(self.p.skin_positions(u), target.positions)
        row = {"wall_seconds": time.perf_counter() - self._t0, "stage": stage, "target": target.name,
               "max_error_cm": float(err.max()), "mean_error_cm": float(err.mean()),
               "objective": float(objective)}
        self.progress.append(row)
        return row

    # ----------------------------------------------------------------- step 1
    def control_budget(self, name: str) -> int | None:
        """The most control nodes target ``name`` may have (None: no cap)."""
        return self.s.search.budget(name)

    def _rest_linearization(self, target: TargetState, rest_factorization):
        """(D0, b, adjoint): the Jacobian of the skin positions (the sampling operator B, scaled),
        the scaled offset of the target's positions from rest, and w -> F0 P^T K0^-1 D0^T w
        over the candidates' load columns. The search fits positions only: which sites
        can move the skin where the sculpt goes (normals and Laplacian rows would triple
        its cost and change little in that choice). A target with a jaw pose measures the
        offset from its jaw-only equilibrium (the mandible posed, no load: ``_jaw_start``)."""
        p = self.p
        sampler = p.obs.sampler
        D0 = (p.residual_scale * sampler.matrix).tocsr()
        start = sampler.rest_positions if target.jaw is None else p.skin_positions(self._jaw_start(target).u)
        b = p.residual_scale * (target.positions - start).reshape(-1)
        F0 = p.force_scale
        P = self._candidate_loads()

        def adjoint(w):
            return F0 * p.model.sum_over_ranks(P.T @ rest_factorization.solve(D0.T @ w))

        return D0, b, adjoint

    def _jaw_start(self, target: TargetState):
        """The target's equilibrium with its jaw posed and no load (solved once per search), as
        a Relief: when that equilibrium has a tet past a barrier's goal (``jaw_relief.goals``:
        a quarter of the band inside the limit), the loads at relief sites that bring it back.

        Raises
        ------
        InputError
            When no relief is found and the equilibrium is past the tet barrier
            (``refuse_torn_jaw``)."""
        if self._jaw_starts.get(target.name) is None:
            before = target.u        # (a resumed search's searched target keeps its state)
            try:
                self._jaw_starts[target.name] = self._solve_jaw_start(target)
            finally:
                target.u = before
        return self._jaw_starts[target.name]

    def _solve_jaw_start(self, target: TargetState) -> Relief:
        """``_jaw_start``'s solve (it restores ``target.u`` afterwards)."""
        # a pose another target of this group already has (a rig's correctives share
        # their jaw shape's pose, its non-jaw shapes the neutral's, to the sculpt's
        # round-off): Newton starts from that one's equilibrium, and its relief first
        near = self._same_jaw_pose(target)
        target.u = None if near is None else self._jaw_equilibria[near]
        result = self.p.solve_target(target, None, robust=True)
        self._jaw_equilibria[target.name] = result.u
        start = Relief(result, np.zeros(0, dtype=np.int64), np.zeros(0))
        # relief sites are point loads: the sites of the fit are held, or point forces
        relievable = self.s.control.control_mode == "displacement" or self.p.loads.is_point
        # past the goals, not only the limits: a start a hair inside a limit is admissible, but
        # the barrier's residual there is unbounded in all but name, and it stalls every
        # target's steps of a joint fit (docs/results.md, the whole face's first rig fit)
        if self.p.barrier is not None and offending(self.p.barrier, result.u):
            relief = relieve(self.p, target, result, self.candidates,
                             start=None if near is None else self._jaw_starts[near]) if relievable else None
            if relief is None:
                refuse_torn_jaw(self.p, target, result.u, self.candidates)    # raises unless admissible
            else:
                start = relief
                largest = self.p.force_scale * np.linalg.norm(relief.z.reshape(-1, 3), axis=1).max()
                self.log(f"  {target.name}: its jaw pose alone takes tets past the barriers' goals; "
                         f"{len(relief.sites)} relief sites (largest load {largest:.3g} N) bring them back")
        return start

    def _same_jaw_pose(self, target: TargetState) -> str | None:
        """The target before this one in the group whose pose moves no mandible node farther
        than SAME_JAW_POSE_M from this one's (the nearest, the first of equals), its jaw start
        solved (the search solves them in this order; a run resumed during the search solves
        a searched one's again, as the unstopped run had it), or None. Poses from the teeth
        only: a fitted pose starts where the scene puts it, and a resumed run has moved the
        searched targets' on."""
        if target.jaw.fitted:
            return None
        earlier = []
        for name, other in self.p.targets.items():
            if name == target.name:
                break
            if other.jaw is not None and not other.jaw.fitted:
                move = self.p.mandible.largest_move(other.jaw, target.jaw)
                if move <= SAME_JAW_POSE_M:
                    earlier.append((move, len(earlier), name))
        if not earlier:
            return None
        near = min(earlier)[2]
        self._jaw_start(self.p.targets[near])
        return near

    def _candidate_loads(self):
        """The load operator of every candidate site (dofs x 3 candidates), made once."""
        if self._loads is None:
            self._loads = self.p.loads.operator(self.candidates)
        return self._loads

    def _load_columns(self, idx: np.ndarray) -> np.ndarray:
        """F0 times the dense load columns of candidates ``idx``."""
        cols = (3 * np.asarray(idx)[:, None] + np.arange(3)).reshape(-1)
        return self.p.force_scale * self._candidate_loads()[:, cols].toarray()

    def find_control_nodes(self, target: TargetState, rest_factorization) -> tuple[np.ndarray, np.ndarray]:
        """Sparse linear force fit at rest; returns (control nodes, their scaled forces z)."""
        if self.s.search.control_search == "greedy":
            idx, z = self._greedy_search(target, rest_factorization)
        else:
            idx, z = self._group_lasso_search(target, rest_factorization)
        # the paper's rule: a control node is a candidate whose force exceeds the threshold
        force_norms = self.p.force_scale * np.linalg.norm(z.reshape(-1, 3), axis=1)
        keep = np.flatnonzero(force_norms > self.s.search.force_threshold_n)
        budget = self.control_budget(target.name)
        if budget is not None and len(keep) > budget:
            keep = keep[np.argsort(-force_norms[keep])[:budget]]
        if len(keep) == 0:
            raise InputError("optimization settings",
                             f"no candidate force exceeds force_threshold_n = {self.s.search.force_threshold_n:g} N "
                             f"for target {target.name} (largest {force_norms.max():.3g} N); lower the threshold")
        keep = np.sort(keep)
        return self.candidates[idx[keep]], z.reshape(-1, 3)[keep].reshape(-1)

    def _greedy_search(self, target: TargetState, rest_factorization):
        """Group orthogonal matching pursuit on the rest linearization.

        Each round adds the ``search_batch`` candidates whose nodal force alone would lower
        the ridge-regularized linear fit the most, then refits the forces on all chosen
        nodes by ridge least squares (``search_ridge``). It stops at the control-node
        budget or when a round lowers the fit cost by less than ``min_relative_progress``.
        """
        p, s = self.p, self.s
        D0, b, adjoint = self._rest_linearization(target, rest_factorization)
        budget = self.control_budget(target.name) or len(self.candidates)
        budget = min(budget, len(self.candidates))
        chosen = np.zeros(0, dtype=np.int64)     # indices into self.candidates
        A = np.zeros((len(b), 0))                # J0 restricted to the chosen nodes' dofs
        gram = np.zeros((0, 0))                  # A^T A, grown block by block
        z = np.zeros(0)
        r = -b
        cost = 0.5 * float(b @ b)
        # score: the decrease of the ridge-regularized fit from adding node j alone,
        # |g_j|^2 / (sigma_j^2 + gamma) with g_j = J0_j^T r and sigma_j^2 the mean squared
        # column norm of J0_j; without normalization, |g_j|^2.
        ridge = s.search.search_ridge
        if s.search.search_normalized:
            denominator = self._response_norms(D0, rest_factorization) ** 2 / 3.0 + ridge
        else:
            denominator = 1.0
        while len(chosen) < budget:
            score = np.sum(adjoint(r).reshape(-1, 3) ** 2, axis=1) / denominator
            score[chosen] = -1.0
            new = np.argsort(-score)[: min(s.search.search_batch, budget - len(chosen))]
            A_new = p.model.sum_over_ranks(D0 @ rest_factorization.solve_many(self._load_columns(new)))
            cross = A.T @ A_new
            gram = np.block([[gram, cross], [cross.T, A_new.T @ A_new]])
            A = np.hstack([A, A_new])
            chosen = np.concatenate([chosen, new])
            # ridge refit: (A^T A + search_ridge I) z = A^T b; the ridge
            # bounds the condition number, so the normal equations are safe here
            z = scipy.linalg.cho_solve(scipy.linalg.cho_factor(gram + max(ridge, 1e-12) * np.eye(len(gram))),
                                       A.T @ b)
            r = A @ z - b
            new_cost = 0.5 * float(r @ r) + 0.5 * ridge * float(z @ z)
            self.log(f"  control search {target.name}: {len(chosen)} nodes, linear fit cost {new_cost:.4g}")
            if cost - new_cost < s.fit.min_relative_progress * cost:
                break
            cost = new_cost
        order = np.argsort(chosen)
        return chosen[order], z.reshape(-1, 3)[order].reshape(-1)

    #: probes of the randomized estimate of the candidates' response norms (_response_norms)
    NORM_PROBES = 192

    def _response_norms(self, D0, rest_factorization) -> np.ndarray:
        """Per candidate, the Frobenius norm of its 3 columns of J0 = D0 K0^-1 P F0: how much
        a unit force there moves the skin. Dividing the greedy score by it ranks nodes by
        how well their response pattern matches the residual, not by how strong it is (so
        deep nodes with broad, smooth responses compete with nodes right under the skin).

        Estimated, not computed column by column (3 solves per candidate): with Y = K0^-1
        D0^T W for NORM_PROBES Gaussian columns W, ||J0_j||_F^2 = E ||F0 P_j^T Y||^2 /
        NORM_PROBES (Hutchinson), to about sqrt(2 / (3 NORM_PROBES)) ~ 6 % relative, from a
        fixed seed: the same on every run."""
        if self._norms is None:
            rng = np.random.default_rng(20261216)
            W = rng.standard_normal((D0.shape[0], self.NORM_PROBES))
            Y = rest_factorization.solve_many(np.asarray(D0.T @ W))
            # R: (3 candidates, probes)
            R = self.p.force_scale * self.p.model.sum_over_ranks(self._candidate_loads().T @ Y)
            out = np.sqrt(np.sum(R.reshape(-1, 3, self.NORM_PROBES) ** 2, axis=(1, 2)) / self.NORM_PROBES)
            self._norms = np.maximum(out, 1e-300)
        return self._norms

    def _group_lasso_search(self, target: TargetState, rest_factorization):
        """Iteratively reweighted least squares for
        1/2 ||J0 z - b||^2 + gamma_s sum_j ||z_j|| over every candidate."""
        p = self.p
        D0, b, adjoint = self._rest_linearization(target, rest_factorization)
        F0 = p.force_scale
        P = self._candidate_loads()

        def matvec(z):
            return p.model.sum_over_ranks(D0 @ rest_factorization.solve(P @ (F0 * z)))

        op = LinearOperator((len(b), P.shape[1]), matvec=matvec, rmatvec=adjoint, dtype=float)
        g = adjoint(b).reshape(-1, 3)
        gamma_s = self.s.search.sparsity * float(np.linalg.norm(g, axis=1).max())
        z = np.zeros(P.shape[1])
        weights = np.full(len(self.candidates), max(gamma_s, 1e-12))  # first round: ridge
        for round_ in range(self.s.search.sparsity_rounds):
            gamma_diag = np.sqrt(np.repeat(weights, 3))
            res = levenberg_marquardt(lambda x: op.matvec(x) - b, lambda x: op, z, rtol=1e-6, atol=0.0,
                                      regularization=scipy.sparse.diags(gamma_diag), max_iterations=4,
                                      initial_damping=1e-9, inner_rtol=1e-3, max_inner_iterations=150)
            z = res.x
            norms = np.linalg.norm(z.reshape(-1, 3), axis=1)
            eps = 1e-3 * max(float(norms.max()), 1e-30)
            weights = gamma_s / (norms + eps)
            self.log(f"  control search {target.name}: round {round_ + 1}/{self.s.search.sparsity_rounds}, "
                     f"{int(np.sum(F0 * norms > self.s.search.force_threshold_n))} nodes above "
                     f"{self.s.search.force_threshold_n:g} N, fit cost {res.cost:.4g}")
        return np.arange(len(self.candidates)), z

    # ----------------------------------------------------------------- step 2
    def fit_forces(self, target: TargetState, z0: np.ndarray, gamma_f: float, outer: int) -> np.ndarray:
        """E_f for one target: LM over its scaled forces, or held displacements (the
        regularization then sits in the residual, since f(d) is not linear)."""
        step_filter = None
        self.p.watch_barrier([target.u])
        if target.held:
            residual, jacobian, _ = self.p.displacement_map(target, target.control_nodes, gamma_f)
            regularization = None
            step_filter = self._control_step_filter(target)
        else:
            residual, jacobian, _ = self.p.force_map(target, target.control_nodes)
            regularization = math.sqrt(gamma_f) if gamma_f > 0 else None
            if self._fits_jaw(target) and regularization is not None:   # gamma_f on the forces, not the pose
                regularization = scipy.sparse.diags(np.r_[np.full(len(z0) - 6, regularization), np.zeros(6)])
        stage = f"forces[{outer}]"

        def callback(h):      # LM accepted the point it evaluated last
            self.p.accept_last_evaluation(target)
            self._record(stage, target, target.u, h["cost"])

        res = levenberg_marquardt(residual, jacobian, z0, rtol=1e-4, atol=0.0, regularization=regularization,
                                  max_iterations=self.s.fit.force_iterations, callback=callback,
                                  step_filter=step_filter)
        self.log(f"  forces {target.name} (outer {outer}): {res.accepted} steps, cost {res.cost:.5g} ({res.status})")
        return res.x

    def _control_step_filter(self, target: TargetState):
        """A trust region for held displacements z = d / length_scale: the step is scaled
        down so that no control node moves by more than ``control_step_limit`` times the
        shortest rest edge of its tets (a longer move can invert the tets next to it, where
        the trial solve stalls), and with a contact so that the sites' jump can start a
        trial solve (``_contact_step_scale``)."""
        limit = None if self.s.safeguards.control_step_limit is None else \
            self.s.safeguards.control_step_limit * self.p.node_lengths(target.control_nodes) / self.p.length_scale

        def step_filter(x, step):
            if limit is not None:
                ratio = float(np.max(np.linalg.norm(step.reshape(-1, 3), axis=1) / limit))
                step = step if ratio <= 1.0 else step / ratio
            scale = self._contact_step_scale(target, x, step)
            return step if scale >= 1.0 else scale * step

        return step_filter

    def fit_materials(self, gamma_m: float, outer: int, gamma_f: float = 0.0) -> float:
        """E_m, all targets together (held targets add their gamma_f reaction term)."""
        p = self.p
        ot_tets = p.model.tets[p.optimized_tets]
        L = material_smoothness(ot_tets)
        targets = list(p.targets.values())
        p.watch_barrier([t.u for t in targets], self.groups.any)
        residual, jacobian = self.groups.stacked_map(*p.material_map(gamma_f), slice(0, 0), 0, 0)
        p_init = p.material_parameters()
        stage = f"materials[{outer}]"
        step_filter = p.materials.step_filter(self.s.safeguards.material_step_limit)

        def callback(h):      # LM accepted the point it evaluated last
            p.accept_last_evaluation()
            for t in targets:
                self._record(stage, t, t.u, h["cost"])

        res = levenberg_marquardt(residual, jacobian, p_init, rtol=1e-4, atol=0.0,
                                  regularization=math.sqrt(gamma_m) * L if gamma_m > 0 else None,
                                  max_iterations=self.s.fit.material_iterations, callback=callback,
                                  step_filter=step_filter, inner_rtol=1e-2, max_inner_iterations=60,
                                  initial_damping=self._material_damping)
        if res.accepted:
            self._material_damping = float(res.history[-1]["damping"])
        p.model.set_material(p.material_from_parameters(res.x))   # the targets hold its equilibria
        self.log(f"  materials (outer {outer}): {res.accepted} steps, cost {res.cost:.5g} ({res.status}), "
                 f"{res.inner_iterations} CGLS iterations")
        return res.cost

    def fit_jointly(self, z_of: dict, gamma_f: float, gamma_m: float, outer: int) -> dict:
        """E_f + E_m over every target's forces and the materials in one LM (operator J):
        1/2 ||y - x(z, p)||^2 + 1/2 gamma_f ||z||^2 + 1/2 gamma_m ||L p||^2."""
        p = self.p
        targets = list(p.targets.values())
        p.watch_barrier([t.u for t in targets], self.groups.any)
        sizes = [len(z_of[t.name]) for t in targets]
        num_local = int(sum(sizes))
        # every group's site unknowns, in group order, then the shared materials
        everyone = self.groups.gather([(z_of[t.name], self._force_rows(t, len(z_of[t.name]))) for t in targets])
        first = int(sum(len(z) for part in everyone[:self.groups.index] for z, _ in part))
        all_z = [z for part in everyone for z, _ in part]
        all_rows = [rows for part in everyone for _, rows in part]     # where gamma_f acts (_force_rows)
        num_forces = int(sum(len(z) for z in all_z))
        residual, jacobian = self.groups.stacked_map(*p.material_map(with_forces=True),
                                                     slice(first, first + num_local), num_forces, num_local)
        x0 = np.concatenate(all_z + [p.material_parameters()])
        L = material_smoothness(p.model.tets[p.optimized_tets])
        # gamma_f on the forces; a held kernel target's displacements (the second half of its z)
        # are not regularized
        force_rows = np.concatenate(all_rows)
        regularization = scipy.sparse.block_diag(
            [scipy.sparse.diags(math.sqrt(gamma_f) * force_rows), math.sqrt(gamma_m) * L], format="csr")
        material_filter = p.materials.step_filter(self.s.safeguards.material_step_limit)
        blocks = np.cumsum([0] + [len(z) for z in all_z])     # every target's unknowns in x
        bounds = first + np.cumsum([0] + sizes)                 # this group's
        mine = [(t, int(bounds[i]), int(bounds[i + 1])) for i, t in enumerate(targets)]

        def step_filter(x, step):
            out = step.copy()
            out[num_forces:] = material_filter(x[num_forces:], step[num_forces:])
            # a held target's sites: no trial start through a surface (_contact_step_scale)
            scales = self.groups.gather([self._contact_step_scale(t, x[a:b], out[a:b]) for t, a, b in mine])
            for k, scale in enumerate(c for part in scales for c in part):
                if scale < 1.0:
                    out[blocks[k]:blocks[k + 1]] *= scale
            return out

        stage = f"joint[{outer}]"

        def callback(h):      # LM accepted the point it evaluated last
            p.accept_last_evaluation()
            for t in targets:
                self._record(stage, t, t.u, h["cost"])

        res = levenberg_marquardt(residual, jacobian, x0, rtol=1e-4, atol=0.0, regularization=regularization,
                                  max_iterations=self.s.fit.material_iterations, callback=callback,
                                  step_filter=step_filter, inner_rtol=1e-2, max_inner_iterations=60,
                                  initial_damping=self._material_damping)
        if res.accepted:
            self._material_damping = float(res.history[-1]["damping"])
        p.model.set_material(p.material_from_parameters(res.x[num_forces:]))
        self.log(f"  forces and materials (outer {outer}): {res.accepted} steps, cost {res.cost:.5g} "
                 f"({res.status}), {res.inner_iterations} CGLS iterations")
        bounds = first + np.cumsum([0] + sizes)
        return {t.name: res.x[bounds[i]:bounds[i + 1]].copy() for i, t in enumerate(targets)}

    def _fits_jaw(self, target: TargetState) -> bool:
        """True when the target's jaw pose is an unknown of its fit (the last six of its z): free
        sites (force_map, or the joint fit) or held kernel sites (the joint fit)."""
        return target.jaw is not None and target.jaw.fitted and (not target.held or self.p.holds_kernel_sites(target))

    def _held_of(self, target: TargetState, z: np.ndarray) -> np.ndarray:
        """The held displacements (dof array, m) of a held target's unknowns z: all of its site
        unknowns with point sites (d / length_scale), their second half with kernel sites
        ([loads; d / length_scale])."""
        p = self.p
        z = self._site_unknowns(target, z)
        held = np.zeros(p.model.num_dofs)
        dofs, positions = p.model.node_dof_positions(target.control_nodes)
        held[dofs] = p.length_scale * z[len(z) // 2 if p.holds_kernel_sites(target) else 0:][positions]
        return held

    def _contact_step_scale(self, target: TargetState, z: np.ndarray, step: np.ndarray) -> float:
        """The factor in (0, 1] that LM's step of a held target's unknowns (z to z + step) is
        scaled by so that its trial solve can start: where the jump of the held sites would
        carry the skin through a surface or move a skin vertex beyond the contact's
        ``max_move_m`` (``FaceProblem.held_jump_fraction``), HELD_JUMP_SAFETY of the fraction
        that does neither (a trial solve refuses that start, and LM would only raise its
        damping; docs/contact.md). 1 for a free target or without a contact."""
        if not target.held or self.p.contact is None:
            return 1.0
        alpha = self.p.held_jump_fraction(target, self._held_of(target, np.asarray(z) + np.asarray(step)))
        return 1.0 if alpha >= 1.0 else HELD_JUMP_SAFETY * alpha

    def _site_unknowns(self, target: TargetState, z: np.ndarray) -> np.ndarray:
        """The target's z without a fitted jaw pose's six."""
        z = np.asarray(z, dtype=float)
        return z[:-6] if self._fits_jaw(target) else z

    def _force_rows(self, target: TargetState, n: int) -> np.ndarray:
        """1 where gamma_f regularizes the target's n unknowns of the joint fit: its forces, not
        a held kernel target's displacements (the second half of its sites' z) or a jaw pose."""
        k = n - 6 if self._fits_jaw(target) else n
        rows = np.ones(k) if not target.held else np.repeat([1.0, 0.0], k // 2)
        return np.r_[rows, np.zeros(n - k)]

    def _scaled_site_forces(self, target: TargetState, forces: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The control sites' forces / force_scale: the unknowns z (force mode; without a
        fitted jaw pose's six) or the held nodes' reactions (displacement mode), which
        gamma_f ||f||^2 penalizes."""
        z = self._site_unknowns(target, z)
        if self.p.holds_kernel_sites(target):
            return z[: len(z) // 2]
        if target.held:
            return self.p.model.node_values(forces, target.control_nodes) / self.p.force_scale
        return z

    def _reaction_cost(self, target: TargetState, u: np.ndarray, forces: np.ndarray,
                       jaw: JawState | None = None) -> float:
        """1/2 reaction_weight ||reactions / force_scale||^2 of held kernel sites (else 0), the
        contact's teeth at ``jaw`` (default: the target's)."""
        if not self.p.holds_kernel_sites(target):
            return 0.0
        self.p.pose_contact(target.jaw if jaw is None else jaw)
        r = self.p.site_reactions(target, u, forces) / self.p.force_scale
        return 0.5 * self.s.control.reaction_weight * float(r @ r)

    def total_cost_of(self, kept: tuple, gamma_f: float) -> float:
        """total_cost of a snapshot's state (its material must be the model's for u to be
        an equilibrium; only the residuals and forces are used here)."""
        total = 0.0
        material, ts, z_of = kept
        current = self.p.model.material
        self.p.model.set_material(material)      # (the reactions of held kernel sites depend on it)
        try:
            for t in self.p.targets.values():
                forces, u, _, jaw = ts[t.name]
                if u is None:
                    total = math.inf      # (the groups still add up their costs together)
                    break
                r = self.p.scaled_residual(t, u)
                z = self._scaled_site_forces(t, forces, z_of[t.name])
                total += 0.5 * float(r @ r) + 0.5 * gamma_f * float(z @ z) + self._reaction_cost(t, u, forces, jaw)
        finally:
            self.p.model.set_material(current)
        return self.groups.sum(total)

    def total_cost(self, gamma_f: float, z_of: dict) -> float:
        """Sum over the targets of E_f at the current state (the barrier rows included)."""
        total = 0.0
        for t in self.p.targets.values():
            r = self.p.scaled_residual(t, t.u)
            z = self._scaled_site_forces(t, t.forces, z_of[t.name])
            total += 0.5 * float(r @ r) + 0.5 * gamma_f * float(z @ z) + self._reaction_cost(t, t.u, t.forces)
        return self.groups.sum(total)

    # ----------------------------------------------------------------- driver
    def _save(self, outer_done: int, z_of: dict, previous: float, status: str = "", finished: bool = False):
        if self.checkpoint is None:
            return
        model = self.p.model
        m = model.material
        targets = {t.name: {"control_nodes": t.control_nodes, "z": z_of[t.name],
                            "forces": model.gather_dofs(t.forces),
                            "u": np.zeros(0) if t.u is None else model.gather_dofs(t.u),
                            "work": np.array(t.work)}
                   for t in self.p.targets.values() if t.name in z_of}     # (mid-search: those searched)
        if model.comm.rank != 0:      # the arrays are whole on every rank: rank 0 writes them
            return
        checkpoint_io.save(self.checkpoint, self._key, checkpoint_io.Checkpoint(
            outer_done, finished, status, previous, time.perf_counter() - self._t0, m.mu, m.lam, targets,
            self.progress, math.nan if self._material_damping is None else self._material_damping, self._slow),
            self.p.model.points, self.p.model.tets)

    def _restore(self, cp: "checkpoint_io.Checkpoint") -> dict:
        p = self.p
        searching = cp.outer_done < 0          # saved during the control search: the targets searched
        if not (set(cp.targets) <= set(p.targets) if searching else set(cp.targets) == set(p.targets)):
            raise InputError(self.checkpoint, f"holds targets {sorted(cp.targets)}, the scene {sorted(p.targets)}")
        p.model.set_material(Material(cp.mu.copy(), cp.lam.copy()))
        z_of = {}
        for t in (t for t in p.targets.values() if t.name in cp.targets):
            saved = cp.targets[t.name]
            t.control_nodes = saved["control_nodes"].astype(np.int64)
            t.forces, z_of[t.name] = p.model.dofs_of(saved["forces"]), saved["z"].copy()
            t.u = p.model.dofs_of(saved["u"]) if saved["u"].size else None
            t.held = self.s.control.control_mode == "displacement"
            t.work = float(saved.get("work", 0.0))
            if self._fits_jaw(t):      # the pose the saved state is at (the last six of z)
                pose = z_of[t.name][-6:] * p.mandible.scales
                t.jaw = JawState(pose[:3], pose[3:], True, t.jaw.teeth_residual_m)
        self.progress = list(cp.progress)
        self._material_damping = None if math.isnan(cp.material_damping) else cp.material_damping
        self._slow = cp.slow_iterations
        self._t0 = time.perf_counter() - cp.elapsed_seconds
        done = f"the control search of {len(cp.targets)} of {len(p.targets)} target(s) done" if searching \
            else f"{cp.outer_done} outer iteration(s) done"
        finished = f", run had finished ({cp.status})" if cp.finished else ""
        self.log(f"resuming from {self.checkpoint}: {done}{finished}")
        return z_of

    def _snapshot(self, z_of: dict) -> tuple:
        ts = {t.name: (t.forces.copy(), None if t.u is None else t.u.copy(), t.result,
                       None if t.jaw is None else dataclasses.replace(t.jaw))
              for t in self.p.targets.values()}
        return self.p.model.material, ts, {k: v.copy() for k, v in z_of.items()}

    def _restore_snapshot(self, kept: tuple) -> dict:
        material, ts, z_of = kept
        self.p.model.set_material(material)
        for t in self.p.targets.values():
            t.forces, t.u, t.result, t.jaw = ts[t.name]
        return z_of

    def _start_equilibrium(self, t, base):
        """The equilibrium of target t's start forces (from ``base``, its jaw-only state, or rest),
        or the SolverError of a load that Newton cannot bring to equilibrium (the start is then
        scaled down as one past the tet barrier is)."""
        t.u = base
        try:
            return self.p.solve_target(t, t.forces, robust=True, base=base)
        except SolverError as exc:
            return exc

    def _control_search(self, z_of: dict | None = None) -> dict:
        """Each target's control sites and start, but those already in ``z_of`` (a resumed
        search); a checkpoint is written after each target but the last (outer_done -1)."""
        p = self.p
        if p.mandible is not None:     # the rest state: a contact's lower teeth at rest too
            p.pose_contact(JawState(np.zeros(3), np.zeros(3)))
        rest = p.solver.solve(None)
        rest_fact = rest.factorization()
        z_of = {} if z_of is None else dict(z_of)
        todo = [t for t in p.targets.values() if t.name not in z_of]
        for t in todo:
            u_start = rest.u if t.jaw is None else self._jaw_start(t).u
            self._record("initial", t, u_start, 0.5 * float(np.sum(p.scaled_residual(t, u_start) ** 2)))
            t.control_nodes, z_search = self.find_control_nodes(t, rest_fact)
            # the linear fit, restricted to the control nodes, starts the nonlinear one
            u_linear = rest_fact.solve(p.loads.loads(t.control_nodes, p.force_scale * z_search))
            z_relief, relief_forces = np.zeros_like(z_search), np.zeros(p.model.num_dofs)
            if t.jaw is not None:       # the linear fit's prediction from the jaw-only equilibrium
                u_linear = u_linear + self._jaw_start(t).u
                # a relieved jaw start: its sites join the target's, their point loads kept in
                # the start (held sites then hold them where those loads put them)
                relief = self._jaw_start(t)
                t.control_nodes, z_search, z_relief = self._with_relief(t, z_search, relief)
                relief_forces = relief.forces(p)
            # the site loads: a held site's point load becomes its reaction once it is held;
            # with point forces as the unknowns, the relief's are theirs
            held_sites = self.s.control.control_mode == "displacement"
            z_of[t.name] = z_search if held_sites else z_search + z_relief
            t.u = None
            t.forces = p.loads.loads(t.control_nodes, p.force_scale * z_search) + relief_forces
            # the nonlinear equilibrium of the linear fit starts the fit; where it would
            # crush or tear a tet past the tet barrier, the forces are scaled down until not.
            # A jaw target's forces act on its jaw-only equilibrium (solved from there, and
            # stepped from there if need be, not from rest with the jaw again)
            base = None if t.jaw is None else self._jaw_start(t).u
            result = self._start_equilibrium(t, base)
            scaled, why = 0, set()
            while isinstance(result, SolverError) or p.rejects(t, result):
                why.add("reach their equilibrium" if isinstance(result, SolverError) else "keep every tet above "
                                                                                            "the barrier")
                scaled += 1
                if scaled > 20:
                    raise InputError("optimization settings", f"target {t.name}: even 0.7^20 of the linear fit's "
                                                              f"forces crush or tear a tet past the tet barrier or "
                                                              f"have no equilibrium Newton reaches ({result})")
                z_search = 0.7 * z_search
                z_of[t.name] = z_search if held_sites else z_search + z_relief
                t.forces = p.loads.loads(t.control_nodes, p.force_scale * z_search) + relief_forces
                result = self._start_equilibrium(t, base)
            if scaled:
                self.log(f"  {t.name}: start forces scaled by 0.7^{scaled} to {' and '.join(sorted(why))}")
            t.u, t.result = result.u, result
            if self.s.control.control_mode == "displacement":
                # hold the control nodes where the fitted forces put them (kernel loads: and
                # keep those forces, z = [forces; displacements])
                t.held = True
                d = p.model.node_values(t.u, t.control_nodes) / p.length_scale
                z_of[t.name] = np.concatenate([z_of[t.name], d]) if not p.loads.is_point else d
            if self._fits_jaw(t):
                z_of[t.name] = np.concatenate([z_of[t.name], p.jaw_unknowns(t)])
            self._record("control_search", t, u_linear, float("nan"))
            if t is not todo[-1]:
                self._save(-1, z_of, math.inf)          # a resumed run redoes no searched target
            self.log(f"  {t.name}: {len(t.control_nodes)} control nodes")
        return z_of

    def _with_relief(self, t: TargetState, z_search: np.ndarray, start: Relief) -> tuple:
        """(control nodes, search loads, relief point loads) of jaw target t: its searched sites
        and the relief sites of its jaw start together, each site's loads on the union (zero
        elsewhere); within the control budget the searched sites with the smallest loads give way."""
        if len(start.sites) == 0:
            return t.control_nodes, z_search, np.zeros_like(z_search)
        searched, forces = t.control_nodes, z_search.reshape(-1, 3)
        budget = self.control_budget(t.name)
        shared = np.isin(searched, start.sites)
        others = np.flatnonzero(~shared)
        if budget is not None and len(start.sites) + len(others) > budget:
            keep = others[np.argsort(-np.linalg.norm(forces[others], axis=1), kind="stable")]
            others = keep[:max(budget - len(start.sites), 0)]
        kept = np.sort(np.concatenate([np.flatnonzero(shared), others]))
        nodes = np.union1d(searched[kept], start.sites)
        search = np.zeros((len(nodes), 3))
        relief = np.zeros((len(nodes), 3))
        search[np.searchsorted(nodes, searched[kept])] = forces[kept]
        relief[np.searchsorted(nodes, start.sites)] = start.z.reshape(-1, 3)
        return nodes, search.reshape(-1), relief.reshape(-1)

    @single_threaded_blas()       # one BLAS thread, unless the environment sets them
    def run(self) -> OptimizationResult:
        p, s = self.p, self.s
        self._t0 = time.perf_counter()
        # a run starts from the problem's initial material and fresh targets, never from an
        # earlier run's state (its cached rest-state operators are the same every time)
        p.reset()
        self.progress, self._material_damping, self._jaw_starts, self._jaw_equilibria = [], None, {}, {}
        if self.groups.is_grouped and list(self.groups.first) != list(self.groups.gather(self.groups.mine)):
            self._hand_over(list(self.groups.first), {})      # (an earlier run on this problem moved them)
        cp, searching = self._load_checkpoint()
        if searching:
            searched = self.groups.collective(lambda: None if cp is None else self._restore(cp))
            z_of = self.groups.collective(self._control_search, searched)
            first, previous, status, finished = 0, math.inf, "max_outer_iterations", False
            self._slow = 0
            self._save(0, z_of, previous)
        else:
            z_of = self._restore(cp)
            first, previous, status, finished = cp.outer_done, cp.previous_cost, cp.status, cp.finished
            status = status or "max_outer_iterations"
        if not finished:
            for k in range(first, s.fit.outer_iterations):
                z_of = self._rebalance(z_of, k)
                for t in p.targets.values():
                    t.work = 0.0          # (what this outer iteration's solves cost: _rebalance)
                gamma_f = s.fit.gamma_f * s.fit.gamma_decay**k
                gamma_m = s.fit.gamma_m * s.fit.gamma_decay**k
                kept = self._snapshot(z_of)
                try:
                    if s.fit.joint_fit and s.materials.optimize_materials and len(p.optimized_tets):
                        z_of = self.fit_jointly(z_of, gamma_f, gamma_m, k)
                    else:
                        z_of = self.groups.collective(self._fit_each_target, z_of, gamma_f, k)
                        if s.materials.optimize_materials and len(p.optimized_tets):
                            self.fit_materials(gamma_m, k, gamma_f)
                except SolverError as exc:
                    # keep the best state so far (the one this iteration started from)
                    z_of = self._restore_snapshot(kept)
                    status = f"solver_failed: {exc}"
                    self.log(f"outer iteration {k + 1}: an equilibrium solve failed ({exc}); "
                             f"stopping with the result of the previous iteration")
                    break
                cost = self.total_cost(gamma_f, z_of)
                self.log(f"outer iteration {k + 1}/{s.fit.outer_iterations}: total cost {cost:.5g}")
                # slow: gained less than min_relative_progress; stop after `patience` in a row
                slow = previous - cost < s.fit.min_relative_progress * previous
                self._slow = self._slow + 1 if slow else 0
                stop = self._slow >= s.fit.patience
                if stop:
                    status = "no_progress"
                    if cost > self.total_cost_of(kept, gamma_f):
                        # each LM only lowers its own cost, but a smaller gamma_f can make the
                        # sum larger: keep the better state
                        z_of = self._restore_snapshot(kept)
                        self.log(f"  outer iteration {k + 1} did not lower the cost; keeping the previous state")
                else:
                    previous = min(previous, cost)
                self._save(k + 1, z_of, previous, status if stop else "", finished=stop)
                if stop:
                    break
            if s.fit.outer_iterations == 0 and not p.loads.is_point and s.control.control_mode == "displacement":
                pass      # held kernel sites: the search's equilibrium is the result
            elif s.fit.outer_iterations == 0:
                z_of = self.groups.collective(self._fit_each_target, z_of, s.fit.gamma_f, 0)
            self._save(max(s.fit.outer_iterations, first), z_of, previous, status, finished=True)
        control = {"control_mode": s.control.control_mode, "control_load": s.control.control_load,
                   "control_radius_m": float(p.loads.radius)}
        return OptimizationResult(self._outcomes(z_of), p.model.material, self.progress,
                                  time.perf_counter() - self._t0, status, control)

    def _fit_each_target(self, z_of: dict, gamma_f: float, outer: int) -> dict:
        """E_f of each of this group's targets, one after the other (fit_forces)."""
        z_of = dict(z_of)
        for t in self.p.targets.values():
            z_of[t.name] = self.fit_forces(t, z_of[t.name], gamma_f, outer)
        return z_of

    def _load_checkpoint(self) -> "tuple[checkpoint_io.Checkpoint | None, bool]":
        """This group's checkpoint when resuming (None: start afresh), and whether the run is
        (still) in its control search: some group has no checkpoint or one written during the
        search, and then every group goes through the search (a finished group's is empty).
        Past the search every group must resume from the same outer iteration."""
        m = self.p.model
        if self.resume and self.groups.is_grouped:
            self._adopt_checkpoint_shares()
        cp = self.groups.collective(checkpoint_io.load, self.checkpoint, self._key, m.points, m.tets) \
            if self.resume else None
        states = self.groups.gather(None if cp is None else (cp.outer_done, cp.finished))
        searching = any(s is None or s[0] < 0 for s in states)
        if len(set(states)) > 1 and not (searching and all(s is None or s[0] <= 0 for s in states)):
            raise InputError(self.checkpoint, f"the target groups' checkpoints are at different points "
                                              f"({states}: the run was stopped while saving); run without --resume")
        return cp, searching

    # ------------------------------------------------------------ target groups
    def _rebalance(self, z_of: dict, outer: int) -> dict:
        """Before outer iteration ``outer`` (0-based): from the second on, new shares for the
        groups when the last outer iteration's solver work (``TargetState.work``) says that
        another split lowers the busiest group's by REBALANCE_GAIN (target_groups
        docstring); before the first, the control search's work is only reported."""
        g = self.groups
        if not (g.is_grouped and g.rebalance):
            return z_of
        work = {name: w for part in g.gather({t.name: t.work for t in self.p.targets.values()})
                for name, w in part.items()}
        current, new = g.gather(g.mine), shares(g.names, g.count, work)
        spent = ", ".join(f"{name} {work[name]:.0f}" for name in g.names)
        if outer == 0:
            self.log(f"target groups: the search's solver work (Newton iterations) {spent}")
            return z_of
        if busiest(new, work) > (1.0 - REBALANCE_GAIN) * busiest(current, work):
            self.log(f"target groups kept before outer iteration {outer + 1}: the last one's solver work "
                     f"(Newton iterations) {spent}")
            return z_of
        z_of = self._hand_over(new, z_of)
        self.log(f"target groups rebalanced before outer iteration {outer + 1} by the last one's solver work "
                 f"(Newton iterations) {spent}: busiest group {busiest(current, work):.0f} -> "
                 f"{busiest(new, work):.0f}, now " + "; ".join(", ".join(share) for share in new))
        return z_of

    def _hand_over(self, new: list, z_of: dict) -> dict:
        """Make ``new`` (every group's share) the groups' targets (collective): each target
        that changes groups goes with its state (``FaceProblem.packed_target``) and its z."""
        g, p = self.groups, self.p
        mine = tuple(new[g.index])
        leaving = {t.name: (p.packed_target(t), z_of.get(t.name)) for t in p.targets.values() if t.name not in mine}
        arriving = {name: state for part in g.gather(leaving) for name, state in part.items() if name in mine}
        p.take_targets(mine, {name: state for name, (state, _) in arriving.items()})
        g.mine = mine
        kept = {name: z for name, z in z_of.items() if name in mine}
        kept.update({name: z for name, (_, z) in arriving.items() if z is not None})
        return {name: kept[name] for name in mine if name in kept}

    def _adopt_checkpoint_shares(self) -> None:
        """A resumed grouped run holds the shares its groups' checkpoints were written with
        (a rebalanced run's are not the first split's); nothing to adopt when a group has no
        checkpoint or they do not split the targets."""
        g = self.groups
        held = g.gather(checkpoint_io.target_names(self.checkpoint))
        if any(names is None for names in held) or sorted(n for names in held for n in names) != sorted(g.names):
            return
        order = {name: i for i, name in enumerate(g.names)}
        new = [tuple(sorted(names, key=order.get)) for names in held]
        if new != list(g.gather(g.mine)):
            self._hand_over(new, {})

    def _outcomes(self, z_of: dict) -> dict[str, TargetOutcome]:
        """Each target's outcome at the final state (a state resumed after the search
        only gets its equilibrium first)."""
        p = self.p
        outcomes = {}
        for t in p.targets.values():
            if t.u is None:    # resumed after the search only: no equilibrium yet
                if t.held:
                    kernel = p.holds_kernel_sites(t)
                    held = self._held_of(t, z_of[t.name])
                    t.u = p.solve_target(t, t.forces if kernel else None, robust=True, held=held).u
                    if not kernel:
                        t.forces = p.reaction_forces(t.u, p.control_dofs(t.control_nodes))
                else:
                    t.u = p.solve_target(t, t.forces, robust=True).u
            pos = p.skin_positions(t.u)
            site_forces = p.force_scale * self._scaled_site_forces(t, t.forces, z_of[t.name])
            outcomes[t.name] = TargetOutcome(
                t.name, t.control_nodes.copy(), site_forces.reshape(-1, 3),
                p.model.node_values(t.u, t.control_nodes).reshape(-1, 3).copy(), t.u.copy(), pos,
                vertex_errors_cm(pos, t.positions), None if t.jaw is None else dataclasses.replace(t.jaw))
            outcomes[t.name].site_checks = self._site_checks(t, outcomes[t.name])
        return outcomes

    def _site_checks(self, t: TargetState, o: TargetOutcome) -> dict:
        """The control sites' health at a target's outcome (collective on the model's ranks):
        the unstable modes with the sites held (0: a state playback, which holds them, can
        stay at) and, with kernel sites, the largest force they need beyond their kernel
        loads (N; small at a kernel-load equilibrium)."""
        p = self.p
        p.pose_contact(t.jaw)              # (a contact's teeth at this target's pose)
        checks = {"unstable_modes_sites_held": p.held_negative_pivots(o.control_nodes, o.u)}
        if p.holds_kernel_sites(t):
            reactions = p.site_reactions(t, o.u, p.loads.loads(o.control_nodes, o.forces))
            checks["largest_site_reaction_n"] = float(np.linalg.norm(reactions.reshape(-1, 3), axis=1).max())
        return checks


def refuse_torn_jaw(p, target: TargetState, u: np.ndarray, candidates: np.ndarray) -> None:
    """Raise when the jaw alone (the target's pose, no control load: state u, m) crushes or
    tears a tet past the tet barrier and no relief (``jaw_relief``) brings it back: the
    fit could not begin from an admissible state; the message says how far past the
    barrier and where, and how many of those tets have held corners only (no load at the
    control candidates ``candidates``, input nodes, moves them), for the scene's author (a
    smaller pose, more free flesh around the jaw, or the target left out).

    Raises
    ------
    InputError
        Naming the target, its jaw angle, the tets past the floor or limits, the smallest J,
        the largest principal stretch and the worst tet's centre (cm).
    """
    barrier = p.barrier
    if barrier is None or barrier.admissible(u):
        return
    J, stretch = barrier.measures(u)           # every tet's, on every rank
    m = p.model
    principal = largest_stretches(m.points, m.tets, m.to_nodal(u))
    past = (J <= barrier.j_floor) | (stretch >= barrier.i_limit) | (principal >= barrier.stretch_limit)
    bad = int(np.count_nonzero(past))
    held = int(np.count_nonzero(past & ~np.isin(m.tets, candidates).any(axis=1)))
    worst = int(np.argmax(principal))
    centre = 100.0 * m.points[m.tets[worst]].mean(axis=0)
    j_min, s_max = float(J.min()), float(principal.max())
    angle = target.jaw.summary()["rotation_deg"]
    raise InputError(f"target {target.name}",
                     f"its jaw pose alone ({angle:.1f} deg, no control load) takes {bad} tets past the tet barrier "
                     f"(smallest J {j_min:.3f}, floor {barrier.j_floor:g}; largest stretch {s_max:.2f}, "
                     f"limit {barrier.stretch_limit:g}, the worst tet at x y z = {centre[0]:.1f} {centre[1]:.1f} "
                     f"{centre[2]:.1f} cm), {held} of them between held nodes only, and no load at the control "
                     f"candidates brings them back: no start of the force fit is admissible; pose the jaw less far, "
                     f"free more flesh around it ([jaw] gap_m) or leave the target out")
