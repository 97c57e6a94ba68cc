r"""Control loads and the tet barriers of the optimizer, written in UFL (pure functions).

Control load. A control site k acts on the flesh through a body-force density b (N/m^3);
its potential is

    V_b(u) = - int b . u dx            (J)

and the nodal load vector is -dV_b/du[v] = int b . v dx (``ufl.derivative``). A kernel
site spreads its force a_k (N) over b = a_k phi_k / int phi_k dx with phi_k the Wendland
C^2 function of the distance to the site's centre, scaled by a radius r:

    w(s) = (1 - s)^4 (4 s + 1)  for s < 1,  0 beyond:   C^2, compactly supported, w(0) = 1.

Tet barriers. The optimizer's objective sees a tet being crushed or torn through two
residuals per tet, of the volume ratio J = det F and of the isochoric stretch
I1_bar = tr(F^T F) / J^(2/3) (3 for a rigid motion, lambda^2 + 2/lambda for a volume-keeping
stretch lambda), F = I + grad u:

    crush:  r(J)  = (J_a - J)^2 / ((J_a - J_f) (J - J_f))        for J_f < J < J_a,
    tear:   r(I)  = (I - I_a)^2 / ((I_l - I_a) (I_l - I))        for I_a < I < I_l,

and 0 beyond J_a, below I_a: C^1 (value and slope zero where they start, so a least-squares
model of them is smooth there), growing without bound as J falls to the floor J_f or I
rises to the limit I_l. Their squares are the barriers a least-squares solver minimizes;
states at the floor or the limit anywhere are not admissible (the caller rejects them
before evaluating r).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import ufl
from ufl.core.expr import Expr

if TYPE_CHECKING:
    import numpy as np


def wendland_c2(s: float | np.ndarray | Expr) -> float | np.ndarray | Expr:
    """The Wendland C^2 kernel w(s) = (1 - s)^4 (4 s + 1) on [0, 1).

    Works on floats, NumPy arrays and UFL expressions alike for s in [0, 1); callers clamp s
    (``numpy.minimum(s, 1)``, ``ufl.min_value``) so that w(1) = 0 covers everything beyond.

    Parameters
    ----------
    s : float, numpy.ndarray or ufl.core.expr.Expr
        The distance to the site's centre over the kernel radius, s >= 0.

    Returns
    -------
    float, numpy.ndarray or ufl.core.expr.Expr
        w(s), of the type of ``s``; w(0) = 1.
    """
    return (1.0 - s) ** 4 * (4.0 * s + 1.0)


def load_potential(u: Expr, b: Expr, dx: ufl.Measure) -> ufl.Form:
    """V_b = - int b . u dx (J): the potential of a body-force density b.

    Parameters
    ----------
    u : ufl.core.expr.Expr
        The displacement (m).
    b : ufl.core.expr.Expr
        The body-force density (N/m^3).
    dx : ufl.Measure
        The cell measure.

    Returns
    -------
    ufl.Form
        V_b.
    """
    return -ufl.inner(b, u) * dx


def load_form(u: ufl.Coefficient, b: Expr, dx: ufl.Measure, test: ufl.Argument) -> ufl.Form:
    """The nodal load of b: - dV_b/du[test] = int b . test dx (N).

    Parameters
    ----------
    u : ufl.Coefficient
        The displacement (m) that V_b is differentiated in.
    b : ufl.core.expr.Expr
        The body-force density (N/m^3).
    dx : ufl.Measure
        The cell measure.
    test : ufl.Argument
        The test function.

    Returns
    -------
    ufl.Form
        The linear form of the load.
    """
    return -ufl.derivative(load_potential(u, b, dx), u, test)


def crush_barrier(u: Expr, j_active: float, j_floor: float) -> Expr:
    """The crush residual r(J) of the module docstring (dimensionless), J = det(I + grad u).

    Parameters
    ----------
    u : ufl.core.expr.Expr
        The displacement (m).
    j_active : float
        J_a: r is 0 for J >= J_a.
    j_floor : float
        J_f < J_a: r grows without bound as J falls to it.

    Returns
    -------
    ufl.core.expr.Expr
        r(J).
    """
    J = ufl.det(ufl.Identity(len(u)) + ufl.grad(u))
    return ufl.conditional(ufl.lt(J, j_active), (j_active - J) ** 2 / ((j_active - j_floor) * (J - j_floor)), 0.0)


def tear_barrier(u: Expr, i_active: float, i_limit: float) -> Expr:
    """The tear residual r(I1_bar) of the module docstring (dimensionless), for states with J > 0.

    Parameters
    ----------
    u : ufl.core.expr.Expr
        The displacement (m).
    i_active : float
        I_a: r is 0 for I1_bar <= I_a.
    i_limit : float
        I_l > I_a: r grows without bound as I1_bar rises to it.

    Returns
    -------
    ufl.core.expr.Expr
        r(I1_bar).
    """
    F = ufl.Identity(len(u)) + ufl.grad(u)
    stretch = ufl.inner(F, F) * ufl.det(F) ** (-2.0 / 3.0)
    return ufl.conditional(ufl.gt(stretch, i_active),
                           (stretch - i_active) ** 2 / ((i_limit - i_active) * (i_limit - stretch)), 0.0)
