"""Everything that depends on the DOLFINx version lives here (written for DOLFINx 0.5.2).

Newer DOLFINx renamed much of this API (``functionspace``, ``bb_tree``, ``Function.x``
layout, ``create_matrix`` signatures...). The rest of fenics-face calls only these
helpers, so a port to a newer DOLFINx touches this file alone.
"""
from __future__ import annotations

import contextlib
import logging

import numpy as np
import scipy.sparse
import ufl
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc
import dolfinx.geometry
import dolfinx.mesh

DOLFINX_VERSION = dolfinx.__version__


def create_tet_mesh(points: np.ndarray, tets: np.ndarray, comm=None) -> dolfinx.mesh.Mesh:
    """A DOLFINx P1 tetrahedral mesh from node coordinates (N, 3) in metres and tets (T, 4).

    ``comm`` defaults to COMM_WORLD; only rank 0's arrays are used, and DOLFINx partitions
    the cells over the ranks of ``comm``."""
    if comm is None:
        comm = MPI.COMM_WORLD
    domain = ufl.Mesh(ufl.VectorElement("Lagrange", ufl.tetrahedron, 1))
    x = np.ascontiguousarray(points, dtype=np.float64)
    cells = np.ascontiguousarray(tets, dtype=np.int64)
    if comm.rank != 0:
        x = np.empty((0, 3), dtype=np.float64)
        cells = np.empty((0, 4), dtype=np.int64)
    return dolfinx.mesh.create_mesh(comm, cells, x, domain)


@contextlib.contextmanager
def _quiet_jit():
    """FFCx drives the C compiler through setuptools, which logs each step at INFO level
    on the root logger; silence that while JIT compilation may happen."""
    logging.disable(logging.INFO)
    try:
        yield
    finally:
        logging.disable(logging.NOTSET)


def vector_p1_space(mesh):
    with _quiet_jit():
        return dolfinx.fem.VectorFunctionSpace(mesh, ("Lagrange", 1))


def scalar_p1_space(mesh):
    with _quiet_jit():
        return dolfinx.fem.FunctionSpace(mesh, ("Lagrange", 1))


def dg0_space(mesh):
    with _quiet_jit():
        return dolfinx.fem.FunctionSpace(mesh, ("DG", 0))


def original_node_to_block(mesh, V, num_nodes: int) -> np.ndarray:
    """For each of the ``num_nodes`` input nodes (as given to create_tet_mesh), the block
    (node) dof of V, or -1 for a node that no cell uses (DOLFINx drops those).

    P1 dofs and geometry nodes sit on the same vertices in the same local order, so the
    cell-wise dofmaps give the correspondence.
    """
    tdim = mesh.topology.dim
    num_cells = mesh.topology.index_map(tdim).size_local
    geom = mesh.geometry.dofmap.array.reshape(-1, 4)[:num_cells]
    dofs = V.dofmap.list.array.reshape(-1, 4)[:num_cells]
    igi = np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)
    out = np.full(num_nodes, -1, dtype=np.int64)
    out[igi[geom.ravel()]] = dofs.ravel()
    return out


def original_cell_index(mesh) -> np.ndarray:
    """For each local cell of the DOLFINx mesh, its row in the input tets array."""
    tdim = mesh.topology.dim
    n = mesh.topology.index_map(tdim).size_local
    return np.asarray(mesh.topology.original_cell_index, dtype=np.int64)[:n]


def dg0_cell_dofs(W) -> np.ndarray:
    """DG0 dof of each local cell."""
    return W.dofmap.list.array.reshape(-1)


def function_array(f: dolfinx.fem.Function) -> np.ndarray:
    """The local values of a Function (owned + ghosts), as a writable NumPy view."""
    return f.x.array


def scatter_forward(f: dolfinx.fem.Function) -> None:
    f.x.scatter_forward()


