"""Tests for fenics_face.solvers.levenberg_marquardt against scipy.optimize.least_squares.

No FEniCS here: the module is plain NumPy; scipy is used only as the reference and to
build sparse test problems.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.optimize import least_squares

import fenics_face.solvers.levenberg_marquardt as lm_module
from fenics_face.solvers.levenberg_marquardt import (
    CONVERGED_STATUSES,
    LMResult,
    NielsenDamping,
    StoppingTest,
    levenberg_marquardt,
)

EPS = np.finfo(float).eps


def linear_operator(shape, matvec, rmatvec):
    """The one operator type LM takes: a SciPy LinearOperator from its two products."""
    return spla.LinearOperator(shape, matvec=matvec, rmatvec=rmatvec, dtype=float)


# ----------------------------------------------------------------------------- problems


def rosenbrock_residual(x: np.ndarray) -> np.ndarray:
    return np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


def rosenbrock_jacobian(x: np.ndarray) -> np.ndarray:
    return np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]])


def as_operator(jacobian):
    """Wrap a dense-Jacobian callable so it returns a LinearOperator instead."""
    def operator(x):
        J = jacobian(x)
        return linear_operator(J.shape, lambda v: J @ v, lambda w: J.T @ w)
    return operator


SQRT5, SQRT10 = math.sqrt(5.0), math.sqrt(10.0)


def powell_residual(x: np.ndarray) -> np.ndarray:
    return np.array([x[0] + 10.0 * x[1], SQRT5 * (x[2] - x[3]),
                     (x[1] - 2.0 * x[2]) ** 2, SQRT10 * (x[0] - x[3]) ** 2])


def powell_jacobian(x: np.ndarray) -> np.ndarray:
    a, b = x[1] - 2.0 * x[2], x[0] - x[3]
    return np.array([[1.0, 10.0, 0.0, 0.0],
                     [0.0, 0.0, SQRT5, -SQRT5],
                     [0.0, 2.0 * a, -4.0 * a, 0.0],
                     [2.0 * SQRT10 * b, 0.0, 0.0, -2.0 * SQRT10 * b]])


class Recorder:
    """Wraps residual/jacobian callables, logging every call and every J product."""

    def __init__(self, residual, jacobian, operator: bool = False):
        self.residual_fn, self.jacobian_fn, self.operator = residual, jacobian, operator
        self.log: list[tuple[str, np.ndarray]] = []
        self.products = 0

    def residual(self, x):
        self.log.append(("r", x.copy()))
        return self.residual_fn(x)

    def jacobian(self, x):
        self.log.append(("J", x.copy()))
        J = self.jacobian_fn(x)
        if not self.operator:
            return J

        def matvec(v):
            self.products += 1
            return J @ v

        def rmatvec(w):
            self.products += 1
            return J.T @ w
        return linear_operator(J.shape, matvec, rmatvec)

    def count(self, kind: str) -> int:
        return sum(1 for k, _ in self.log if k == kind)

    def assert_order_contract(self):
        """Every jacobian(x) call comes right after residual(x) at that same x."""
        for i, (kind, x) in enumerate(self.log):
            if kind == "J":
                assert i > 0, "jacobian called before any residual"
                prev_kind, prev_x = self.log[i - 1]
                assert prev_kind == "r", f"call {i}: jacobian not preceded by residual"
                assert np.array_equal(prev_x, x), f"call {i}: jacobian at another x"


# ----------------------------------------------------------------------------- Rosenbrock


@pytest.mark.parametrize("operator", [False, True], ids=["dense", "operator"])
def test_rosenbrock_reaches_minimum_like_scipy(operator):
    jac = as_operator(rosenbrock_jacobian) if operator else rosenbrock_jacobian
    res = levenberg_marquardt(rosenbrock_residual, jac, np.array([-1.2, 1.0]),
                              rtol=1e-12, atol=1e-30)
    ref = least_squares(rosenbrock_residual, [-1.2, 1.0], jac=rosenbrock_jacobian,
                        method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert isinstance(res, LMResult)
    assert res.success and res.status in CONVERGED_STATUSES, res.message
    # zero-residual problem with a well-conditioned Jacobian at (1,1) (κ≈100): the
    # quadratic convergence puts x far inside 1e-8; this is the required accuracy.
    np.testing.assert_allclose(res.x, [1.0, 1.0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(ref.x, [1.0, 1.0], rtol=0, atol=1e-8)
    # cost ~ ‖x − x*‖² so 1e-8 in x is 1e-16 in cost.
    assert res.cost < 1e-16
    if operator:
        assert res.inner_iterations > 0
    else:
        assert res.inner_iterations == 0 and res.jacobian_products == 0


# ----------------------------------------------------------------------------- Powell


def test_powell_singular_converges_linearly_to_zero():
    x0 = np.array([3.0, -1.0, 0.0, 1.0])
    res = levenberg_marquardt(powell_residual, powell_jacobian, x0, rtol=1e-15,
                              atol=1e-20, max_iterations=200)
    ref = least_squares(powell_residual, x0, jac=powell_jacobian, method="lm",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    # The minimum is C = 0 at x = 0 with a singular Jacobian there, so convergence is
    # only linear and both solvers just drive the cost towards 0: the check is atol.
    assert res.status == "converged_atol", res.message
    assert res.cost < 1e-20 and ref.cost < 1e-20
    # C < 1e-20 bounds the quartic terms |x2−2x3|, |x1−x4| by (2e-20)^(1/4) ≈ 1.2e-5 and
    # the linear ones by ~1e-10, so ‖x‖ is O(1e-5); 1e-4 leaves a factor for the mix.
    assert np.linalg.norm(res.x) < 1e-4
    # Linear convergence: the cost decreases at every accepted step, by a factor < 1.
    costs = np.array([h["cost"] for h in res.history])
    assert np.all(costs[1:] < costs[:-1])


# ----------------------------------------------------------------------------- large sparse


def _sparse_problem():
    """m = 4000 nonlinear residuals in n = 2000 unknowns, sparse J, Laplacian Tikhonov."""
    n, m = 2000, 4000
    rng = np.random.default_rng(0)
    B = (sp.random(m, n, density=3.0 / n, random_state=1, format="csr")
         + sp.vstack([sp.eye(n), 0.5 * sp.eye(n)])).tocsr()
    k = rng.integers(0, n, m)
    rows = np.arange(m)
    alpha = 0.5  # mild nonlinearity: a single minimizer near x_true, so both solvers agree
    x_true = np.sin(np.linspace(0.0, 6.0, n))
    data = B @ x_true + alpha * x_true[k] ** 2 + 0.05 * rng.standard_normal(m)

    def residual(x):
        return B @ x + alpha * x[k] ** 2 - data

    def jacobian_sparse(x):
        return (B + sp.csr_matrix((2.0 * alpha * x[k], (rows, k)), shape=(m, n))).tocsr()

    laplacian = sp.diags([np.ones(n - 1), -2.0 * np.ones(n), np.ones(n - 1)], [-1, 0, 1],
                         shape=(n, n), format="csr")
    gamma = np.sqrt(1e-1) * laplacian
    return n, m, residual, jacobian_sparse, gamma


def test_large_sparse_operator_path_matches_scipy():
    n, m, residual, jacobian_sparse, gamma = _sparse_problem()
    rec_products = [0]

    def jacobian(x):
        J = jacobian_sparse(x)
        JT = J.T.tocsr()

        def matvec(v):
            rec_products[0] += 1
            return J @ v

        def rmatvec(w):
            rec_products[0] += 1
            return JT @ w
        return linear_operator((m, n), matvec, rmatvec)

    x0 = np.zeros(n)
    res = levenberg_marquardt(residual, jacobian, x0, rtol=1e-12, atol=0.0,
                              regularization=gamma, max_inner_iterations=200)
    assert res.success, res.message
    assert res.jacobian_products == rec_products[0]

    def stacked_residual(x):
        return np.concatenate([residual(x), gamma @ x])

    def stacked_jacobian(x):
        return sp.vstack([jacobian_sparse(x), gamma]).tocsr()

    ref = least_squares(stacked_residual, x0, jac=stacked_jacobian, method="trf",
                        tr_solver="lsmr", tr_options={"atol": 1e-14, "btol": 1e-14},
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    # Both stop at rtol ≈ 1e-12 relative on the cost, far inside the required 1e-6.
    assert abs(res.cost - ref.cost) <= 1e-6 * ref.cost

    # x tolerance from strong convexity near the minimum: ‖x − x*‖ ≤ ‖∇C(x)‖ / μ with μ
    # the smallest eigenvalue of the Gauss–Newton Hessian JᵀJ + ΓᵀΓ; the same holds for
    # the reference, so ‖x_lm − x_ref‖ ≤ (‖g_lm‖ + ‖g_ref‖)/μ.  Factor 2: the true
    # Hessian differs from Gauss–Newton by Σ rᵢ∇²rᵢ (small residuals here).
    J = jacobian_sparse(res.x)
    hessian = (J.T @ J + gamma.T @ gamma).tocsc()
    mu = spla.eigsh(hessian, k=1, sigma=0.0, which="LM", return_eigenvectors=False)[0]

    def grad(x):
        return jacobian_sparse(x).T @ residual(x) + gamma.T @ (gamma @ x)

    bound = 2.0 * (np.linalg.norm(grad(res.x)) + np.linalg.norm(grad(ref.x))) / mu
    # ... plus the rounding floor of evaluating the gradient, ~eps·‖J‖‖r‖ / μ.
    bound += 1e3 * EPS * np.linalg.norm(ref.x)
    assert np.linalg.norm(res.x - ref.x) <= bound
    assert bound < 1e-6 * np.linalg.norm(ref.x)  # and the bound itself is tight


# ----------------------------------------------------------------------------- linear Tikhonov


def _tikhonov_problem():
    rng = np.random.default_rng(3)
    m, n = 30, 10
    A = rng.standard_normal((m, n))
    b = rng.standard_normal(m)
    L = np.diff(np.eye(n), axis=0)  # (n-1, n) first-difference operator
    gamma_dense = 0.7 * L
    return A, b, gamma_dense


@pytest.mark.parametrize("form", ["dense", "sparse", "scalar"])
@pytest.mark.parametrize("operator", [False, True], ids=["dense_J", "operator_J"])
def test_one_step_on_linear_problem_is_tikhonov_solution(form, operator):
    A, b, gamma_dense = _tikhonov_problem()
    n = A.shape[1]
    if form == "scalar":
        gamma_dense = 0.3 * np.eye(n)
        gamma = 0.3
    elif form == "sparse":
        gamma = sp.csr_matrix(gamma_dense)
    else:
        gamma = gamma_dense
    stacked = np.vstack([A, gamma_dense])
    exact = np.linalg.lstsq(stacked, np.concatenate([b, np.zeros(gamma_dense.shape[0])]),
                            rcond=None)[0]
    jac = (lambda x: linear_operator(A.shape, lambda v: A @ v, lambda w: A.T @ w)) \
        if operator else (lambda x: A)
    damping = 1e-12
    res = levenberg_marquardt(lambda x: A @ x - b, jac, np.ones(n), rtol=1e-14, atol=0.0,
                              regularization=gamma, max_iterations=1,
                              initial_damping=damping, inner_rtol=1e-14,
                              max_inner_iterations=200)
    assert res.status == "max_iterations" and res.accepted == 1
    sigma = np.linalg.svd(stacked, compute_uv=False)
    kappa = sigma[0] / sigma[-1]
    step = np.linalg.norm(exact - np.ones(n))
    # Relative to the exact step: the damping perturbs it by ≤ λ/σmin²; CGLS stopped at a
    # relative normal-equation residual 1e-14 adds ≤ κ²·1e-14; rounding adds ~κ·eps
    # (κ ≈ 4 here, factor 100 for the O(n) accumulation in QR/CGLS).
    tol = damping / sigma[-1] ** 2 + kappa ** 2 * (1e-14 if operator else 0.0) + 100 * kappa * EPS
    assert np.linalg.norm(res.x - exact) <= tol * step


# ----------------------------------------------------------------------------- history, messages


def test_history_monotone_and_timed():
    res = levenberg_marquardt(rosenbrock_residual, rosenbrock_jacobian,
                              np.array([-1.2, 1.0]), rtol=1e-10, atol=0.0)
    costs = [h["cost"] for h in res.history]
    walls = [h["wall_seconds"] for h in res.history]
    assert len(res.history) == res.accepted + 1
    assert set(res.history[0]) >= {"iteration", "cost", "wall_seconds", "damping", "step_norm"}
    assert all(c1 <= c0 for c0, c1 in zip(costs, costs[1:]))
    assert all(w1 > w0 for w0, w1 in zip(walls, walls[1:]))
    assert res.history[-1]["cost"] == res.cost
    assert [h["iteration"] for h in res.history] == sorted(h["iteration"] for h in res.history)
    assert res.iterations >= res.accepted
    assert isinstance(res.message, str) and len(res.message) > 10
    assert res.status in CONVERGED_STATUSES and res.success


def test_rtol_status_message():
    # A non-zero-residual problem (inconsistent linear data): only rtol can stop it.
    A = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    b = np.array([1.0, 1.0, 0.0])
    res = levenberg_marquardt(lambda x: A @ x - b, lambda x: A, np.zeros(2),
                              rtol=1e-6, atol=0.0)
    assert res.status == "converged_rtol"
    assert "rtol=1e-06" in res.message


def test_max_iterations_status():
    res = levenberg_marquardt(rosenbrock_residual, rosenbrock_jacobian,
                              np.array([-1.2, 1.0]), rtol=1e-12, atol=0.0, max_iterations=3)
    assert res.status == "max_iterations" and not res.success
    assert res.iterations == 3
    assert "max_iterations=3" in res.message


def test_rtol_is_required():
    with pytest.raises(TypeError):
        levenberg_marquardt(rosenbrock_residual, rosenbrock_jacobian, np.zeros(2), atol=0.0)
    with pytest.raises(TypeError):
        levenberg_marquardt(rosenbrock_residual, rosenbrock_jacobian, np.zeros(2), rtol=0.0)


@pytest.mark.parametrize("name", ["rtol", "atol"])
@pytest.mark.parametrize("bad", [-1e-6, float("nan"), float("inf"), "x"])
def test_bad_tolerance_raises_value_error_naming_it(name, bad):
    kwargs = {"rtol": 1e-6, "atol": 0.0, name: bad}
    with pytest.raises(ValueError, match=name):
        levenberg_marquardt(rosenbrock_residual, rosenbrock_jacobian, np.zeros(2), **kwargs)


# ----------------------------------------------------------------------------- non-finite


def test_nan_region_is_rejected_and_run_still_converges():
    target = np.array([2.0, 3.0, 1.0])
    returned_nan = []

    def residual(x):
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.where(x > 0, np.log(np.where(x > 0, x, 1.0)), np.nan) - np.log(target)
        returned_nan.append(bool(np.any(np.isnan(r))))
        return r

    def jacobian(x):
        return np.diag(1.0 / x)

    # The Gauss–Newton step from x0 is −x·log(x/target), which lands at x < 0 (NaN).
    res = levenberg_marquardt(residual, jacobian, np.array([20.0, 30.0, 0.5]),
                              rtol=1e-14, atol=1e-28, initial_damping=1e-8)
    assert any(returned_nan), "the test must actually visit the NaN region"
    assert res.iterations > res.accepted
    assert res.success, res.message
    assert all(math.isfinite(h["cost"]) for h in res.history)
    # zero-residual, J = diag(1/x) well conditioned at the target: x to ~1e-12 relative.
    np.testing.assert_allclose(res.x, target, rtol=1e-10)


def test_first_step_after_a_failed_evaluation_keeps_its_damping():
    """An evaluator that fails (NaN) for any step longer than 1 from the last point it
    evaluated, like a forward solve that fails for a too long optimizer step. After the
    failures the accepted step's damping is kept, so the next step is as short and
    succeeds at once; Nielsen's shrink by up to 3 would propose a failing length again."""
    last = {"x": None}

    def residual(x):
        if last["x"] is not None and abs(float(x[0] - last["x"])) > 1.0:
            return np.array([np.nan])
        last["x"] = float(x[0])
        return np.array([x[0] - 10.0])

    res = levenberg_marquardt(residual, lambda x: np.array([[1.0]]), np.array([0.0]), rtol=1e-12,
                              atol=0.0, initial_damping=1e-3, max_iterations=60)
    h = res.history
    assert res.iterations > res.accepted                      # failures happened
    first = next(i for i in range(1, len(h)) if h[i]["iteration"] > h[i - 1]["iteration"] + 1)
    # the step after the first post-failure acceptance: same damping, no failure between
    assert h[first + 1]["iteration"] == h[first]["iteration"] + 1
    assert h[first + 1]["damping"] == h[first]["damping"]
    # and the run gets there: 10 units in steps of at most 1
    assert abs(res.x[0] - 10.0) < 1e-6


