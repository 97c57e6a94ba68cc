"""The physics of fenics-face, written once, as pure functions that build UFL expressions.

Nothing in this package assembles, solves or touches a mesh: every function takes UFL
objects (a displacement, per-tet Lamé fields, ...) and returns a UFL expression. The
residual, the tangent, the material sensitivities and the dynamics are all derived from
these energies with ``ufl.derivative`` elsewhere (``fenics_face.fem.model``).
"""
from .neo_hookean import (  # noqa: F401
    J_MIN,
    SERIES_RADIUS,
    energy_density,
    internal_energy,
    lame_from_youngs,
    log_jacobian,
    volume_change,
)
