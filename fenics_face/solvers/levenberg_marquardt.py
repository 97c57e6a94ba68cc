"""Levenberg–Marquardt for regularized nonlinear least squares, in NumPy and SciPy.

Minimizes

    C(z) = ½‖r(z)‖² + ½‖Γ z‖²

for a residual function ``r`` whose Jacobian ``J`` is given either as a dense array or
as a matrix-free :class:`scipy.sparse.linalg.LinearOperator` (``matvec`` J·v,
``rmatvec`` Jᵀ·w). Γ (``regularization``) may be ``None``, a scalar γ (meaning γ·I), a
dense array or a ``scipy.sparse`` matrix; it is used only through ``Γ @ v`` and
``Γ.T @ w``.

The solver is three parts and a short driver loop, in the spirit of optimistix (a
solver = a descent + a search + a stopping test):

* the step (descent): the damped, linearized problem

      min_δ ‖J δ + r‖² + ‖Γ (x + δ)‖² + λ ‖δ‖²

  with damping matrix D = I on both paths (so they solve the same subproblem). Dense
  J: the n × n Gram matrix JᵀJ + ΓᵀΓ and its eigendecomposition once per Jacobian,
  then O(n²) per damping value (:class:`_DenseModel`). Operator J
  (:class:`_OperatorModel`): CGLS on [J; Γ; √λ I], one J·v and one Jᵀ·w per inner
  iteration, the gradient Jᵀr computed once per Jacobian; or SciPy's ``lsmr`` /
  ``lsqr`` with ``damp=√λ`` (``inner_solver``; docs/physics.md "The least-squares
  step" measures them against CGLS on the Table 1 fit);
* the damping rule (:class:`NielsenDamping`): with gain ratio ρ = actual / predicted
  reduction, a step with ρ > 0 is accepted and λ ← λ·max(1/3, 1 − (2ρ − 1)³), ν ← 2;
  otherwise λ ← λ·ν, ν ← 2ν. A trial point whose residual is non-finite is a rejected
  step; it marks how far the residual can be evaluated at all (for a forward map, a
  solve that failed), so the first step accepted after such a failure keeps its
  damping instead of shrinking it (Nielsen's shrink would propose the failing step
  length again at once);
* the stopping test (:class:`StoppingTest`): atol on the cost, rtol on the relative
  decrease and on the step length, max_iterations.

Call-order contract (callers rely on it to reuse a forward solve):
``jacobian(x) is called only right after residual(x) was evaluated at that same x``.
The Jacobian is requested only at accepted points (including x0), immediately after
the residual evaluation there, before any callback runs.  It is not requested at the
final point when the run stops there.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import scipy.sparse
from scipy.sparse.linalg import LinearOperator, lsmr, lsqr

__all__ = ["INNER_SOLVERS", "LMResult", "NielsenDamping", "StoppingTest", "levenberg_marquardt"]

#: Nielsen's τ for the initial damping λ0 = τ·max diag(JᵀJ + ΓᵀΓ).
NIELSEN_TAU = 1e-3
#: "stalled" once λ exceeds this factor times the damping of the last accepted step.
STALL_FACTOR = 1e16
#: A step too short to evaluate, made at a damping above the point's Nielsen estimate, is
#: solved again with the damping divided by this (not below the estimate).
DAMPING_RETRY_FACTOR = 10.0
#: The least-squares methods of the operator step.
INNER_SOLVERS = ("cgls", "lsmr", "lsqr")

CONVERGED_STATUSES = ("converged_rtol", "converged_atol", "converged_step")

#: (status, message) of a finished run; None while it goes on.
Stop = tuple[str, str] | None


@dataclass
class LMResult:
    """Outcome of :func:`levenberg_marquardt`.

    ``x`` is the best accepted iterate (accepted steps strictly lower the cost, so
    this is the last accepted one) and ``cost`` is C(x).  ``history`` has one dict per
    accepted iterate, the start included, with keys ``iteration`` (steps tried so
    far), ``cost``, ``wall_seconds`` (``time.perf_counter`` seconds since the start),
    ``damping`` (the λ that produced this iterate; λ0 for the start, NaN if the run
    stopped before any step) and ``step_norm`` (‖δ‖ of that step; 0 for the start).
    ``iterations`` counts proposed steps: accepted, rejected, and a final one that was
    too small to evaluate (``converged_step``).  ``inner_iterations`` counts the
    least-squares iterations of the operator steps; ``jacobian_products`` every J·v
    and Jᵀ·w on the operator path (0 on the dense path).  ``success`` is True exactly
    for the ``converged_*`` statuses.
    """

    x: np.ndarray
    cost: float
    status: str
    message: str
    success: bool
    iterations: int
    accepted: int
    residual_evaluations: int
    jacobian_evaluations: int
    inner_iterations: int
    history: list[dict] = field(default_factory=list)
    jacobian_products: int = 0


# ----------------------------------------------------------------------------- helpers


def _check_tolerance(name: str, value: Any) -> float:
    """Return ``value`` as a float, or raise ValueError naming ``name``."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}") from None
    if not math.isfinite(number) or number < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return number