def test_non_finite_residual_at_x0_raises():
    with pytest.raises(ValueError, match="x0"):
        levenberg_marquardt(lambda x: np.array([np.nan, 1.0]), lambda x: np.eye(2),
                            np.zeros(2), rtol=1e-6, atol=0.0)


def test_stalled_when_every_trial_is_non_finite():
    x0 = np.array([1.0, 2.0])

    def residual(x):
        return x.copy() if np.array_equal(x, x0) else np.full(2, np.nan)

    res = levenberg_marquardt(residual, lambda x: np.eye(2), x0, rtol=0.0, atol=0.0,
                              max_iterations=1000)
    assert res.status == "stalled" and not res.success
    assert res.accepted == 0 and np.array_equal(res.x, x0)
    assert "damping" in res.message or "floating point" in res.message


# ----------------------------------------------------------------------------- contract, counts


@pytest.mark.parametrize("operator", [False, True], ids=["dense", "operator"])
def test_jacobian_called_right_after_residual_at_same_x(operator):
    rec = Recorder(rosenbrock_residual, rosenbrock_jacobian, operator=operator)
    # A tiny initial damping makes the first step nearly Gauss–Newton, which overshoots
    # on Rosenbrock and is rejected, so the contract is exercised across rejections.
    res = levenberg_marquardt(rec.residual, rec.jacobian, np.array([-1.2, 1.0]),
                              rtol=1e-12, atol=1e-30, initial_damping=1e-12)
    assert res.iterations > res.accepted, "the test needs at least one rejected step"
    rec.assert_order_contract()


