"""How a control site's force acts on the flesh: a point force, or a kernel body force.

A control site is a mesh vertex c. Its unknown is a force a (N, 3 components); its load on
the flesh is P_c a, P_c a (dofs x 3) block of the load operator:

* ``radius_m = 0``: the paper's point force, on the site's own dofs (P_c = unit columns);
* ``radius_m = r > 0``: a body-force density spread over the Wendland C^2 kernel of radius
  r around c (``fenics_face.forms.control``), normalized so that it integrates to a. The
  density is interpolated into the P1 space on the tets (its values phi_j at the mesh
  vertices) and loaded by the UFL form int b . v dx against the displacement's test
  functions v, i.e. P_c = M (phi / m.phi) x I3 with M the mass matrix of that form
  (displacement dofs x P1 dofs, assembled once) and m_j = int N_j dx. P1, whatever the
  displacement degree: P1's m_j are positive, so a kernel's integral m.phi is too, where
  the vertex functions of P2 integrate to -V/20 and a kernel interpolated in P2 on tets
  not much smaller than its radius may integrate to nothing.

Kernel loads converge, as the mesh is refined, to the continuum body force sum_k a_k phi_k:
the fitted equilibrium does too. A point force has no continuum limit in 3-D (its
displacement is singular at the node), which is why refinement concentrates its strain.
Rows at constrained dofs are zero (a load there does nothing). On several ranks P has this
rank's dof rows.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse
import ufl
from scipy.spatial import cKDTree

from ..errors import InputError
from ..fem import compat, portable_math
from ..fem.form_compiler import compile_form
from ..fem.model import FleshModel
from ..forms.control import load_form, wendland_c2


class ControlLoads:
    """The load operator of control sites on a model (module docstring).

    Parameters
    ----------
    model : FleshModel
        The flesh model.
    constrained_dofs : numpy.ndarray
        The held dofs: their rows of every load are zero.
    radius_m : float
        The kernel radius (m); 0 (the default) puts each site's force on its node.

    Raises
    ------
    InputError
        A negative or non-finite radius.
    """

    def __init__(self, model: FleshModel, constrained_dofs: np.ndarray, radius_m: float = 0.0):
        radius_m = float(radius_m)
        if not (np.isfinite(radius_m) and radius_m >= 0.0):
            raise InputError("control_radius_m", f"must be a finite length >= 0 m, got {radius_m!r}")
        self.model = model
        self.radius = radius_m
        self.free = np.ones(model.num_dofs)
        self.free[np.asarray(constrained_dofs, dtype=np.int64)] = 0.0
        self._mass = None        # M of int b . v dx, on first use
        self._lumped = None      # its row sums per block (m^3)
        self._coordinates = None

    @property
    def is_point(self) -> bool:
        """True when every site's force acts on its node alone (radius 0)."""
        return self.radius == 0.0

    def _kernel_setup(self):
        """M (this rank's displacement dof rows, a column per global P1 dof), and the masses
        m_j and coordinates of every P1 block in the global numbering (one rank: all)."""
        if self._mass is None:
            model, V = self.model, self.model.V
            Q = V if model.degree == 1 else compat.vector_lagrange_space(model.mesh, 1)
            b = compat.function(Q, "load density")
            v, db = ufl.TestFunction(V), ufl.TrialFunction(Q)
            dx = ufl.dx(domain=model.mesh, metadata={"quadrature_degree": 1 + model.degree})
            form = ufl.derivative(load_form(model.u, b, dx, v), b, db)
            self._mass = compat.assemble_scipy_matrix(compile_form(form))
            if Q is V:        # M is symmetric: m_j its row sums
                ones_x = np.zeros(self._mass.shape[1])
                ones_x[0::3] = 1.0
                self._lumped = model.global_dofs((self._mass @ ones_x)[0::3])
            else:             # m_j = int N_j = sum_i M_ij (the test functions sum to 1)
                ones_x = np.zeros(self._mass.shape[0])
                ones_x[0::3] = 1.0
                self._lumped = model.sum_over_ranks(self._mass.T @ ones_x)[0::3]
            owned = compat.block_coordinates(Q)[: compat.num_owned_blocks(Q)]
            self._coordinates = model.global_dofs(owned.reshape(-1)).reshape(-1, 3)
            self._tree = cKDTree(self._coordinates)
        return self._mass

    def kernel_weights(self, sites: np.ndarray) -> scipy.sparse.csr_matrix:
        """The kernel's vertex values phi_j / (m . phi) per site (1/m^3).

        The interpolated density of a unit force integrates to 1 N.

        Parameters
        ----------
        sites : numpy.ndarray
            The input nodes of the k control sites.

        Returns
        -------
        scipy.sparse.csr_matrix
            Shape (P1 blocks, k), every P1 block in the global numbering.

        Raises
        ------
        InputError
            A site's kernel covers no flesh.
        """
        self._kernel_setup()
        centres = self.model.points[np.asarray(sites, dtype=np.int64)]
        rows, cols, vals = [], [], []
        for k, (c, near) in enumerate(zip(centres, self._tree.query_ball_point(centres, self.radius))):
            near = np.asarray(near, dtype=np.int64)
            s = np.linalg.norm(self._coordinates[near] - c, axis=1) / self.radius
            w = portable_math.elementwise(wendland_c2, np.minimum(s, 1.0))
            total = float(self._lumped[near] @ w)
            if not total > 0.0:
                raise InputError("control_radius_m", f"the kernel of radius {self.radius * 1e3:.2f} mm around "
                                                     f"site {int(sites[k])} covers no flesh")
            rows.append(near)
            cols.append(np.full(len(near), k))
            vals.append(w / total)
        shape = (len(self._coordinates), len(centres))
        if not rows:
            return scipy.sparse.csr_matrix(shape)
        return scipy.sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                       shape=shape)

    def operator(self, sites: np.ndarray) -> scipy.sparse.csc_matrix:
        """The load operator P: column 3 j + c is the load of 1 N in direction c at site j.

        Parameters
        ----------
        sites : numpy.ndarray
            The input nodes of the k control sites.

        Returns
        -------
        scipy.sparse.csc_matrix
            Shape (num_dofs, 3 k), zero rows at the constrained dofs.
        """
        sites = np.asarray(sites, dtype=np.int64)
        n, k = self.model.num_dofs, len(sites)
        if self.is_point:
            dofs, columns = self.model.node_dof_positions(sites)
            P = scipy.sparse.csc_matrix((np.ones(len(dofs)), (dofs, columns)), shape=(n, 3 * k))
        else:
            phi = scipy.sparse.kron(self.kernel_weights(sites), scipy.sparse.identity(3), format="csr")
            P = (self._kernel_setup() @ phi).tocsc()
        return (scipy.sparse.diags(self.free) @ P).tocsc()

    def loads(self, sites: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """The load dof array (N) of forces at the sites.

        Parameters
        ----------
        sites : numpy.ndarray
            The input nodes of the k control sites.
        forces : numpy.ndarray
            The force per site (N), shape (k, 3).

        Returns
        -------
        numpy.ndarray
            A dof array (N).
        """
        return self.operator(sites) @ np.asarray(forces, dtype=np.float64).reshape(-1)
