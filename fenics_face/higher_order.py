"""Quadratic (P2) displacement for quasi-static forward solves: the remedy for P1 locking.

P1 tetrahedra lock as nu -> 0.5 (docs/stability.md, case ``poisson``): a linear
displacement per tet cannot bend without changing volume. ``P2FleshModel`` keeps the P1
geometry mesh (the same ``compat.create_tet_mesh``; the tets stay straight) and puts a P2
vector field on it: one displacement node per input vertex plus one per edge. Energy,
residual and tangent are the very forms of ``fenics_face.model.flesh_forms`` (the one
energy of ``fenics_face.forms``), only integrated with a higher quadrature degree, and the
Newton solver is ``QuasiStaticSolver`` (exact tangent, MUMPS and CG preconditioned by it,
the energy line search) with
its constraint set extended to the edge nodes.

Quadrature. grad u is linear on a P2 tet, so the integrands are no longer constant:
the energy density is a polynomial in grad u of degrees 2 (the linear-elastic part), 3,
4, ... (plus the log terms), the residual's integrand is (stress, linear in grad u at
small strain) x (linear test gradient), and the tangent's is grad v : A(grad u) : grad du.
``QUADRATURE_DEGREE = 4`` integrates exactly the linear-elastic stiffness (degree 2) and
the first two nonlinear corrections of the tangent (A linear and quadratic in grad u:
degrees 3, 4), and the energy through its quartic terms; what is left is O(strain^3)
relative to the O(1) tangent. All three forms use the same rule, so the residual is the
exact derivative of the discrete energy the line search decreases. (The degree FFCx
would estimate for the log terms is far higher and buys nothing at facial strains.)
Measured on bench_stability's nu = 0.49 cantilever (2 elements through the thickness),
relative L2 change of the solution against degree 6: at the benchmark load (tip 1.6 mm)
degree 2 is 1.2e-5 off and degree 4 2e-10; at 30x that load (tip 44 mm) 3.1e-3 and 3.0e-6.

Constraints. Fixing a set of vertex nodes to zero means, for P1, that u vanishes on every
edge, face and tet spanned by fixed vertices. The P2 equivalent fixes the vertex nodes
and the edge node of every edge whose two ends are both fixed (a face or tet is then
fixed too, as P2 has no face or interior nodes). That is done here by edge, on the cell
dofmap, not geometrically (a geometric test on, say, a clamp plane would miss edges
between fixed nodes that are not on a plane, and catch edges that only touch it). A
prescribed vertex displacement is extended to such edges as the mean of the two ends,
i.e. the P1 interpolant, which keeps affine displacements exact. Point forces act on
vertex nodes only.

In playback the control nodes are prescribed too, but only the edges between *clamped*
nodes (the fixed skull layer) are held (``clamped_nodes``): an edge node next to a
driven control node stays free, as in the optimization, where forces act on the control
vertices only; so the optimized equilibrium is reproduced at weight 1.

Everything else is shared with P1 through ``CompiledFlesh``: the material sensitivities
dR/dmu, dR/dlam (DG0 trial functions, so per tet), the node dofs the control forces act
on. The skin is sampled with the P2 basis (``p2_basis``; fenics_face.skin). A scene asks
for this model with ``[flesh] degree = 2`` (fenics_face.displacement_degree); the
optimizer, playback and ``fenics-face solve MESH --degree 2`` use it. Serial only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import compat
from .errors import InputError
from .model import CompiledFlesh, Material, _check_mesh, flesh_forms
from .quasi_static import QuasiStaticSolver, _dof_array

#: Quadrature degree of the P2 forms (module docstring: why 4).
QUADRATURE_DEGREE = 4


@dataclass
class P2Result:
    """One P2 equilibrium: vertex displacements (N, 3) in input node order (m), the edge
    node displacements (E, 3) in the order of ``P2FleshModel.edges``, and Newton's record."""

    u: np.ndarray
    u_edges: np.ndarray
    iterations: int
    residual_history: list[float]
    wall_seconds: float
    dofs: np.ndarray            # the full P2 dof array