@pytest.mark.parametrize("operator", [False, True], ids=["dense", "operator"])
def test_evaluation_counts_match_wrappers(operator):
    rec = Recorder(rosenbrock_residual, rosenbrock_jacobian, operator=operator)
    res = levenberg_marquardt(rec.residual, rec.jacobian, np.array([-1.2, 1.0]),
                              rtol=1e-12, atol=1e-30)
    assert res.residual_evaluations == rec.count("r")
    assert res.jacobian_evaluations == rec.count("J")
    # one residual for x0 plus one per evaluated trial point
    assert res.residual_evaluations <= res.iterations + 1
    # the Jacobian is needed at x0 and at every accepted point except the final one
    assert res.jacobian_evaluations <= res.accepted + 1
    assert res.jacobian_products == rec.products
    if operator:
        # one Jᵀr per Jacobian, then ≤ one J·v and one Jᵀ·w per CGLS iteration
        assert rec.products <= res.jacobian_evaluations + 2 * res.inner_iterations


# ----------------------------------------------------------------------------- callback, filter


def test_callback_sees_every_accepted_entry_and_can_stop():
    seen = []

    def callback(entry):
        seen.append(entry)
        return len(seen) == 3

    res = levenberg_marquardt(rosenbrock_residual, rosenbrock_jacobian,
                              np.array([-1.2, 1.0]), rtol=1e-12, atol=0.0, callback=callback)
    assert res.status == "callback_stop" and not res.success
    assert seen == res.history and len(seen) == 3


