"""Newton's method on an energy, as a descent (the direction) composed with a search (the
step), with one result type. The quasi-static solve (``fenics_face.solvers.quasi_static``) and the
dynamics step (``fenics_face.playback.dynamics``) are problems it solves, on one rank or many.

A problem (``EnergyProblem``) is an energy Phi(u) of a dof array u, its gradient g (zero
on the held dofs) and its tangent K (held rows and columns identity). Newton stops when
||g|| <= rtol * scale + atol, scale the size of the terms g balances (its ``Gradient``).

The descent (``TangentDescent``) solves K du = -g:

* exactly: factor K (``linear_solver.Factorization``: CHOLMOD's LL^T, or MUMPS' LDL^T
  where K is not positive definite or on several ranks), the first direction of every
  solve and whenever Newton is out of its stride (below);
* inexactly (``inexact=True``), while Newton is in its stride (the last step was a full
  one and lowered the residual): conjugate gradients on the current K, preconditioned by
  the factorization kept from an earlier iterate of the same solve, to the relative linear
  tolerance eta_k of Eisenstat and Walker's choice 2 (``forcing_term``), never tighter than
  half the convergence tolerance: loose far from the solution, where an exact direction is
  wasted, and tight near it, so convergence stays quadratic. Each CG iteration costs one
  back-substitution and one product with K, a small fraction of a refactorization. When CG
  gives up (K or the kept factorization is not positive definite, or more than
  ``max_cg_iterations`` products would be needed) K is factored: that direction is exact
  and the new factorization preconditions the ones after it. The kept factorization lives
  for one solve only, so a solve's result depends on its inputs alone.

A direction that is not a descent one (K is indefinite far from rest) is replaced by one
from a tangent shifted towards positive definiteness, unless the descent is ``indefinite``
(for ResidualSearch).

The search (``EnergySearch``) backtracks (Armijo) on Phi, or, once the change of Phi is
lost in round-off near the solution, on ||g||. With ``full_step_rules`` (the companion of
inexact directions): in stride, a full step that halves the residual is taken without the
energy test (its gradient is the next iteration's, so it costs nothing), and a full step
that overshoots the minimum of Phi along its direction is pulled back to the cubic
interpolant's minimizer. ``ResidualSearch`` backtracks on ||g|| instead: composed with an
``indefinite`` descent it converges to the equilibrium next to the start, a minimum of Phi
or a saddle (an optimizer's trial state, stable only with its control sites held).

A problem with contact (``max_step``, e.g. ``contact_term.ContactTerm.max_step``) caps
every step first: both searches start from the collision-free step alpha_max <= 1 along
du instead of 1 (the barrier is infinite where surfaces touch, but a step can jump past
it: the energy beyond a crossing is finite again), and a capped step is not a full one
(the full-step rules apply to alpha_max = 1 only). Without ``max_step`` (or None) every
operation is the same as with no cap.

``Newton(descent, search).run(...)`` never returns NaN and never raises for a hard case: its
``NewtonResult`` has a ``status`` ("converged", or why it stopped) and the solve's
statistics; ``raise_on_failure()`` turns a failed status into its named SolverError.

``Newton(descent, search, nonlinear="snes")`` runs the same solve by PETSc's SNES newtonls
(``_SnesSolve``: the descent's choices as KSP settings, the search's merit as its "bt" line
search), kept to measure one against the other: docs/physics.md, "What stays hand-written:
Newton and CG", has the figures and why this module's iteration is the default.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ..errors import LineSearchFailed, MaxIterationsReached, NewtonDiverged, NewtonStalled
from .linear_solver import Factorization, configure_cholesky, default_method, preconditioned_cg

#: The status of a NewtonResult and the SolverError each failed one raises.
FAILURES = {"diverged": NewtonDiverged, "line_search_failed": LineSearchFailed,
            "max_iterations": MaxIterationsReached, "stalled": NewtonStalled}


@dataclass
class Gradient:
    """The gradient g of a problem's energy at a point and the size of what it balances.

    Attributes
    ----------
    g
        dPhi/du (N), a dof array, zero on the held dofs.
    scale
        The size (N) of the terms g balances, for the relative convergence test.
    """

    g: np.ndarray
    scale: float


class EnergyProblem(Protocol):
    """What Newton minimizes: an energy of a dof array (this rank's owned dofs, m).

    Attributes
    ----------
    comm
        The communicator the dofs are distributed over (every method is collective).
    free
        bool per dof: the dofs Newton moves (the others are held).
    """

    comm: MPI.Comm
    free: np.ndarray
    #: Optional (absent or None: no cap): ``max_step(u, du) -> float`` in [0, 1], the
    #: longest step along du from u the problem admits (contact's collision-free step).
    #: Optional (absent or None: none): ``projected_tangent(u) -> PETSc.Mat``, the tangent with a
    #: contact's Hessian made positive semi-definite, and ``projected_tangent.differs(u)``:
    #: whether it can differ from ``tangent(u)`` (a pair in contact); Newton's directions
    #: then come from either (``Newton.EXACT_NEAR``).

    def potential(self, u: np.ndarray) -> float:
        """The energy Phi(u) (J), NaN or inf where it is not defined (an inverted tet)."""

    def gradient(self, u: np.ndarray) -> Gradient:
        """dPhi/du at u (N), zero on the held dofs, with its scale."""

    def tangent(self, u: np.ndarray) -> PETSc.Mat:
        """The tangent at u (held rows and columns identity), assembled into the
        problem's PETSc matrix (the same one each call)."""


def dot(comm: MPI.Comm, a: np.ndarray, b: np.ndarray) -> float:
    """a . b over the owned dofs of all ranks.

    Parameters
    ----------
    comm
        The dofs' communicator.
    a, b
        This rank's owned entries of the two dof arrays.

    Returns
    -------
    float
        The inner product (the same on every rank).
    """
    local = float(a @ b)
    return local if comm.size == 1 else comm.allreduce(local, op=MPI.SUM)


def norm(comm: MPI.Comm, a: np.ndarray) -> float:
    """The Euclidean norm of a dof array over all ranks (``dot(comm, a, a)`` ** 0.5)."""
    return math.sqrt(dot(comm, a, a))


def max_step(problem: EnergyProblem, u: np.ndarray, du: np.ndarray) -> float:
    """The step cap of ``problem`` along du from u (its ``max_step``, module docstring): 1.0
    when it has none.

    Parameters
    ----------
    problem
        The energy problem.
    u, du
        The iterate and the direction (dof arrays, m).

    Returns
    -------
    float
        The longest admissible step in [0, 1].
    """
    cap = getattr(problem, "max_step", None)
    return 1.0 if cap is None else float(cap(u, du))


def _all(comm, flag: bool) -> bool:
    return bool(flag) if comm.size == 1 else comm.allreduce(bool(flag), op=MPI.LAND)


def forcing_term(r_norm: float, r_previous: float, eta_max: float) -> float:
    """Relative linear tolerance of the next inexact Newton direction: Eisenstat and
    Walker's choice 2 with gamma = 1, alpha = 2, eta = (|R_k| / |R_k-1|)^2, at most eta_max
    (S. C. Eisenstat, H. F. Walker, SIAM J. Sci. Comput. 17 (1996) 16-32). Their safeguard
    (eta_k >= eta_k-1^2 while that exceeds 0.1) is left out: CG runs only while Newton is
    in its stride, where the safeguard only tightens directions that were good enough.

    Parameters
    ----------
    r_norm, r_previous
        The residual norms (N) at this iterate and the one before.
    eta_max
        The cap.

    Returns
    -------
    float
        The relative tolerance eta_k (eta_max when ``r_previous`` is not positive).
    """
    if r_previous <= 0.0:
        return eta_max
    return min(eta_max, (r_norm / r_previous) ** 2)


@dataclass
class NewtonResult:
    """One Newton solve: its last iterate, how it ended and its statistics.

    Attributes
    ----------
    u
        The last iterate (dof array, m).
    status
        "converged", or a key of FAILURES saying why it stopped.
    message
        Why it stopped, for a failed status ("" otherwise).
    iterations
        Newton iterations.
    residual_history
        ||g|| (N) at every iterate, the start included.
    wall_seconds
        The solve's wall time (s).
    factorizations
        Factorizations of the tangent (directions solved exactly, shifts included).
    cg_iterations
        Preconditioned CG products, over the other directions.
    """

    u: np.ndarray
    status: str
    message: str
    iterations: int
    residual_history: list[float]
    wall_seconds: float
    factorizations: int = 0
    cg_iterations: int = 0
    _problem: EnergyProblem | None = field(default=None, repr=False)
    _factorization: Factorization | None = field(default=None, repr=False)

    @property
    def converged(self) -> bool:
        """Whether the solve met its convergence test."""
        return self.status == "converged"

    def raise_on_failure(self) -> "NewtonResult":
        """This result if it converged.

        Raises
        ------
        SolverError
            The subclass FAILURES names for the status, with the message and the residual
            history.
        """
        if not self.converged:
            raise FAILURES[self.status](self.message, self.residual_history)
        return self

    def factorization(self) -> Factorization:
        """The factorization of the tangent at ``u`` (made on first use, then kept).

        Its rows and columns at the held dofs are identity, so K^-1 b with b zero on the
        held dofs gives a response that is zero there as well."""
        if self._factorization is None:
            self._factorization = Factorization(self._problem.tangent(self.u), copy=True)
        return self._factorization


class TangentDescent:
    """Newton directions K du = -g, exact or (``inexact``) by CG preconditioned with the
    factorization kept from earlier in the solve (module docstring). The factorization
    object is kept across solves (for a tangent of the same pattern); what it factored is not.

    Parameters
    ----------
    inexact
        CG directions while Newton is in its stride (else every direction exact).
    max_cg_iterations
        Most preconditioned CG products of one direction before the tangent is refactored.
    eta_max
        Loosest relative linear tolerance of a CG direction.
    indefinite
        Keep the Newton direction of an indefinite tangent (for ResidualSearch) instead of
        shifting the tangent towards a descent direction.
    """

    def __init__(self, inexact: bool = True, max_cg_iterations: int = 12, eta_max: float = 0.5,
                 indefinite: bool = False):
        self.inexact = inexact
        #: Keep the Newton direction of an indefinite tangent (for ResidualSearch, which
        #: converges to any equilibrium) instead of shifting the tangent towards a descent
        #: direction of the energy (for EnergySearch, which converges to minima only).
        self.indefinite = indefinite
        #: Most preconditioned CG products one direction may take before the tangent is
        #: refactored instead (a refactorization costs about as much as a dozen of them
        #: on the forward benchmark, and a fresh one also speeds up the directions after it).
        self.max_cg_iterations = max_cg_iterations
        #: Loosest relative linear tolerance of a CG direction (the forcing term's cap).
        self.eta_max = eta_max
        self._fact = None
        self._kept = False       # _fact holds a factorization made in this solve, of an unshifted tangent
        self._work = None        # PETSc vectors for products with the tangent
        self._shift = None       # the last shift of this solve that gave a descent direction
        self.factorizations = self.cg_iterations = 0

    def start(self) -> None:
        """Forget what an earlier solve factored (and shifted) and reset the counts."""
        self._kept = False
        self._shift = None
        self.factorizations = self.cg_iterations = 0

    def __call__(self, problem: EnergyProblem, u: np.ndarray, g: np.ndarray, r_norm: float,
                 r_previous: float | None, target: float, in_stride: bool,
                 projected: bool = False) -> np.ndarray:
        """The direction at u (``projected``: from the problem's ``projected_tangent``).

        Parameters
        ----------
        problem, u, g
            The problem, the iterate (m) and its gradient (N).
        r_norm, r_previous
            ||g|| (N) here and at the iterate before (None at the first).
        target
            The convergence tolerance on ||g|| (N), which floors CG's tolerance at half of it.
        in_stride
            The last step was a full one and lowered the residual (CG may be used).

        Returns
        -------
        np.ndarray
            du (m), zero on the held dofs; a descent direction unless ``indefinite``.
        """
        comm = problem.comm
        K = problem.projected_tangent(u) if projected else problem.tangent(u)
        if self._fact is not None and self._fact.A is not K:    # a new matrix: a new factorization
            self._fact.destroy()
            self._fact, self._kept, self._work = None, False, None
        if self.inexact and in_stride and self._kept:
            eta = self.eta_max if r_previous is None else forcing_term(r_norm, r_previous, self.eta_max)
            tol = max(eta * r_norm, 0.5 * target)
            out = preconditioned_cg(lambda v: self._product(K, v, problem.free), -g, self._fact, tol,
                                    self.max_cg_iterations, lambda a, b: dot(comm, a, b))
            self.cg_iterations += out.iterations
            if out.x is not None and _all(comm, np.all(np.isfinite(out.x))) and dot(comm, g, out.x) < 0.0:
                out.x[~problem.free] = 0.0
                return out.x
        if self._fact is None:
            self._fact = Factorization(K, copy=False)
        else:
            self._fact.refactor()
        self._kept = True
        self.factorizations += 1
        du = -self._fact.solve(g)
        finite = _all(comm, np.all(np.isfinite(du)))
        if not (finite and (self.indefinite or dot(comm, g, du) < 0.0)):
            du = self._shifted(problem, K, g)
        du[~problem.free] = 0.0
        return du

    def _shifted(self, problem, K, g) -> np.ndarray:
        """A descent direction from K + s I, s raised about tenfold until it is one (or -g /
        max |diagonal| if none is). The first s is 1e-3 of the mean |diagonal|, or, after a
        shifted direction earlier in the solve, a tenth of the last increment that gave it: the
        tangents of consecutive iterates are alike, so the search for s starts next to the
        last one instead of three or four refactorizations below it (Nocedal and Wright,
        Numerical Optimization, Algorithm 3.3, with the shift remembered)."""
        comm = problem.comm
        diag = np.abs(K.getDiagonal().getArray())
        total = float(diag.sum()) if comm.size == 1 else comm.allreduce(float(diag.sum()), op=MPI.SUM)
        count = len(diag) if comm.size == 1 else comm.allreduce(len(diag), op=MPI.SUM)
        shift = 1e-3 * total / max(count, 1) if self._shift is None else 0.1 * self._shift
        self._kept = False      # a shifted tangent's factorization preconditions nothing
        for _ in range(12):
            K.shift(shift)      # (added to the shifts before: s, 11 s, 111 s, ...)
            self._fact.refactor()
            self.factorizations += 1
            du = -self._fact.solve(g)
            if _all(comm, np.all(np.isfinite(du))) and dot(comm, g, du) < 0.0:
                self._shift = shift
                return du
            shift *= 10.0
        largest = float(diag.max(initial=0.0))
        largest = largest if comm.size == 1 else comm.allreduce(largest, op=MPI.MAX)
        return -g / largest

    def _product(self, K, v: np.ndarray, free: np.ndarray) -> np.ndarray:
        """K v for the tangent last assembled (v zero on the held dofs), zero on the held dofs."""
        if self._work is None:
            self._work = K.createVecs()
        x, y = self._work
        x.getArray()[:] = v
        K.mult(x, y)
        out = y.getArray().copy()
        out[~free] = 0.0
        return out


@dataclass
class Step:
    """An accepted point, with its potential and gradient when the search computed them."""

    u: np.ndarray
    potential: float | None
    gradient: Gradient | None
    full: bool                   # a full Newton step (or its overshoot refinement)


class EnergySearch:
    """Backtracking on the energy along a descent direction (module docstring)."""

    MERIT = "energy"

    #: Armijo's sufficient-decrease constant.
    ARMIJO = 1e-4
    #: Step halvings tried before the search gives up.
    MAX_HALVINGS = 30
    #: A full step whose energy slope at its end is above this fraction of the (absolute)
    #: slope at its start has overshot the energy minimum along the direction.
    OVERSHOOT_SLOPE = 0.1

    def __init__(self, full_step_rules: bool = True):
        self.full_step_rules = full_step_rules

    def __call__(self, problem: EnergyProblem, u, du, g, r_norm: float, phi: float | None,
                 in_stride: bool) -> Step | None:
        """The accepted point along du from u.

        Parameters
        ----------
        problem, u, du
            The problem, the iterate (m) and the direction (m).
        g, r_norm
            The gradient at u (N) and its norm.
        phi
            The potential at u (J) if known, else None.
        in_stride
            The last step was a full one and lowered the residual (the full-step rules apply).

        Returns
        -------
        Step or None
            The accepted point, or None if no step lowered the energy.
        """
        comm = problem.comm
        alpha_max = max_step(problem, u, du)
        if self.full_step_rules and in_stride and alpha_max == 1.0:
            trial = u + du
            grad = problem.gradient(trial)
            if norm(comm, grad.g) <= 0.5 * r_norm:
                return Step(trial, None, grad, True)
        if phi is None:
            phi = problem.potential(u)
        slope = dot(comm, g, du)
        found = self.backtrack(problem, u, du, slope, r_norm, phi, alpha_max)
        if found is None:
            return None
        trial, phi_trial, alpha = found
        if alpha == 1.0 and self.full_step_rules:
            return self.refine_overshoot(problem, u, du, slope, phi, trial, phi_trial)
        return Step(trial, phi_trial, None, alpha == 1.0)

    def backtrack(self, problem: EnergyProblem, u, du, slope: float, r_norm: float, phi0: float,
                  alpha_max: float = 1.0):
        """(point, potential, step length) of the first of the steps a, a/2, a/4, ... (a =
        ``alpha_max``, the problem's step cap) that passes Armijo's test, or, when the change
        of the potential is lost in round-off, lowers the residual norm; None if none of
        MAX_HALVINGS does."""
        alpha = alpha_max
        for _ in range(self.MAX_HALVINGS):
            trial = u + alpha * du
            phi = problem.potential(trial)
            if math.isfinite(phi):
                if phi <= phi0 + self.ARMIJO * alpha * slope:
                    return trial, phi, alpha
                if abs(phi - phi0) <= 1e-11 * max(abs(phi0), 1e-300) + 1e-14:
                    if norm(problem.comm, problem.gradient(trial).g) < r_norm:
                        return trial, phi, alpha
            alpha *= 0.5
        return None

    def refine_overshoot(self, problem: EnergyProblem, u, du, slope0: float, phi0: float, trial,
                         phi1: float) -> Step:
        """After a full step u -> trial = u + du that passed the Armijo test: if the energy
        is rising again at its end (slope phi'(1) = g(trial).du > OVERSHOOT_SLOPE |phi'(0)|),
        the minimum along du lies well inside the step, as after the first step of a point
        load from rest; the cubic through phi(0), phi'(0), phi(1), phi'(1) estimates it
        (Nocedal and Wright, Numerical Optimization, eq. 3.59), and that point is taken if
        its energy is lower still. The gradient at ``trial`` is needed for phi'(1) and is
        the next iteration's when ``trial`` is kept, so the test costs nothing unless it
        refines."""
        grad = problem.gradient(trial)
        slope1 = dot(problem.comm, grad.g, du)
        kept = Step(trial, phi1, grad, True)
        if not (math.isfinite(slope1) and slope1 > self.OVERSHOOT_SLOPE * abs(slope0)):
            return kept
        d1 = slope0 + slope1 + 3.0 * (phi0 - phi1)
        d2 = math.sqrt(max(d1 * d1 - slope0 * slope1, 0.0))
        a = 1.0 - (slope1 + d2 - d1) / (slope1 - slope0 + 2.0 * d2)
        if not (math.isfinite(a) and a <= 0.9):
            return kept
        inner = u + max(a, 0.1) * du
        phi_inner = problem.potential(inner)
        if math.isfinite(phi_inner) and phi_inner < phi1:
            return Step(inner, phi_inner, None, True)
        return kept


class ResidualSearch:
    """Backtracking on the residual norm ||g|| along the Newton direction: converges to the
    equilibrium next to the start whether it is an energy minimum or a saddle (an
    equilibrium that is stable only with more nodes held, as an optimizer's trial point
    whose control sites playback holds). With an exact direction, ||g(u + a du)|| =
    (1 - a) ||g|| + O(a^2), so a short enough step always passes."""

    MERIT = "residual norm"
    #: Sufficient decrease of ||g||, relative to the step length.
    DECREASE = 1e-4
    MAX_HALVINGS = 30

    def __call__(self, problem: EnergyProblem, u, du, g, r_norm: float, phi: float | None,
                 in_stride: bool) -> Step | None:
        """The first of the points u + a du, u + a du/2, ... (a the problem's step cap,
        ``max_step``, 1 without one) whose residual norm is below (1 - DECREASE a) r_norm
        (arguments as EnergySearch's; ``phi`` and ``in_stride`` are not used).

        Returns
        -------
        Step or None
            The accepted point, or None if none of MAX_HALVINGS steps lowered ||g||.
        """
        alpha = max_step(problem, u, du)
        for _ in range(self.MAX_HALVINGS):
            trial = u + alpha * du
            grad = problem.gradient(trial)
            r_trial = norm(problem.comm, grad.g)
            if math.isfinite(r_trial) and r_trial <= (1.0 - self.DECREASE * alpha) * r_norm:
                return Step(trial, None, grad, alpha == 1.0)
            alpha *= 0.5
        return None


NONLINEAR = ("hand", "snes")


class Newton:
    """Newton's method: a descent composed with a search (module docstring).

    Parameters
    ----------
    descent
        The directions (exact, or inexact by preconditioned CG).
    search
        The step along them (on the energy, or on the residual norm).
    nonlinear
        "hand" (the default): this module's iteration; "snes": PETSc's SNES newtonls
        configured to match (``_SnesSolve``): the same problem, convergence test and held
        dofs, the descent's choices as KSP settings and the search's merit as its line search.
    """

    def __init__(self, descent: TangentDescent, search: EnergySearch | ResidualSearch,
                 nonlinear: str = "hand"):
        if nonlinear not in NONLINEAR:
            raise ValueError(f"nonlinear must be one of {NONLINEAR}, got {nonlinear!r}")
        self.descent = descent
        self.search = search
        self.nonlinear = nonlinear

    def run(self, problem: EnergyProblem, u: np.ndarray, *, rtol: float = 1e-10, atol: float = 0.0,
            max_iterations: int = 50, stall_window: int | None = None) -> NewtonResult:
        """Minimize the problem's energy from u (held dofs already at their values).

        Converged when ||g|| <= rtol * scale + atol (or g = 0). Converging Newton halves the
        residual every iteration or two; near a limit point or through collapsing tets it
        wanders instead, and an optimizer's trial point is better rejected at once than
        after the whole cap (``stall_window``).

        Parameters
        ----------
        problem
            The energy problem.
        u
            The start (dof array, m).
        rtol, atol
            Relative (to the gradient's scale) and absolute (N) tolerances on ||g||.
        max_iterations
            The iteration cap (status "max_iterations").
        stall_window
            Give up (status "stalled") when the residual has not halved over that many
            iterations; None: never.

        Returns
        -------
        NewtonResult
            The solve, converged or not (it never raises for a hard case, never returns NaN).
        """
        with np.errstate(over="ignore", invalid="ignore"):    # overflow: inf, then a failed status
            if self.nonlinear == "snes":
                return _SnesSolve(problem, self.descent, self.search.MERIT == "energy").run(
                    u, rtol, atol, max_iterations, stall_window)
            return self._run(problem, u, rtol, atol, max_iterations, stall_window)

    #: With a problem's ``projected_tangent`` (a contact: its barrier's exact Hessian is
    #: indefinite where skin slides along a surface, and where that makes the tangent nearly
    #: singular exact directions grow far past the collision-free step), the directions
    #: come from the projected tangent while the residual is above EXACT_NEAR times the
    #: tolerance and from the exact one below it (quadratic convergence at the end), and a
    #: step shorter than SHORT_STEP of its direction is taken again along the other one.
    EXACT_NEAR = 1.0e3
    SHORT_STEP = 0.1

    def _run(self, problem, u, rtol, atol, max_iterations, stall_window) -> NewtonResult:
        t0 = time.perf_counter()
        comm = problem.comm
        self.descent.start()
        history: list[float] = []
        phi, grad, full_step = None, None, False
        status, message = "max_iterations", ""
        for it in range(max_iterations + 1):
            if grad is None:
                grad = problem.gradient(u)
            r_norm = norm(comm, grad.g)
            history.append(r_norm)
            if not math.isfinite(r_norm):
                status, message = "diverged", f"residual became non-finite at Newton iteration {it}"
                break
            target = rtol * grad.scale + atol
            if r_norm <= target or r_norm == 0.0:
                status = "converged"
                break
            if it == max_iterations:
                message = (f"Newton reached its cap of {max_iterations} iterations with residual "
                           f"{r_norm:.3e} N (tolerance {rtol:.1e} relative)")
                break
            if stall_window is not None and it >= stall_window and r_norm > 0.5 * history[-1 - stall_window]:
                status = "stalled"
                message = (f"Newton stalled: the residual {r_norm:.3e} N did not halve over {stall_window} "
                           f"iterations")
                break
            in_stride = full_step and r_norm < history[-2]
            r_previous = history[-2] if it else None
            projection = getattr(problem, "projected_tangent", None)
            both = projection is not None and projection.differs(u)
            projected = both and r_norm > self.EXACT_NEAR * target
            du = self.descent(problem, u, grad.g, r_norm, r_previous, target, in_stride, projected=projected)
            step = self.search(problem, u, du, grad.g, r_norm, phi, in_stride)
            if both and _short(comm, step, u, du, self.SHORT_STEP):       # the other direction
                du = self.descent(problem, u, grad.g, r_norm, r_previous, target, False, projected=not projected)
                step = self.search(problem, u, du, grad.g, r_norm, phi, False) or step
            if step is None:
                status = "line_search_failed"
                message = (f"no step along the Newton direction lowered the {self.search.MERIT} "
                           f"(residual {r_norm:.3e} N)")
                break
            u, phi, grad, full_step = step.u, step.potential, step.gradient, step.full
        return NewtonResult(u, status, message, len(history) - 1, history, time.perf_counter() - t0,
                            self.descent.factorizations, self.descent.cg_iterations, problem)


def _short(comm, step, u: np.ndarray, du: np.ndarray, fraction: float) -> bool:
    """True when ``step`` is None or went less than ``fraction`` of the direction du from u."""
    if step is None:
        return True
    return norm(comm, step.u - u) < fraction * norm(comm, du)


class _SnesSolve:
    """One solve by PETSc's SNES newtonls (``Newton(..., nonlinear="snes")``).

    The problem's gradient is SNES's function and, with an energy merit, its potential the
    objective of the "bt" line search (backtracking on it; without one, on ||g||^2). The
    convergence test is Newton.run's (||g|| <= rtol * scale + atol, the stall window, the
    iteration cap). Directions: exact (KSP preonly, PC cholesky: CHOLMOD on one rank, MUMPS
    LDL^T on several or where CHOLMOD finds the tangent not positive definite), or with an
    inexact descent KSP cg on the current tangent K, preconditioned by the factorization of
    a copy K_old (``setOperators(K, K_old)``) refreshed only when the last CG direction
    failed or took more than ``max_cg_iterations`` products, or the residual did not fall,
    to Eisenstat-Walker's choice-2 tolerance (capped at ``eta_max``, floored at half the
    convergence tolerance). No shift of an indefinite tangent: a direction that is not a
    descent one can end the solve ("line_search_failed").

    The solve runs in legs, each a SNES on the same vectors, matrices and preconditioner (the
    factorization is carried to the next leg's KSP; a KSP is never moved to another SNES:
    its Eisenstat-Walker hooks point at the SNES that made it): the energy's
    change along a Newton step, about ||g||^2 / (2 lambda_min), is lost in the round-off of
    its assembly once the residual is below ROUND_OFF_RESIDUAL of its scale, where bt on
    the energy would fail, so a leg on the energy ends there and the next backtracks on
    ||g||^2 (EnergySearch does the same when it sees the round-off); a leg whose CHOLMOD
    factorization fails (K not positive definite) is followed by one with MUMPS' LDL^T.
    """

    PREFIX = "fenics_face_snes_"
    ROUND_OFF_RESIDUAL = 1e-6

    def __init__(self, problem: EnergyProblem, descent: TangentDescent, energy_merit: bool):
        self.problem, self.descent, self.energy_merit = problem, descent, energy_merit
        self.method = default_method(problem.comm.size)
        self.history: list[float] = []
        self.scale = 0.0
        self.factorizations = self.linear_iterations = 0
        self.status, self.message = "max_iterations", ""
        self.leg_done = False
        self._assembled_at: np.ndarray | None = None
        # the last CG direction's (converged reason, iterations), carried over a new leg
        self._last_direction: tuple[int, int] | None = None

    def function(self, snes, x, f) -> None:
        grad = self.problem.gradient(x.getArray(readonly=True).copy())
        f.getArray()[:] = grad.g
        self.scale = grad.scale

    def objective(self, snes, x) -> float:
        phi = self.problem.potential(x.getArray(readonly=True).copy())
        return phi if math.isfinite(phi) else math.inf

    def jacobian(self, snes, x, J, P) -> None:
        """Assemble K (= J) at x; refactor (copy K into P) unless the kept factorization of
        P still serves a CG direction (class docstring)."""
        if self._assembled_at is None:
            self.problem.tangent(x.getArray(readonly=True).copy())
        self._assembled_at = None           # (run() assembled K at the start)
        ksp = snes.getKSP()
        h = self.history
        last = self._last_direction or (ksp.getConvergedReason(), ksp.getIterationNumber())
        self._last_direction = None
        lagged = (self.descent.inexact and self.factorizations > 0 and last[0] > 0
                  and last[1] <= self.descent.max_cg_iterations
                  and len(h) >= 2 and h[-1] < h[-2])
        if self.descent.inexact:
            ksp.setTolerances(atol=0.5 * self.target)
        if not lagged:
            _copy_values(J, P)
            self.factorizations += 1

    @property
    def target(self) -> float:
        return self.rtol * self.scale + self.atol

    def converged(self, snes, it, norms) -> int:
        """Newton.run's test on ||g|| (SNES's fnorm), with its statuses; ends a leg on the
        energy where its change is round-off (class docstring)."""
        reason = PETSc.SNES.ConvergedReason
        r_norm = float(norms[2])
        self.history.append(r_norm)
        n = len(self.history) - 1
        if not math.isfinite(r_norm):
            self.status, self.message = "diverged", f"residual became non-finite at Newton iteration {n}"
            return reason.DIVERGED_FNORM_NAN
        if r_norm <= self.target or r_norm == 0.0:
            self.status = "converged"
            return reason.CONVERGED_FNORM_ABS
        if n >= self.max_iterations:
            self.message = (f"Newton reached its cap of {self.max_iterations} iterations with residual "
                            f"{r_norm:.3e} N (tolerance {self.rtol:.1e} relative)")
            return reason.DIVERGED_MAX_IT
        w = self.stall_window
        if w is not None and n >= w and r_norm > 0.5 * self.history[-1 - w]:
            self.status = "stalled"
            self.message = f"Newton stalled: the residual {r_norm:.3e} N did not halve over {w} iterations"
            return reason.DIVERGED_DTOL
        if self.energy_merit and r_norm <= self.ROUND_OFF_RESIDUAL * self.scale:
            self.leg_done = True
            return reason.CONVERGED_ITS
        return reason.ITERATING

    def _snes(self, K: PETSc.Mat, P: PETSc.Mat, f: PETSc.Vec, pc: PETSc.PC | None) -> PETSc.SNES:
        """A SNES for the next leg (on the energy while ``energy_merit``), its KSP on the last
        leg's preconditioner ``pc`` (and its factorization) if given."""
        snes = PETSc.SNES().create(self.problem.comm)
        snes.setOptionsPrefix(self.PREFIX)
        snes.setType("newtonls")
        snes.setFunction(self.function, f)
        snes.setJacobian(self.jacobian, K, P)
        if self.energy_merit:
            snes.setObjective(self.objective)
        snes.setConvergenceTest(self.converged)
        snes.setTolerances(max_it=self.max_iterations, stol=0.0)
        snes.setMaxKSPFailures(10 ** 6)        # a failed CG direction is still tried, then refactored
        options = PETSc.Options(self.PREFIX)
        if not options.hasName("snes_linesearch_type"):
            options["snes_linesearch_type"] = "bt"
        if self.descent.inexact:
            snes.setUseEW(True)
            snes.setParamsEW(version=2, rtol_0=self.descent.eta_max, rtol_max=self.descent.eta_max,
                             gamma=1.0, alpha=2.0, threshold=0.999)
        self._configure_ksp(snes.getKSP(), pc)
        snes.setFromOptions()
        return snes

    def _configure_ksp(self, ksp: PETSc.KSP, pc: PETSc.PC | None) -> None:
        if self.descent.inexact:
            ksp.setType("cg")
            ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
            ksp.setTolerances(rtol=self.descent.eta_max, max_it=self.descent.max_cg_iterations)
        else:
            ksp.setType("preonly")
        if pc is None:
            configure_cholesky(ksp, self.method, self.PREFIX)
        else:
            ksp.setPC(pc)

    def run(self, u: np.ndarray, rtol: float, atol: float, max_iterations: int,
            stall_window: int | None) -> NewtonResult:
        """Newton.run by SNES from u (held dofs already at their values)."""
        t0 = time.perf_counter()
        self.rtol, self.atol = rtol, atol
        self.max_iterations, self.stall_window = max_iterations, stall_window
        K = self.problem.tangent(u)
        self._assembled_at = u
        P = K.convert("aij", PETSc.Mat()) if self.method == "cholmod" else K.duplicate(copy=True)
        x, f = K.createVecs()
        x.getArray()[:] = u
        snes, pc = None, None
        while True:
            snes = self._snes(K, P, f, pc)
            try:
                snes.solve(None, x)
            except PETSc.Error:
                if self.method != "cholmod":
                    raise
                self.method, pc = "mumps", None        # CHOLMOD: K is not positive definite
                P.destroy()
                P = K.duplicate(copy=True)
            else:
                if not self.leg_done:
                    break
                self.energy_merit, self.leg_done = False, False
                ksp = snes.getKSP()
                pc = ksp.getPC()
                self._last_direction = (ksp.getConvergedReason(), ksp.getIterationNumber())
            self.linear_iterations += snes.getLinearSolveIterations()
            self.history.pop()          # the next leg tests its first residual again
            snes.destroy()
        u_out = x.getArray().copy()
        self._finish(snes)
        for obj in (snes, P, x, f):
            obj.destroy()
        cg = self.linear_iterations - self.factorizations if self.descent.inexact else 0
        return NewtonResult(u_out, self.status, self.message, len(self.history) - 1, self.history,
                            time.perf_counter() - t0, self.factorizations, cg, self.problem)

    def _finish(self, snes: PETSc.SNES) -> None:
        """The last leg's linear iterations and, for a failed line search, its status."""
        self.linear_iterations += snes.getLinearSolveIterations()
        if snes.getConvergedReason() == PETSc.SNES.ConvergedReason.DIVERGED_LINE_SEARCH:
            self.status = "line_search_failed"
            merit = "energy" if self.energy_merit else "residual norm"
            self.message = (f"no step along the Newton direction lowered the {merit} "
                            f"(residual {self.history[-1]:.3e} N)")


def _copy_values(K: PETSc.Mat, P: PETSc.Mat) -> None:
    """P's values := K's (the same pattern; P may be AIJ where K is SBAIJ)."""
    if K.getType() == P.getType():
        K.copy(P, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
        return
    fresh = K.convert(P.getType(), PETSc.Mat())   # (converting into P keeps P's old values)
    fresh.copy(P, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
    fresh.destroy()