def p2_basis(bary: np.ndarray) -> np.ndarray:
    """Values (n, 10) of a straight tet's P2 Lagrange basis at points with barycentric
    coordinates ``bary`` (n, 4), in DOLFINx's local dof order: the 4 vertex functions
    l_i (2 l_i - 1), then 4 l_a l_b for the edges (a, b) of ``compat.TET_REFERENCE_EDGES``.
    The basis sums to 1 and interpolates quadratics exactly (tests/test_p2_scene.py)."""
    bary = np.asarray(bary, dtype=np.float64)
    edges = compat.TET_REFERENCE_EDGES
    return np.hstack([bary * (2.0 * bary - 1.0), 4.0 * bary[:, edges[:, 0]] * bary[:, edges[:, 1]]])


class _P2Solver(QuasiStaticSolver):
    """QuasiStaticSolver whose constraint set also holds the edge nodes between clamped
    vertices (``clamped_nodes``; default: all the constrained ones). Newton, line search and
    convergence test are inherited."""

    def __init__(self, model: "P2FleshModel", constrained_nodes: np.ndarray,
                 clamped_nodes: np.ndarray | None = None):
        super().__init__(model, constrained_nodes)       # the vertex nodes' dofs and bc
        import dolfinx.fem

        clamped = self.constrained_nodes if clamped_nodes is None else clamped_nodes
        self.constrained_edges = model.edges_between(np.intersect1d(clamped, self.constrained_nodes))
        blocks = model.constraint_blocks(self.constrained_nodes, clamped)
        self.constrained_blocks = blocks
        self.constrained_dofs = (3 * blocks[:, None] + np.arange(3)).reshape(-1)
        self.bcs = [compat.dirichlet_bc_blocks(model.V, blocks, dolfinx.fem.Function(model.V))]
        self.free_mask = np.ones(model.num_dofs, dtype=bool)
        self.free_mask[self.constrained_dofs] = False

    def solve(self, forces=None, *, u0=None, prescribed=None, **kw):
        """QuasiStaticSolver.solve; with ``prescribed``, Newton starts from ``u0`` with the
        jump to the prescribed vertex values spread onto the edge nodes around them
        (``P2FleshModel.lift_vertex_jump``): a vertex moved alone, its edge nodes left
        behind, would distort its tets far more than the same move with P1."""
        if prescribed is not None:
            n = self.model.num_dofs
            start = np.zeros(n) if u0 is None else _dof_array(u0, n, "initial displacement u0")
            u0 = self.model.lift_vertex_jump(start, _dof_array(prescribed, n, "prescribed displacement"),
                                             self.constrained_nodes)
        return super().solve(forces, u0=u0, prescribed=prescribed, **kw)


