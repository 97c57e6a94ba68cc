"""Levenberg–Marquardt for regularized nonlinear least squares, in NumPy only.

Minimizes

    C(z) = ½‖r(z)‖² + ½‖Γ z‖²

for a residual function ``r`` whose Jacobian ``J`` is given either as a dense array
or as a matrix-free :class:`JacobianOperator`.  Γ (``regularization``) may be ``None``,
a scalar γ (meaning γ·I), a dense array or a ``scipy.sparse`` matrix; it is used only
through ``Γ @ v`` and ``Γ.T @ w``, so any object supporting those works.

Each step solves the damped, linearized problem

    min_δ ‖J δ + r‖² + ‖Γ (x + δ)‖² + λ ‖δ‖²

i.e. the damping matrix is D = I (no Marquardt column scaling, on both paths, so the
two paths solve the same subproblem):

* dense path: the n × n Gram matrix JᵀJ + ΓᵀΓ and its eigendecomposition once per
  Jacobian, then O(n²) per damping value (``_DenseModel`` says what that costs in
  accuracy);
* operator path: CGLS written here, matrix-free, one J·v and one Jᵀ·w per inner
  iteration and nothing more (the gradient Jᵀr is computed once per Jacobian and
  reused by every damping value tried at that point).

The damping follows Nielsen's rule: with gain ratio ρ = actual / predicted reduction,
a step with ρ > 0 is accepted and λ ← λ·max(1/3, 1 − (2ρ − 1)³), ν ← 2; otherwise
λ ← λ·ν, ν ← 2ν.  A trial point whose residual is non-finite is a rejected step; it
marks how far the residual can be evaluated at all (for a forward map, a solve that
failed), so the first step accepted after such a failure keeps its damping instead of
shrinking it (Nielsen's shrink would propose the failing step length again at once).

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

__all__ = ["JacobianOperator", "LMResult", "levenberg_marquardt"]

#: Nielsen's τ for the initial damping λ0 = τ·max diag(JᵀJ + ΓᵀΓ).
NIELSEN_TAU = 1e-3
#: "stalled" once λ exceeds this factor times the damping of the last accepted step.
STALL_FACTOR = 1e16
#: A step too short to evaluate, made at a damping above the point's Nielsen estimate, is
#: solved again with the damping divided by this (not below the estimate).
DAMPING_RETRY_FACTOR = 10.0

CONVERGED_STATUSES = ("converged_rtol", "converged_atol", "converged_step")


@dataclass
class JacobianOperator:
    """A Jacobian J of shape (m, n) known only through products.

    ``matvec(v)`` returns J @ v (length m) and ``rmatvec(w)`` returns J.T @ w
    (length n).
    """

    shape: tuple[int, int]
    matvec: Callable[[np.ndarray], np.ndarray]
    rmatvec: Callable[[np.ndarray], np.ndarray]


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
    too small to evaluate (``converged_step``).  ``jacobian_products`` counts every
    J·v and Jᵀ·w on the operator path (0 on the dense path).  ``success`` is True
    exactly for the ``converged_*`` statuses.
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
    """The linearization at x for a matrix-free J, stepped by CGLS."""

    def __init__(self, op: JacobianOperator, r: np.ndarray, gamma_x: np.ndarray,
                 reg: _Regularization):
        self.op = op
        self.reg = reg
        self.m, self.n = op.shape
        self.r = r
        self.gamma_x = gamma_x
        self.jacobian_products = 0
        self.gradient = self._rmatvec(r) + reg.rapply(gamma_x)  # Jᵀr + ΓᵀΓx
        self._last_delta: np.ndarray | None = None
        self._last_j_delta: np.ndarray | None = None

    def _matvec(self, v: np.ndarray) -> np.ndarray:
        self.jacobian_products += 1
        return _vector(self.op.matvec(v), self.m, "JacobianOperator.matvec(v)")

    def _rmatvec(self, w: np.ndarray) -> np.ndarray:
        self.jacobian_products += 1
        return _vector(self.op.rmatvec(w), self.n, "JacobianOperator.rmatvec(w)")

    def nielsen_damping(self) -> float:
        """τ·(‖Aᵀb‖/‖b‖)² with A = [J; Γ], b = [r; Γx]: a free lower bound of λmax(AᵀA).

        It uses only the gradient already computed, so it costs no products.
        """
        b_norm_sq = float(self.r @ self.r + self.gamma_x @ self.gamma_x)
        if b_norm_sq == 0.0:
            return NIELSEN_TAU
        return NIELSEN_TAU * float(self.gradient @ self.gradient) / b_norm_sq

    def step(self, damping: float, forcing: float, max_inner: int) -> tuple[np.ndarray, int]:
        """CGLS on [J; Γ; √λ I] δ ≈ −[r; Γx; 0], started at δ = 0.

        Stops when the normal-equation residual ‖(JᵀJ + ΓᵀΓ + λI)δ + g‖ is at most
        ``forcing``·‖g‖, or after ``max_inner`` iterations.  Every iteration costs one
        J·v and one Jᵀ·w (the last allowed one only the J·v); Jδ is accumulated from
        the J·p products, so the predicted reduction needs no extra product.
        """
        reg = self.reg
        delta = np.zeros(self.n)
        j_delta = np.zeros(self.m)
        s_j = -self.r.copy()         # top block of b − Aδ
        s_g = -self.gamma_x.copy()   # Γ block of b − Aδ
        z = -self.gradient           # Aᵀ(b − Aδ) at δ = 0
        p = z.copy()
        gamma = float(z @ z)
        target = forcing * math.sqrt(gamma)
        iterations = 0
        while iterations < max_inner and gamma > 0.0:
            q_j = self._matvec(p)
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
            z = self._rmatvec(s_j) + reg.rapply(s_g) - damping * delta
            gamma_new = float(z @ z)
            if math.sqrt(gamma_new) <= target:
                break
            p = z + (gamma_new / gamma) * p
            gamma = gamma_new
        self._last_delta, self._last_j_delta = delta, j_delta
        return delta, iterations

    def predicted_reduction(self, delta: np.ndarray) -> float:
        """L(0) − L(δ) = −gᵀδ − ½‖Jδ‖² − ½‖Γδ‖²; one extra J·v only if δ was filtered."""
        if self._last_delta is not None and delta is self._last_delta:
            j_delta = self._last_j_delta
        else:
            j_delta = self._matvec(delta)
        g_delta = self.reg.apply(delta)
        return float(-(self.gradient @ delta) - 0.5 * (j_delta @ j_delta)
                     - 0.5 * (g_delta @ g_delta))


# ----------------------------------------------------------------------------- driver


def levenberg_marquardt(
    residual: Callable[[np.ndarray], np.ndarray],
    jacobian: Callable[[np.ndarray], np.ndarray | JacobianOperator],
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
) -> LMResult:
    """Minimize C(x) = ½‖residual(x)‖² + ½‖Γx‖² by Levenberg–Marquardt.

    ``jacobian(x)`` returns J at x as a dense (m, n) array or a
    :class:`JacobianOperator`.  Contract: jacobian(x) is called only right after
    residual(x) was evaluated at that same x — only at accepted points, with no other
    residual evaluation (and no callback) in between.

    Stopping (``status``):

    * ``converged_atol``: an accepted cost (or the cost at x0) is below ``atol``;
    * ``converged_rtol``: an accepted step lowered the cost by less than
      ``rtol`` times the cost before it (not a step that failed evaluations had
      shortened);
    * ``converged_step``: the proposed step has ‖δ‖ < rtol·(‖x‖ + rtol), so x
      cannot move by more than the tolerance (checked before evaluating the trial
      point, which saves a residual evaluation; also stops at a zero gradient). Not
      when failed evaluations since the last accepted step made the damping that
      short: then the short step is tried; and not while the damping exceeds the
      point's Nielsen estimate (see ``initial_damping``): then the damping is divided
      by ``DAMPING_RETRY_FACTOR`` (not below the estimate) and the step solved again,
      which counts as no iteration;
    * ``stalled``: λ grew past ``STALL_FACTOR`` times the damping of the last accepted
      step without an acceptance, or the step no longer changes x in floating point;
    * ``callback_stop``: ``callback`` returned True;
    * ``max_iterations``: ``max_iterations`` steps (accepted + rejected) were tried.

    ``initial_damping=None`` uses Nielsen's λ0 = τ·max diag(JᵀJ + ΓᵀΓ) on the dense
    path and the free estimate τ·‖Aᵀb‖²/‖b‖² (A = [J; Γ], b = [r; Γx]) on the operator
    path, τ = ``NIELSEN_TAU``.

    On the operator path each step is solved by CGLS to the inexact-Newton tolerance
    η = min(inner_rtol, √(‖g‖/‖g0‖)) on the normal-equation residual relative to the
    gradient g = Jᵀr + ΓᵀΓx, which tightens as the gradient shrinks towards the
    minimum, and at most ``max_inner_iterations`` inner iterations.

    ``step_filter(x, δ)`` may replace the proposed step (e.g. clip it to keep x in
    bounds); the predicted reduction is then computed for the filtered step, which on
    the operator path costs one extra J·v when the filter changed the step.

    ``callback`` receives a copy of each accepted history dict (the start included);
    returning True stops the run.

    Raises ValueError for invalid tolerances (naming the argument), a non-finite
    residual at x0, mismatched shapes, or a non-finite Jacobian/step.
    """
    rtol = _check_tolerance("rtol", rtol)
    atol = _check_tolerance("atol", atol)
    inner_rtol = _check_tolerance("inner_rtol", inner_rtol)
    if int(max_iterations) != max_iterations or max_iterations < 0:
        raise ValueError(f"max_iterations must be an integer >= 0, got {max_iterations!r}")
    if int(max_inner_iterations) != max_inner_iterations or max_inner_iterations < 1:
        raise ValueError(
            f"max_inner_iterations must be an integer >= 1, got {max_inner_iterations!r}")
    if initial_damping is not None:
        initial_damping = float(initial_damping)
        if not math.isfinite(initial_damping) or initial_damping <= 0:
            raise ValueError(f"initial_damping must be a finite number > 0, got {initial_damping!r}")

    start = time.perf_counter()
    x = np.array(x0, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"x0 must be a non-empty 1-D array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("x0 contains non-finite values")
    n = x.size
    reg = _Regularization(regularization, n)

    r = np.asarray(residual(x.copy()), dtype=float)
    residual_evaluations = 1
    if r.ndim != 1:
        raise ValueError(f"residual(x) must return a 1-D array, got shape {r.shape}")
    m = r.size
    if not np.all(np.isfinite(r)):
        raise ValueError("residual(x0) returned non-finite values; start from a point "
                         "where the residual is defined")
    gamma_x = reg.apply(x)
    cost = 0.5 * float(r @ r + gamma_x @ gamma_x)

    jacobian_evaluations = 0
    iterations = 0
    accepted = 0
    inner_total = 0
    products = 0
    model: _DenseModel | _OperatorModel | None = None

    def linearize() -> _DenseModel | _OperatorModel:
        """jacobian(x) at the current point — called right after residual(x)."""
        nonlocal jacobian_evaluations
        jac = jacobian(x.copy())
        jacobian_evaluations += 1
        if isinstance(jac, JacobianOperator):
            if tuple(jac.shape) != (m, n):
                raise ValueError(f"JacobianOperator.shape is {tuple(jac.shape)}, expected {(m, n)}")
            return _OperatorModel(jac, r, gamma_x, reg)
        jac = np.asarray(jac, dtype=float)
        if jac.shape != (m, n):
            raise ValueError(f"jacobian(x) has shape {jac.shape}, expected {(m, n)}")
        if not np.all(np.isfinite(jac)):
            raise ValueError("jacobian(x) returned non-finite entries at an accepted point")
        return _DenseModel(jac, r, gamma_x, reg)

    def record(step_norm: float, damping_used: float) -> dict:
        entry = {"iteration": iterations, "cost": cost,
                 "wall_seconds": time.perf_counter() - start,
                 "damping": damping_used, "step_norm": step_norm}
        history.append(entry)
        return entry

    history: list[dict] = []
    status = ""
    message = ""
    damping = float("nan")
    entry = record(0.0, damping)
    if cost < atol:
        status, message = "converged_atol", f"cost {cost:.3e} at x0 is below atol={atol:g}"
    elif max_iterations == 0:
        status, message = "max_iterations", "max_iterations=0: no step was tried"
    else:
        model = linearize()
        g0_norm = float(np.linalg.norm(model.gradient))
        damping = initial_damping if initial_damping is not None else model.nielsen_damping()
        if not damping > 0.0:
            damping = NIELSEN_TAU
        entry["damping"] = damping
    nu = 2.0
    damping_floor = math.inf if model is None else model.nielsen_damping()
    damping_at_accept = damping
    failed_since_accept = False
    if not status and callback is not None and callback(dict(entry)) is True:
        status, message = "callback_stop", "callback requested a stop at the start point"

    while not status:
        assert model is not None
        if iterations >= max_iterations:
            status = "max_iterations"
            message = f"reached max_iterations={max_iterations} before meeting rtol/atol"
            break
        g_norm = float(np.linalg.norm(model.gradient))
        if g_norm == 0.0:
            status, message = "converged_step", "the gradient is exactly zero: x is stationary"
            break
        forcing = min(inner_rtol, math.sqrt(g_norm / g0_norm))
        delta, inner = model.step(damping, forcing, int(max_inner_iterations))
        inner_total += inner
        if step_filter is not None:
            filtered = np.asarray(step_filter(x.copy(), delta.copy()), dtype=float)
            if filtered.shape != (n,):
                raise ValueError(
                    f"step_filter must return a step of shape {(n,)}, got {filtered.shape}")
            if not np.array_equal(filtered, delta):  # unchanged: keep Jδ from CGLS
                delta = filtered
        if not np.all(np.isfinite(delta)):
            raise ValueError("the damped step is non-finite; check the Jacobian")
        iterations += 1
        step_norm = float(np.linalg.norm(delta))
        x_norm = float(np.linalg.norm(x))
        tiny = step_norm < rtol * (x_norm + rtol)
        if tiny and step_norm > 0.0 and not failed_since_accept and damping > damping_floor:
            # A step made short by a damping above this point's own estimate (one handed
            # over from an earlier run, or grown by failures and kept) says nothing about
            # convergence: lower the damping and solve again, at the cost of one step.
            damping = max(damping_floor, damping / DAMPING_RETRY_FACTOR)
            nu = 2.0
            continue
        # (a step shortened by failed evaluations is not a sign of convergence)
        if (tiny and not failed_since_accept) or step_norm == 0.0:
            status = "converged_step"
            message = (f"step norm {step_norm:.3e} is below rtol*(|x|+rtol) = "
                       f"{rtol * (x_norm + rtol):.3e} (rtol={rtol:g})")
            break
        x_new = x + delta
        if np.array_equal(x_new, x):
            status, message = "stalled", "the step no longer changes x in floating point"
            break

        predicted = model.predicted_reduction(delta)
        r_new = np.asarray(residual(x_new.copy()), dtype=float)
        residual_evaluations += 1
        rho = -math.inf
        if r_new.shape == (m,) and np.all(np.isfinite(r_new)):
            gamma_x_new = reg.apply(x_new)
            cost_new = 0.5 * float(r_new @ r_new + gamma_x_new @ gamma_x_new)
            actual = cost - cost_new
            if math.isfinite(cost_new) and actual > 0.0 and predicted > 0.0:
                rho = actual / predicted
        elif r_new.shape != (m,):
            raise ValueError(f"residual(x) must return shape {(m,)}, got {r_new.shape}")
        else:
            failed_since_accept = True

        if rho > 0.0:
            cost_before = cost
            x, r, gamma_x, cost = x_new, r_new, gamma_x_new, cost_new
            accepted += 1
            entry = record(step_norm, damping)
            if cost < atol:
                status, message = "converged_atol", f"cost {cost:.3e} fell below atol={atol:g}"
            elif cost_before - cost < rtol * cost_before and not failed_since_accept:
                status = "converged_rtol"
                message = (f"cost reduced by less than rtol={rtol:g} relative "
                           f"over the last step")
            elif iterations >= max_iterations:
                status = "max_iterations"
                message = f"reached max_iterations={max_iterations} before meeting rtol/atol"
            else:
                products += model.jacobian_products
                model = linearize()
                damping_floor = model.nielsen_damping()
            if not failed_since_accept:
                damping *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            failed_since_accept = False
            nu = 2.0
            damping_at_accept = damping
            if callback is not None and callback(dict(entry)) is True and not status:
                status = "callback_stop"
                message = f"callback requested a stop after iteration {iterations}"
        else:
            damping *= nu
            nu *= 2.0
            if damping > STALL_FACTOR * damping_at_accept:
                status = "stalled"
                message = (f"damping grew past {STALL_FACTOR:g} times its last accepted "
                           f"value without an accepted step")

    if model is not None:
        products += model.jacobian_products
    return LMResult(
        x=x, cost=cost, status=status, message=message,
        success=status in CONVERGED_STATUSES, iterations=iterations, accepted=accepted,
        residual_evaluations=residual_evaluations,
        jacobian_evaluations=jacobian_evaluations, inner_iterations=inner_total,
        history=history, jacobian_products=products,
    )
