"""Everything that depends on the DOLFINx version lives here (written for DOLFINx 0.5.2).

Newer DOLFINx renamed much of this API (``functionspace``, ``bb_tree``, ``Function.x``
layout, ``create_matrix`` signatures...). The rest of fenics-face reaches DOLFINx only
through these helpers, so a port to a newer DOLFINx touches this file alone. Each helper
is a thin wrapper: its summary line and type hints say what it takes and gives.

Local numbering (DOLFINx 0.5.2): on each rank, "local" entities are the owned ones first,
then the ghosts; cells, vertices, geometry nodes and dofs each have their own index map.
"""
from __future__ import annotations

import contextlib
import logging
from collections.abc import Sequence
from pathlib import Path

import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc
import dolfinx.geometry
import dolfinx.mesh
import numpy as np
import scipy.sparse
import ufl
from mpi4py import MPI
from petsc4py import PETSc


def create_tet_mesh(points: np.ndarray, tets: np.ndarray, comm: MPI.Comm | None = None) -> dolfinx.mesh.Mesh:
    """A DOLFINx P1 tetrahedral mesh from node coordinates (N, 3) in metres and tets (T, 4).

    ``comm`` defaults to COMM_WORLD; only rank 0's arrays are used, and DOLFINx partitions
    the cells over the ranks of ``comm`` (ghost cells on shared facets)."""
    if comm is None:
        comm = MPI.COMM_WORLD
    domain = ufl.Mesh(ufl.VectorElement("Lagrange", ufl.tetrahedron, 1))
    x = np.ascontiguousarray(points, dtype=np.float64)
    cells = np.ascontiguousarray(tets, dtype=np.int64)
    if comm.rank != 0:
        x = np.empty((0, 3), dtype=np.float64)
        cells = np.empty((0, 4), dtype=np.int64)
    return dolfinx.mesh.create_mesh(comm, cells, x, domain)


