"""The flesh as a finite-element model: a Lagrange displacement of degree 1 or 2 on straight
tets, per-tet Lamé fields, compiled forms, on one MPI rank or many.

Everything here is derived from the single energy in ``fenics_face.forms``:

    energy    Pi(u; mu, lam) = int Psi dx
    residual  R = dPi/du[v]                 (ufl.derivative)
    tangent   K = dR/du[du]                 (ufl.derivative)
    material  dR/dmu[dm], dR/dlam[dl]       (ufl.derivative, DG0 trial functions)

The tangent is the second derivative of the same energy written without the small-strain
guards (``small_strain_guard=False``): the guards only remove round-off from the O(strain)
energy and residual values, the tangent's entries are O(1), and that kernel is ~3x cheaper.

Degree (a scene's ``[flesh] degree``). P1 (``degree=1``, the default) is fast but locks as
nu -> 0.5 (docs/stability.md); P2 (``degree=2``) puts a quadratic displacement on the same
straight tets: one node per vertex and one per edge. Point forces act on vertex nodes.

Quadrature. For P1, grad u is constant per tet and one point is exact. For P2, grad u is
linear on a tet: degree 4 integrates exactly the linear-elastic stiffness (degree 2) and
the first two nonlinear corrections of the tangent (degrees 3 and 4), and the energy
through its quartic terms; what is left is O(strain^3) relative to the O(1) tangent (the
degree FFCx would estimate for the log terms is far higher and buys nothing at facial
strains; docs/stability.md). All forms use the same rule, so the residual is the exact
derivative of the discrete energy the line search decreases.

Ranks. DOLFINx partitions the mesh over ``comm``; each rank holds the cells it owns and a
layer of ghost cells. A *dof array* is the rank's owned displacement dofs in DOLFINx's
blocked order (3 * block + component), the local part of DOLFINx's PETSc vectors; ghost
values follow from their owners (``set_displacement``, ``with_ghosts``). On one rank owned
is all, and a dof array holds the whole mesh. Arrays in the caller's numbering -- points,
tets, per-tet material, (N, 3) nodal vectors, node ids -- are the whole mesh's and the same
on every rank; the methods that return them (``to_nodal``, ``node_values``, ``node_rows``,
``gather_dofs``) are collective. A product of a matrix with this rank's dof columns and a
dof array is this rank's part of the whole product: ``sum_over_ranks`` adds the parts.
"""
from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import dolfinx.fem
import dolfinx.mesh
import numpy as np
import scipy.sparse
import ufl
from mpi4py import MPI
from numpy.typing import ArrayLike
from petsc4py import PETSc

from ..errors import InputError
from ..forms import internal_energy, lame_from_youngs
from . import compat
from .form_compiler import compile_form

#: Displacement degrees a model can have.
DEGREES = (1, 2)
#: Quadrature degree of the forms per displacement degree (module docstring: why).
QUADRATURE_DEGREE = {1: 1, 2: 4}


@dataclass(frozen=True)
class Material:
    """Per-tet Lamé parameters, in input tet order.

    Parameters
    ----------
    mu : numpy.ndarray
        The shear modulus per tet (Pa), shape (T,).
    lam : numpy.ndarray
        Lamé's lambda per tet (Pa), shape (T,).
    """

    mu: np.ndarray
    lam: np.ndarray

    @classmethod
    def uniform(cls, num_tets: int, youngs_modulus: float, poisson_ratio: float) -> "Material":
        """The same material in every tet.

        Parameters
        ----------
        num_tets : int
            The number of tets T.
        youngs_modulus : float
            Young's modulus (Pa).
        poisson_ratio : float
            Poisson's ratio, in (-1, 0.5).

        Returns
        -------
        Material
            mu and lambda (Pa) repeated T times.

        Raises
        ------
        ValueError
            The modulus or the ratio is out of range (``fenics_face.forms.lame_from_youngs``).
        """
        mu, lam = lame_from_youngs(youngs_modulus, poisson_ratio)
        return cls(np.full(num_tets, mu), np.full(num_tets, lam))


def check_degree(degree: int, source: str = "degree") -> int:
    """A displacement degree, checked.

    Parameters
    ----------
    degree : int
        1 (P1) or 2 (P2).
    source : str
        What the error names (a scene key, say).

    Returns
    -------
    int
        ``degree`` as an int.

    Raises
    ------
    InputError
        ``degree`` is not 1 or 2 (a bool is not a degree).
    """
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or int(degree) not in DEGREES:
        raise InputError(source, f"must be 1 (P1, linear displacement) or 2 (P2, quadratic), got {degree!r}")
    return int(degree)


