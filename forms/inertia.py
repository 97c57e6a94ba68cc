r"""Inertia and body forces of the flesh, written in UFL (pure functions, no assembly).

    kinetic energy   T(v) = 1/2 int rho |v|^2 dx           (J)
    mass matrix      M    = d^2 T / dv^2                   (ufl.derivative twice; kg)
    gravity          V_g(u) = - int rho g . u dx           (J; its -derivative is the body force rho g)

``rho`` is the density (kg/m^3, default DENSITY_KG_M3 = 1100, soft tissue), ``g`` the
gravitational acceleration vector (m/s^2). The mass integrand is quadratic in P1 fields,
so the caller should integrate it with quadrature degree >= 2 (``mass_measure``) to get
the exact consistent mass matrix. Assembly lives in ``fenics_face.playback.dynamics``.
"""
from __future__ import annotations

import ufl

#: Default flesh density (kg/m^3).
DENSITY_KG_M3 = 1100.0
#: Quadrature degree that integrates rho v.w exactly for P1 v, w and constant rho.
MASS_QUADRATURE_DEGREE = 2


def mass_measure(mesh, degree: int = MASS_QUADRATURE_DEGREE):
    """The cell measure used for the inertia forms (exact for P1 x P1 at degree 2)."""
    return ufl.dx(domain=mesh, metadata={"quadrature_degree": degree})


def kinetic_energy(v, rho, dx):
    """T = 1/2 int rho v.v dx (J) of a velocity field v (m/s)."""
    return 0.5 * rho * ufl.inner(v, v) * dx


def mass_form(v, rho, dx, test, trial):
    """The bilinear mass form: the second derivative of the kinetic energy in v."""
    return ufl.derivative(ufl.derivative(kinetic_energy(v, rho, dx), v, test), v, trial)


def gravity_potential(u, rho, g, dx):
    """V_g = - int rho g.u dx (J): the potential of the body force rho g (N/m^3)."""
    return -rho * ufl.inner(g, u) * dx


def gravity_load(u, rho, g, dx, test):
    """The body-force load vector form int rho g.w dx (N): minus the derivative of V_g."""
    return -ufl.derivative(gravity_potential(u, rho, g, dx), u, test)