def test_step_filter_keeps_parameters_in_bounds():
    # Unconstrained minimum at x = (−1, 2); with x ≥ 0 the constrained one is (0, 2).
    def residual(x):
        return np.array([x[0] + 1.0, x[1] - 2.0, 0.1 * x[0] * x[1]])

    def jacobian(x):
        return np.array([[1.0, 0.0], [0.0, 1.0], [0.1 * x[1], 0.1 * x[0]]])

    def keep_nonnegative(x, step):
        return np.maximum(x + step, 0.0) - x

    visited = []
    res = levenberg_marquardt(lambda x: (visited.append(x.copy()), residual(x))[1], jacobian,
                              np.array([1.0, 1.0]), rtol=1e-12, atol=0.0,
                              step_filter=keep_nonnegative)
    assert all(np.all(x >= 0.0) for x in visited)
    assert res.success, res.message
    # x1 sits exactly on the bound; x2 solves the 1-D problem there (r = x2 − 2).
    np.testing.assert_allclose(res.x, [0.0, 2.0], atol=1e-10)


def test_start_below_atol_needs_no_jacobian():
    rec = Recorder(rosenbrock_residual, rosenbrock_jacobian)
    res = levenberg_marquardt(rec.residual, rec.jacobian, np.array([1.0, 1.0]),
                              rtol=1e-6, atol=1e-12)
    assert res.status == "converged_atol" and res.success
    assert res.iterations == 0 and res.jacobian_evaluations == 0 == rec.count("J")
    assert res.residual_evaluations == 1 and len(res.history) == 1