def check_material(mu: ArrayLike, lam: ArrayLike, num_tets: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-tet Lamé arrays, checked.

    Parameters
    ----------
    mu, lam : array_like
        The Lamé parameters per tet (Pa).
    num_tets : int
        The number of tets they must have.

    Returns
    -------
    mu, lam : numpy.ndarray
        The arrays as float64.

    Raises
    ------
    InputError
        Wrong length, non-finite values, mu <= 0 or a non-positive bulk modulus (lambda <= -2/3 mu).
    """
    mu = np.asarray(mu, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    if mu.shape != (num_tets,) or lam.shape != (num_tets,):
        raise InputError("material", f"mu and lambda need one value per tet ({num_tets})")
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(lam))):
        raise InputError("material", "mu or lambda contains NaN or infinite values")
    if np.any(mu <= 0) or np.any(lam <= -2.0 / 3.0 * mu):
        raise InputError("material", "need mu > 0 and a positive bulk modulus (lambda > -2/3 mu)")
    return mu, lam


def _checked_mesh(points, tets) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError("mesh", f"points must be a non-empty (N, 3) array, got shape {points.shape}")
    if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0:
        raise InputError("mesh", f"tets must be a non-empty (T, 4) array, got shape {tets.shape}")
    if not np.all(np.isfinite(points)):
        raise InputError("mesh", "points contain NaN or infinite coordinates")
    if tets.min() < 0 or tets.max() >= len(points):
        raise InputError("mesh", f"tet indices must lie in [0, {len(points) - 1}]")
    if len(np.unique(tets)) != len(points):
        raise InputError("mesh", "some nodes belong to no tet; remove unused nodes first")
    return points, tets


@dataclass(frozen=True)
class FleshForms:
    """The UFL forms of the flesh, all derived from the one energy (module docstring).

    Parameters
    ----------
    energy : ufl.Form
        Pi(u; mu, lam) (J).
    residual : ufl.Form
        dPi/du[v] (N).
    tangent : ufl.Form
        d^2 Pi/du^2[v, du] (N/m), from the unguarded energy.
    dR_dmu, dR_dlam : ufl.Form
        dR/dmu[v, dm] and dR/dlam[v, dm], dm a DG0 trial function.
    """

    energy: object      # Pi(u; mu, lam)
    residual: object    # dPi/du[v]
    tangent: object     # d^2 Pi/du^2[v, du], from the unguarded energy
    dR_dmu: object      # dR/dmu[v, dm], dm a DG0 trial function
    dR_dlam: object     # dR/dlam[v, dm]


def flesh_forms(mesh: dolfinx.mesh.Mesh, V: dolfinx.fem.FunctionSpace, W: dolfinx.fem.FunctionSpace,
                u: dolfinx.fem.Function, mu: dolfinx.fem.Function, lam: dolfinx.fem.Function, *,
                quadrature_degree: int = 1) -> FleshForms:
    """The forms of FleshModel.

    Parameters
    ----------
    mesh : dolfinx.mesh.Mesh
        The flesh mesh.
    V : dolfinx.fem.FunctionSpace
        The displacement space.
    W : dolfinx.fem.FunctionSpace
        The DG0 space of the Lamé fields.
    u : dolfinx.fem.Function
        The displacement (m), in V.
    mu, lam : dolfinx.fem.Function
        The Lamé fields (Pa), in W.
    quadrature_degree : int
        The quadrature degree of every form (QUADRATURE_DEGREE).

    Returns
    -------
    FleshForms
        Energy, residual, tangent and material sensitivities.
    """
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


class FleshModel:
    """Neo-Hookean tetrahedral flesh on a mesh distributed over ``comm``.

    A degree-``degree`` Lagrange displacement ``u`` in V and per-tet mu, lambda in the DG0
    space W. Numbering (module docstring): dof arrays are this rank's owned dofs,
    ``num_dofs`` long; ``node_to_block`` is the local block (owned or ghost) of each input
    node, -1 where the node is not on this rank; ``block_to_node`` the input node of each
    local block, -1 for the edge blocks of P2.

    Parameters
    ----------
    points : numpy.ndarray
        Node coordinates (m), shape (N, 3), the same on every rank.
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4), every node used.
    material : Material
        Lamé parameters per input tet (Pa).
    degree : int
        1 (P1, the default) or 2 (P2).
    comm : mpi4py.MPI.Comm, optional
        The communicator; COMM_WORLD when omitted.

    Raises
    ------
    InputError
        A bad mesh, degree or material.
    """

    def __init__(self, points: np.ndarray, tets: np.ndarray, material: Material, *, degree: int = 1,
                 comm: MPI.Comm | None = None):
        self.degree = check_degree(degree)
        self.points, self.tets = _checked_mesh(points, tets)
        self.num_nodes, self.num_tets = len(self.points), len(self.tets)
        self.mesh = compat.create_tet_mesh(self.points, self.tets, comm)
        self.comm = self.mesh.comm
        self.V = compat.vector_lagrange_space(self.mesh, self.degree)
        self.W = compat.dg0_space(self.mesh)
        self._number()

        self.u = compat.function(self.V, "displacement")
        self.mu = compat.function(self.W, "mu")
        self.lam = compat.function(self.W, "lambda")
        self.set_material(material)

        forms = flesh_forms(self.mesh, self.V, self.W, self.u, self.mu, self.lam,
                            quadrature_degree=QUADRATURE_DEGREE[self.degree])
        self.energy_form = compile_form(forms.energy)
        self.residual_form = compile_form(forms.residual)
        self.tangent_form = compile_form(forms.tangent)
        self._sensitivity_exprs = (forms.dR_dmu, forms.dR_dlam)
        self._sensitivity = None    # compiled on first use: a scene without material optimization never needs them
        self._K = None              # the full tangent's matrix, made on first use
        self._b = compat.create_petsc_vector(self.residual_form)

    # ----- numbering -----
    def _number(self) -> None:
        """Input node <-> local vertex <-> block of V, and input tet <-> local cell <-> DG0
        dof, from DOLFINx's geometry, topology and dof layout (each cell's geometry nodes
        are its vertices, in the same order)."""
        mesh, V = self.mesh, self.V
        cell_nodes = compat.cell_input_nodes(mesh)                        # (C, 4) input nodes
        vertex_dofs = [d[0] for d in compat.entity_dofs(V, 0)]            # local dof of each cell vertex
        self.num_owned_blocks = compat.num_owned_blocks(V)
        self.num_dofs = 3 * self.num_owned_blocks
        self.node_to_block = np.full(self.num_nodes, -1, dtype=np.int64)
        self.node_to_block[cell_nodes.ravel()] = compat.cell_dofs(V)[:, vertex_dofs].ravel()
        self.node_to_vertex = np.full(self.num_nodes, -1, dtype=np.int64)
        self.node_to_vertex[cell_nodes.ravel()] = compat.cell_vertices(mesh)[: len(cell_nodes)].ravel()
        self.block_to_node = np.full(compat.num_local_blocks(V), -1, dtype=np.int64)
        here = np.flatnonzero(self.node_to_block >= 0)
        self.block_to_node[self.node_to_block[here]] = here
        owned = here[self.node_to_block[here] < self.num_owned_blocks]
        self._owned_nodes, self._owned_node_blocks = owned, self.node_to_block[owned]
        self.cell_tets = compat.original_cell_index(mesh)                 # input tet of each local cell
        self._cell_dg0 = compat.cell_dofs(self.W)[:, 0]
        self._tet_of_dg0 = np.empty(len(self._cell_dg0), dtype=np.int64)
        self._tet_of_dg0[self._cell_dg0] = self.cell_tets

    @functools.cached_property
    def dg0_of_tet(self) -> np.ndarray:
        """The local DG0 dof of each input tet, shape (T,); -1 for a tet whose cell is not on this rank."""
        out = np.full(self.num_tets, -1, dtype=np.int64)
        out[self.cell_tets] = self._cell_dg0
        return out

    @functools.cached_property
    def block_graph(self) -> scipy.sparse.csr_matrix:
        """The block coupling pattern of V (``symmetric_matrix.block_coupling_graph``), CSR."""
        from .symmetric_matrix import block_coupling_graph

        return block_coupling_graph(self.V)

    def node_dofs(self, nodes: np.ndarray) -> np.ndarray:
        """The dofs of the given input nodes that this rank owns.

        Parameters
        ----------
        nodes : numpy.ndarray
            Input node indices.

        Returns
        -------
        numpy.ndarray
            Their dofs, 3 each, node-major (on one rank: of all of them).
        """
        blocks = self.node_to_block[np.asarray(nodes, dtype=np.int64)]
        blocks = blocks[(blocks >= 0) & (blocks < self.num_owned_blocks)]
        return (3 * blocks[:, None] + np.arange(3)).reshape(-1)

    def to_dofs(self, nodal: np.ndarray, *, interpolate: bool = False) -> np.ndarray:
        """Vertex vectors in input node order as a dof array.

        Parameters
        ----------
        nodal : numpy.ndarray
            Shape (N, 3): a force (N) or a displacement (m) per vertex.
        interpolate : bool
            For P2: False gives the edge nodes zero (forces act on vertices only), True the P1
            interpolant of the vertex values (the mean of the edge's ends).

        Returns
        -------
        numpy.ndarray
            This rank's dof array, ``num_dofs`` long.
        """
        nodal = np.asarray(nodal, dtype=np.float64).reshape(self.num_nodes, 3)
        if interpolate and self.degree > 1:
            vertex, nodes, blocks, field = self._p1_interpolation
            compat.function_array(vertex).reshape(-1, 3)[blocks] = nodal[nodes]
            compat.interpolate(field, vertex)
            return compat.function_array(field)[: self.num_dofs].copy()
        out = np.zeros((self.num_owned_blocks, 3))
        out[self._owned_node_blocks] = nodal[self._owned_nodes]
        return out.reshape(-1)

    @functools.cached_property
    def _p1_interpolation(self):
        """(a P1 vector Function on the mesh, the input nodes on this rank, their blocks in
        its space, a Function of V): the work space of to_dofs(..., interpolate=True). The P1
        values are set on owned and ghost blocks alike, from the whole mesh's nodal array."""
        vertex = compat.function(compat.vector_lagrange_space(self.mesh, 1), "vertex values")
        blocks = compat.original_node_to_block(self.mesh, vertex.function_space, self.num_nodes)
        nodes = np.flatnonzero(blocks >= 0)
        return vertex, nodes, blocks[nodes], compat.function(self.V, "interpolant")

    def to_nodal(self, dofs: np.ndarray) -> np.ndarray:
        """A dof array as (N, 3) vertex values in input node order, on every rank (collective).

        Parameters
        ----------
        dofs : numpy.ndarray
            This rank's dof array.

        Returns
        -------
        numpy.ndarray
            Shape (N, 3).
        """
        out = np.zeros((self.num_nodes, 3))
        out[self._owned_nodes] = np.asarray(dofs).reshape(-1, 3)[self._owned_node_blocks]
        if self.comm.size > 1:
            self.comm.Allreduce(MPI.IN_PLACE, out, op=MPI.SUM)
        return out

    def sum_over_ranks(self, partial: float | np.ndarray) -> float | np.ndarray:
        """The sum of every rank's ``partial``, the same to the last bit on every rank (collective).

        A product of a matrix with this rank's dof columns and a dof array is this rank's part of
        the whole product.

        Parameters
        ----------
        partial : float or numpy.ndarray
            This rank's part.

        Returns
        -------
        float or numpy.ndarray
            The sum (one rank: ``partial`` itself).
        """
        if self.comm.size == 1:
            return partial
        if np.ndim(partial) == 0:
            return self.comm.bcast(self.comm.reduce(partial, op=MPI.SUM, root=0), root=0)
        out = np.ascontiguousarray(partial, dtype=np.float64).copy()
        self.comm.Reduce(MPI.IN_PLACE if self.comm.rank == 0 else out, out, op=MPI.SUM, root=0)
        self.comm.Bcast(out, root=0)
        return out

    def node_dof_positions(self, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The dofs this rank owns of the given input nodes, and where each sits among all of theirs.

        Parameters
        ----------
        nodes : numpy.ndarray
            Input node indices.

        Returns
        -------
        dofs : numpy.ndarray
            As ``node_dofs``.
        positions : numpy.ndarray
            The index of each in the node-major vector of all of them: 3 j + c for component c
            of ``nodes[j]`` (one rank: 0, 1, ..., 3 len(nodes) - 1).
        """
        nodes = np.asarray(nodes, dtype=np.int64)
        blocks = self.node_to_block[nodes]
        here = np.flatnonzero((blocks >= 0) & (blocks < self.num_owned_blocks))
        dofs = (3 * blocks[here][:, None] + np.arange(3)).reshape(-1)
        return dofs, (3 * here[:, None] + np.arange(3)).reshape(-1)

    def node_values(self, dofs: np.ndarray, nodes: np.ndarray) -> np.ndarray:
        """The entries of a dof array at the dofs of ``nodes``, on every rank (collective).

        Parameters
        ----------
        dofs : numpy.ndarray
            This rank's dof array.
        nodes : numpy.ndarray
            Input node indices.

        Returns
        -------
        numpy.ndarray
            Node-major values, 3 len(nodes).
        """
        if self.comm.size == 1:
            return np.asarray(dofs)[self.node_dofs(nodes)]
        owned, positions = self.node_dof_positions(nodes)
        out = np.zeros(3 * len(nodes))
        out[positions] = np.asarray(dofs)[owned]
        return self.sum_over_ranks(out)

    def node_rows(self, A: scipy.sparse.spmatrix, nodes: np.ndarray) -> scipy.sparse.csr_matrix:
        """The rows at the dofs of ``nodes`` of a sparse matrix with this rank's dof rows, on every rank (collective).

        Parameters
        ----------
        A : scipy.sparse.spmatrix
            This rank's dof rows, e.g. the tangent's (``tangent_scipy``).
        nodes : numpy.ndarray
            Input node indices.

        Returns
        -------
        scipy.sparse.csr_matrix
            Shape (3 len(nodes), A.shape[1]), node-major rows.
        """
        dofs, positions = self.node_dof_positions(nodes)
        rows = A[dofs].tocsr()
        if self.comm.size == 1:
            return rows
        coo = rows.tocoo()
        parts = self.comm.allgather((positions[coo.row], coo.col, coo.data))
        r, c, v = (np.concatenate(a) for a in zip(*parts))
        return scipy.sparse.csr_matrix((v, (r, c)), shape=(3 * len(nodes), A.shape[1]))

    def global_dofs(self, dofs: np.ndarray) -> np.ndarray:
        """The dof arrays of all ranks one after the other (collective).

        The whole field in DOLFINx's global numbering, for products with a matrix of this rank's
        rows and a column per global dof (``tangent_scipy``, the mass matrix).

        Parameters
        ----------
        dofs : numpy.ndarray
            This rank's dof array (or a per-owned-block array).

        Returns
        -------
        numpy.ndarray
            The concatenation over the ranks (one rank: ``dofs`` itself).
        """
        if self.comm.size == 1:
            return dofs
        return np.concatenate(self.comm.allgather(np.asarray(dofs)))

    @functools.cached_property
    def block_keys(self) -> np.ndarray:
        """A key of each owned block that does not depend on how the mesh is split.

        n (N + 1) + n for the block of input node n; a (N + 1) + b for the P2 block of the edge
        between input nodes a < b.
        """
        N = self.num_nodes
        keys = np.full(compat.num_local_blocks(self.V), -1, dtype=np.int64)
        here = np.flatnonzero(self.node_to_block >= 0)
        keys[self.node_to_block[here]] = here * (N + 1) + here
        if compat.num_entity_dofs(self.V, 1):
            nodes, blocks = compat.cell_input_nodes(self.mesh), compat.cell_dofs(self.V)
            for (i, j), dofs in zip(compat.reference_entity_vertices(self.V, 1), compat.entity_dofs(self.V, 1)):
                a, b = np.minimum(nodes[:, i], nodes[:, j]), np.maximum(nodes[:, i], nodes[:, j])
                keys[blocks[:, dofs[0]]] = a * (N + 1) + b
        return keys[: self.num_owned_blocks]

    @functools.cached_property
    def _sorted_block_keys(self) -> np.ndarray:
        """The block keys of all ranks, sorted (collective on first use)."""
        if self.comm.size == 1:
            return np.sort(self.block_keys)
        return np.sort(np.concatenate(self.comm.allgather(self.block_keys)))

    def gather_dofs(self, dofs: np.ndarray) -> np.ndarray:
        """The dof arrays of all ranks as one whole field, the same on any number of ranks (collective).

        Parameters
        ----------
        dofs : numpy.ndarray
            This rank's dof array.

        Returns
        -------
        numpy.ndarray
            The whole field, its blocks in the order of their ``block_keys``.
        """
        values = np.asarray(dofs).reshape(-1, 3)
        keys = self.block_keys
        if self.comm.size > 1:
            parts = self.comm.allgather((keys, values))
            keys, values = (np.concatenate(a) for a in zip(*parts))
        return values[np.argsort(keys)].reshape(-1)

    def dofs_of(self, gathered: np.ndarray) -> np.ndarray:
        """This rank's dof array of a ``gather_dofs`` array (made on any number of ranks).

        Parameters
        ----------
        gathered : numpy.ndarray
            A whole field in ``block_keys`` order.

        Returns
        -------
        numpy.ndarray
            This rank's dof array.
        """
        positions = np.searchsorted(self._sorted_block_keys, self.block_keys)
        return np.asarray(gathered).reshape(-1, 3)[positions].reshape(-1)

    def tet_values(self, owned: np.ndarray) -> np.ndarray:
        """Per input tet, on every rank, the values of an array over this rank's owned DG0 dofs (collective).

        Parameters
        ----------
        owned : numpy.ndarray
            Values on this rank's owned DG0 dofs (a DG0 vector assembled, say).

        Returns
        -------
        numpy.ndarray
            Shape (T,), in input tet order.
        """
        if self.comm.size == 1:
            return np.asarray(owned)[self.dg0_of_tet]
        out = np.zeros(self.num_tets)
        out[self._tet_of_dg0[: len(owned)]] = owned
        return self.sum_over_ranks(out)

    def tet_rows(self, A: scipy.sparse.spmatrix, tets: np.ndarray) -> scipy.sparse.csr_matrix:
        """The rows at the given input tets of a matrix with this rank's owned DG0 rows, on every rank (collective).

        Parameters
        ----------
        A : scipy.sparse.spmatrix
            A DG0 x V form assembled: this rank's owned DG0 rows, a column per global dof.
        tets : numpy.ndarray
            Input tet indices.

        Returns
        -------
        scipy.sparse.csr_matrix
            Shape (len(tets), A.shape[1]).
        """
        tets = np.asarray(tets, dtype=np.int64)
        if self.comm.size == 1:
            return A[self.dg0_of_tet[tets]].tocsr()
        dg0 = self.dg0_of_tet[tets]
        here = np.flatnonzero((dg0 >= 0) & (dg0 < A.shape[0]))
        coo = A[dg0[here]].tocoo()
        parts = self.comm.allgather((here[coo.row], coo.col, coo.data))
        r, c, v = (np.concatenate(a) for a in zip(*parts))
        return scipy.sparse.csr_matrix((v, (r, c)), shape=(len(tets), A.shape[1]))

    def own_columns(self, A: scipy.sparse.spmatrix) -> scipy.sparse.spmatrix:
        """The columns of a matrix with one column per global dof that belong to this rank's dof array.

        Parameters
        ----------
        A : scipy.sparse.spmatrix
            E.g. ``node_rows`` of the tangent.

        Returns
        -------
        scipy.sparse.spmatrix
            ``A[:, owned_columns]`` (one rank: A itself).
        """
        return A if self.comm.size == 1 else A[:, self.owned_columns]

    @property
    def owned_columns(self) -> slice:
        """The global dof indices of this rank's dof array, a slice (they are contiguous)."""
        first, _ = compat.owned_range(self.V)
        return slice(3 * first, 3 * first + self.num_dofs)

    def with_ghosts(self, dofs: np.ndarray) -> np.ndarray:
        """A dof array extended by this rank's ghost values (collective).

        Parameters
        ----------
        dofs : numpy.ndarray
            This rank's dof array.

        Returns
        -------
        numpy.ndarray
            Owned, then ghost entries: the layout of ``u.x.array`` (one rank: ``dofs`` itself).
        """
        if self.comm.size == 1:
            return dofs
        values = compat.function_array(self._ghosted)
        values[: self.num_dofs] = dofs
        compat.scatter_forward(self._ghosted)
        return values.copy()

    @functools.cached_property
    def _ghosted(self):
        """The work Function of with_ghosts."""
        return compat.function(self.V, "ghosted")

    # ----- state -----
    def set_material(self, material: Material) -> None:
        """Set the Lamé fields.

        Parameters
        ----------
        material : Material
            Per input tet (Pa); kept as ``material`` (a copy).

        Raises
        ------
        InputError
            The material fails ``check_material``.
        """
        mu, lam = check_material(material.mu, material.lam, self.num_tets)
        compat.function_array(self.mu)[self._cell_dg0] = mu[self.cell_tets]
        compat.function_array(self.lam)[self._cell_dg0] = lam[self.cell_tets]
        self.material = Material(mu.copy(), lam.copy())

    def set_displacement(self, u_dofs: np.ndarray) -> None:
        """Set the displacement; the ghosts follow from their owners.

        Parameters
        ----------
        u_dofs : numpy.ndarray
            This rank's dof array (m).
        """
        compat.function_array(self.u)[: self.num_dofs] = u_dofs
        compat.scatter_forward(self.u)

    def displacement(self) -> np.ndarray:
        """The current displacement.

        Returns
        -------
        numpy.ndarray
            A copy of this rank's dof array (m).
        """
        return compat.function_array(self.u)[: self.num_dofs].copy()

    # ----- evaluations at the current displacement -----
    def energy(self) -> float:
        """The internal elastic energy at the current displacement (collective).

        Returns
        -------
        float
            Pi (J), summed over the ranks.
        """
        return float(compat.assemble_scalar(self.energy_form))

    def assemble_residual(self) -> PETSc.Vec:
        """The internal nodal forces dPi/du at the current displacement.

        Returns
        -------
        petsc4py.PETSc.Vec
            The model's residual vector (N), assembled in place, ghost contributions added to their owners.
        """
        return compat.assemble_petsc_vector(self._b, self.residual_form)

    def internal_force(self) -> np.ndarray:
        """The internal nodal forces dPi/du at the current displacement.

        Returns
        -------
        numpy.ndarray
            A dof array (N), a copy.
        """
        return self.assemble_residual().getArray().copy()

    def assemble_tangent(self, bcs: Sequence = ()) -> PETSc.Mat:
        """The tangent matrix (N/m) at the current displacement.

        Parameters
        ----------
        bcs : sequence of dolfinx.fem.DirichletBCMetaClass
            Their rows and columns become those of the identity.

        Returns
        -------
        petsc4py.PETSc.Mat
            The model's tangent matrix, assembled in place.
        """
        if self._K is None:
            self._K = compat.create_petsc_matrix(self.tangent_form)
        return compat.assemble_petsc_matrix(self._K, self.tangent_form, bcs)

    def free_petsc_garbage(self) -> None:
        """Free the PETSc objects (factorizations, matrices) no longer referenced from Python.

        Collective (``compat.free_petsc_garbage``): every rank calls it at the same point.
        """
        if self._K is None:
            self._K = compat.create_petsc_matrix(self.tangent_form)
        compat.free_petsc_garbage(self._K)

    def tangent_scipy(self) -> scipy.sparse.csr_matrix:
        """The full tangent (no boundary conditions) at the current displacement.

        Returns
        -------
        scipy.sparse.csr_matrix
            This rank's dof rows (one rank: the whole matrix), a column per global dof (N/m).
        """
        return compat.petsc_to_scipy(self.assemble_tangent())

    def material_sensitivities(self) -> tuple[scipy.sparse.csr_matrix, scipy.sparse.csr_matrix]:
        """dR/dmu and dR/dlam at the current displacement.

        Returns
        -------
        dR_dmu, dR_dlam : scipy.sparse.csr_matrix
            Shape (num_dofs, T) (N/Pa): this rank's dofs, all tets in input order. A product with
            a per-tet vector is this rank's part of dR/dp . d; the transpose products of the ranks
            add up.
        """
        if self._sensitivity is None:
            forms = tuple(compile_form(e) for e in self._sensitivity_exprs)
            self._sensitivity = tuple((f, compat.create_petsc_matrix(f)) for f in forms)
        out = []
        for form, mat in self._sensitivity:
            compat.assemble_petsc_matrix(mat, form)
            rows = compat.petsc_to_scipy(mat)          # columns: global DG0 dofs
            out.append(scipy.sparse.csr_matrix((rows.data, self._tet_of_global_dg0[rows.indices], rows.indptr),
                                               shape=(self.num_dofs, self.num_tets)))
        return out[0], out[1]

    @functools.cached_property
    def _tet_of_global_dg0(self) -> np.ndarray:
        """The input tet of every global DG0 dof: a rank's rows of a V x W matrix reach the
        cells of other ranks that are not its ghosts (collective on first use)."""
        first, owned = compat.owned_range(self.W)
        mine = (np.arange(first, first + owned), self._tet_of_dg0[:owned])
        out = np.empty(self.num_tets, dtype=np.int64)
        for index, tets in (self.comm.allgather(mine) if self.comm.size > 1 else [mine]):
            out[index] = tets
        return out
