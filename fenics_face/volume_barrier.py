"""The optimizer's volume barrier: one residual per tet that grows as the tet collapses.

r_e = weight * (mean of forms.control.volume_barrier over tet e), zero (with zero slope)
for tets with J >= j_active, unbounded as J -> j_floor. The residual and its Jacobian dr/du are the UFL
form int r(J) q dx (q a DG0 test function, divided by the tet volume) and its
``ufl.derivative`` in u, so any displacement degree is exact. A state in which some tet
has J <= j_floor at a corner-based measure (``tet_geometry.volume_ratios``, exact for P1)
is not admissible: ``admissible`` says so, and the forward maps reject such trial points.

The rows a least-squares run sees are fixed for that run (``select``): the tets whose J is
below ``watch_j`` in one of the given states; the others are zero there and stay so for
steps short enough not to cross from watch_j to j_active.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse
import ufl

from . import compat
from .form_compiler import compile_form
from .errors import InputError
from .tet_geometry import volume_ratios
from fenics_face.forms.control import volume_barrier

#: tets with J below this in a run's start states get a barrier row for that run
WATCH_J = 0.8


class VolumeBarrier:
    """Per-tet barrier residuals on ``model`` (module docstring)."""

    def __init__(self, model, *, j_active: float, j_floor: float, weight: float, watch_j: float = WATCH_J):
        if not (0.0 <= j_floor < j_active < 1.0):
            raise InputError("volume barrier", f"need 0 <= j_floor < j_active < 1, got j_floor = {j_floor!r}, "
                                               f"j_active = {j_active!r}")
        if not (np.isfinite(weight) and weight > 0.0):
            raise InputError("volume barrier", f"weight must be a positive number, got {weight!r}")
        self.model = model
        self.j_active, self.j_floor, self.weight = float(j_active), float(j_floor), float(weight)
        self.watch_j = max(float(watch_j), self.j_active)
        W = model.W
        q, du = ufl.TestFunction(W), ufl.TrialFunction(model.V)
        dx = ufl.dx(domain=model.mesh, metadata={"quadrature_degree": 2 * (model.degree - 1)})
        density = volume_barrier(model.u, self.j_active, self.j_floor) * q * dx
        self._residual_form = compile_form(density)
        self._jacobian_form = compile_form(ufl.derivative(density, model.u, du))
        volumes = compat.assemble_vector_array(compile_form(q * ufl.dx(domain=model.mesh)))
        self._scale = self.weight / volumes[model.dg0_of_tet]      # per input tet
        self.rows = np.zeros(0, dtype=np.int64)                    # input tets with a row

    def volume_ratios(self, u: np.ndarray) -> np.ndarray:
        """J per tet (corner-based) in state u (dof array, m)."""
        m = self.model
        return volume_ratios(m.points, m.tets, m.to_nodal(u))

    def admissible(self, u: np.ndarray) -> bool:
        """True when every tet keeps J > j_floor."""
        return bool(self.volume_ratios(u).min() > self.j_floor)

    def select(self, states) -> None:
        """Give a row to every tet with J < watch_j in one of ``states`` (dof arrays)."""
        watched = np.zeros(self.model.num_tets, dtype=bool)
        for u in states:
            if u is not None:
                watched |= self.volume_ratios(u) < self.watch_j
        self.rows = np.flatnonzero(watched)

    @property
    def size(self) -> int:
        return len(self.rows)

    def residual(self, u: np.ndarray) -> np.ndarray:
        """(size,) the rows' residuals at u (the caller checks ``admissible`` first)."""
        if not self.size:
            return np.zeros(0)
        self.model.set_displacement(u)
        r = compat.assemble_vector_array(self._residual_form)[self.model.dg0_of_tet]
        return (self._scale * r)[self.rows]

    def jacobian(self, u: np.ndarray) -> scipy.sparse.csr_matrix:
        """(size x dofs) d residual / du at u."""
        if not self.size:
            return scipy.sparse.csr_matrix((0, self.model.num_dofs))
        self.model.set_displacement(u)
        A = compat.assemble_scipy_matrix(self._jacobian_form)
        dg0 = self.model.dg0_of_tet[self.rows]
        return (scipy.sparse.diags(self._scale[self.rows]) @ A[dg0]).tocsr()