def _vector(value: Any, length: int, what: str) -> np.ndarray:
    """``value`` as a 1-D float array of the given length, or ValueError naming ``what``."""
    array = np.asarray(value, dtype=float)
    if array.ndim != 1 or array.shape[0] != length:
        raise ValueError(f"{what} must be a vector of length {length}, got shape {array.shape}")
    return array


class _Regularization:
    """Γ seen only through Γ @ v and Γ.T @ w: absent, scalar·I, dense or sparse."""

    def __init__(self, gamma: Any, n: int):
        self.n = n
        self.scale: float | None = None
        self.matrix: Any = None
        if gamma is None:
            return
        if np.ndim(gamma) == 0:
            scale = float(gamma)
            if not math.isfinite(scale):
                raise ValueError(f"regularization must be finite, got {gamma!r}")
            if scale != 0.0:
                self.scale = scale
            return
        if not hasattr(gamma, "shape"):
            gamma = np.asarray(gamma, dtype=float)
        shape = tuple(gamma.shape)
        if len(shape) != 2 or shape[1] != n:
            raise ValueError(f"regularization must have shape (p, {n}), got {shape}")
        self.matrix = gamma
        # Γ.T as a matrix of its own: a product with a transposed CSR view runs column by
        # column, at less than half the speed of a row-ordered product
        self.matrix_t = gamma.T.tocsr() if scipy.sparse.issparse(gamma) else gamma.T

    @property
    def rows(self) -> int:
        """The number of rows of Γ (0 without one)."""
        if self.matrix is not None:
            return int(self.matrix.shape[0])
        return 0 if self.scale is None else self.n

    def apply(self, v: np.ndarray) -> np.ndarray:
        """Γ @ v (an empty vector when there is no Γ)."""
        if self.matrix is not None:
            return np.asarray(self.matrix @ v, dtype=float).reshape(-1)
        if self.scale is not None:
            return self.scale * v
        return np.zeros(0)

    def rapply(self, w: np.ndarray) -> np.ndarray:
        """Γ.T @ w (zeros when there is no Γ)."""
        if self.matrix is not None:
            return np.asarray(self.matrix_t @ w, dtype=float).reshape(-1)
        if self.scale is not None:
            return self.scale * w
        return np.zeros(self.n)

    def dense(self) -> np.ndarray:
        """Γ as a dense (p, n) array, built through ``Γ @ I`` only."""
        if self.matrix is not None:
            return np.asarray(self.matrix @ np.eye(self.n), dtype=float)
        if self.scale is not None:
            return self.scale * np.eye(self.n)
        return np.zeros((0, self.n))


# ----------------------------------------------------------------------------- the step