#: Added to DOLFINx's C flags for the form kernels. FFCx writes a derivative such as that
#: of d**k once per component of grad u, as separate pow() calls; with errno semantics
#: GCC must keep every call, without them it computes each once. The values are
#: bit-identical (the same libm functions, called fewer times); the guarded residual
#: kernel runs ~2x faster.
KERNEL_EXTRA_CFLAGS = ("-fno-math-errno",)


def _jit_params() -> dict:
    import dolfinx.jit

    flags = list(dolfinx.jit.get_parameters()["cffi_extra_compile_args"])
    return {"cffi_extra_compile_args": flags + [f for f in KERNEL_EXTRA_CFLAGS if f not in flags]}


def compile_form(expr):
    """JIT-compile a UFL form (cached by FFCx in ~/.cache/fenics), quietly, with
    DOLFINx's C flags (its defaults or the user's JIT configuration) plus
    KERNEL_EXTRA_CFLAGS."""
    with _quiet_jit():
        return dolfinx.fem.form(expr, jit_params=_jit_params())


def assemble_scalar(form) -> float:
    local = dolfinx.fem.assemble_scalar(form)
    return form.mesh.comm.allreduce(local, op=MPI.SUM) if hasattr(form, "mesh") else local


def create_petsc_matrix(form):
    return dolfinx.fem.petsc.create_matrix(form)


def create_petsc_vector(form):
    return dolfinx.fem.petsc.create_vector(form)


def block_coupling_graph(V) -> scipy.sparse.csr_matrix:
    """Serial (num_blocks x num_blocks) CSR pattern (sorted, values 1) of the block (node)
    dofs of V that share a cell: the block sparsity of any bilinear form on V x V."""
    cells = np.asarray(V.dofmap.list.array, dtype=np.int64).reshape(-1, V.dofmap.dof_layout.num_dofs)
    n = num_blocks(V)
    per_cell = cells.shape[1]
    rows = np.repeat(cells, per_cell, axis=1).ravel()
    cols = np.tile(cells, (1, per_cell)).ravel()
    graph = scipy.sparse.csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n, n))
    graph.sum_duplicates()
    graph.sort_indices()
    graph.data[:] = 1
    return graph


