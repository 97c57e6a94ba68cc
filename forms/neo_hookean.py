r"""Invertible compressible Neo-Hookean energy (the paper's eq. 2), written in UFL.

    Psi = mu/2 (I1 - 3) - mu log sqrt(I3) + lambda/2 (log sqrt(I3))^2,
    I1 = tr C, I3 = det C = J^2, C = F^T F, F = I + grad u.

Two things make the plain formula unfit for faces, and both are handled here once:

Small strains. Facial strains are small, and I1 - 3 - 2 log J cancels catastrophically
(each term is O(1), their sum O(strain^2)). With H = grad u the same quantity is

    I1 - 3 - 2 log J = |H|^2 - 2 i2(H) - 2 det H + 2 g(d),
    d = J - 1 = tr H + i2(H) + det H,     i2(H) = ((tr H)^2 - tr(H H)) / 2,
    g(d) = d - log(1 + d),

in which no O(1) term appears: d is computed from the invariants of H, g(d) uses a power
series for |d| < SERIES_RADIUS (there log(1 + d) = d - g(d)), and elsewhere log(1 + d)
uses Kahan's log1p trick (UFL has no log1p). Energy and residual keep their relative
accuracy at strains of 1e-6 and below.

Inversion (Teran et al. 2005 make the model usable through element inversion). log J is
undefined for J <= 0 and its derivatives blow up as J -> 0. Below J_MIN we replace
l(J) = log J by its second-order Taylor expansion about J_MIN,

    l(J) = log J_MIN + (J - J_MIN)/J_MIN - (J - J_MIN)^2 / (2 J_MIN^2),   J < J_MIN,

which is C^2 at J_MIN (value, slope and curvature match), finite for every J including
J <= 0, and keeps the energy growing as the element is compressed through zero volume:
-mu l(J) and lambda/2 l(J)^2 both grow without bound as J -> -inf, so the elastic forces
push an inverted element back. J_MIN = 0.2 (an 80 % volume loss) is far outside what a
face sculpt asks for, so the extension changes nothing in normal use.
"""
from __future__ import annotations

import math

import ufl
from ufl.core.expr import Expr

#: Below this volume ratio J = det F the log terms use their quadratic extension.
J_MIN = 0.2
#: For |J - 1| below this, d - log(1 + d) is evaluated by its power series.
SERIES_RADIUS = 1.0e-3
# Terms of g(d) = sum_{k>=2} (-1)^k d^k / k kept: the first neglected term, d^7/7, is
# 3e-16 relative to g ~ d^2/2 at d = 1e-3, i.e. below double-precision eps.
_SERIES_TERMS = 6


def lame_from_youngs(youngs_modulus: float, poisson_ratio: float) -> tuple[float, float]:
    """Lamé parameters from Young's modulus and Poisson's ratio.

    Parameters
    ----------
    youngs_modulus : float
        Young's modulus E (Pa), positive and finite.
    poisson_ratio : float
        Poisson's ratio nu, in (-1, 0.5).

    Returns
    -------
    mu, lam : float
        The shear modulus mu = E / (2 (1 + nu)) and lambda = E nu / ((1 + nu)(1 - 2 nu)) (Pa).

    Raises
    ------
    ValueError
        E not positive and finite, or nu outside (-1, 0.5).
    """
    E, nu = float(youngs_modulus), float(poisson_ratio)
    if not (E > 0.0) or not math.isfinite(E):
        raise ValueError(f"Young's modulus must be positive and finite, got {E} Pa")
    if not (-1.0 < nu < 0.5):
        raise ValueError(f"Poisson's ratio must lie in (-1, 0.5), got {nu}")
    mu = E / (2.0 * (1.0 + nu))
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return mu, lam


def _second_invariant(H):
    """i2(H) = ((tr H)^2 - tr(H H)) / 2."""
    return 0.5 * (ufl.tr(H) ** 2 - ufl.tr(H * H))


def volume_change(H: Expr) -> Expr:
    """d = det(I + H) - 1, computed from the invariants of H (no cancellation).

    Parameters
    ----------
    H : ufl.core.expr.Expr
        The displacement gradient grad u (3 x 3).

    Returns
    -------
    ufl.core.expr.Expr
        tr H + i2(H) + det H.
    """
    return ufl.tr(H) + _second_invariant(H) + ufl.det(H)