def box_tet_mesh(extent: Sequence[Sequence[float]], cells: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) m, tets (T, 4)) of the axis-aligned box ``extent`` = (lower corner,
    upper corner) split into ``cells`` = (nx, ny, nz) hexahedra of 6 tets each (DOLFINx's
    ``create_box`` on this rank alone), as FleshModel takes them."""
    mesh = dolfinx.mesh.create_box(MPI.COMM_SELF, [list(extent[0]), list(extent[1])], list(cells),
                                   dolfinx.mesh.CellType.tetrahedron)
    points = np.array(mesh.geometry.x[:, :3], dtype=np.float64)
    tets = np.array(mesh.geometry.dofmap.array.reshape(-1, 4), dtype=np.int64)
    return points, tets


@contextlib.contextmanager
def _quiet_jit():
    """FFCx drives the C compiler through setuptools, which logs each step at INFO level
    on the root logger; silence that while JIT compilation may happen."""
    logging.disable(logging.INFO)
    try:
        yield
    finally:
        logging.disable(logging.NOTSET)


def vector_lagrange_space(mesh: dolfinx.mesh.Mesh, degree: int) -> dolfinx.fem.FunctionSpace:
    """The vector Lagrange space of the given degree (3 components) on ``mesh``."""
    with _quiet_jit():
        return dolfinx.fem.VectorFunctionSpace(mesh, ("Lagrange", int(degree)))


def scalar_p1_space(mesh: dolfinx.mesh.Mesh) -> dolfinx.fem.FunctionSpace:
    """The scalar P1 space on ``mesh``."""
    with _quiet_jit():
        return dolfinx.fem.FunctionSpace(mesh, ("Lagrange", 1))


def dg0_space(mesh: dolfinx.mesh.Mesh) -> dolfinx.fem.FunctionSpace:
    """The scalar DG0 space (one value per cell) on ``mesh``."""
    with _quiet_jit():
        return dolfinx.fem.FunctionSpace(mesh, ("DG", 0))


# ----------------------------------------------------------------------------- numbering

def num_local_entities(mesh: dolfinx.mesh.Mesh, dim: int) -> int:
    """Owned + ghost entities of dimension ``dim`` on this rank (created on first use)."""
    mesh.topology.create_entities(dim)
    im = mesh.topology.index_map(dim)
    return int(im.size_local + im.num_ghosts)


def num_local_cells(mesh: dolfinx.mesh.Mesh) -> int:
    """Owned + ghost cells on this rank."""
    return num_local_entities(mesh, mesh.topology.dim)


def num_owned_cells(mesh: dolfinx.mesh.Mesh) -> int:
    return int(mesh.topology.index_map(mesh.topology.dim).size_local)


def cell_input_nodes(mesh: dolfinx.mesh.Mesh) -> np.ndarray:
    """(num_local_cells, 4): the input node index (row of the points given to
    create_tet_mesh) of each local cell's geometry nodes, in the cell's vertex order."""
    geom = mesh.geometry.dofmap.array.reshape(-1, 4)[: num_local_cells(mesh)]
    return np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)[geom]


def cell_vertices(mesh: dolfinx.mesh.Mesh) -> np.ndarray:
    """(num_local_cells, 4) local topology vertices of each local cell (the order of its
    geometry nodes, for the P1 coordinate map)."""
    return np.asarray(mesh.topology.connectivity(mesh.topology.dim, 0).array, dtype=np.int64).reshape(-1, 4)


def entity_vertices(mesh: dolfinx.mesh.Mesh, dim: int) -> np.ndarray:
    """(num_local_entities, dim + 1) local vertices of each local entity of dimension
    ``dim`` (the entities are created on first use)."""
    mesh.topology.create_connectivity(dim, 0)
    return np.asarray(mesh.topology.connectivity(dim, 0).array, dtype=np.int64).reshape(-1, dim + 1)


def original_cell_index(mesh: dolfinx.mesh.Mesh) -> np.ndarray:
    """For each local cell (owned, then ghost), its row in the input tets array."""
    return np.asarray(mesh.topology.original_cell_index, dtype=np.int64)[: num_local_cells(mesh)]


def original_node_to_block(mesh: dolfinx.mesh.Mesh, V: dolfinx.fem.FunctionSpace, num_nodes: int) -> np.ndarray:
    """For each of the ``num_nodes`` input nodes, the block (node) dof of the P1 space V,
    or -1 for a node that no local cell uses (P1 dofs and geometry nodes sit on the same
    vertices in the same local order)."""
    dofs = V.dofmap.list.array.reshape(-1, 4)[: num_local_cells(mesh)]
    out = np.full(num_nodes, -1, dtype=np.int64)
    out[cell_input_nodes(mesh).ravel()] = dofs.ravel()
    return out


def cell_dofs(V: dolfinx.fem.FunctionSpace) -> np.ndarray:
    """(num_local_cells, dofs per cell) block dofs of each local cell of V."""
    per_cell = V.dofmap.dof_layout.num_dofs
    return np.asarray(V.dofmap.list.array, dtype=np.int64).reshape(-1, per_cell)[: num_local_cells(V.mesh)]


def entity_dofs(V: dolfinx.fem.FunctionSpace, dim: int) -> list[list[int]]:
    """For each entity of dimension ``dim`` of the reference cell, the local (cell) block
    dofs of V that belong to it (basix's layout of V's element)."""
    return [list(d) for d in V.element.basix_element.entity_dofs[dim]]


def reference_entity_vertices(V: dolfinx.fem.FunctionSpace, dim: int) -> list:
    """For each entity of dimension ``dim`` of V's reference cell, its vertices (basix's
    topology: the order of each cell's geometry nodes)."""
    import basix

    return [list(e) for e in basix.topology(V.element.basix_element.cell_type)[dim]]


def num_entity_dofs(V: dolfinx.fem.FunctionSpace, dim: int) -> int:
    """Block dofs of V per entity of dimension ``dim``."""
    return int(V.dofmap.dof_layout.num_entity_dofs(dim))


def num_owned_blocks(V: dolfinx.fem.FunctionSpace) -> int:
    """Blocks (nodes of 3 dofs) of V this rank owns; they come first locally."""
    return int(V.dofmap.index_map.size_local)


def num_local_blocks(V: dolfinx.fem.FunctionSpace) -> int:
    """Owned + ghost blocks of V on this rank."""
    im = V.dofmap.index_map
    return int(im.size_local + im.num_ghosts)


def owned_range(V: dolfinx.fem.FunctionSpace) -> tuple[int, int]:
    """(global index of this rank's first owned block of V, number of owned blocks)."""
    im = V.dofmap.index_map
    return int(im.local_range[0]), int(im.size_local)


def num_global_blocks(V: dolfinx.fem.FunctionSpace) -> int:
    """Blocks of V over all ranks."""
    return int(V.dofmap.index_map.size_global)


def local_to_global_blocks(V: dolfinx.fem.FunctionSpace, blocks: np.ndarray) -> np.ndarray:
    """The global indices of local (owned or ghost) blocks of V."""
    return np.asarray(V.dofmap.index_map.local_to_global(np.asarray(blocks, dtype=np.int32)), dtype=np.int64)


