"""The flesh as a finite-element model: P1 displacement, per-tet Lamé fields, compiled forms.

Everything here is derived from the single energy in ``fenics_face.forms``:

    energy    Pi(u; mu, lam) = int Psi dx
    residual  R = dPi/du[v]                 (ufl.derivative)
    tangent   K = dR/du[du]                 (ufl.derivative)
    material  dR/dmu[dm], dR/dlam[dl]       (ufl.derivative, DG0 trial functions)

The tangent is the second derivative of the same energy written without the small-strain
guards (``small_strain_guard=False``): the guards only remove round-off from the O(strain)
energy and residual values, the tangent's entries are O(1), and that kernel is ~3x cheaper.

Arrays handed in and out use the caller's numbering: node i of the input mesh, tet e of
the input tets. Vectors over displacement dofs are "dof arrays" in DOLFINx's blocked
order (3 * block + component); ``to_dofs``/``to_nodal`` convert.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse
import ufl

from . import compat
from .errors import InputError
from fenics_face.forms import internal_energy


@dataclass(frozen=True)
class Material:
    """Per-tet Lamé parameters (Pa), in input tet order."""

    mu: np.ndarray
    lam: np.ndarray

    @classmethod
    def uniform(cls, num_tets: int, youngs_modulus: float, poisson_ratio: float) -> "Material":
        from fenics_face.forms import lame_from_youngs

        mu, lam = lame_from_youngs(youngs_modulus, poisson_ratio)
        return cls(np.full(num_tets, mu), np.full(num_tets, lam))


def _check_mesh(points: np.ndarray, tets: np.ndarray) -> None:
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError("mesh", f"points must be a non-empty (N, 3) array, got shape {points.shape}")
    if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0:
        raise InputError("mesh", f"tets must be a non-empty (T, 4) array, got shape {tets.shape}")
    if not np.all(np.isfinite(points)):
        raise InputError("mesh", "points contain NaN or infinite coordinates")
    if tets.min() < 0 or tets.max() >= len(points):
        raise InputError("mesh", f"tet indices must lie in [0, {len(points) - 1}]")


def check_material(mu, lam, num_tets: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-tet Lamé arrays as float64, or an InputError saying what is wrong with them."""
    mu = np.asarray(mu, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    if mu.shape != (num_tets,) or lam.shape != (num_tets,):
        raise InputError("material", f"mu and lambda need one value per tet ({num_tets})")
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(lam))):
        raise InputError("material", "mu or lambda contains NaN or infinite values")
    if np.any(mu <= 0) or np.any(lam <= -2.0 / 3.0 * mu):
        raise InputError("material", "need mu > 0 and a positive bulk modulus (lambda > -2/3 mu)")
    return mu, lam


@dataclass(frozen=True)
class FleshForms:
    """The UFL forms of the flesh, all derived from the one energy (module docstring)."""

    energy: object      # Pi(u; mu, lam)
    residual: object    # dPi/du[v]
    tangent: object     # d^2 Pi/du^2[v, du], from the unguarded energy
    dR_dmu: object      # dR/dmu[v, dm], dm a DG0 trial function
    dR_dlam: object     # dR/dlam[v, dm]


def flesh_forms(mesh, V, W, u, mu, lam, *, quadrature_degree: int = 1) -> FleshForms:
    """The forms of FleshModel for displacement u in V and Lamé fields mu, lam in the DG0
    space W; shared by the serial model, the MPI-distributed one (fenics_face.parallel)
    and the P2 model (fenics_face.higher_order, which passes a higher quadrature degree;
    for P1, grad u is constant per tet and one point is exact)."""
    dx = ufl.dx(domain=mesh, metadata={"quadrature_degree": int(quadrature_degree)})
    v = ufl.TestFunction(V)
    du = ufl.TrialFunction(V)
    dm = ufl.TrialFunction(W)
    energy = internal_energy(u, mu, lam, dx)
    residual = ufl.derivative(energy, u, v)
    direct_energy = internal_energy(u, mu, lam, dx, small_strain_guard=False)
    tangent = ufl.derivative(ufl.derivative(direct_energy, u, v), u, du)
    return FleshForms(energy, residual, tangent,
                      ufl.derivative(residual, mu, dm), ufl.derivative(residual, lam, dm))


