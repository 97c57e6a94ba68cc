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
from ufl.core.expr import Expr

#: Default flesh density (kg/m^3).
DENSITY_KG_M3 = 1100.0
#: Quadrature degree that integrates rho v.w exactly for P1 v, w and constant rho.
MASS_QUADRATURE_DEGREE = 2


def mass_measure(mesh, degree: int = MASS_QUADRATURE_DEGREE) -> ufl.Measure:
    """The cell measure of the inertia forms (exact for P1 x P1 at degree 2).

    Parameters
    ----------
    mesh : dolfinx.mesh.Mesh
        The flesh mesh.
    degree : int
        The quadrature degree.

    Returns
    -------
    ufl.Measure
        ``ufl.dx`` on ``mesh`` with that quadrature degree.
    """
    return ufl.dx(domain=mesh, metadata={"quadrature_degree": degree})


def kinetic_energy(v: Expr, rho: Expr | float, dx: ufl.Measure) -> ufl.Form:
    """T = 1/2 int rho v.v dx (J).

    Parameters
    ----------
    v : ufl.core.expr.Expr
        The velocity field (m/s).
    rho : ufl.core.expr.Expr or float
        The density (kg/m^3).
    dx : ufl.Measure
        The cell measure (``mass_measure``).

    Returns
    -------
    ufl.Form
        T.
    """
    return 0.5 * rho * ufl.inner(v, v) * dx


def mass_form(v: ufl.Coefficient, rho: Expr | float, dx: ufl.Measure, test: ufl.Argument,
              trial: ufl.Argument) -> ufl.Form:
    """The bilinear mass form: the second derivative of the kinetic energy in v.

    Parameters
    ----------
    v : ufl.Coefficient
        The velocity (m/s) the kinetic energy is differentiated in.
    rho : ufl.core.expr.Expr or float
        The density (kg/m^3).
    dx : ufl.Measure
        The cell measure (``mass_measure``).
    test, trial : ufl.Argument
        The test and trial functions.

    Returns
    -------
    ufl.Form
        The mass matrix's form (kg).
    """
    return ufl.derivative(ufl.derivative(kinetic_energy(v, rho, dx), v, test), v, trial)


def gravity_potential(u: Expr, rho: Expr | float, g: Expr, dx: ufl.Measure) -> ufl.Form:
    """V_g = - int rho g.u dx (J): the potential of the body force rho g (N/m^3).

    Parameters
    ----------
    u : ufl.core.expr.Expr
        The displacement (m).
    rho : ufl.core.expr.Expr or float
        The density (kg/m^3).
    g : ufl.core.expr.Expr
        The gravitational acceleration (m/s^2), a vector.
    dx : ufl.Measure
        The cell measure.

    Returns
    -------
    ufl.Form
        V_g.
    """
    return -rho * ufl.inner(g, u) * dx


def gravity_load(u: ufl.Coefficient, rho: Expr | float, g: Expr, dx: ufl.Measure,
                 test: ufl.Argument) -> ufl.Form:
    """The body-force load form int rho g.w dx (N): minus the derivative of V_g.

    Parameters
    ----------
    u : ufl.Coefficient
        The displacement (m).
    rho, g, dx
        As in ``gravity_potential``.
    test : ufl.Argument
        The test function w.

    Returns
    -------
    ufl.Form
        The linear form of the gravity load.
    """
    return -ufl.derivative(gravity_potential(u, rho, g, dx), u, test)