class P2FleshModel(CompiledFlesh):
    """Neo-Hookean tetrahedral flesh with a P2 displacement on the straight P1 mesh.

    ``points`` (N, 3) m and ``tets`` (T, 4) as for FleshModel; ``material`` per input tet
    (DG0 mu, lambda, Pa). Dof arrays are DOLFINx's blocked P2 order (3 * block + component);
    ``node_to_block`` gives each input vertex's block, ``edges`` (E, 2) lists the mesh edges
    as sorted input node pairs and ``edge_to_block`` their edge-node blocks; ``block_to_node``
    is the input vertex of each block (-1 for edge nodes).
    """

    degree = 2

    def __init__(self, points: np.ndarray, tets: np.ndarray, material: Material, *,
                 quadrature_degree: int = QUADRATURE_DEGREE, comm=None):
        from mpi4py import MPI

        points = np.asarray(points, dtype=np.float64)
        tets = np.asarray(tets, dtype=np.int64)
        _check_mesh(points, tets)
        self.points, self.tets = points, tets
        self.mesh = compat.create_tet_mesh(points, tets, MPI.COMM_SELF if comm is None else comm)
        if self.mesh.comm.size > 1:
            raise InputError("mpi", f"P2FleshModel ([flesh] degree = 2) is serial but its communicator has "
                                    f"{self.mesh.comm.size} ranks: run without mpirun, or pass "
                                    f"comm=MPI.COMM_SELF (docs/mpi.md)")
        self.V = compat.vector_lagrange_space(self.mesh, 2)
        self.W = compat.dg0_space(self.mesh)
        self.num_nodes, self.num_tets = len(points), len(tets)
        self.num_blocks = compat.num_blocks(self.V)
        self.num_dofs = 3 * self.num_blocks
        self.quadrature_degree = int(quadrature_degree)
        self._number_dofs()

        cell_original = compat.original_cell_index(self.mesh)
        self.tet_to_dg0 = np.empty(self.num_tets, dtype=np.int64)
        self.tet_to_dg0[cell_original] = compat.dg0_cell_dofs(self.W)[: len(cell_original)]

        self.u = compat.function(self.V, "displacement")
        self.mu = compat.function(self.W, "mu")
        self.lam = compat.function(self.W, "lambda")
        self.set_material(material)

        forms = flesh_forms(self.mesh, self.V, self.W, self.u, self.mu, self.lam,
                            quadrature_degree=self.quadrature_degree)
        self.energy_form = compat.compile_form(forms.energy)
        self.residual_form = compat.compile_form(forms.residual)
        self.tangent_form = compat.compile_form(forms.tangent)
        self.dR_dmu_expr, self.dR_dlam_expr = forms.dR_dmu, forms.dR_dlam
        self._sensitivity_forms = None  # compiled on first use (material optimization only)
        self._K = compat.create_petsc_matrix(self.tangent_form)
        self._b = compat.create_petsc_vector(self.residual_form)
        self._solvers: dict[tuple, _P2Solver] = {}

    # ----- numbering -----
    def _number_dofs(self) -> None:
        """Vertex and edge blocks from the cell dofmap (4 vertex dofs, then 6 edge dofs in
        the reference edge order), checked against the dof coordinates."""
        cell_nodes = compat.cell_geometry_input_nodes(self.mesh)          # (C, 4) input nodes
        cell_blocks = compat.cell_dof_blocks(self.V)                      # (C, 10)
        if cell_blocks.shape[1] != 10:
            raise RuntimeError(f"expected 10 P2 dofs per tet, got {cell_blocks.shape[1]}")
        self.node_to_block = np.full(self.num_nodes, -1, dtype=np.int64)
        self.node_to_block[cell_nodes.ravel()] = cell_blocks[:, :4].ravel()
        if np.any(self.node_to_block < 0):
            raise InputError("mesh", "some nodes belong to no tet; remove unused nodes first")
        ends = np.sort(cell_nodes[:, compat.TET_REFERENCE_EDGES], axis=2).reshape(-1, 2)   # (6C, 2)
        edge_blocks = cell_blocks[:, 4:].ravel()
        self.edges, first = np.unique(ends, axis=0, return_index=True)
        self.edge_to_block = edge_blocks[first]
        # the numbering rests on the dof layout: check it where the dofs actually are
        xb = compat.block_coordinates(self.V)
        if not (np.allclose(xb[self.node_to_block], self.points, rtol=0, atol=1e-12 * self._size())
                and np.allclose(xb[edge_blocks], 0.5 * self.points[ends].sum(axis=1),
                                rtol=0, atol=1e-12 * self._size())):
            raise RuntimeError("P2 dof layout is not vertices then reference edges (DOLFINx version?)")
        self._edge_keys = self.edges[:, 0] * self.num_nodes + self.edges[:, 1]
        self.block_to_node = np.full(self.num_blocks, -1, dtype=np.int64)
        self.block_to_node[self.node_to_block] = np.arange(self.num_nodes)

    def _size(self) -> float:
        return float(np.ptp(self.points, axis=0).max()) or 1.0

    def edges_between(self, nodes: np.ndarray) -> np.ndarray:
        """Indices (into ``edges``) of the edges whose two ends are both in ``nodes``."""
        mask = np.zeros(self.num_nodes, dtype=bool)
        mask[np.asarray(nodes, dtype=np.int64)] = True
        return np.flatnonzero(mask[self.edges[:, 0]] & mask[self.edges[:, 1]])

    def constraint_blocks(self, nodes: np.ndarray, clamped_nodes: np.ndarray | None = None) -> np.ndarray:
        """Blocks held by a displacement constraint on ``nodes``: their vertex blocks and
        the edge blocks between two ``clamped_nodes`` (default: ``nodes``; module docstring)."""
        nodes = np.asarray(nodes, dtype=np.int64)
        clamped = nodes if clamped_nodes is None else np.intersect1d(clamped_nodes, nodes)
        return np.concatenate([self.node_to_block[nodes], self.edge_to_block[self.edges_between(clamped)]])

    def lift_vertex_jump(self, u: np.ndarray, target: np.ndarray, nodes: np.ndarray) -> np.ndarray:
        """``u`` (dof array) with the vertices ``nodes`` moved to their values in ``target``
        and every edge node moved by the mean of its two ends' moves (the P1 interpolant of
        the jump: a Newton start that keeps the tets around the moved vertices straight)."""
        u = np.array(u, dtype=np.float64)
        jump = np.zeros((self.num_nodes, 3))
        nodes = np.asarray(nodes, dtype=np.int64)
        jump[nodes] = self.to_nodal(target)[nodes] - self.to_nodal(u)[nodes]
        blocks = u.reshape(-1, 3)
        blocks[self.node_to_block[nodes]] += jump[nodes]
        blocks[self.edge_to_block] += 0.5 * (jump[self.edges[:, 0]] + jump[self.edges[:, 1]])
        return u

    def to_dofs(self, nodal: np.ndarray, *, interpolate_edges: bool = False) -> np.ndarray:
        """(N, 3) vertex vectors -> P2 dof array. Edge nodes get zero (forces act on
        vertices only) or, with ``interpolate_edges``, the mean of their ends (the P1
        interpolant of a displacement)."""
        nodal = np.asarray(nodal, dtype=np.float64).reshape(self.num_nodes, 3)
        out = np.zeros((self.num_blocks, 3))
        out[self.node_to_block] = nodal
        if interpolate_edges:
            out[self.edge_to_block] = 0.5 * (nodal[self.edges[:, 0]] + nodal[self.edges[:, 1]])
        return out.reshape(-1)

    def to_nodal(self, dofs: np.ndarray) -> np.ndarray:
        """P2 dof array -> (N, 3) vertex values in input node order."""
        return np.asarray(dofs).reshape(-1, 3)[self.node_to_block]

    def to_edges(self, dofs: np.ndarray) -> np.ndarray:
        """P2 dof array -> (E, 3) edge-node values in the order of ``edges``."""
        return np.asarray(dofs).reshape(-1, 3)[self.edge_to_block]

    def edge_index(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Index into ``edges`` of the edges (a[k], b[k]) (input node ids, any order)."""
        a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
        keys = np.minimum(a, b) * self.num_nodes + np.maximum(a, b)
        idx = np.searchsorted(self._edge_keys, keys)
        if np.any(idx >= len(self._edge_keys)) or np.any(self._edge_keys[np.minimum(idx, len(self._edge_keys) - 1)] != keys):
            raise InputError("edges", "some node pairs are not edges of the mesh")
        return idx

    # ----- the forward solve -----
    def solver(self, fixed_nodes: np.ndarray, clamped_nodes: np.ndarray | None = None) -> _P2Solver:
        """The Newton solver for this set of constrained vertex nodes (kept per set), with
        the edges between ``clamped_nodes`` (default: all of them) held as well."""
        fixed = np.unique(np.asarray(fixed_nodes, dtype=np.int64))
        if len(fixed) and (fixed[0] < 0 or fixed[-1] >= self.num_nodes):
            raise InputError("fixed nodes", f"node ids must lie in [0, {self.num_nodes - 1}]")
        clamped = None if clamped_nodes is None else np.unique(np.asarray(clamped_nodes, dtype=np.int64))
        key = (fixed.tobytes(), None if clamped is None else clamped.tobytes())
        if key not in self._solvers:
            self._solvers[key] = _P2Solver(self, fixed, clamped)
        return self._solvers[key]

    def solve(self, forces_nodal: np.ndarray | None, fixed_nodes: np.ndarray, *,
              prescribed_nodal: np.ndarray | None = None, rtol: float = 1e-10, atol: float = 0.0,
              max_iterations: int = 50) -> P2Result:
        """Equilibrium under point forces (N, 3) N on the vertices, with ``fixed_nodes``
        (input vertex ids) held at zero or at ``prescribed_nodal`` (N, 3) m (extended to
        the edges between them as the P1 interpolant). Newton with the energy line search
        (``QuasiStaticSolver.solve``); raises its SolverErrors the same way."""
        solver = self.solver(fixed_nodes)
        f = None
        if forces_nodal is not None:
            f = self.to_dofs(_dof_array(np.asarray(forces_nodal, dtype=np.float64).reshape(-1),
                                        3 * self.num_nodes, "forces"))
        p = None
        if prescribed_nodal is not None:
            p = self.to_dofs(_dof_array(np.asarray(prescribed_nodal, dtype=np.float64).reshape(-1),
                                        3 * self.num_nodes, "prescribed displacement"),
                             interpolate_edges=True)
        res = solver.solve(f, prescribed=p, rtol=rtol, atol=atol, max_iterations=max_iterations)
        return P2Result(self.to_nodal(res.u), self.to_edges(res.u), res.iterations,
                        list(res.residual_history), res.wall_seconds, res.u)