def block_coordinates(V: dolfinx.fem.FunctionSpace) -> np.ndarray:
    """(num_local_blocks, 3) coordinates of the interpolation point of each block of V."""
    return np.asarray(V.tabulate_dof_coordinates(), dtype=np.float64)[:, :3]


def locate_blocks(V: dolfinx.fem.FunctionSpace, dim: int, entities: np.ndarray) -> np.ndarray:
    """The local block dofs of V on the closure of the given local entities of dimension
    ``dim`` (sorted, unique)."""
    return np.asarray(dolfinx.fem.locate_dofs_topological(V, dim, np.asarray(entities, dtype=np.int32)),
                      dtype=np.int64)


# ----------------------------------------------------------------------------- functions

def function(space: dolfinx.fem.FunctionSpace, name: str = "f") -> dolfinx.fem.Function:
    """A zero Function of ``space`` called ``name`` (the name XDMF files show)."""
    f = dolfinx.fem.Function(space)
    f.name = name
    return f


def function_array(f: dolfinx.fem.Function) -> np.ndarray:
    """The local values of a Function (owned + ghosts), as a writable NumPy view."""
    return f.x.array


def scatter_forward(f: dolfinx.fem.Function) -> None:
    """Ghost values of f from their owners."""
    f.x.scatter_forward()


def interpolate(target: dolfinx.fem.Function, source: dolfinx.fem.Function) -> None:
    """target = the interpolant of ``source`` (a Function on the same mesh) in target's space."""
    target.interpolate(source)


def basis_values(V: dolfinx.fem.FunctionSpace, reference_points: np.ndarray) -> np.ndarray:
    """(n, dofs per cell) values of V's scalar basis at points (n, 3) of the reference
    tetrahedron (basix tabulation), in the local dof order of V's cells."""
    element = V.element
    if element.needs_dof_transformations:
        raise NotImplementedError("basis values of an element with dof transformations")
    return element.basix_element.tabulate(0, np.asarray(reference_points, dtype=np.float64))[0, :, :, 0]


def constant(mesh: dolfinx.mesh.Mesh, value: float | Sequence[float]) -> dolfinx.fem.Constant:
    """A dolfinx Constant (scalar or vector) on ``mesh``, updatable through ``.value``."""
    return dolfinx.fem.Constant(mesh, np.asarray(value, dtype=PETSc.ScalarType))


def compile_form(expr: ufl.Form, extra_cflags: Sequence[str] = ()) -> dolfinx.fem.FormMetaClass:
    """JIT-compile a UFL form (cached by FFCx in ~/.cache/fenics), quietly, with DOLFINx's
    C flags (its defaults or the user's JIT configuration) plus ``extra_cflags``."""
    import dolfinx.jit

    flags = list(dolfinx.jit.get_parameters()["cffi_extra_compile_args"])
    flags += [f for f in extra_cflags if f not in flags]
    with _quiet_jit():
        return dolfinx.fem.form(expr, jit_params={"cffi_extra_compile_args": flags})


# ----------------------------------------------------------------------------- assembly

def assemble_scalar(form: dolfinx.fem.FormMetaClass) -> float:
    """A functional summed over the ranks of its mesh."""
    return form.mesh.comm.allreduce(dolfinx.fem.assemble_scalar(form), op=MPI.SUM)


def create_petsc_matrix(form: dolfinx.fem.FormMetaClass) -> PETSc.Mat:
    """An empty PETSc matrix with the pattern of the bilinear ``form``."""
    return dolfinx.fem.petsc.create_matrix(form)


def create_petsc_vector(form: dolfinx.fem.FormMetaClass) -> PETSc.Vec:
    """A PETSc vector (with ghosts) for the linear ``form``."""
    return dolfinx.fem.petsc.create_vector(form)


def assemble_petsc_matrix(A: PETSc.Mat, form: dolfinx.fem.FormMetaClass, bcs: Sequence = (),
                          diagonal: float = 1.0) -> PETSc.Mat:
    """Assemble into A (zeroed first), with bc rows and columns set to ``diagonal`` times
    the identity, and finalize it."""
    A.zeroEntries()
    dolfinx.fem.petsc.assemble_matrix(A, form, bcs=list(bcs), diagonal=diagonal)
    A.assemble()
    return A


def assemble_petsc_vector(b: PETSc.Vec, form: dolfinx.fem.FormMetaClass) -> PETSc.Vec:
    """Assemble into b (zeroed first) and add the ghost contributions to their owners."""
    with b.localForm() as loc:
        loc.set(0.0)
    dolfinx.fem.petsc.assemble_vector(b, form)
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    return b


