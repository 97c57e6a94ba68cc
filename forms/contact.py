r"""Contact of the flesh with a kinematic rigid sphere: a penalty energy written in UFL.

With x = X + u the current position of a surface point, c the sphere's current centre
and r its radius (m), the gap is g = |x - c| - r (negative inside the sphere) and

    E_c = kappa/2 int_Gamma <r - |x - c|>_+^2 dA        (J)

with <s>_+ = max(s, 0) and kappa (N/m^3, i.e. Pa per metre of penetration) the penalty
stiffness. E_c is C^1 in u (its Hessian jumps where contact begins), exactly zero, with
zero derivatives, wherever every point is outside the sphere, and pushes a penetrating
point out along the sphere's normal with pressure kappa * depth.

``penalty_density`` is the integrand; ``sphere_penalty_energy`` the form over a surface
measure (e.g. ``ufl.ds`` of the flesh's outer facets, or ``ufl.dx`` of a skin surface
mesh). ``fenics_face.playback.dynamics`` uses the same law, vertex-sampled on the embedded skin
(see its docstring for why); residual and tangent come from ``ufl.derivative``.
"""
from __future__ import annotations

import ufl
from ufl.core.expr import Expr


def penetration(x: Expr, centre: Expr, radius: Expr | float) -> Expr:
    """<r - |x - c|>_+ (m): how deep the point x lies inside the sphere (0 outside).

    Parameters
    ----------
    x : ufl.core.expr.Expr
        The current position (m).
    centre : ufl.core.expr.Expr
        The sphere's centre (m).
    radius : ufl.core.expr.Expr or float
        Its radius (m).

    Returns
    -------
    ufl.core.expr.Expr
        The penetration depth (m).
    """
    d = x - centre
    return ufl.max_value(radius - ufl.sqrt(ufl.inner(d, d)), 0.0)


def penalty_density(x: Expr, centre: Expr, radius: Expr | float, stiffness: Expr | float) -> Expr:
    """kappa/2 <r - |x - c|>_+^2 (J/m^2).

    Parameters
    ----------
    x, centre, radius
        As in ``penetration`` (m).
    stiffness : ufl.core.expr.Expr or float
        The penalty stiffness kappa (N/m^3).

    Returns
    -------
    ufl.core.expr.Expr
        The penalty energy per unit area (J/m^2).
    """
    return 0.5 * stiffness * penetration(x, centre, radius) ** 2


def sphere_penalty_energy(u: Expr, X: Expr, centre: Expr, radius: Expr | float, stiffness: Expr | float,
                          measure: ufl.Measure) -> ufl.Form:
    """E_c = int kappa/2 <r - |X + u - c|>_+^2 over ``measure`` (J).

    Parameters
    ----------
    u : ufl.core.expr.Expr
        The displacement (m).
    X : ufl.core.expr.Expr
        The rest position (``ufl.SpatialCoordinate``, m).
    centre : ufl.core.expr.Expr
        A vector ``Constant`` (m), updated as the sphere moves.
    radius : ufl.core.expr.Expr or float
        The sphere's radius (m): a ``Constant`` or a float.
    stiffness : ufl.core.expr.Expr or float
        The penalty stiffness kappa (N/m^3): a ``Constant`` or a float.
    measure : ufl.Measure
        The surface measure integrated over.

    Returns
    -------
    ufl.Form
        E_c.
    """
    return penalty_density(X + u, centre, radius, stiffness) * measure