def _log1p(d):
    """log(1 + d) for J = 1 + d >= J_MIN, accurate for small d (Kahan's log1p trick).

    w = 1 + d is rounded; log(w) * d / (w - 1) cancels that rounding error. The arguments
    are clamped so that the branch not taken by the caller stays finite.
    """
    w = ufl.max_value(1.0 + d, J_MIN)
    small = ufl.lt(abs(w - 1.0), 1e-300)
    return ufl.conditional(small, d, ufl.ln(w) * d / ufl.conditional(small, 1.0, w - 1.0))


def _log_extension(j):
    """Second-order Taylor expansion of log J about J_MIN (used for J < J_MIN)."""
    s = j - J_MIN
    return math.log(J_MIN) + s / J_MIN - s**2 / (2.0 * J_MIN**2)


def _g(d):
    """g(d) = d - l(1 + d), l = log with the inversion extension; a series near d = 0."""
    series = 0
    for k in range(_SERIES_TERMS, 1, -1):  # smallest terms first
        series = series + (-1) ** k * d**k / k
    log_j = ufl.conditional(ufl.lt(1.0 + d, J_MIN), _log_extension(1.0 + d), _log1p(d))
    return ufl.conditional(ufl.lt(abs(d), SERIES_RADIUS), series, d - log_j)


def log_jacobian(H: Expr) -> Expr:
    """log J with J = det(I + H): a series near J = 1, the quadratic extension below J_MIN.

    Parameters
    ----------
    H : ufl.core.expr.Expr
        The displacement gradient grad u (3 x 3).

    Returns
    -------
    ufl.core.expr.Expr
        l(J) of the module docstring, d - g(d) with d = J - 1.
    """
    d = volume_change(H)
    return d - _g(d)


def _log_jacobian_direct(J):
    """log J with the inversion extension, evaluated directly (no small-strain guards)."""
    return ufl.conditional(ufl.lt(J, J_MIN), _log_extension(J), ufl.ln(ufl.max_value(J, J_MIN)))


def energy_density(u: Expr, mu: Expr | float, lam: Expr | float, *, small_strain_guard: bool = True) -> Expr:
    """Neo-Hookean strain-energy density Psi (J/m^3).

    Equal to mu/2 (I1 - 3) - mu log J + lam/2 (log J)^2 wherever J >= J_MIN, with the
    inversion extension below.

    Parameters
    ----------
    u : ufl.core.expr.Expr
        The displacement (m), a vector field.
    mu, lam : ufl.core.expr.Expr or float
        The Lamé fields (Pa), e.g. per-tet DG0 functions.
    small_strain_guard : bool
        True (the default) evaluates Psi in the cancellation-free form of the module
        docstring: use it for the energy and the residual, whose values are O(strain^2) and
        O(strain) sums of O(1) terms in the direct form. False gives the same function
        written directly; its second derivative (the tangent) is O(1) at rest and has no such
        cancellation, and it compiles to a kernel about 3x cheaper, so the tangent is derived
        from it (see ``fenics_face.fem.model``).

    Returns
    -------
    ufl.core.expr.Expr
        Psi (J/m^3).
    """
    H = ufl.grad(u)
    if not small_strain_guard:
        F = ufl.Identity(len(u)) + H
        log_j = _log_jacobian_direct(ufl.det(F))
        return 0.5 * mu * (ufl.inner(F, F) - 3.0) - mu * log_j + 0.5 * lam * log_j**2
    d = volume_change(H)
    g = _g(d)
    log_j = d - g
    deviatoric = ufl.inner(H, H) - 2.0 * _second_invariant(H) - 2.0 * ufl.det(H) + 2.0 * g
    return 0.5 * mu * deviatoric + 0.5 * lam * log_j**2


def internal_energy(u: Expr, mu: Expr | float, lam: Expr | float, dx: ufl.Measure | None = None, *,
                    small_strain_guard: bool = True) -> ufl.Form:
    """Total elastic energy (J): the integral of ``energy_density`` over the flesh volume.

    Parameters
    ----------
    u : ufl.core.expr.Expr
        The displacement (m).
    mu, lam : ufl.core.expr.Expr or float
        The Lamé fields (Pa).
    dx : ufl.Measure, optional
        The cell measure; ``ufl.dx`` when omitted.
    small_strain_guard : bool
        As in ``energy_density``.

    Returns
    -------
    ufl.Form
        The energy functional.
    """
    if dx is None:
        dx = ufl.dx
    return energy_density(u, mu, lam, small_strain_guard=small_strain_guard) * dx