class _DenseModel:
    """The linearization at x for a dense J: the Gram matrix once, many damping values.

    G = JᵀJ + ΓᵀΓ (n × n, one BLAS-3 product: m n² flops, where a QR of the m × n matrix
    costs 2 m n² at BLAS-2 speed) and its eigendecomposition G = V Λ Vᵀ; each damping value
    then costs O(n²): δ = −V (Λ + λ)⁻¹ Vᵀ g. Forming G squares the condition number, so
    directions with σ² below ~eps·σ_max² are resolved only to round-off; the damping λ
    dominates them, and a step they spoil is rejected by its gain ratio like any other.
    """

    def __init__(self, J: np.ndarray, r: np.ndarray, gamma_x: np.ndarray, reg: _Regularization):
        gamma = reg.dense()
        gram = J.T @ J + gamma.T @ gamma
        self.gradient = J.T @ r + gamma.T @ gamma_x     # Jᵀr + ΓᵀΓx
        self.diagonal = np.diag(gram).copy()
        eigenvalues, self.V = np.linalg.eigh(0.5 * (gram + gram.T))
        self.eigenvalues = np.maximum(eigenvalues, 0.0)
        self.g_v = self.V.T @ self.gradient
        self.jacobian_products = 0

    def nielsen_damping(self) -> float:
        """τ·max diag(JᵀJ + ΓᵀΓ), the largest squared column norm of [J; Γ]."""
        return NIELSEN_TAU * float(np.max(self.diagonal, initial=0.0))

    def step(self, damping: float, forcing: float, max_inner: int) -> tuple[np.ndarray, int]:
        """The exact damped step: (G + λI) δ = −g (``forcing`` is unused)."""
        return -(self.V @ (self.g_v / (self.eigenvalues + damping))), 0

    def predicted_reduction(self, delta: np.ndarray) -> float:
        """L(0) − L(δ) = −gᵀδ − ½ δᵀGδ for the Gauss–Newton model L."""
        d_v = self.V.T @ delta
        return float(-(self.gradient @ delta) - 0.5 * (d_v @ (self.eigenvalues * d_v)))


class _OperatorModel:
    """The linearization at x for a matrix-free J, stepped by ``inner_solver``."""

    def __init__(self, op: LinearOperator, r: np.ndarray, gamma_x: np.ndarray,
                 reg: _Regularization, inner_solver: str = "cgls"):
        self.op = op
        self.reg = reg
        self.m, self.n = op.shape
        self.r = r
        self.gamma_x = gamma_x
        self.inner_solver = inner_solver
        self.jacobian_products = 0
        self.gradient = self.rmatvec(r) + reg.rapply(gamma_x)  # Jᵀr + ΓᵀΓx
        self._last_delta: np.ndarray | None = None
        self._last_j_delta: np.ndarray | None = None

    def matvec(self, v: np.ndarray) -> np.ndarray:
        """J·v (counted)."""
        self.jacobian_products += 1
        return _vector(self.op.matvec(v), self.m, "the Jacobian's matvec(v)")

    def rmatvec(self, w: np.ndarray) -> np.ndarray:
        """Jᵀ·w (counted)."""
        self.jacobian_products += 1
        return _vector(self.op.rmatvec(w), self.n, "the Jacobian's rmatvec(w)")

    def nielsen_damping(self) -> float:
        """τ·(‖Aᵀb‖/‖b‖)² with A = [J; Γ], b = [r; Γx]: a free lower bound of λmax(AᵀA).

        It uses only the gradient already computed, so it costs no products.
        """
        b_norm_sq = float(self.r @ self.r + self.gamma_x @ self.gamma_x)
        if b_norm_sq == 0.0:
            return NIELSEN_TAU
        return NIELSEN_TAU * float(self.gradient @ self.gradient) / b_norm_sq

    def step(self, damping: float, forcing: float, max_inner: int) -> tuple[np.ndarray, int]:
        """The damped step by ``inner_solver``, and its number of inner iterations."""
        if self.inner_solver == "cgls":
            delta, j_delta, iterations = _cgls_step(self, damping, forcing, max_inner)
        else:
            delta, j_delta, iterations = _library_step(self, damping, forcing, max_inner)
        self._last_delta, self._last_j_delta = delta, j_delta
        return delta, iterations

    def predicted_reduction(self, delta: np.ndarray) -> float:
        """L(0) − L(δ) = −gᵀδ − ½‖Jδ‖² − ½‖Γδ‖²; one extra J·v unless the step is CGLS's own."""
        if self._last_j_delta is not None and delta is self._last_delta:
            j_delta = self._last_j_delta
        else:
            j_delta = self.matvec(delta)
        g_delta = self.reg.apply(delta)
        return float(-(self.gradient @ delta) - 0.5 * (j_delta @ j_delta)
                     - 0.5 * (g_delta @ g_delta))


