"""Quasi-static equilibrium of the flesh: Newton's method with a line search on the energy.

Solves  R(u) = dPi/du(u) - f = 0  on the free dofs, with displacement prescribed on the
fixed (and, in playback, driven) nodes and point forces f (N) on chosen nodes.

Newton directions solve K(u) du = -R with the exact tangent (``ufl.derivative`` of the
residual), an inexact Newton method:

* the first direction of a solve factors K (MUMPS LDL^T);
* while Newton is in its stride (the last step was a full one and lowered the residual),
  the next direction is found by conjugate gradients on the current K, preconditioned by
  the factorization kept from an earlier iterate of the same solve, to the relative linear
  tolerance eta_k of Eisenstat and Walker's choice 2 (eta_k = (|R_k| / |R_k-1|)^2, at most
  ETA_MAX; ``forcing_term``) but never tighter than half the convergence tolerance: loose
  far from the solution, where an exact direction is wasted, and tight near it, so
  convergence stays quadratic. Each CG iteration costs one back-substitution and one
  product with K, a small fraction of a refactorization;
* out of stride (a step cut back by the line search, a residual that rose: inversion,
  limit points), and when CG gives up (the tangent or the kept factorization is not
  positive definite, or CG would need more than ``max_cg_iterations`` products), the
  current K is factored: that direction is exact and the new factorization preconditions
  the directions after it.

The kept factorization lives for one solve only, so a solve's result depends on its
inputs alone, not on what the solver solved before.

Each step is accepted by a backtracking line search on the total potential Pi(u) - f.u
(Armijo), or, once the energy change is lost in round-off near the solution, on the
residual norm; in stride, a full step that halves the residual is taken without the
energy test, and a full step that overshoots the energy minimum along its direction is
pulled back to the cubic interpolant's minimizer (``_refine_overshoot``).
``inexact_directions = False`` gives plain Newton: every direction exact, the plain line
search. A non-descent direction (the tangent can be indefinite far from rest) is
replaced by one from a shifted tangent. The solver never returns NaN: it converges or
raises one of the SolverError subclasses, each saying why.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import compat
from .errors import InputError, LineSearchFailed, MaxIterationsReached, NewtonStalled, NewtonDiverged
from .linear_solver import Factorization, preconditioned_cg
from .model import FleshModel


@dataclass
class SolveResult:
    """Outcome of one equilibrium solve. ``u`` is a dof array (m)."""

    u: np.ndarray
    iterations: int
    residual_history: list[float]
    wall_seconds: float
    _solver: "QuasiStaticSolver" = field(repr=False)
    factorizations: int = 0      # MUMPS factorizations made by this solve (directions solved exactly)
    cg_iterations: int = 0       # preconditioned CG products, over the other directions
    _factorization: Factorization | None = field(default=None, repr=False)

    def factorization(self) -> Factorization:
        """MUMPS factorization of the tangent at the converged u (made on first use, then kept).

        Its rows and columns at constrained dofs are identity, so K^-1 b with b zero on
        the constrained dofs gives a response that is zero there as well.
        """
        if self._factorization is None:
            self._solver.model.set_displacement(self.u)
            self._factorization = Factorization(self._solver.assemble_tangent(), copy=False)
        return self._factorization


class QuasiStaticSolver:
    """Newton solver for one FleshModel with a fixed set of constrained nodes.

    ``constrained_nodes`` (input node ids) have prescribed displacement (zero unless given
    per solve): the skull layer, and in playback the driven control nodes too.
    """

    def __init__(self, model: FleshModel, constrained_nodes: np.ndarray):
        self.model = model
        self.constrained_nodes = np.unique(np.asarray(constrained_nodes, dtype=np.int64))
        self.constrained_dofs = model.node_dofs(self.constrained_nodes)
        import dolfinx.fem

        zero = dolfinx.fem.Function(model.V)
        blocks = model.node_to_block[self.constrained_nodes]
        self.bcs = [compat.dirichlet_bc_blocks(model.V, blocks, zero)]
        self.free_mask = np.ones(model.num_dofs, dtype=bool)
        self.free_mask[self.constrained_dofs] = False
        # One tangent matrix and one factorization object for all Newton steps: the
        # tangent keeps its sparsity pattern, so MUMPS redoes only the numerical
        # factorization. Made on first use (a subclass may extend the constraint set).
        self._K = None
        self._newton = None
        self._kept = False          # _newton holds a factorization made in this solve
        self._Kv = None             # PETSc work vectors for products with the tangent
        self._counts = [0, 0]       # factorizations, CG iterations in this solve

    #: Most preconditioned CG products one Newton direction may take before the tangent is
    #: refactored instead. On the 13,700-tet benchmark box a refactorization costs about
    #: as much as 14 CG iterations (bench forward), and a fresh one also speeds up the
    #: directions after it.
    max_cg_iterations = 12
    #: False: every direction exact, one factorization per Newton iteration (plain Newton,
    #: as the distributed solver of fenics_face.parallel does it).
    inexact_directions = True
    #: Loosest relative linear tolerance of a CG direction (the forcing term's cap).
    ETA_MAX = 0.5

    # ------------------------------------------------------------------
    def _potential(self, u: np.ndarray, f: np.ndarray) -> float:
        self.model.set_displacement(u)
        return self.model.energy() - float(f @ u)

    def _residual(self, u: np.ndarray, f: np.ndarray) -> np.ndarray:
        self.model.set_displacement(u)
        r = self.model.assemble_residual().getArray().copy() - f
        r[self.constrained_dofs] = 0.0
        return r

    def solve(self, forces: np.ndarray | None = None, *, u0: np.ndarray | None = None,
              prescribed: np.ndarray | None = None, rtol: float = 1e-10, atol: float = 0.0,
              max_iterations: int = 50, stall_window: int | None = None) -> SolveResult:
        """Equilibrium for dof-array forces (N) and prescribed constrained displacements (m).

        ``u0`` warm-starts Newton (its constrained entries are overwritten by ``prescribed``).
        Converged when ||R_free|| <= rtol * scale + atol (N), scale = the larger of ||f|| and
        the norm of the internal forces at the current iterate (reactions included); both
        scale with the load, so tiny loads are solved as accurately as large ones. With no
        load at all the rest state is returned at once.

        ``stall_window``: give up (NewtonStalled) when the residual has not halved over that
        many iterations. Converging Newton halves it every iteration or two; near a limit
        point or through collapsing tets it wanders instead, and an optimizer's trial point
        is better rejected at once than after the whole cap.
        """
        t0 = time.perf_counter()
        n = self.model.num_dofs
        f = np.zeros(n) if forces is None else np.asarray(forces, dtype=np.float64).copy()
        f = _dof_array(f, n, "forces")
        f[self.constrained_dofs] = 0.0
        u = np.zeros(n) if u0 is None else _dof_array(u0, n, "initial displacement u0").copy()
        if prescribed is not None:
            p = _dof_array(prescribed, n, "prescribed displacement")
            u[self.constrained_dofs] = p[self.constrained_dofs]
        else:
            u[self.constrained_dofs] = 0.0

        history: list[float] = []
        f_norm = float(np.linalg.norm(f))
        phi = None  # potential at u, once a line search has evaluated it
        self._kept = False
        self._counts = [0, 0]
        eta = self.ETA_MAX
        full_step = False  # the last step was a full Newton step (or its refinement)
        r_int = None  # internal force at u, when testing the last step has assembled it
        for it in range(max_iterations + 1):
            if r_int is None:
                r_int = self._internal_force(u)
            scale = max(f_norm, float(np.linalg.norm(r_int)))
            r = r_int - f
            r[self.constrained_dofs] = 0.0
            r_norm = float(np.linalg.norm(r))
            history.append(r_norm)
            if not math.isfinite(r_norm):
                raise NewtonDiverged(f"residual became non-finite at Newton iteration {it}", history)
            target = rtol * scale + atol
            if r_norm <= target or r_norm == 0.0:
                return SolveResult(u, it, history, time.perf_counter() - t0, self, *self._counts)
            if it == max_iterations:
                break
            if stall_window is not None and it >= stall_window and r_norm > 0.5 * history[-1 - stall_window]:
                raise NewtonStalled(
                    f"Newton stalled: the residual {r_norm:.3e} N did not halve over {stall_window} "
                    f"iterations", history)
            if it > 0:
                eta = forcing_term(r_norm, history[-2], self.ETA_MAX)
            # CG only while Newton is in its stride: the last step was a full one and
            # lowered the residual. Otherwise (far from the solution, through inversion,
            # near a limit point) each direction is exact, as in plain Newton.
            in_stride = self.inexact_directions and full_step and r_norm < history[-2]
            du = self._direction(r, max(eta * r_norm, 0.5 * target), inexact=in_stride)
            if in_stride:
                # In stride a full step that halves the residual is taken without the
                # energy test: its residual is the next iteration's, so it costs nothing.
                trial = u + du
                r_int = self._internal_force(trial)
                r_trial = r_int - f
                r_trial[self.constrained_dofs] = 0.0
                if float(np.linalg.norm(r_trial)) <= 0.5 * r_norm:
                    u, phi = trial, None
                    continue
            r_int = None
            if phi is None:
                phi = self._potential(u, f)
            trial, phi_trial, alpha = self._line_search(u, du, r, f, history, phi)
            full_step = alpha == 1.0
            if full_step and self.inexact_directions:
                trial, phi_trial, r_int = self._refine_overshoot(u, du, float(r @ du), phi, f, trial, phi_trial)
            u, phi = trial, phi_trial
        raise MaxIterationsReached(
            f"Newton reached its cap of {max_iterations} iterations with residual {history[-1]:.3e} N "
            f"(tolerance {rtol:.1e} relative)", history)

    def assemble_tangent(self, into=None):
        """The tangent at the model's current displacement with the constrained rows and
        columns set to identity, assembled into ``into`` or into a new matrix."""
        if into is None:
            blocks = compat.fully_constrained_blocks(self.model.V, self.bcs)
            into = self.model.constrained_tangent_matrix(blocks)
        return self.model.assemble_tangent_into(into, self.bcs)

    def _direction(self, r: np.ndarray, tol: float, inexact: bool = False) -> np.ndarray:
        """A Newton direction du with ||K du + r|| <= tol (N), K the tangent at the model's
        displacement: with ``inexact``, by preconditioned CG if a factorization of an
        unshifted tangent is kept; else (or if CG gives up) exactly."""
        K = self._K = self.assemble_tangent(self._K)
        if self._kept and inexact:
            out = preconditioned_cg(self._tangent_product, -r, self._newton, tol, self.max_cg_iterations)
            self._counts[1] += out.iterations
            if out.x is not None and np.all(np.isfinite(out.x)) and float(r @ out.x) < 0.0:
                out.x[self.constrained_dofs] = 0.0
                return out.x
        if self._newton is None:
            self._newton = Factorization(K, copy=False)
        else:
            self._newton.refactor()
        self._kept = True
        self._counts[0] += 1
        fact = self._newton
        du = -fact.solve(r)
        if not np.all(np.isfinite(du)) or float(r @ du) >= 0.0:
            # Not a descent direction: shift the tangent towards positive definiteness.
            diag = K.getDiagonal().getArray()
            shift = 1e-3 * float(np.mean(np.abs(diag)))
            for _ in range(12):
                K.shift(shift)
                fact.refactor()
                self._counts[0] += 1
                du = -fact.solve(r)
                if np.all(np.isfinite(du)) and float(r @ du) < 0.0:
                    break
                shift *= 10.0
            else:
                du = -r / float(np.max(np.abs(diag)))
            self._kept = False  # a shifted tangent's factorization preconditions nothing
        du[self.constrained_dofs] = 0.0
        return du

    #: A full step whose energy slope at its end is above this fraction of the (absolute)
    #: slope at its start has overshot the energy minimum along the direction (below).
    OVERSHOOT_SLOPE = 0.1

    def _refine_overshoot(self, u, du, slope0, phi0, f, trial, phi1):
        """After a full step u -> trial = u + du that passed the Armijo test: if the energy
        is rising again at its end (slope phi'(1) = R(trial).du > OVERSHOOT_SLOPE |phi'(0)|),
        the minimum along du lies well inside the step, as after the first step of a point
        load from rest; the cubic through phi(0), phi'(0), phi(1), phi'(1) estimates it
        (Nocedal and Wright, Numerical Optimization, eq. 3.59), and that point is taken if
        its energy is lower still. Returns (point, its potential, internal force there or
        None). The internal force at ``trial`` is needed for phi'(1) and is the next
        iteration's when ``trial`` is kept, so the test costs nothing unless it refines."""
        r_int = self._internal_force(trial)
        g = r_int - f
        g[self.constrained_dofs] = 0.0
        slope1 = float(g @ du)
        if not (math.isfinite(slope1) and slope1 > self.OVERSHOOT_SLOPE * abs(slope0)):
            return trial, phi1, r_int
        d1 = slope0 + slope1 + 3.0 * (phi0 - phi1)
        d2 = math.sqrt(max(d1 * d1 - slope0 * slope1, 0.0))
        a = 1.0 - (slope1 + d2 - d1) / (slope1 - slope0 + 2.0 * d2)
        if not (math.isfinite(a) and a <= 0.9):
            return trial, phi1, r_int
        inner = u + max(a, 0.1) * du
        phi_inner = self._potential(inner, f)
        if math.isfinite(phi_inner) and phi_inner < phi1:
            return inner, phi_inner, None
        return trial, phi1, r_int

    def _internal_force(self, u: np.ndarray) -> np.ndarray:
        self.model.set_displacement(u)
        return self.model.assemble_residual().getArray().copy()

    def _tangent_product(self, v: np.ndarray) -> np.ndarray:
        """K v with the tangent last assembled (v zero on the constrained dofs)."""
        if self._Kv is None:
            self._Kv = self._K.createVecs()
        x, y = self._Kv
        x.getArray()[:] = v
        self._K.mult(x, y)
        out = y.getArray().copy()
        out[self.constrained_dofs] = 0.0
        return out

    def _line_search(self, u, du, r, f, history, phi0=None) -> tuple[np.ndarray, float, float]:
        return backtrack_on_energy(u, du, float(r @ du), float(np.linalg.norm(r)),
                                   lambda v: self._potential(v, f),
                                   lambda v: float(np.linalg.norm(self._residual(v, f))), history, phi0)


