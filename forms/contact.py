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


def penetration(x, centre, radius):
    """<r - |x - c|>_+ (m): how deep the point x lies inside the sphere (0 outside)."""
    d = x - centre
    return ufl.max_value(radius - ufl.sqrt(ufl.inner(d, d)), 0.0)


def penalty_density(x, centre, radius, stiffness):
    """kappa/2 <r - |x - c|>_+^2 (J/m^2)."""
    return 0.5 * stiffness * penetration(x, centre, radius) ** 2


def sphere_penalty_energy(u, X, centre, radius, stiffness, measure):
    """E_c = int kappa/2 <r - |X + u - c|>_+^2 over ``measure`` (J).

    u: displacement (m); X: rest position (``ufl.SpatialCoordinate``); centre: a vector
    ``Constant`` (m) updated as the sphere moves; radius (m) and stiffness (N/m^3):
    ``Constant`` or float.
    """
    return penalty_density(X + u, centre, radius, stiffness) * measure