class CompiledFlesh:
    """State and evaluations shared by the P1 model and the P2 one (fenics_face.higher_order).

    A subclass sets ``node_to_block``, ``num_tets``, ``tet_to_dg0``, the Functions ``u``,
    ``mu``, ``lam``, the compiled ``energy_form``, ``residual_form``, ``tangent_form``, the
    PETSc vector ``_b`` and matrix ``_K`` they assemble into, the material-derivative forms
    ``dR_dmu_expr``, ``dR_dlam_expr`` and ``_sensitivity_forms = None``.
    """

    _block_graph = None  # block coupling pattern of V, made on first use
    #: polynomial degree of the displacement (P2FleshModel: 2)
    degree = 1

    def node_dofs(self, nodes: np.ndarray) -> np.ndarray:
        """The 3 dofs of each given input node, as a flat array (node-major)."""
        blocks = self.node_to_block[np.asarray(nodes, dtype=np.int64)]
        return (3 * blocks[:, None] + np.arange(3)).reshape(-1)

    def constraint_blocks(self, nodes: np.ndarray, clamped_nodes: np.ndarray | None = None) -> np.ndarray:
        """The blocks a displacement constraint on ``nodes`` holds: for P1 the nodes' own
        blocks (P2 adds the edge nodes between ``clamped_nodes``; fenics_face.higher_order)."""
        return self.node_to_block[np.asarray(nodes, dtype=np.int64)]

    def material_sensitivities(self) -> tuple[scipy.sparse.csr_matrix, scipy.sparse.csr_matrix]:
        """(dR/dmu, dR/dlam) at the current displacement: sparse (dofs x tets), input tet order."""
        if self._sensitivity_forms is None:
            self._sensitivity_forms = tuple(
                compat.compile_form(e) for e in (self.dR_dmu_expr, self.dR_dlam_expr))
            self._sensitivity_mats = tuple(compat.create_petsc_matrix(f) for f in self._sensitivity_forms)
        out = []
        for form, mat in zip(self._sensitivity_forms, self._sensitivity_mats):
            compat.assemble_petsc_matrix(mat, form)
            out.append(compat.petsc_to_scipy(mat)[:, self.tet_to_dg0].tocsr())
        return out[0], out[1]

    # ----- state -----
    def set_material(self, material: Material) -> None:
        mu, lam = check_material(material.mu, material.lam, self.num_tets)
        compat.function_array(self.mu)[self.tet_to_dg0] = mu
        compat.function_array(self.lam)[self.tet_to_dg0] = lam
        self.material = Material(mu.copy(), lam.copy())

    def set_displacement(self, u_dofs: np.ndarray) -> None:
        compat.function_array(self.u)[:] = u_dofs
        compat.scatter_forward(self.u)

    def displacement(self) -> np.ndarray:
        return compat.function_array(self.u).copy()

    # ----- evaluations at the current displacement -----
    def energy(self) -> float:
        """Internal elastic energy (J) at the current displacement."""
        return float(compat.assemble_scalar(self.energy_form))

    def assemble_residual(self):
        """PETSc vector of internal nodal forces dPi/du (N) at the current displacement."""
        return compat.assemble_petsc_vector(self._b, self.residual_form)

    def assemble_tangent(self, bcs=()):
        """PETSc tangent matrix (N/m) at the current displacement (bc rows/cols -> identity)."""
        return compat.assemble_petsc_matrix(self._K, self.tangent_form, bcs)

    def internal_force(self) -> np.ndarray:
        return self.assemble_residual().getArray().copy()

    # ----- the tangent of a constrained solve -----
    def constrained_tangent_matrix(self, constrained_blocks: np.ndarray):
        """A new PETSc matrix for the tangent with the given blocks (nodes) constrained:
        symmetric block storage without the (zero) couplings of constrained blocks, which
        assembles and factors about twice as fast as the full matrix of assemble_tangent.
        Fill it with assemble_tangent_into(A, bcs) (bcs on the same blocks)."""
        if self._block_graph is None:
            self._block_graph = compat.block_coupling_graph(self.V)
        return compat.create_constrained_symmetric_matrix(self.V, self._block_graph, constrained_blocks)

    def tangent_scipy(self) -> scipy.sparse.csr_matrix:
        """The full tangent (no boundary conditions) at the current displacement, as CSR."""
        return compat.petsc_to_scipy(self.assemble_tangent())

    def assemble_tangent_into(self, A, bcs):
        """The tangent (N/m) at the current displacement, assembled into a matrix from
        constrained_tangent_matrix (bc rows/cols -> identity)."""
        return compat.assemble_petsc_matrix(A, self.tangent_form, bcs)