@pytest.mark.parametrize("operator", [False, True], ids=["dense", "operator"])
def test_a_large_handed_over_damping_is_lowered_not_taken_for_convergence(operator):
    """A run started with a damping far above the point's own scale (as the optimizer hands
    the last material LM's damping to the next) makes a first step far below the step
    tolerance. That is not convergence: the damping is lowered and the run reaches the
    minimum of r = x - 10 instead of stopping at x0 with no step."""
    J = np.array([[1.0]])
    jac = (lambda x: linear_operator((1, 1), lambda v: J @ v, lambda w: J.T @ w)) if operator else (lambda x: J)
    res = levenberg_marquardt(lambda x: x - 10.0, jac, np.array([1.0]), rtol=1e-6, atol=0.0,
                              initial_damping=1e12, max_iterations=60)
    assert res.accepted >= 1
    # it stops on the step test, ||step|| < rtol (|x| + rtol) ~ 1e-5; the damped steps
    # before it shrink geometrically, so x lies within a few such steps of 10
    assert abs(res.x[0] - 10.0) < 1e-4
    assert res.success, res.message


# ----------------------------------------------------------------------------- the parts


def _step_model(inner_solver="cgls", seed=7):
    """An operator linearization: random J (40 x 12), r, sparse Γ, at x; and its dense data."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((40, 12))
    r = rng.standard_normal(40)
    gamma = sp.csr_matrix(0.5 * np.diff(np.eye(12), axis=0))
    x = rng.standard_normal(12)
    reg = lm_module._Regularization(gamma, 12)
    op = linear_operator(A.shape, lambda v: A @ v, lambda w: A.T @ w)
    model = lm_module._OperatorModel(op, r, reg.apply(x), reg, inner_solver)
    return model, A, r, gamma.toarray(), x


def _exact_step(A, r, G, x, damping):
    """(JᵀJ + ΓᵀΓ + λI)⁻¹ applied to −(Jᵀr + ΓᵀΓx), and the smallest eigenvalue of that matrix."""
    H = A.T @ A + G.T @ G + damping * np.eye(A.shape[1])
    g = A.T @ r + G.T @ (G @ x)
    return np.linalg.solve(H, -g), float(np.linalg.eigvalsh(H)[0]), H, g


@pytest.mark.parametrize("forcing", [1e-3, 1e-12])
def test_cgls_step_meets_its_forcing_on_the_normal_equations(forcing):
    model, A, r, G, x = _step_model()
    damping = 0.3
    delta, iterations = model.step(damping, forcing, 100)
    exact, lam_min, H, g = _exact_step(A, r, G, x, damping)
    normal_residual = np.linalg.norm(H @ delta + g)
    # CGLS's own test, recomputed from the matrices (rounding: ~eps·‖H‖‖δ‖)
    assert normal_residual <= forcing * np.linalg.norm(g) + 1e3 * EPS * np.linalg.norm(H, 2) * np.linalg.norm(delta)
    # so the step error is at most that residual over the smallest eigenvalue
    assert np.linalg.norm(delta - exact) <= normal_residual / lam_min * (1 + 1e-8) + 1e-12
    assert 0 < iterations <= 12 + 2     # CG on 12 unknowns, plus a little for rounding
    # Jδ accumulated by CGLS is J times the step (no extra product needed for the model)
    products = model.jacobian_products
    model.predicted_reduction(delta)
    assert model.jacobian_products == products
    np.testing.assert_allclose(model._last_j_delta, A @ delta, rtol=0, atol=1e3 * EPS * np.abs(A).sum())


def test_cgls_step_respects_the_inner_cap_and_costs_two_products_an_iteration():
    model, *_ = _step_model()
    before = model.jacobian_products
    _, iterations = model.step(1e-6, 1e-14, 3)
    assert iterations == 3
    assert model.jacobian_products - before == 2 * 3 - 1    # the last iteration needs no Jᵀ·w


@pytest.mark.parametrize("inner_solver", ["lsmr", "lsqr"])
def test_library_step_solves_the_same_damped_problem(inner_solver):
    model, A, r, G, x = _step_model(inner_solver)
    damping = 0.3
    forcing = 1e-12
    delta, iterations = model.step(damping, forcing, 100)
    exact, lam_min, H, g = _exact_step(A, r, G, x, damping)
    # SciPy's test ‖Āᵀr̄‖ ≤ atol·‖Ā‖·‖r̄‖ (Ā the damped matrix, r̄ ≤ ‖b‖): error ≤ that / λmin
    a_norm = np.sqrt(np.linalg.norm(H, 2))
    b_norm = np.linalg.norm(np.concatenate([r, G @ x]))
    bound = forcing * a_norm * b_norm / lam_min + 1e3 * EPS * np.linalg.norm(exact)
    assert np.linalg.norm(delta - exact) <= bound
    assert 0 < iterations <= 100
    # the predicted reduction needs Jδ: one more product, and the model's value
    products = model.jacobian_products
    predicted = model.predicted_reduction(delta)
    assert model.jacobian_products == products + 1
    Gd = G @ delta
    expected = -(g @ delta) - 0.5 * (A @ delta) @ (A @ delta) - 0.5 * Gd @ Gd
    assert predicted == pytest.approx(expected, rel=1e-12)


def test_dense_step_is_the_exact_damped_step():
    _, A, r, G, x = _step_model()
    reg = lm_module._Regularization(sp.csr_matrix(G), 12)
    model = lm_module._DenseModel(A, r, reg.apply(x), reg)
    exact, lam_min, H, _ = _exact_step(A, r, G, x, 0.3)
    delta, inner = model.step(0.3, 0.1, 5)
    kappa = np.linalg.norm(H, 2) / lam_min
    assert inner == 0
    assert np.linalg.norm(delta - exact) <= 100 * kappa * EPS * np.linalg.norm(exact)


@pytest.mark.parametrize("inner_solver", ["cgls", "lsmr", "lsqr"])
def test_every_inner_solver_converges_on_the_large_sparse_problem(inner_solver):
    n, m, residual, jacobian_sparse, gamma = _sparse_problem()

    def jacobian(x):
        J = jacobian_sparse(x)
        return linear_operator((m, n), lambda v: J @ v, lambda w: J.T @ w)

    # the reference: CGLS (test_large_sparse_operator_path_matches_scipy checks it against SciPy)
    # (LSMR's and LSQR's test ‖Āᵀr̄‖ ≤ η‖Ā‖‖r̄‖ is far looser than CGLS's ‖Āᵀr̄‖ ≤ η‖g‖ at
    # the same η: with the default forcing their steps are too rough for rtol = 1e-12 in 100
    # iterations, so every method gets a tight forcing here)
    reference = levenberg_marquardt(residual, jacobian, np.zeros(n), rtol=1e-12, atol=0.0,
                                    regularization=gamma, max_inner_iterations=200, inner_rtol=1e-8)
    res = levenberg_marquardt(residual, jacobian, np.zeros(n), rtol=1e-12, atol=0.0,
                              regularization=gamma, max_inner_iterations=200, inner_rtol=1e-8,
                              inner_solver=inner_solver)
    assert res.success and reference.success, res.message
    assert res.inner_iterations > 0
    # both stop at rtol ~1e-12 relative on the cost
    assert abs(res.cost - reference.cost) <= 1e-8 * reference.cost


def test_unknown_inner_solver_is_refused():
    with pytest.raises(ValueError, match="inner_solver"):
        levenberg_marquardt(lambda x: x, lambda x: np.eye(1), np.ones(1), rtol=1e-6, atol=0.0,
                            inner_solver="qr")


def test_nielsen_damping_rule():
    rule = NielsenDamping(8.0, floor=1.0)
    rule.accept(1.0)                      # a perfect model: 1 − (2·1 − 1)³ = 0 → factor 1/3
    assert rule.value == 8.0 / 3.0 and rule.nu == 2.0 and rule.at_accept == rule.value
    rule.accept(0.5)                      # 1 − 0³ = 1: kept
    assert rule.value == 8.0 / 3.0
    rule.accept(0.25)                     # 1 − (−0.5)³ = 1.125: grows a little
    assert rule.value == pytest.approx(8.0 / 3.0 * 1.125, rel=1e-15)
    start = rule.value
    assert rule.reject() is False and rule.value == 2.0 * start and rule.nu == 4.0
    assert rule.reject() is False and rule.value == 8.0 * start and rule.nu == 8.0
    rule.failed = True
    rule.accept(1.0)                      # after a failed evaluation the damping is kept
    assert rule.value == 8.0 * start and rule.failed is False and rule.nu == 2.0
    while not rule.reject():              # stalls once past STALL_FACTOR times the accepted one
        pass
    assert (lm_module.STALL_FACTOR * rule.at_accept < rule.value
            <= 2.0 * rule.nu * lm_module.STALL_FACTOR * rule.at_accept)


def test_nielsen_damping_lowers_to_its_floor_only():
    rule = NielsenDamping(50.0, floor=2.0)
    assert rule.too_large()
    rule.nu = 16.0
    rule.lower()
    assert rule.value == 5.0 and rule.nu == 2.0
    rule.lower()
    assert rule.value == 2.0 and not rule.too_large()     # not below the estimate
    rule.value, rule.failed = 10.0, True
    assert not rule.too_large()           # short after failures: a real limit, not the damping


def test_stopping_test():
    stop = StoppingTest(rtol=1e-3, atol=1e-8, max_iterations=5)
    assert stop.at_start(1e-9)[0] == "converged_atol"
    assert stop.at_start(1.0) is None
    assert StoppingTest(1e-3, 0.0, 0).at_start(1.0)[0] == "max_iterations"
    assert stop.before_step(5, 1.0)[0] == "max_iterations"
    assert stop.before_step(4, 0.0)[0] == "converged_step"
    assert stop.before_step(4, 1e-30) is None
    # ‖δ‖ < rtol (‖x‖ + rtol) = 1e-3 · (2 + 1e-3)
    assert stop.is_small(2.0e-3, 2.0) and not stop.is_small(2.002e-3, 2.0)
    assert stop.small_step(1e-4, 2.0)[0] == "converged_step"
    assert stop.after_accept(1.0, 1e-9, 1, failed=False)[0] == "converged_atol"
    assert stop.after_accept(1.0, 0.9995, 1, failed=False)[0] == "converged_rtol"
    assert stop.after_accept(1.0, 0.9995, 1, failed=True) is None    # a step failures shortened
    assert stop.after_accept(1.0, 0.5, 5, failed=False)[0] == "max_iterations"
    assert stop.after_accept(1.0, 0.5, 4, failed=False) is None