def _cgls_step(model: _OperatorModel, damping: float, forcing: float,
               max_inner: int) -> tuple[np.ndarray, np.ndarray, int]:
    """CGLS on [J; Γ; √λ I] δ ≈ −[r; Γx; 0], started at δ = 0: (δ, Jδ, iterations).

    Stops when the normal-equation residual ‖(JᵀJ + ΓᵀΓ + λI)δ + g‖ is at most
    ``forcing``·‖g‖, or after ``max_inner`` iterations.  Every iteration costs one J·v
    and one Jᵀ·w (the last allowed one only the J·v); Jδ is accumulated from the J·p
    products, so the predicted reduction needs no extra product.
    """
    reg = model.reg
    delta = np.zeros(model.n)
    j_delta = np.zeros(model.m)
    s_j = -model.r.copy()         # top block of b − Aδ
    s_g = -model.gamma_x.copy()   # Γ block of b − Aδ
    z = -model.gradient           # Aᵀ(b − Aδ) at δ = 0
    p = z.copy()
    gamma = float(z @ z)
    target = forcing * math.sqrt(gamma)
    iterations = 0
    while iterations < max_inner and gamma > 0.0:
        q_j = model.matvec(p)
        q_g = reg.apply(p)
        iterations += 1
        q_norm_sq = float(q_j @ q_j + q_g @ q_g + damping * (p @ p))
        alpha = gamma / q_norm_sq
        delta += alpha * p
        j_delta += alpha * q_j
        s_j -= alpha * q_j
        s_g -= alpha * q_g
        if iterations == max_inner:
            break
        z = model.rmatvec(s_j) + reg.rapply(s_g) - damping * delta
        gamma_new = float(z @ z)
        if math.sqrt(gamma_new) <= target:
            break
        p = z + (gamma_new / gamma) * p
        gamma = gamma_new
    return delta, j_delta, iterations


def _library_step(model: _OperatorModel, damping: float, forcing: float,
                  max_inner: int) -> tuple[np.ndarray, None, int]:
    """SciPy's ``lsmr`` or ``lsqr`` on [J; Γ] δ ≈ −[r; Γx] with ``damp=√λ``: (δ, None, iterations).

    Their own stopping test with atol = btol = ``forcing`` (‖Āᵀr̄‖ ≤ forcing·‖Ā‖·‖r̄‖, Ā
    the damped matrix), no condition limit, at most ``max_inner`` iterations. Each
    iteration costs one J·v and one Jᵀ·w, the start one Jᵀ·w more (the gradient again),
    and Jδ for the predicted reduction one J·v more.
    """
    reg, m = model.reg, model.m

    def matvec(v: np.ndarray) -> np.ndarray:
        return np.concatenate([model.matvec(v), reg.apply(v)])

    def rmatvec(w: np.ndarray) -> np.ndarray:
        return model.rmatvec(w[:m]) + reg.rapply(w[m:])

    A = LinearOperator((m + reg.rows, model.n), matvec=matvec, rmatvec=rmatvec, dtype=float)
    b = -np.concatenate([model.r, model.gamma_x])
    if model.inner_solver == "lsmr":
        out = lsmr(A, b, damp=math.sqrt(damping), atol=forcing, btol=forcing, conlim=0.0,
                   maxiter=max_inner)
    else:
        out = lsqr(A, b, damp=math.sqrt(damping), atol=forcing, btol=forcing, conlim=0.0,
                   iter_lim=max_inner)
    return np.asarray(out[0], dtype=float), None, int(out[2])


# ----------------------------------------------------------------------------- the damping


@dataclass
class NielsenDamping:
    """Nielsen's damping rule: λ (``value``), its growth factor ν and what it remembers.

    Parameters
    ----------
    value : float
        The damping λ of the next step.
    floor : float
        The current point's Nielsen estimate: a step made short by a damping above it is
        solved again at a lower damping (:meth:`lower`) before it counts as convergence.
    """

    value: float
    floor: float
    nu: float = 2.0
    #: a trial residual was non-finite since the last accepted step
    failed: bool = False
    at_accept: float = field(init=False)

    def __post_init__(self) -> None:
        self.at_accept = self.value

    def accept(self, rho: float) -> None:
        """An accepted step of gain ratio ``rho`` > 0: λ ← λ·max(1/3, 1 − (2ρ − 1)³), ν ← 2.

        After a failed evaluation λ is kept: the step that failed was only a little longer.
        """
        if not self.failed:
            self.value *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        self.failed = False
        self.nu = 2.0
        self.at_accept = self.value

    def reject(self) -> bool:
        """A rejected step: λ ← λ·ν, ν ← 2ν. True when λ has grown past ``STALL_FACTOR``
        times the damping of the last accepted step (the run has stalled)."""
        self.value *= self.nu
        self.nu *= 2.0
        return self.value > STALL_FACTOR * self.at_accept

    def lower(self) -> None:
        """λ ← max(floor, λ / ``DAMPING_RETRY_FACTOR``), ν ← 2: a step too short at a damping
        above the point's estimate is solved again."""
        self.value = max(self.floor, self.value / DAMPING_RETRY_FACTOR)
        self.nu = 2.0

    def too_large(self) -> bool:
        """True when λ is above the point's estimate and no evaluation failed since the last
        acceptance (then a short step says nothing about convergence)."""
        return not self.failed and self.value > self.floor