class FleshModel(CompiledFlesh):
    """Neo-Hookean P1 tetrahedral flesh with per-tet mu, lambda in DG0 fields.

    Parameters are SI: points in m, Lamé parameters in Pa.
    """

    def __init__(self, points: np.ndarray, tets: np.ndarray, material: Material, *, comm=None):
        """``comm``: the MPI communicator of the mesh; None means COMM_WORLD. This model
        is serial (NumPy dof arrays of the whole mesh): under mpirun pass MPI.COMM_SELF,
        and use ``fenics_face.parallel`` for a mesh distributed over the ranks."""
        points = np.asarray(points, dtype=np.float64)
        tets = np.asarray(tets, dtype=np.int64)
        _check_mesh(points, tets)
        self.points = points
        self.tets = tets
        self.mesh = compat.create_tet_mesh(points, tets, comm)
        if self.mesh.comm.size > 1:
            raise InputError("mpi", f"FleshModel is serial but its communicator has {self.mesh.comm.size} "
                                    f"ranks: under mpirun pass comm=MPI.COMM_SELF, or use "
                                    f"fenics_face.parallel for a distributed mesh (docs/mpi.md)")
        self.V = compat.vector_p1_space(self.mesh)
        self.W = compat.dg0_space(self.mesh)
        self.num_nodes = len(points)
        self.num_tets = len(tets)
        self.num_dofs = 3 * self.num_nodes

        self.node_to_block = compat.original_node_to_block(self.mesh, self.V, self.num_nodes)
        if np.any(self.node_to_block < 0):
            raise InputError("mesh", "some nodes belong to no tet; remove unused nodes first")
        self.block_to_node = np.empty_like(self.node_to_block)
        self.block_to_node[self.node_to_block] = np.arange(self.num_nodes)
        # DG0 dof of each input tet
        cell_original = compat.original_cell_index(self.mesh)
        cell_dofs = compat.dg0_cell_dofs(self.W)
        self.tet_to_dg0 = np.empty(self.num_tets, dtype=np.int64)
        self.tet_to_dg0[cell_original] = cell_dofs[: len(cell_original)]

        self.u = _function(self.V, "displacement")
        self.mu = _function(self.W, "mu")
        self.lam = _function(self.W, "lambda")
        self.set_material(material)

        # --- the forms, all derived from the one energy ---
        forms = flesh_forms(self.mesh, self.V, self.W, self.u, self.mu, self.lam)
        self.energy_expr = forms.energy
        self.residual_expr = forms.residual
        self.tangent_expr = forms.tangent
        self.dR_dmu_expr = forms.dR_dmu
        self.dR_dlam_expr = forms.dR_dlam
        self.energy_form = compat.compile_form(self.energy_expr)
        self.residual_form = compat.compile_form(self.residual_expr)
        self.tangent_form = compat.compile_form(self.tangent_expr)
        self._sensitivity_forms = None  # compiled on first use: a scene without material optimization never needs them

        self._K = compat.create_petsc_matrix(self.tangent_form)
        self._b = compat.create_petsc_vector(self.residual_form)

    # ----- numbering -----
    def to_dofs(self, nodal: np.ndarray) -> np.ndarray:
        """(N, 3) nodal vectors in input order -> dof array."""
        nodal = np.asarray(nodal, dtype=np.float64).reshape(self.num_nodes, 3)
        out = np.empty((self.num_nodes, 3))
        out[self.node_to_block] = nodal
        return out.reshape(-1)

    def to_nodal(self, dofs: np.ndarray) -> np.ndarray:
        """dof array -> (N, 3) nodal vectors in input order."""
        return np.asarray(dofs).reshape(-1, 3)[self.node_to_block]



def _function(space, name):
    import dolfinx.fem

    f = dolfinx.fem.Function(space)
    f.name = name
    return f
