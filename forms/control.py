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

import ufl


def wendland_c2(s):
    """w(s) = (1 - s)^4 (4 s + 1) on [0, 1), 0 beyond (s >= 0). Works on floats, NumPy arrays
    and UFL expressions alike for s in [0, 1); callers clamp s (``numpy.minimum(s, 1)``,
    ``ufl.min_value``) so that w(1) = 0 covers everything beyond."""
    return (1.0 - s) ** 4 * (4.0 * s + 1.0)


def load_potential(u, b, dx):
    """V_b = - int b . u dx (J): the potential of a body-force density b (N/m^3)."""
    return -ufl.inner(b, u) * dx


def load_form(u, b, dx, test):
    """The nodal load of b: - dV_b/du[test] = int b . test dx (N)."""
    return -ufl.derivative(load_potential(u, b, dx), u, test)


def crush_barrier(u, j_active: float, j_floor: float):
    """r(J) of the module docstring (dimensionless), J = det(I + grad u)."""
    J = ufl.det(ufl.Identity(len(u)) + ufl.grad(u))
    return ufl.conditional(ufl.lt(J, j_active), (j_active - J) ** 2 / ((j_active - j_floor) * (J - j_floor)), 0.0)


def tear_barrier(u, i_active: float, i_limit: float):
    """r(I1_bar) of the module docstring (dimensionless), for states with J > 0."""
    F = ufl.Identity(len(u)) + ufl.grad(u)
    stretch = ufl.inner(F, F) * ufl.det(F) ** (-2.0 / 3.0)
    return ufl.conditional(ufl.gt(stretch, i_active),
                           (stretch - i_active) ** 2 / ((i_limit - i_active) * (i_limit - stretch)), 0.0)