def fully_constrained_blocks(V, bcs) -> np.ndarray:
    """The blocks (nodes) of V all of whose components the DirichletBCs ``bcs`` fix, sorted."""
    bs = V.dofmap.index_map_bs
    dofs = [np.asarray(bc.dof_indices()[0], dtype=np.int64) for bc in bcs]
    dofs = np.unique(np.concatenate(dofs)) if dofs else np.zeros(0, dtype=np.int64)
    blocks, counts = np.unique(dofs // bs, return_counts=True)
    return blocks[counts == bs]


def create_constrained_symmetric_matrix(V, graph: scipy.sparse.csr_matrix,
                                        constrained_blocks: np.ndarray) -> PETSc.Mat:
    """A serial symmetric block matrix (PETSc SBAIJ, block size that of V, upper triangle
    stored) for a symmetric bilinear form on V x V assembled with Dirichlet conditions on
    ``constrained_blocks``, whose rows and columns are then identity.

    Its pattern is ``graph`` (block_coupling_graph(V)) without the couplings of a
    constrained block to any other block: those entries are zero after the Dirichlet
    conditions, and dropping them from the pattern (rather than storing zeros) keeps
    them out of the sparse factorization. The matrix ignores insertions outside this
    pattern and below the diagonal, so the ordinary DOLFINx assembly (blocked insertion)
    fills it; see assemble_petsc_matrix.
    """
    n = graph.shape[0]
    bs = V.dofmap.index_map_bs
    constrained = np.zeros(n, dtype=bool)
    constrained[np.asarray(constrained_blocks, dtype=np.int64)] = True
    upper = scipy.sparse.triu(graph, format="coo")
    keep = ~(constrained[upper.row] | constrained[upper.col]) | (upper.row == upper.col)
    pattern = scipy.sparse.csr_matrix((upper.data[keep], (upper.row[keep], upper.col[keep])), shape=(n, n))
    pattern.sort_indices()
    A = PETSc.Mat().createSBAIJ((bs * n, bs * n), bs, comm=PETSc.COMM_SELF,
                                csr=(pattern.indptr.astype(PETSc.IntType),
                                     pattern.indices.astype(PETSc.IntType)))
    lgmap = PETSc.LGMap().create(np.arange(n, dtype=PETSc.IntType), bsize=bs, comm=PETSc.COMM_SELF)
    A.setLGMap(lgmap, lgmap)
    A.setOption(PETSc.Mat.Option.NEW_NONZERO_LOCATIONS, False)
    A.setOption(PETSc.Mat.Option.IGNORE_LOWER_TRIANGULAR, True)
    A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
    A.assemble()
    return A


def assemble_petsc_matrix(A, form, bcs=(), diagonal: float = 1.0):
    A.zeroEntries()
    dolfinx.fem.petsc.assemble_matrix(A, form, bcs=list(bcs), diagonal=diagonal)
    A.assemble()
    return A


def assemble_petsc_vector(b, form):
    with b.localForm() as loc:
        loc.set(0.0)
    dolfinx.fem.petsc.assemble_vector(b, form)
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    return b


def dirichlet_bc_blocks(V, blocks: np.ndarray, values: dolfinx.fem.Function):
    """A DirichletBC fixing all components of the given block (node) dofs to ``values``."""
    return dolfinx.fem.dirichletbc(values, np.asarray(blocks, dtype=np.int32))


def petsc_to_scipy(A) -> scipy.sparse.csr_matrix:
    """A serial PETSc AIJ matrix as a SciPy CSR matrix (a copy)."""
    indptr, indices, data = A.getValuesCSR()
    return scipy.sparse.csr_matrix((data.copy(), indices.copy(), indptr.copy()), shape=A.getSize())


def bounding_box_tree(mesh):
    return dolfinx.geometry.BoundingBoxTree(mesh, mesh.topology.dim)


def cells_containing(mesh, tree, points: np.ndarray):
    """For each point, the local cells whose closure contains it (an adjacency list)."""
    candidates = dolfinx.geometry.compute_collisions(tree, points)
    return dolfinx.geometry.compute_colliding_cells(mesh, candidates, points)


def closest_cells(mesh, tree, points: np.ndarray) -> np.ndarray:
    """For each point, the nearest local cell."""
    midpoint_tree = dolfinx.geometry.create_midpoint_tree(
        mesh, mesh.topology.dim, np.arange(mesh.topology.index_map(mesh.topology.dim).size_local, dtype=np.int32))
    return dolfinx.geometry.compute_closest_entity(tree, midpoint_tree, mesh, points)


def cell_vertex_coordinates(mesh) -> np.ndarray:
    """(num_cells, 4, 3) coordinates of each local cell's geometry nodes."""
    n = mesh.topology.index_map(mesh.topology.dim).size_local
    geom = mesh.geometry.dofmap.array.reshape(-1, 4)[:n]
    return mesh.geometry.x[geom]


def cell_block_dofs(V) -> np.ndarray:
    """(num_cells, 4) block dofs of each local cell (same local order as the geometry)."""
    return V.dofmap.list.array.reshape(-1, 4)


def write_xdmf_functions(path, mesh, functions) -> None:
    """One XDMF (+ .h5) file with the mesh and P1 / DG0 functions (written at t = 0)."""
    import dolfinx.io

    with dolfinx.io.XDMFFile(mesh.comm, str(path), "w") as xdmf:
        xdmf.write_mesh(mesh)
        for f in functions:
            xdmf.write_function(f, 0.0)


# ======================================================================================
# Playback with dynamics (fenics_face.dynamics / playback / animation_export).
# Added by the playback work; everything below is DOLFINx 0.5.2 / petsc4py API.
# ======================================================================================

def constant(mesh, value):
    """A dolfinx Constant (scalar or vector) on ``mesh``, updatable through ``.value``."""
    return dolfinx.fem.Constant(mesh, np.asarray(value, dtype=PETSc.ScalarType))


def set_constant(c, value) -> None:
    c.value = np.asarray(value, dtype=PETSc.ScalarType)


def assemble_vector_array(form) -> np.ndarray:
    """A linear form assembled into a NumPy dof array (serial)."""
    vec = dolfinx.fem.petsc.assemble_vector(form)
    vec.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    out = vec.getArray().copy()
    vec.destroy()
    return out


def assemble_scipy_matrix(form) -> scipy.sparse.csr_matrix:
    """A bilinear form assembled (no boundary conditions) as a SciPy CSR matrix."""
    A = dolfinx.fem.petsc.assemble_matrix(form)
    A.assemble()
    out = petsc_to_scipy(A)
    A.destroy()
    return out


def scipy_to_petsc(A: scipy.sparse.csr_matrix):
    """A SciPy CSR matrix as a serial PETSc AIJ matrix (a copy)."""
    A = scipy.sparse.csr_matrix(A)
    A.sort_indices()
    M = PETSc.Mat().createAIJ(size=A.shape, csr=(A.indptr.astype(PETSc.IntType),
                                                 A.indices.astype(PETSc.IntType), A.data))
    M.assemble()
    return M


def add_upper_triangle(Y, X: scipy.sparse.csr_matrix) -> None:
    """Y += X for a symmetric SciPy matrix X and a serial symmetric block matrix Y (PETSc
    SBAIJ from create_constrained_symmetric_matrix), whose pattern must hold X's upper
    triangle (ValueError otherwise). Insertion is by rows of the upper
    triangle (MatSetValuesCSR). (MatAXPY of an AIJ X into an SBAIJ Y, or a MatConvert of Y
    before the insertion, gave wrong sums with PETSc 3.18.)"""
    U = scipy.sparse.triu(X, format="csr")
    U.eliminate_zeros()
    U.sort_indices()
    # Y drops insertions outside its pattern (DOLFINx's assembly relies on that); here
    # one would be lost silently, so check the block pattern first.
    bs = Y.getBlockSize()
    ia, ja = Y.getRowIJ(symmetric=False, compressed=True)
    n = len(ia) - 1
    pattern = scipy.sparse.csr_matrix((np.ones(len(ja)), ja, ia), shape=(n, n))
    coo = U.tocoo()
    wanted = scipy.sparse.csr_matrix((np.ones(coo.nnz), (coo.row // bs, coo.col // bs)), shape=(n, n))
    if (wanted - wanted.multiply(pattern)).count_nonzero():
        raise ValueError("add_upper_triangle: X has entries outside the pattern of Y")
    Y.setValuesCSR(U.indptr.astype(PETSc.IntType), U.indices.astype(PETSc.IntType), U.data,
                   addv=PETSc.InsertMode.ADD_VALUES)
    Y.assemble()


def write_xdmf_time_series(path, mesh, function, arrays, times) -> None:
    """XDMF (+ .h5) with the mesh once and ``function`` set to each array at each time (s)."""
    import dolfinx.io

    with dolfinx.io.XDMFFile(mesh.comm, str(path), "w") as xdmf:
        xdmf.write_mesh(mesh)
        for values, t in zip(arrays, times):
            function.x.array[:] = values
            function.x.scatter_forward()
            xdmf.write_function(function, float(t))


# ======================================================================================
# A mesh distributed over MPI ranks (fenics_face.parallel). DOLFINx 0.5.2 numbering:
# "local" = owned entries first, then ghosts; cells, geometry nodes and P1 blocks each
# have their own index map.
# ======================================================================================

def num_owned_cells(mesh) -> int:
    return int(mesh.topology.index_map(mesh.topology.dim).size_local)


def num_owned_blocks(V) -> int:
    """Number of P1 nodes (blocks of 3 dofs) this rank owns; they come first locally."""
    return int(V.dofmap.index_map.size_local)


def num_local_blocks(V) -> int:
    """Owned + ghost P1 nodes on this rank."""
    im = V.dofmap.index_map
    return int(im.size_local + im.num_ghosts)


def local_block_input_nodes(mesh, V) -> np.ndarray:
    """For each local (owned, then ghost) block of V, its node index in the input points.

    Every local block belongs to a local (owned or ghost) cell, and a cell's P1 dofs and
    geometry nodes are listed in the same order, so the cell-wise dofmaps give it.
    """
    geom = mesh.geometry.dofmap.array.reshape(-1, 4)
    dofs = V.dofmap.list.array.reshape(-1, 4)
    igi = np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)
    out = np.full(num_local_blocks(V), -1, dtype=np.int64)
    out[dofs.ravel()] = igi[geom.ravel()]
    return out


def local_original_cell_index(mesh) -> np.ndarray:
    """For each local cell (owned, then ghost), its row in the input tets array."""
    tdim = mesh.topology.dim
    im = mesh.topology.index_map(tdim)
    n = im.size_local + im.num_ghosts
    return np.asarray(mesh.topology.original_cell_index, dtype=np.int64)[:n]


def num_owned_dg0_dofs(W) -> int:
    return int(W.dofmap.index_map.size_local)


def owned_cell_tree(mesh):
    """Bounding-box tree of the cells this rank owns (ghost cells left out, so that a
    point is found only by the ranks that own a cell containing it)."""
    n = num_owned_cells(mesh)
    return dolfinx.geometry.BoundingBoxTree(mesh, mesh.topology.dim,
                                            entities=np.arange(n, dtype=np.int32))


def function(space, name: str = "f") -> dolfinx.fem.Function:
    f = dolfinx.fem.Function(space)
    f.name = name
    return f


def function_vector(f: dolfinx.fem.Function):
    """The PETSc (ghosted) vector of a Function; its local array is the owned part."""
    return f.vector


# ======================================================================================
# Higher-order (P2) displacement on the P1 geometry mesh (fenics_face.higher_order).
# DOLFINx 0.5.2 / basix: a tet's P2 dofs are its 4 vertex dofs (in the cell's vertex =
# geometry-node order) followed by one dof per edge in the reference edge order below.
# ======================================================================================

#: Local vertex pairs of the reference tetrahedron's edges 0..5 (basix / UFC order).
TET_REFERENCE_EDGES = np.array([[2, 3], [1, 3], [1, 2], [0, 3], [0, 2], [0, 1]], dtype=np.int64)


def vector_lagrange_space(mesh, degree: int):
    with _quiet_jit():
        return dolfinx.fem.VectorFunctionSpace(mesh, ("Lagrange", int(degree)))


def cell_geometry_input_nodes(mesh) -> np.ndarray:
    """(num_local_cells, 4) input node index of each local cell's geometry nodes."""
    n = mesh.topology.index_map(mesh.topology.dim).size_local
    geom = mesh.geometry.dofmap.array.reshape(-1, 4)[:n]
    igi = np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)
    return igi[geom]


def cell_dof_blocks(V) -> np.ndarray:
    """(num_local_cells, dofs_per_cell) block dofs of each local cell of V."""
    n = V.mesh.topology.index_map(V.mesh.topology.dim).size_local
    per_cell = V.dofmap.dof_layout.num_dofs
    return np.asarray(V.dofmap.list.array, dtype=np.int64).reshape(-1, per_cell)[:n]


def num_blocks(V) -> int:
    """Number of blocks (nodes of 3 dofs) of V on this rank, owned + ghosts."""
    im = V.dofmap.index_map
    return int(im.size_local + im.num_ghosts)


def block_coordinates(V) -> np.ndarray:
    """(num_blocks, 3) coordinates of the interpolation point of each block of V."""
    return np.asarray(V.tabulate_dof_coordinates(), dtype=np.float64)[:, :3]