# ----------------------------------------------------------------------------- stopping


@dataclass(frozen=True)
class StoppingTest:
    """When a run of :func:`levenberg_marquardt` stops (the statuses are its docstring's)."""

    rtol: float
    atol: float
    max_iterations: int

    def at_start(self, cost: float) -> Stop:
        """Before any Jacobian: the cost at x0 below atol, or no step allowed."""
        if cost < self.atol:
            return "converged_atol", f"cost {cost:.3e} at x0 is below atol={self.atol:g}"
        if self.max_iterations == 0:
            return "max_iterations", "max_iterations=0: no step was tried"
        return None

    def before_step(self, iterations: int, gradient_norm: float) -> Stop:
        """Before solving for a step: the iteration budget spent, or a zero gradient."""
        if iterations >= self.max_iterations:
            return self._out_of_iterations()
        if gradient_norm == 0.0:
            return "converged_step", "the gradient is exactly zero: x is stationary"
        return None

    def is_small(self, step_norm: float, x_norm: float) -> bool:
        """‖δ‖ < rtol·(‖x‖ + rtol): x cannot move by more than the tolerance."""
        return step_norm < self.rtol * (x_norm + self.rtol)

    def small_step(self, step_norm: float, x_norm: float) -> Stop:
        """The ``converged_step`` stop for a step that :meth:`is_small` (or zero)."""
        return "converged_step", (f"step norm {step_norm:.3e} is below rtol*(|x|+rtol) = "
                                  f"{self.rtol * (x_norm + self.rtol):.3e} (rtol={self.rtol:g})")

    def after_accept(self, cost_before: float, cost: float, iterations: int, failed: bool) -> Stop:
        """After an accepted step: cost below atol, a relative decrease below rtol (not for
        a step that failed evaluations had shortened), or the iteration budget spent."""
        if cost < self.atol:
            return "converged_atol", f"cost {cost:.3e} fell below atol={self.atol:g}"
        if cost_before - cost < self.rtol * cost_before and not failed:
            return "converged_rtol", (f"cost reduced by less than rtol={self.rtol:g} relative "
                                      f"over the last step")
        if iterations >= self.max_iterations:
            return self._out_of_iterations()
        return None

    def _out_of_iterations(self) -> Stop:
        return "max_iterations", (f"reached max_iterations={self.max_iterations} before "
                                  f"meeting rtol/atol")


# ----------------------------------------------------------------------------- the run


