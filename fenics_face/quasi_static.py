"""Quasi-static equilibrium of the flesh: Newton's method with a line search on the energy.

Solves  R(u) = dPi/du(u) - f = 0  on the free dofs, with displacement prescribed on the
fixed (and, in playback, driven) nodes and point forces f (N) on chosen nodes.

Newton directions come from the exact tangent (``ufl.derivative`` of the residual),
factored by MUMPS. Each step is accepted by a backtracking line search on the total
potential Pi(u) - f.u (Armijo), or, once the energy change is lost in round-off near the
solution, on the residual norm. A non-descent direction (the tangent can be indefinite far
from rest) is replaced by one from a shifted tangent. The solver never returns NaN: it
converges or raises one of the SolverError subclasses, each saying why.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import compat
from .errors import InputError, LineSearchFailed, MaxIterationsReached, NewtonStalled, NewtonDiverged
from .linear_solver import Factorization
from .model import FleshModel


@dataclass
class SolveResult:
    """Outcome of one equilibrium solve. ``u`` is a dof array (m)."""

    u: np.ndarray
    iterations: int
    residual_history: list[float]
    wall_seconds: float
    _solver: "QuasiStaticSolver" = field(repr=False)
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
        for it in range(max_iterations + 1):
            self.model.set_displacement(u)
            r_int = self.model.assemble_residual().getArray().copy()
            scale = max(f_norm, float(np.linalg.norm(r_int)))
            r = r_int - f
            r[self.constrained_dofs] = 0.0
            r_norm = float(np.linalg.norm(r))
            history.append(r_norm)
            if not math.isfinite(r_norm):
                raise NewtonDiverged(f"residual became non-finite at Newton iteration {it}", history)
            if r_norm <= rtol * scale + atol or r_norm == 0.0:
                return SolveResult(u, it, history, time.perf_counter() - t0, self)
            if it == max_iterations:
                break
            if stall_window is not None and it >= stall_window and r_norm > 0.5 * history[-1 - stall_window]:
                raise NewtonStalled(
                    f"Newton stalled: the residual {r_norm:.3e} N did not halve over {stall_window} "
                    f"iterations", history)
            du = self._direction(r)
            u, phi = self._line_search(u, du, r, f, history, phi)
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

    def _direction(self, r: np.ndarray) -> np.ndarray:
        K = self._K = self.assemble_tangent(self._K)
        if self._newton is None:
            self._newton = Factorization(K, copy=False)
        fact = self._newton
        fact.refactor()
        du = -fact.solve(r)
        if not np.all(np.isfinite(du)) or float(r @ du) >= 0.0:
            # Not a descent direction: shift the tangent towards positive definiteness.
            diag = K.getDiagonal().getArray()
            shift = 1e-3 * float(np.mean(np.abs(diag)))
            for _ in range(12):
                K.shift(shift)
                fact.refactor()
                du = -fact.solve(r)
                if np.all(np.isfinite(du)) and float(r @ du) < 0.0:
                    break
                shift *= 10.0
            else:
                du = -r / float(np.max(np.abs(diag)))
        du[self.constrained_dofs] = 0.0
        return du

    def _line_search(self, u, du, r, f, history, phi0=None) -> tuple[np.ndarray, float]:
        return backtrack_on_energy(u, du, float(r @ du), float(np.linalg.norm(r)),
                                   lambda v: self._potential(v, f),
                                   lambda v: float(np.linalg.norm(self._residual(v, f))), history, phi0)


def energy_line_search(u, du, slope: float, r0: float, potential, residual_norm, history):
    """The accepted point of backtrack_on_energy."""
    return backtrack_on_energy(u, du, slope, r0, potential, residual_norm, history)[0]


def backtrack_on_energy(u, du, slope: float, r0: float, potential, residual_norm, history,
                        phi0: float | None = None) -> tuple[np.ndarray, float]:
    """Backtracking (Armijo) on the potential along a descent direction du: the accepted
    point and its potential (J), which the next line search can take as ``phi0``.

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
                return trial, phi
            if abs(phi - phi0) <= 1e-12 * max(abs(phi0), 1e-300) * 10 + 1e-14:
                if residual_norm(trial) < r0:
                    return trial, phi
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
