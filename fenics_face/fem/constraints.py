"""The displacement constraints of a solve, in one place: which dofs are held (found on
DOLFINx's topology), the Dirichlet conditions the tangent is assembled with, the matrix that
tangent lives in, and the start of a solve whose held values jump.

Holding a set of vertex nodes fixes, for P1, u on every edge, face and tet they span. For a
higher degree the same is true when the dofs of every entity whose vertices are all held
are held too: for P2, the edge node of every edge between two held vertices (P2 has no
face or interior nodes). Those blocks come from ``locate_dofs_topological`` on the held
vertices and on the entities between them, so nothing here depends on DOLFINx's dof order.

``clamped_nodes`` narrows the entities: only those between clamped nodes are held. Playback
and displacement control hold the driven control nodes together with the skull layer but
clamp only the skull layer, so an edge node next to a driven control node stays free, as in
the optimization, where forces act on the control vertices alone; the optimized equilibrium
is then reproduced exactly.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse
from petsc4py import PETSc

from ..errors import InputError
from . import compat

if TYPE_CHECKING:
    from .model import FleshModel


class Constraints:
    """Held displacements on some nodes of a FleshModel (module docstring).

    Attributes: ``blocks``, the held local blocks (owned and ghost); ``dofs``, the held dofs
    of this rank's dof arrays, ``vertex_dofs`` those of the held nodes themselves (the others
    are the entities between clamped nodes); ``free``, bool per dof, False where held;
    ``bcs``, the DOLFINx DirichletBCs (value zero) the tangent is assembled with.

    Parameters
    ----------
    model : FleshModel
        The model.
    nodes : numpy.ndarray
        Input node ids held.
    clamped_nodes : numpy.ndarray, optional
        Those of ``nodes`` whose P2 edges between them are held too; all of them when omitted.

    Raises
    ------
    InputError
        A node id outside the mesh.
    """

    def __init__(self, model: FleshModel, nodes: np.ndarray, clamped_nodes: np.ndarray | None = None):
        self.model = model
        nodes = np.unique(np.asarray(nodes, dtype=np.int64).reshape(-1))
        if len(nodes) and (nodes[0] < 0 or nodes[-1] >= model.num_nodes):
            raise InputError("constrained nodes", f"node ids must lie in [0, {model.num_nodes - 1}]")
        self.nodes = nodes
        clamped = nodes if clamped_nodes is None else np.intersect1d(np.asarray(clamped_nodes, dtype=np.int64), nodes)
        V, mesh = model.V, model.mesh
        vertices = model.node_to_vertex[nodes]
        parts = [compat.locate_blocks(V, 0, vertices[vertices >= 0])]
        clamped_vertices = model.node_to_vertex[clamped]
        is_clamped = np.zeros(compat.num_local_entities(mesh, 0), dtype=bool)
        is_clamped[clamped_vertices[clamped_vertices >= 0]] = True
        for dim in range(1, mesh.topology.dim + 1):
            if compat.num_entity_dofs(V, dim):
                between = np.flatnonzero(is_clamped[compat.entity_vertices(mesh, dim)].all(axis=1))
                parts.append(compat.locate_blocks(V, dim, between))
        self.blocks = np.unique(np.concatenate(parts))
        owned = self.blocks[self.blocks < model.num_owned_blocks]
        self.dofs = (3 * owned[:, None] + np.arange(3)).reshape(-1)
        self.vertex_dofs = model.node_dofs(nodes)
        self.free = np.ones(model.num_dofs, dtype=bool)
        self.free[self.dofs] = False
        self.bcs = [compat.dirichlet_bc_blocks(self.blocks, compat.function(V, "zero"))]

    def tangent_matrix(self, extra_pattern: scipy.sparse.csr_matrix | None = None) -> PETSc.Mat:
        """A new PETSc matrix for the tangent under these constraints.

        On one rank a symmetric block matrix without the held blocks' couplings
        (``symmetric_matrix``: it assembles and factors about twice as fast), on several
        DOLFINx's own matrix.

        Parameters
        ----------
        extra_pattern : scipy.sparse.csr_matrix, optional
            Block couplings beyond the tet graph's (``symmetric_matrix.block_pattern``, e.g.
            of a contact Hessian) that the pattern must hold too; one rank only.

        Returns
        -------
        petsc4py.PETSc.Mat
            Empty, with the tangent's pattern.

        Raises
        ------
        ValueError
            An ``extra_pattern`` on several ranks.
        """
        if self.model.comm.size == 1:
            from .symmetric_matrix import constrained_symmetric_matrix, union_pattern

            graph = self.model.block_graph
            if extra_pattern is not None:
                graph = union_pattern(graph, extra_pattern)
            return constrained_symmetric_matrix(graph, 3, self.blocks)
        if extra_pattern is not None:
            raise ValueError("tangent_matrix: an extra pattern works on one rank only")
        return compat.create_petsc_matrix(self.model.tangent_form)

    def assemble_tangent(self, A: PETSc.Mat) -> PETSc.Mat:
        """The model's tangent (N/m) at its current displacement, held rows and columns identity.

        Parameters
        ----------
        A : petsc4py.PETSc.Mat
            A matrix from ``tangent_matrix``, assembled in place.

        Returns
        -------
        petsc4py.PETSc.Mat
            ``A``.
        """
        return compat.assemble_petsc_matrix(A, self.model.tangent_form, self.bcs)

    def start(self, u: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The start of a solve from ``u`` with the held nodes at their values in ``target``.

        The jump at the held nodes is spread by its P1 interpolant, which moves the other held
        dofs (P2: the edge nodes between clamped nodes) and the free dofs around the held nodes
        (a P2 vertex moved alone, its edge nodes left behind, would distort its tets far more
        than with P1).

        Parameters
        ----------
        u : numpy.ndarray
            The current displacement, a dof array (m).
        target : numpy.ndarray
            A dof array whose entries at the held nodes are their values (m); the others are not used.

        Returns
        -------
        numpy.ndarray
            The start displacement, a new dof array (m).
        """
        model = self.model
        u = np.array(u, dtype=np.float64)
        if model.degree > 1:          # for P1 the interpolant changes the held nodes alone
            jump = np.zeros((model.num_nodes, 3))
            jump[self.nodes] = model.to_nodal(target - u)[self.nodes]
            if np.any(jump):
                u += model.to_dofs(jump, interpolate=True)
        u[self.vertex_dofs] = target[self.vertex_dofs]
        return u