class _Run:
    """The iterate, its residual and linearization, and the counts LMResult reports."""

    def __init__(self, residual: Callable, jacobian: Callable, x0: np.ndarray,
                 regularization: Any, inner_solver: str):
        self.start = time.perf_counter()
        self.residual, self.jacobian, self.inner_solver = residual, jacobian, inner_solver
        x = np.array(x0, dtype=float)
        if x.ndim != 1 or x.size == 0:
            raise ValueError(f"x0 must be a non-empty 1-D array, got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("x0 contains non-finite values")
        self.n = x.size
        self.reg = _Regularization(regularization, self.n)
        r = np.asarray(residual(x.copy()), dtype=float)
        self.residual_evaluations = 1
        if r.ndim != 1:
            raise ValueError(f"residual(x) must return a 1-D array, got shape {r.shape}")
        self.m = r.size
        if not np.all(np.isfinite(r)):
            raise ValueError("residual(x0) returned non-finite values; start from a point "
                             "where the residual is defined")
        self.x, self.r, self.gamma_x = x, r, self.reg.apply(x)
        self.cost = 0.5 * float(r @ r + self.gamma_x @ self.gamma_x)
        self.model: _DenseModel | _OperatorModel | None = None
        self.g0_norm = math.nan
        self.iterations = self.accepted = self.jacobian_evaluations = 0
        self.inner_iterations = self.products = 0
        self.history: list[dict] = []

    def linearize(self) -> None:
        """jacobian(x) at the current point — called right after residual(x)."""
        jac = self.jacobian(self.x.copy())
        self.jacobian_evaluations += 1
        if self.model is not None:
            self.products += self.model.jacobian_products
        m, n = self.m, self.n
        if isinstance(jac, LinearOperator):
            if tuple(jac.shape) != (m, n):
                raise ValueError(f"the Jacobian operator has shape {tuple(jac.shape)}, expected {(m, n)}")
            self.model = _OperatorModel(jac, self.r, self.gamma_x, self.reg, self.inner_solver)
            return
        jac = np.asarray(jac, dtype=float)
        if jac.shape != (m, n):
            raise ValueError(f"jacobian(x) has shape {jac.shape}, expected {(m, n)}")
        if not np.all(np.isfinite(jac)):
            raise ValueError("jacobian(x) returned non-finite entries at an accepted point")
        self.model = _DenseModel(jac, self.r, self.gamma_x, self.reg)

    def record(self, step_norm: float, damping: float) -> dict:
        """Append the current point to the history and return its entry."""
        entry = {"iteration": self.iterations, "cost": self.cost,
                 "wall_seconds": time.perf_counter() - self.start,
                 "damping": damping, "step_norm": step_norm}
        self.history.append(entry)
        return entry

    def evaluate(self, x_new: np.ndarray) -> tuple | None:
        """(x_new, r, Γx, cost) at a trial point, or None where the residual is non-finite."""
        r_new = np.asarray(self.residual(x_new.copy()), dtype=float)
        self.residual_evaluations += 1
        if r_new.shape == (self.m,) and np.all(np.isfinite(r_new)):
            gamma_x_new = self.reg.apply(x_new)
            return x_new, r_new, gamma_x_new, 0.5 * float(r_new @ r_new + gamma_x_new @ gamma_x_new)
        if r_new.shape != (self.m,):
            raise ValueError(f"residual(x) must return shape {(self.m,)}, got {r_new.shape}")
        return None

    def result(self, stop: tuple[str, str]) -> LMResult:
        """The run's outcome with status and message ``stop``."""
        products = self.products + (0 if self.model is None else self.model.jacobian_products)
        status, message = stop
        return LMResult(
            x=self.x, cost=self.cost, status=status, message=message,
            success=status in CONVERGED_STATUSES, iterations=self.iterations,
            accepted=self.accepted, residual_evaluations=self.residual_evaluations,
            jacobian_evaluations=self.jacobian_evaluations,
            inner_iterations=self.inner_iterations, history=self.history,
            jacobian_products=products)


def _gain_ratio(cost: float, cost_new: float, predicted: float) -> float:
    """ρ = actual / predicted reduction; −inf unless both are positive."""
    actual = cost - cost_new
    if math.isfinite(cost_new) and actual > 0.0 and predicted > 0.0:
        return actual / predicted
    return -math.inf


def _start(run: _Run, stopping: StoppingTest, initial_damping: float | None,
           callback: Callable | None) -> tuple[Stop, NielsenDamping | None]:
    """Record x0, linearize there and choose λ0 (Nielsen's estimate unless given)."""
    entry = run.record(0.0, math.nan)
    stop = stopping.at_start(run.cost)
    if stop is not None:
        return stop, None
    run.linearize()
    run.g0_norm = float(np.linalg.norm(run.model.gradient))
    value = initial_damping if initial_damping is not None else run.model.nielsen_damping()
    if not value > 0.0:
        value = NIELSEN_TAU
    entry["damping"] = value
    damping = NielsenDamping(value, run.model.nielsen_damping())
    if callback is not None and callback(dict(entry)) is True:
        return ("callback_stop", "callback requested a stop at the start point"), damping
    return None, damping


def _proposed_step(run: _Run, damping: float, forcing: float, max_inner: int,
                   step_filter: Callable | None) -> np.ndarray:
    """The model's damped step, through ``step_filter``; ValueError if it is non-finite."""
    delta, inner = run.model.step(damping, forcing, max_inner)
    run.inner_iterations += inner
    if step_filter is not None:
        filtered = np.asarray(step_filter(run.x.copy(), delta.copy()), dtype=float)
        if filtered.shape != (run.n,):
            raise ValueError(
                f"step_filter must return a step of shape {(run.n,)}, got {filtered.shape}")
        if not np.array_equal(filtered, delta):  # unchanged: keep Jδ from CGLS
            delta = filtered
    if not np.all(np.isfinite(delta)):
        raise ValueError("the damped step is non-finite; check the Jacobian")
    return delta


def _accept(run: _Run, trial: tuple, step_norm: float, rho: float, damping: NielsenDamping,
            stopping: StoppingTest, callback: Callable | None) -> Stop:
    """Move to the trial point, test for a stop, else linearize there; update λ."""
    cost_before = run.cost
    run.x, run.r, run.gamma_x, run.cost = trial
    run.accepted += 1
    entry = run.record(step_norm, damping.value)
    stop = stopping.after_accept(cost_before, run.cost, run.iterations, damping.failed)
    if stop is None:
        run.linearize()
        damping.floor = run.model.nielsen_damping()
    damping.accept(rho)
    if callback is not None and callback(dict(entry)) is True and stop is None:
        stop = "callback_stop", f"callback requested a stop after iteration {run.iterations}"
    return stop


def _iterate(run: _Run, damping: NielsenDamping, stopping: StoppingTest, inner_rtol: float,
             max_inner: int, callback: Callable | None, step_filter: Callable | None) -> Stop:
    """One proposed step: solve, test, evaluate, and accept or reject it."""
    g_norm = float(np.linalg.norm(run.model.gradient))
    stop = stopping.before_step(run.iterations, g_norm)
    if stop is not None:
        return stop
    forcing = min(inner_rtol, math.sqrt(g_norm / run.g0_norm))
    delta = _proposed_step(run, damping.value, forcing, max_inner, step_filter)
    run.iterations += 1
    step_norm = float(np.linalg.norm(delta))
    x_norm = float(np.linalg.norm(run.x))
    small = stopping.is_small(step_norm, x_norm)
    if small and step_norm > 0.0 and damping.too_large():
        # A step made short by a damping above this point's own estimate (one handed
        # over from an earlier run, or grown by failures and kept) says nothing about
        # convergence: lower the damping and solve again, at the cost of one step.
        damping.lower()
        return None
    # (a step shortened by failed evaluations is not a sign of convergence)
    if (small and not damping.failed) or step_norm == 0.0:
        return stopping.small_step(step_norm, x_norm)
    x_new = run.x + delta
    if np.array_equal(x_new, run.x):
        return "stalled", "the step no longer changes x in floating point"
    predicted = run.model.predicted_reduction(delta)
    trial = run.evaluate(x_new)
    if trial is None:
        damping.failed = True
    rho = -math.inf if trial is None else _gain_ratio(run.cost, trial[3], predicted)
    if rho > 0.0:
        return _accept(run, trial, step_norm, rho, damping, stopping, callback)
    if damping.reject():
        return "stalled", (f"damping grew past {STALL_FACTOR:g} times its last accepted "
                           f"value without an accepted step")
    return None


# ----------------------------------------------------------------------------- driver


def _checked_counts(max_iterations: Any, max_inner_iterations: Any, initial_damping: Any,
                    inner_solver: Any) -> float | None:
    """Validate the counts, λ0 and the inner solver; return λ0 as a float (or None)."""
    if int(max_iterations) != max_iterations or max_iterations < 0:
        raise ValueError(f"max_iterations must be an integer >= 0, got {max_iterations!r}")
    if int(max_inner_iterations) != max_inner_iterations or max_inner_iterations < 1:
        raise ValueError(
            f"max_inner_iterations must be an integer >= 1, got {max_inner_iterations!r}")
    if inner_solver not in INNER_SOLVERS:
        raise ValueError(f"inner_solver must be one of {INNER_SOLVERS}, got {inner_solver!r}")
    if initial_damping is None:
        return None
    initial_damping = float(initial_damping)
    if not math.isfinite(initial_damping) or initial_damping <= 0:
        raise ValueError(f"initial_damping must be a finite number > 0, got {initial_damping!r}")
    return initial_damping


def levenberg_marquardt(
    residual: Callable[[np.ndarray], np.ndarray],
    jacobian: Callable[[np.ndarray], np.ndarray | LinearOperator],
    x0: np.ndarray,
    *,
    rtol: float,
    atol: float,
    regularization: Any = None,
    max_iterations: int = 100,
    initial_damping: float | None = None,
    inner_rtol: float = 1e-1,
    max_inner_iterations: int = 100,
    callback: Callable[[dict], bool | None] | None = None,
    step_filter: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    inner_solver: str = "cgls",
) -> LMResult:
    """Minimize C(x) = ½‖residual(x)‖² + ½‖Γx‖² by Levenberg–Marquardt.

    Parameters
    ----------
    residual : callable
        x ↦ r(x), a 1-D array of fixed length m; non-finite values mark a point where
        it cannot be evaluated (the step there is rejected).
    jacobian : callable
        x ↦ J at x, a dense (m, n) array or a ``scipy.sparse.linalg.LinearOperator``.
        Contract: called only right after residual(x) at that same x — only at accepted
        points, with no other residual evaluation (and no callback) in between.
    x0 : ndarray
        The start, a non-empty 1-D array where the residual is finite.
    rtol, atol, regularization : float, float, None, float, ndarray or sparse matrix
        Tolerances of the stopping test (below); Γ (a scalar γ means γ·I).
    max_iterations : int
        The most steps tried (accepted + rejected).
    initial_damping : float, optional
        λ0; None uses Nielsen's λ0 = τ·max diag(JᵀJ + ΓᵀΓ) on the dense path and the
        free estimate τ·‖Aᵀb‖²/‖b‖² (A = [J; Γ], b = [r; Γx]) on the operator path,
        τ = ``NIELSEN_TAU``.
    inner_rtol, max_inner_iterations : float, int
        On the operator path each step is solved to the inexact-Newton tolerance
        η = min(inner_rtol, √(‖g‖/‖g0‖)) (g = Jᵀr + ΓᵀΓx; for CGLS on the
        normal-equation residual relative to g), in at most ``max_inner_iterations``.
    callback : callable, optional
        Receives a copy of each accepted history dict (the start included); returning
        True stops the run.
    step_filter : callable, optional
        ``step_filter(x, δ)`` may replace the proposed step (e.g. clip it to keep x in
        bounds); the predicted reduction is then computed for the filtered step, which
        on the operator path costs one extra J·v when the filter changed the step.
    inner_solver : {"cgls", "lsmr", "lsqr"}
        The operator step's least-squares method (the dense path ignores it).

    Returns
    -------
    LMResult
        ``status``: ``converged_atol`` (an accepted cost, or the cost at x0, below
        ``atol``); ``converged_rtol`` (an accepted step lowered the cost by less than rtol
        times the cost before it, not a step that failed evaluations had shortened);
        ``converged_step`` (‖δ‖ < rtol·(‖x‖ + rtol) before evaluating, or a zero gradient;
        not when failures made the damping that short, and not while the damping exceeds
        the point's Nielsen estimate: then it is lowered and the step solved again);
        ``stalled`` (λ past ``STALL_FACTOR`` times the last accepted damping, or x no
        longer changes in floating point); ``callback_stop``; ``max_iterations``.

    Raises
    ------
    ValueError
        For invalid tolerances or counts (naming the argument), a non-finite residual
        at x0, mismatched shapes, or a non-finite Jacobian or step.
    """
    stopping = StoppingTest(_check_tolerance("rtol", rtol), _check_tolerance("atol", atol),
                            max_iterations)
    inner_rtol = _check_tolerance("inner_rtol", inner_rtol)
    initial_damping = _checked_counts(max_iterations, max_inner_iterations, initial_damping,
                                      inner_solver)
    run = _Run(residual, jacobian, x0, regularization, inner_solver)
    stop, damping = _start(run, stopping, initial_damping, callback)
    while stop is None:
        stop = _iterate(run, damping, stopping, inner_rtol, int(max_inner_iterations),
                        callback, step_filter)
    return run.result(stop)
