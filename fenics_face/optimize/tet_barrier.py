"""The optimizer's tet barriers: residuals that grow as a tet is crushed or torn.

Per tet two residuals (``forms.control``): crush, of the volume ratio J below j_active,
unbounded at j_floor; tear, of the isochoric stretch I1_bar = tr(F^T F) / J^(2/3) above the
value of a volume-keeping stretch ``stretch_active``, unbounded at that of ``stretch_limit``
(``tet_geometry.stretch_invariant``). Each is ``weight`` times the mean of its UFL density
over the tet: the form int r q dx (q a DG0 test function) divided by the tet volume, and
its ``ufl.derivative`` in u, so any displacement degree is exact. A state in which some tet
reaches the floor or the limit at its corner-based measures (``tet_geometry``, exact for
P1), or a largest principal stretch at ``stretch_limit`` (the health report's torn tet: a tet
that swells, as at the tip of the slit between the lips when the jaw opens, passes it in
one direction with I1_bar below its limit), is not admissible: ``admissible`` says so, and
the forward maps reject such trial points.

The rows a least-squares run sees are fixed for that run (``select``): the tets whose J is
below ``watch_j``, or whose stretch is above ``watch_stretch``, in one of the given
states; the others are zero there and stay so for steps short enough not to cross from
the watch values to the active ones. On several ranks the rows are whole on every rank
and their Jacobian has this rank's dof columns (``FleshModel.tet_rows``).
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import scipy.sparse
import ufl

from ..errors import InputError
from ..fem import compat
from ..fem.form_compiler import compile_form
from ..fem.model import FleshModel
from ..fem.tet_geometry import isochoric_stretch, largest_stretches, stretch_invariant, volume_ratios
from ..forms.control import crush_barrier, tear_barrier
from ..typed_values import is_number

#: tets with J below this (or a stretch above WATCH_STRETCH) in a run's start states get rows
WATCH_J = 0.8
WATCH_STRETCH = 1.6


class TetBarrier:
    """Per-tet crush and tear residuals on a model (module docstring).

    Parameters
    ----------
    model : FleshModel
        The flesh model.
    weight : float
        The factor on every residual, > 0.
    j_active, j_floor : float
        The crush residual starts below J = j_active and is unbounded at j_floor
        (0 <= j_floor < j_active < 1).
    stretch_active, stretch_limit : float
        The tear residual starts above the isochoric stretch of a volume-keeping stretch
        ``stretch_active`` and is unbounded at that of ``stretch_limit`` (1 < active < limit).
    watch_j, watch_stretch : float
        ``select`` gives rows to the tets below ``watch_j`` or above ``watch_stretch``.

    Raises
    ------
    InputError
        The thresholds out of order or not numbers, or a weight that is not positive.
    """

    def __init__(self, model: FleshModel, *, weight: float, j_active: float, j_floor: float,
                 stretch_active: float, stretch_limit: float, watch_j: float = WATCH_J,
                 watch_stretch: float = WATCH_STRETCH):
        if not (is_number(j_floor) and is_number(j_active) and 0.0 <= j_floor < j_active < 1.0):
            raise InputError("tet barrier", f"need 0 <= j_floor < j_active < 1, got j_floor = {j_floor!r}, "
                                            f"j_active = {j_active!r}")
        if not (is_number(stretch_active) and is_number(stretch_limit) and 1.0 < stretch_active < stretch_limit):
            raise InputError("tet barrier", f"need 1 < stretch_active < stretch_limit, got {stretch_active!r}, "
                                            f"{stretch_limit!r}")
        if not (is_number(weight) and weight > 0.0):
            raise InputError("tet barrier", f"weight must be a positive number, got {weight!r}")
        self.model = model
        self.weight = float(weight)
        self.j_active, self.j_floor = float(j_active), float(j_floor)
        self.stretch_active, self.stretch_limit = float(stretch_active), float(stretch_limit)
        self.i_active, self.i_limit = stretch_invariant(stretch_active), stretch_invariant(stretch_limit)
        self.watch_j = max(float(watch_j), self.j_active)
        self.watch_i = min(stretch_invariant(watch_stretch), self.i_active)
        q, du = ufl.TestFunction(model.W), ufl.TrialFunction(model.V)
        dx = ufl.dx(domain=model.mesh, metadata={"quadrature_degree": 2 * (model.degree - 1)})
        densities = (crush_barrier(model.u, self.j_active, self.j_floor) * q * dx,
                     tear_barrier(model.u, self.i_active, self.i_limit) * q * dx)
        self._residual_forms = tuple(compile_form(d) for d in densities)
        self._jacobian_forms = tuple(compile_form(ufl.derivative(d, model.u, du)) for d in densities)
        volumes = model.tet_values(compat.assemble_vector_array(compile_form(q * ufl.dx(domain=model.mesh))))
        self._scale = self.weight / volumes      # per input tet
        self.rows = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))   # crush, tear: input tets

    def measures(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """J and I1_bar per tet (corner-based).

        Parameters
        ----------
        u : numpy.ndarray
            A displacement dof array (m).

        Returns
        -------
        J, I1_bar : numpy.ndarray
            Shape (T,) each.
        """
        return self._measures_of(self.model.to_nodal(u))

    def _measures_of(self, nodal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = self.model
        return volume_ratios(m.points, m.tets, nodal), isochoric_stretch(m.points, m.tets, nodal)

    def admissible(self, u: np.ndarray) -> bool:
        """Whether every tet keeps J above the floor, its isochoric stretch below the limit's
        and its largest principal stretch below the limit itself (a tet that grows in volume,
        as at a crack tip, can pass the stretch limit in one direction with I1_bar below its
        limit: the tear residual does not see it, this check does; io.health calls such a
        tet torn).

        Parameters
        ----------
        u : numpy.ndarray
            A displacement dof array (m).

        Returns
        -------
        bool
        """
        m = self.model
        nodal = m.to_nodal(u)
        J, stretch = self._measures_of(nodal)
        if not (J.min() > self.j_floor and stretch.max() < self.i_limit):
            return False
        return bool(largest_stretches(m.points, m.tets, nodal).max() < self.stretch_limit)

    def select(self, states: Iterable[np.ndarray | None], combine=None) -> None:
        """Give rows to the tets near either barrier in one of the states.

        Parameters
        ----------
        states : iterable of numpy.ndarray or None
            Displacement dof arrays (m); None entries are skipped.
        combine : callable, optional
            Maps a per-tet bool mask to its union with the other target groups' masks
            (``TargetGroups.any``), so that every group watches the same tets.
        """
        crushed = np.zeros(self.model.num_tets, dtype=bool)
        torn = np.zeros(self.model.num_tets, dtype=bool)
        for u in states:
            if u is not None:
                J, stretch = self.measures(u)
                crushed |= J < self.watch_j
                torn |= stretch > self.watch_i
        if combine is not None:
            crushed, torn = combine(crushed), combine(torn)
        self.rows = (np.flatnonzero(crushed), np.flatnonzero(torn))

    @property
    def size(self) -> int:
        """The number of rows: crush rows, then tear rows."""
        return len(self.rows[0]) + len(self.rows[1])

    def residual(self, u: np.ndarray) -> np.ndarray:
        """The rows' residuals at u, crush rows first (the caller checks ``admissible``).

        Parameters
        ----------
        u : numpy.ndarray
            A displacement dof array (m).

        Returns
        -------
        numpy.ndarray
            Shape (size,), dimensionless.
        """
        if not self.size:
            return np.zeros(0)
        self.model.set_displacement(u)
        parts = []
        for form, rows in zip(self._residual_forms, self.rows):
            if len(rows):
                r = self.model.tet_values(compat.assemble_vector_array(form))[rows]
                parts.append(self._scale[rows] * r)
        return np.concatenate(parts)

    def jacobian(self, u: np.ndarray) -> scipy.sparse.csr_matrix:
        """d residual / du at u.

        Parameters
        ----------
        u : numpy.ndarray
            A displacement dof array (m).

        Returns
        -------
        scipy.sparse.csr_matrix
            Shape (size, num_dofs): this rank's dof columns.
        """
        if not self.size:
            return scipy.sparse.csr_matrix((0, self.model.num_dofs))
        self.model.set_displacement(u)
        blocks = []
        for form, rows in zip(self._jacobian_forms, self.rows):
            if len(rows):
                A = self.model.own_columns(self.model.tet_rows(compat.assemble_scipy_matrix(form), rows))
                blocks.append(scipy.sparse.diags(self._scale[rows]) @ A)
        return scipy.sparse.vstack(blocks).tocsr()
