"""Taylor and adjoint checks of the forward maps' Jacobians (test helpers)."""
from __future__ import annotations

import numpy as np

#: eps values of the Taylor tests (tests/optimize/test_forward_maps.py says why the lower end)
TAYLOR_EPS = 0.1 * 2.0 ** -np.arange(8)          # 1e-1 ... 7.8e-4


def orders_of(rem):
    return np.log(rem[:-1] / rem[1:]) / np.log(TAYLOR_EPS[:-1] / TAYLOR_EPS[1:])


def assert_taylor_order_two(residual, x0, r0, v, Jv, floor):
    """|r(x0 + eps v) - r0 - eps J v| falls as eps^2 over TAYLOR_EPS, stays above the
    Newton floor, and a 1 % wrong J v shows a first-order remainder (the check can fail)."""
    rem, rem_wrong = [], []
    for eps in TAYLOR_EPS:
        d = residual(x0 + eps * v) - r0
        rem.append(np.linalg.norm(d - eps * Jv))
        rem_wrong.append(np.linalg.norm(d - 1.01 * eps * Jv))
    rem, orders = np.array(rem), orders_of(np.array(rem))
    assert rem[-1] > 30 * floor, (rem, floor)        # eps range above the Newton floor
    assert orders.min() >= 1.9, (rem, orders)
    assert orders_of(np.array(rem_wrong))[-1] < 1.2


def assert_adjoint(J, seed):
    """w.(J q) = (J^T w).q for random q, w (the same symmetric LDL^T factors serve both:
    round-off times cond(K), far inside 1e-10 relative); returns (q, J q)."""
    rng = np.random.default_rng(seed)
    q = 0.5 * rng.standard_normal(J.shape[1])
    w = rng.standard_normal(J.shape[0])
    Jq, Jtw = J.matvec(q), J.rmatvec(w)
    lhs, rhs = w @ Jq, Jtw @ q
    assert abs(lhs - rhs) <= 1e-10 * abs(lhs), (lhs, rhs)
    assert abs(lhs) > 1e-3 * np.linalg.norm(w) * np.linalg.norm(Jq)   # not small by cancellation
    return q, Jq