def assemble_vector_array(form: dolfinx.fem.FormMetaClass) -> np.ndarray:
    """A linear form assembled into a NumPy array of the owned dofs."""
    vec = assemble_petsc_vector(create_petsc_vector(form), form)
    out = vec.getArray().copy()
    vec.destroy()
    return out


def assemble_scipy_matrix(form: dolfinx.fem.FormMetaClass) -> scipy.sparse.csr_matrix:
    """A bilinear form assembled (no boundary conditions) as a SciPy CSR matrix (one rank)."""
    A = dolfinx.fem.petsc.assemble_matrix(form)
    A.assemble()
    out = petsc_to_scipy(A)
    A.destroy()
    return out


def dirichlet_bc_blocks(blocks: np.ndarray, values: dolfinx.fem.Function) -> dolfinx.fem.DirichletBCMetaClass:
    """A DirichletBC fixing all components of the given local block dofs of values' space."""
    return dolfinx.fem.dirichletbc(values, np.asarray(blocks, dtype=np.int32))


def petsc_to_scipy(A: PETSc.Mat) -> scipy.sparse.csr_matrix:
    """This rank's rows of a PETSc AIJ matrix as a SciPy CSR matrix (a copy), with global
    column indices; on one rank, the whole matrix."""
    indptr, indices, data = A.getValuesCSR()
    rows = A.getLocalSize()[0]
    return scipy.sparse.csr_matrix((data.copy(), indices.copy(), indptr.copy()), shape=(rows, A.getSize()[1]))


# ----------------------------------------------------------------------------- geometry

def owned_cell_tree(mesh: dolfinx.mesh.Mesh) -> dolfinx.geometry.BoundingBoxTree:
    """Bounding-box tree of the cells this rank owns (ghost cells left out, so that a
    point is found only by the ranks that own a cell containing it)."""
    n = num_owned_cells(mesh)
    return dolfinx.geometry.BoundingBoxTree(mesh, mesh.topology.dim, entities=np.arange(n, dtype=np.int32))


def cells_containing(mesh: dolfinx.mesh.Mesh, tree: dolfinx.geometry.BoundingBoxTree,
                     points: np.ndarray) -> dolfinx.cpp.graph.AdjacencyList_int32:
    """For each point, the cells of ``tree`` whose closure contains it (an adjacency list)."""
    candidates = dolfinx.geometry.compute_collisions(tree, points)
    return dolfinx.geometry.compute_colliding_cells(mesh, candidates, points)


def closest_cells(mesh: dolfinx.mesh.Mesh, tree: dolfinx.geometry.BoundingBoxTree, points: np.ndarray) -> np.ndarray:
    """For each point, the nearest owned cell."""
    midpoint_tree = dolfinx.geometry.create_midpoint_tree(
        mesh, mesh.topology.dim, np.arange(num_owned_cells(mesh), dtype=np.int32))
    return np.asarray(dolfinx.geometry.compute_closest_entity(tree, midpoint_tree, mesh, points), dtype=np.int64)


def cell_vertex_coordinates(mesh: dolfinx.mesh.Mesh) -> np.ndarray:
    """(num_local_cells, 4, 3) coordinates of each local cell's geometry nodes."""
    geom = mesh.geometry.dofmap.array.reshape(-1, 4)[: num_local_cells(mesh)]
    return mesh.geometry.x[geom]


def xdmf_file(comm: MPI.Comm, path: str | Path) -> dolfinx.io.XDMFFile:
    """An XDMF (+ .h5) file open for writing, a context manager with ``write_mesh(mesh)``
    and ``write_function(f, t)``."""
    import dolfinx.io

    return dolfinx.io.XDMFFile(comm, str(path), "w")


def free_petsc_garbage(petsc_object: PETSc.Object) -> None:
    """Destroy the PETSc objects that Python no longer references, on the communicator of
    ``petsc_object``. petsc4py 3.18 and later (Debian 12 has 3.18) do not destroy an object
    when its last Python reference goes: they queue it (destroying a parallel object is
    collective, and Python's garbage collection is not), and free the queue only here,
    collectively. Without this every dropped MUMPS factorization stays in memory (~19 MB
    each on the shipped scene). The queue is per PETSc communicator: pass an object made on
    the one the matrices use (FleshModel.free_petsc_garbage), and on PETSc's COMM_SELF."""
    cleanup = getattr(PETSc, "garbage_cleanup", None)
    if cleanup is not None:
        cleanup(petsc_object.getComm())
        cleanup(PETSc.COMM_SELF)      # (the sequential parts, e.g. of MUMPS on one rank)