def forcing_term(r_norm: float, r_previous: float, eta_max: float) -> float:
    """Relative linear tolerance of the next inexact Newton direction: Eisenstat and
    Walker's choice 2 with gamma = 1, alpha = 2, eta = (|R_k| / |R_k-1|)^2, at most eta_max
    (S. C. Eisenstat, H. F. Walker, SIAM J. Sci. Comput. 17 (1996) 16-32). Their safeguard
    (eta_k >= eta_k-1^2 while that exceeds 0.1) is left out: CG runs only while Newton is
    in its stride (QuasiStaticSolver.solve), where it cost a whole extra Newton iteration
    on the forward benchmark (6 instead of 5) and saved nothing."""
    if r_previous <= 0.0:
        return eta_max
    return min(eta_max, (r_norm / r_previous) ** 2)


def energy_line_search(u, du, slope: float, r0: float, potential, residual_norm, history):
    """The accepted point of backtrack_on_energy."""
    return backtrack_on_energy(u, du, slope, r0, potential, residual_norm, history)[0]


def backtrack_on_energy(u, du, slope: float, r0: float, potential, residual_norm, history,
                        phi0: float | None = None) -> tuple[np.ndarray, float, float]:
    """Backtracking (Armijo) on the potential along a descent direction du: the accepted
    point, its potential (J), which the next line search can take as ``phi0``, and the
    step length taken (1 for the full step).

    ``slope`` is the directional derivative r . du (< 0), ``r0`` the residual norm at u,
    ``phi0`` the potential at u if known; ``potential(v)`` and ``residual_norm(v)``
    evaluate a trial point (serial or MPI-reduced). Near the solution the energy change
    drowns in round-off; then a step that lowers the residual norm is accepted instead.
    """
    if phi0 is None:
        phi0 = potential(u)
    alpha = 1.0
    for _ in range(30):
        trial = u + alpha * du
        phi = potential(trial)
        if math.isfinite(phi):
            if phi <= phi0 + 1e-4 * alpha * slope:
                return trial, phi, alpha
            if abs(phi - phi0) <= 1e-12 * max(abs(phi0), 1e-300) * 10 + 1e-14:
                if residual_norm(trial) < r0:
                    return trial, phi, alpha
        alpha *= 0.5
    raise LineSearchFailed(
        f"no step along the Newton direction lowered the energy (residual {r0:.3e} N)", history)


def _dof_array(values, n: int, what: str) -> np.ndarray:
    """A finite float dof array of length n, or an InputError naming ``what``."""
    a = np.asarray(values, dtype=np.float64)
    if a.shape != (n,):
        raise InputError(what, f"expected a dof array of length {n}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(what, "contains NaN or infinite values")
    return a
