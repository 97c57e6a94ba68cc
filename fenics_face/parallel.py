"""The flesh model distributed over MPI ranks (DOLFINx's own parallelism).

The serial code (``fenics_face.model`` / ``quasi_static`` / ``skin``) works on NumPy dof
arrays of the whole mesh. This module is its distributed counterpart for meshes too
large for one core:

* ``DistributedFleshModel``: the mesh is partitioned by DOLFINx over ``comm`` (default
  COMM_WORLD); the forms are exactly the serial ones (``model.flesh_forms``, derived with
  ``ufl.derivative`` from the one energy in ``fenics_face.forms``); per-tet mu/lambda are
  set on each rank's cells through the original cell index.
* ``DistributedQuasiStaticSolver``: Newton's method on the equilibrium R(u) = f with
  zero displacement on fixed nodes and point forces, distributed MUMPS LU (KSP preonly)
  for the Newton directions, the serial solver's line search (Armijo on the potential,
  then the residual norm near the solution).
* ``sensitivity_product`` / ``sensitivity_transpose_product``: dR/dmu (and dR/dlam)
  assembled as distributed matrices, applied to a per-tet direction or transposed onto a
  nodal vector (the adjoint product).
* ``DistributedSkinSampler``: each rank locates the skin points in the cells it owns
  (a point on a rank interface goes to the lowest rank; points outside the mesh go to
  the rank with the nearest cell, with extrapolated weights as in ``skin``), evaluates
  the displacement there, and rank 0 gathers.

Inputs (points, tets, per-tet mu/lambda, fixed nodes, nodal forces, skin points) are read
on rank 0 only (other ranks may pass None) in the caller's numbering; results are
gathered on rank 0 in that numbering (None elsewhere). All ranks must call every method
(they are collective). Run ``mpirun -n 2 python -m fenics_face.parallel --selftest`` to
compare against the serial code; see docs/mpi.md.
"""
from __future__ import annotations

import argparse
import math
import resource
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse
from mpi4py import MPI
from petsc4py import PETSc

from . import compat
from .errors import (FenicsFaceError, InputError, MaxIterationsReached,
                     NewtonDiverged)
from .model import _check_mesh, check_material, flesh_forms
from .quasi_static import energy_line_search
from .skin import _barycentric, _distance_to_tets

ROOT = 0
#: PETSc options prefix of the Newton KSP: PETSC_OPTIONS="-fenics_face_mat_mumps_icntl_14 80".
OPTIONS_PREFIX = "fenics_face_"


# ----------------------------------------------------------------------------------------
# Communication helpers (plain mpi4py; rank 0 holds the input and the gathered output)
# ----------------------------------------------------------------------------------------

def _on_root(comm, fn):
    """fn() on rank 0; its InputError is raised on every rank (so no rank hangs)."""
    result, error = None, None
    if comm.rank == ROOT:
        try:
            result = fn()
        except InputError as exc:
            error = (exc.source, exc.problem)
    error = comm.bcast(error, root=ROOT)
    if error is not None:
        raise InputError(*error)
    return result


def _pull(comm, root_values, wanted: np.ndarray) -> np.ndarray:
    """root_values[wanted] on every rank: each rank sends rank 0 the indices it needs."""
    requests = comm.gather(np.asarray(wanted, dtype=np.int64), root=ROOT)
    replies = [root_values[r] for r in requests] if comm.rank == ROOT else None
    return comm.scatter(replies, root=ROOT)


def _push(comm, index: np.ndarray, values: np.ndarray, shape, dtype=np.float64):
    """On rank 0, an array of ``shape`` with out[index] = values sent by each rank."""
    parts = comm.gather((np.asarray(index, dtype=np.int64), np.asarray(values, dtype=dtype)), root=ROOT)
    if comm.rank != ROOT:
        return None
    out = np.zeros(shape, dtype=dtype)
    for idx, val in parts:
        out[idx] = val
    return out


def _dot(comm, a: np.ndarray, b: np.ndarray) -> float:
    return comm.allreduce(float(a @ b), op=MPI.SUM)


def _norm(comm, a: np.ndarray) -> float:
    return math.sqrt(_dot(comm, a, a))


def _block_dofs(blocks: np.ndarray) -> np.ndarray:
    return (3 * np.asarray(blocks, dtype=np.int64)[:, None] + np.arange(3)).reshape(-1)


# ----------------------------------------------------------------------------------------
# Model
# ----------------------------------------------------------------------------------------

class DistributedFleshModel:
    """FleshModel on a mesh partitioned over ``comm``.

    Local vectors are "owned dof arrays": the 3 * num_owned displacement dofs this rank
    owns (block-major), which are the local part of DOLFINx's PETSc vectors.
    """

    def __init__(self, points, tets, mu, lam, *, comm=None):
        self.comm = comm = MPI.COMM_WORLD if comm is None else comm

        def read():
            p = np.asarray(points, dtype=np.float64)
            t = np.asarray(tets, dtype=np.int64)
            _check_mesh(p, t)
            return p, t

        data = _on_root(comm, read)
        self.num_nodes, self.num_tets = comm.bcast(
            (len(data[0]), len(data[1])) if comm.rank == ROOT else None, root=ROOT)
        if comm.rank != ROOT:
            data = (np.empty((0, 3)), np.empty((0, 4), dtype=np.int64))
        self.mesh = compat.create_tet_mesh(data[0], data[1], comm)
        del data
        self.V = compat.vector_p1_space(self.mesh)
        self.W = compat.dg0_space(self.mesh)

        # numbering: local block -> input node, local cell -> input tet
        self.block_nodes = compat.local_block_input_nodes(self.mesh, self.V)
        self.num_owned = compat.num_owned_blocks(self.V)
        self.owned_nodes = self.block_nodes[: self.num_owned]
        if comm.allreduce(self.num_owned, op=MPI.SUM) != self.num_nodes:
            raise InputError("mesh", "some nodes belong to no tet; remove unused nodes first")
        self.cell_tets = compat.local_original_cell_index(self.mesh)
        self.cell_dg0 = compat.dg0_cell_dofs(self.W)[: len(self.cell_tets)]
        n_dg0 = compat.num_owned_dg0_dofs(self.W)
        owned = self.cell_dg0 < n_dg0
        self.owned_dg0_tets = np.empty(n_dg0, dtype=np.int64)
        self.owned_dg0_tets[self.cell_dg0[owned]] = self.cell_tets[owned]

        self.u = compat.function(self.V, "displacement")
        self.mu = compat.function(self.W, "mu")
        self.lam = compat.function(self.W, "lambda")
        self.set_material(mu, lam)

        forms = flesh_forms(self.mesh, self.V, self.W, self.u, self.mu, self.lam)
        self.forms = forms
        self.energy_form = compat.compile_form(forms.energy)
        self.residual_form = compat.compile_form(forms.residual)
        self.tangent_form = compat.compile_form(forms.tangent)
        self._b = compat.create_petsc_vector(self.residual_form)
        self._sensitivity = None

    # ----- state -----
    def set_material(self, mu, lam) -> None:
        """Per-tet Lamé parameters (Pa) in input tet order, read on rank 0."""
        values = _on_root(self.comm, lambda: np.column_stack(check_material(mu, lam, self.num_tets)))
        local = _pull(self.comm, values, self.cell_tets)
        compat.function_array(self.mu)[self.cell_dg0] = local[:, 0]
        compat.function_array(self.lam)[self.cell_dg0] = local[:, 1]
        compat.scatter_forward(self.mu)
        compat.scatter_forward(self.lam)

    def set_displacement(self, u_owned: np.ndarray) -> None:
        compat.function_array(self.u)[: 3 * self.num_owned] = u_owned
        compat.scatter_forward(self.u)

    def displacement_owned(self) -> np.ndarray:
        return compat.function_array(self.u)[: 3 * self.num_owned].copy()

    # ----- numbering between rank 0's nodal arrays and owned dof arrays -----
    def scatter_nodal(self, nodal_on_root, what: str = "nodal vectors") -> np.ndarray:
        """(N, 3) nodal vectors in input order on rank 0 -> this rank's owned dof array."""
        def read():
            a = np.asarray(nodal_on_root, dtype=np.float64)
            if a.size != 3 * self.num_nodes:
                raise InputError(what, f"expected ({self.num_nodes}, 3) nodal vectors, got shape {a.shape}")
            a = a.reshape(self.num_nodes, 3)
            if not np.all(np.isfinite(a)):
                raise InputError(what, "contains NaN or infinite values")
            return a
        return _pull(self.comm, _on_root(self.comm, read), self.owned_nodes).reshape(-1)

    def gather_nodal(self, owned: np.ndarray):
        """Owned dof arrays of all ranks -> (N, 3) nodal vectors in input order on rank 0."""
        return _push(self.comm, self.owned_nodes, np.asarray(owned).reshape(-1, 3), (self.num_nodes, 3))

    # ----- evaluations at the current displacement -----
    def energy(self) -> float:
        return float(compat.assemble_scalar(self.energy_form))

    def residual_owned(self) -> np.ndarray:
        """Internal nodal forces dPi/du (N) on the owned dofs."""
        return compat.assemble_petsc_vector(self._b, self.residual_form).getArray().copy()

    # ----- material sensitivities -----
    def sensitivity_matrices(self):
        """(dR/dmu, dR/dlam) at the current displacement as distributed PETSc matrices:
        rows the displacement dofs (V's layout), columns the DG0 dofs (one per cell)."""
        return self._sensitivity_matrix("mu"), self._sensitivity_matrix("lam")

    def _sensitivity_matrix(self, which: str):
        if which not in ("mu", "lam"):
            raise ValueError(f"which must be 'mu' or 'lam', got {which!r}")
        if self._sensitivity is None:   # compiled on first use, like FleshModel's
            fs = tuple(compat.compile_form(e) for e in (self.forms.dR_dmu, self.forms.dR_dlam))
            self._sensitivity = (fs, tuple(compat.create_petsc_matrix(f) for f in fs))
        i = 0 if which == "mu" else 1
        form, mat = self._sensitivity[0][i], self._sensitivity[1][i]
        return compat.assemble_petsc_matrix(mat, form)

    def sensitivity_product(self, direction_on_root, which: str = "mu"):
        """dR/dmu . d (or dR/dlam . d) for a per-tet direction d (input tet order, rank 0):
        (N, 3) nodal vectors in input node order on rank 0, None elsewhere."""
        def read():
            d = np.asarray(direction_on_root, dtype=np.float64)
            if d.shape != (self.num_tets,):
                raise InputError("sensitivity direction", f"need one value per tet ({self.num_tets})")
            return d
        d = _on_root(self.comm, read)
        M = self._sensitivity_matrix(which)
        x, y = M.createVecs()
        x.getArray()[:] = _pull(self.comm, d, self.owned_dg0_tets)
        M.mult(x, y)
        out = self.gather_nodal(y.getArray())
        x.destroy()
        y.destroy()
        return out

    def sensitivity_transpose_product(self, w_on_root, which: str = "mu"):
        """(dR/dmu)^T w (or dR/dlam) for (N, 3) nodal vectors w on rank 0: one value per
        tet, input tet order, on rank 0 (the adjoint product of a material gradient)."""
        w = self.scatter_nodal(w_on_root, "sensitivity weights")
        M = self._sensitivity_matrix(which)
        x, y = M.createVecs()
        y.getArray()[:] = w
        M.multTranspose(y, x)
        out = _push(self.comm, self.owned_dg0_tets, x.getArray(), (self.num_tets,))
        x.destroy()
        y.destroy()
        return out


# ----------------------------------------------------------------------------------------
# Newton solver
# ----------------------------------------------------------------------------------------

@dataclass
class DistributedSolveResult:
    """Outcome of a distributed equilibrium solve. ``displacement`` is (N, 3) in input node
    order on rank 0 (None elsewhere); ``u_owned`` is this rank's owned dof array."""

    displacement: np.ndarray | None
    u_owned: np.ndarray
    iterations: int
    residual_history: list[float]
    wall_seconds: float
    factor_memory_mb: dict = field(default_factory=dict)


class DistributedQuasiStaticSolver:
    """Newton's method for R(u) = dPi/du - f = 0 with u = 0 on ``constrained_nodes``.

    ``factorization``: "lu" (default) or "cholesky" (MUMPS LDL^T, as the serial solver).
    The KSP has the options prefix ``fenics_face_``, so PETSc options such as
    ``-fenics_face_mat_mumps_icntl_14 80`` (in PETSC_OPTIONS) reach MUMPS.
    """

    def __init__(self, model: DistributedFleshModel, constrained_nodes, *, factorization: str = "lu"):
        self.model = model
        comm = model.comm

        def read():
            c = np.unique(np.asarray(constrained_nodes, dtype=np.int64).reshape(-1))
            if len(c) and (c[0] < 0 or c[-1] >= model.num_nodes):
                raise InputError("fixed nodes", f"node ids must lie in [0, {model.num_nodes - 1}]")
            mask = np.zeros(model.num_nodes, dtype=bool)
            mask[c] = True
            return mask

        local_mask = _pull(comm, _on_root(comm, read), model.block_nodes)
        zero = compat.function(model.V, "zero")
        self.bcs = [compat.dirichlet_bc_blocks(model.V, np.flatnonzero(local_mask), zero)]
        self.constrained_owned = _block_dofs(np.flatnonzero(local_mask[: model.num_owned]))
        self.factorization = factorization
        self.K = compat.create_petsc_matrix(model.tangent_form)
        self.ksp = None
        self._u_solution = None
        self._factored_at_solution = False

    # ------------------------------------------------------------------
    def _setup_ksp(self):
        ksp = PETSc.KSP().create(self.model.comm)
        ksp.setOperators(self.K)
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType(self.factorization)
        pc.setFactorSolverType("mumps")
        ksp.setOptionsPrefix(OPTIONS_PREFIX)
        ksp.setFromOptions()
        self._x, self._rhs = self.K.createVecs()
        return ksp

    def factor_memory_mb(self) -> dict:
        """MUMPS memory of the last factorization, MB: estimated (INFOG 16/17) and actual
        (INFOG 21/22) for the largest rank and the total over ranks."""
        if self.ksp is None:
            return {}
        F = self.ksp.getPC().getFactorMatrix()
        return {"estimated_max_rank": int(F.getMumpsInfog(16)), "estimated_total": int(F.getMumpsInfog(17)),
                "actual_max_rank": int(F.getMumpsInfog(21)), "actual_total": int(F.getMumpsInfog(22))}

    def _linear_solve(self, r: np.ndarray) -> np.ndarray:
        self._rhs.getArray()[:] = r
        self.ksp.solve(self._rhs, self._x)
        if self.ksp.getConvergedReason() < 0:
            raise NewtonDiverged(f"MUMPS solve failed (PETSc reason {self.ksp.getConvergedReason()})")
        return self._x.getArray().copy()

    def _direction(self, r: np.ndarray) -> np.ndarray:
        comm = self.model.comm
        self._factor_tangent()
        du = -self._linear_solve(r)
        finite = comm.allreduce(bool(np.all(np.isfinite(du))), op=MPI.LAND)
        if not finite or _dot(comm, r, du) >= 0.0:
            # Not a descent direction: shift the tangent towards positive definiteness.
            diag = self.K.getDiagonal().getArray()
            diag_sum = comm.allreduce(float(np.abs(diag).sum()), op=MPI.SUM)
            shift = 1e-3 * diag_sum / max(comm.allreduce(len(diag), op=MPI.SUM), 1)
            for _ in range(12):
                self.K.shift(shift)
                self._refactor()
                du = -self._linear_solve(r)
                finite = comm.allreduce(bool(np.all(np.isfinite(du))), op=MPI.LAND)
                if finite and _dot(comm, r, du) < 0.0:
                    break
                shift *= 10.0
            else:
                dmax = comm.allreduce(float(np.max(np.abs(diag), initial=0.0)), op=MPI.MAX)
                du = -r / dmax
        du[self.constrained_owned] = 0.0
        return du

    def _factor_tangent(self) -> None:
        """Assemble the tangent at the current displacement (bc rows/cols -> identity) and
        factor it (MUMPS redoes only the numerical phase after the first time)."""
        compat.assemble_petsc_matrix(self.K, self.model.tangent_form, self.bcs)
        self._refactor()

    def _refactor(self) -> None:
        if self.ksp is None:
            self.ksp = self._setup_ksp()
        self.ksp.setOperators(self.K)
        self.ksp.setUp()

    def _potential(self, u, f) -> float:
        self.model.set_displacement(u)
        return self.model.energy() - _dot(self.model.comm, f, u)

    def _residual(self, u, f) -> np.ndarray:
        self.model.set_displacement(u)
        r = self.model.residual_owned() - f
        r[self.constrained_owned] = 0.0
        return r

    def _line_search(self, u, du, r, f, history) -> np.ndarray:
        comm = self.model.comm
        return energy_line_search(u, du, _dot(comm, r, du), _norm(comm, r), lambda v: self._potential(v, f),
                                  lambda v: _norm(comm, self._residual(v, f)), history)

    def solve(self, forces_on_root=None, *, rtol: float = 1e-10, atol: float = 0.0,
              max_iterations: int = 50) -> DistributedSolveResult:
        """Equilibrium under (N, 3) nodal forces (N, input node order, rank 0; None = no
        load), starting from rest. Convergence test as QuasiStaticSolver.solve."""
        t0 = time.perf_counter()
        comm = self.model.comm
        n = 3 * self.model.num_owned
        have_forces = comm.bcast(forces_on_root is not None if comm.rank == ROOT else None, root=ROOT)
        f = self.model.scatter_nodal(forces_on_root, "forces") if have_forces else np.zeros(n)
        f[self.constrained_owned] = 0.0
        u = np.zeros(n)
        self._u_solution, self._factored_at_solution = None, False
        history: list[float] = []
        f_norm = _norm(comm, f)
        for it in range(max_iterations + 1):
            self.model.set_displacement(u)
            r_int = self.model.residual_owned()
            scale = max(f_norm, _norm(comm, r_int))
            r = r_int - f
            r[self.constrained_owned] = 0.0
            r_norm = _norm(comm, r)
            history.append(r_norm)
            if not math.isfinite(r_norm):
                raise NewtonDiverged(f"residual became non-finite at Newton iteration {it}", history)
            if r_norm <= rtol * scale + atol or r_norm == 0.0:
                self.model.set_displacement(u)
                self._u_solution = u
                return DistributedSolveResult(self.model.gather_nodal(u), u, it, history,
                                              time.perf_counter() - t0, self.factor_memory_mb())
            if it == max_iterations:
                break
            du = self._direction(r)
            u = self._line_search(u, du, r, f, history)
        raise MaxIterationsReached(
            f"Newton reached its cap of {max_iterations} iterations with residual {history[-1]:.3e} N "
            f"(tolerance {rtol:.1e} relative)", history)

    def tangent_solve_owned(self, b: np.ndarray) -> np.ndarray:
        """K^-1 b for an owned dof array b, K the tangent at the last converged solution
        (factored on first use). b's constrained entries are ignored; the response is
        zero there. The ingredient of dx/df = D K^-1 E and dx/dp = -D K^-1 dR/dp."""
        if self._u_solution is None:
            raise RuntimeError("tangent_solve needs a converged solve() first")
        if not self._factored_at_solution:
            self.model.set_displacement(self._u_solution)
            self._factor_tangent()
            self._factored_at_solution = True
        b = np.array(b, dtype=np.float64)
        b[self.constrained_owned] = 0.0
        x = self._linear_solve(b)
        x[self.constrained_owned] = 0.0
        return x

    def tangent_solve(self, rhs_on_root):
        """K^-1 b for (N, 3) nodal vectors b on rank 0 -> (N, 3) on rank 0 (None elsewhere)."""
        b = self.model.scatter_nodal(rhs_on_root, "tangent right-hand side")
        return self.model.gather_nodal(self.tangent_solve_owned(b))

    def destroy(self) -> None:
        if self.ksp is not None:
            self.ksp.destroy()
        self.K.destroy()


# ----------------------------------------------------------------------------------------
# Skin sampling
# ----------------------------------------------------------------------------------------

class DistributedSkinSampler:
    """Skin points (n, 3), m, located in the distributed mesh; ``positions()`` samples the
    model's current displacement there (x_s = X_s + B u) and gathers on rank 0.

    On rank 0: ``matrix`` is B (3n x 3N, columns 3 * input node + component), ``tets``
    the input tet holding (or nearest to) each point, ``nodes``/``weights`` its four
    nodes and barycentric weights, ``outside_distance`` (m, 0 inside).
    """

    def __init__(self, model: DistributedFleshModel, skin_points_on_root, *,
                 tolerance: float = 2e-3, source: str = "skin"):
        self.model = model
        comm = model.comm
        mesh = model.mesh

        def read():
            p = np.ascontiguousarray(skin_points_on_root, dtype=np.float64)
            if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
                raise InputError(source, f"skin vertices must be a non-empty (n, 3) array, got {p.shape}")
            if not np.all(np.isfinite(p)):
                raise InputError(source, "skin vertices contain NaN or infinite coordinates")
            return p

        pts = comm.bcast(_on_root(comm, read), root=ROOT)
        tolerance = comm.bcast(float(tolerance) if comm.rank == ROOT else None, root=ROOT)
        n = len(pts)
        has_cells = compat.num_owned_cells(mesh) > 0
        cells = np.full(n, -1, dtype=np.int64)
        if has_cells:
            tree = compat.owned_cell_tree(mesh)
            colliding = compat.cells_containing(mesh, tree, pts)
            for i in range(n):
                links = colliding.links(i)
                if len(links):
                    cells[i] = links[0]
        # each point goes to the lowest rank that owns a cell containing it
        claim = np.where(cells >= 0, comm.rank, comm.size).astype(np.int64)
        comm.Allreduce(MPI.IN_PLACE, claim, op=MPI.MIN)
        distance = np.zeros(n)
        missing = np.flatnonzero(claim == comm.size)
        if len(missing):
            # outside the mesh: the nearest cell over all ranks, extrapolated weights
            dist = np.full(len(missing), np.inf)
            near = np.full(len(missing), -1, dtype=np.int64)
            if has_cells:
                near = np.asarray(compat.closest_cells(mesh, tree, pts[missing]), dtype=np.int64)
                coords = compat.cell_vertex_coordinates(mesh)[near]
                dist = _distance_to_tets(coords, pts[missing], _barycentric(coords, pts[missing]))
            best = dist.copy()
            comm.Allreduce(MPI.IN_PLACE, best, op=MPI.MIN)
            owner = np.where(dist == best, comm.rank, comm.size).astype(np.int64)
            comm.Allreduce(MPI.IN_PLACE, owner, op=MPI.MIN)
            claim[missing] = owner
            cells[missing] = np.where(owner == comm.rank, near, -1)
            distance[missing] = best
            worst = int(np.argmax(distance))
            if distance[worst] > tolerance:
                raise InputError(source, f"skin vertex {worst} lies {distance[worst] * 1e3:.2f} mm outside the "
                                         f"tet mesh (tolerance {tolerance * 1e3:.2f} mm); the flesh volume "
                                         f"does not cover the skin")
        self.local_points = np.flatnonzero(claim == comm.rank)
        self.local_cells = cells[self.local_points]
        if len(self.local_points):
            coords = compat.cell_vertex_coordinates(mesh)[self.local_cells]
            self.local_weights = _barycentric(coords, pts[self.local_points])
            self.local_blocks = compat.cell_block_dofs(model.V)[self.local_cells]
        else:
            self.local_weights = np.zeros((0, 4))
            self.local_blocks = np.zeros((0, 4), dtype=np.int64)

        # what rank 0 keeps: B in input numbering, and where each point was found
        nodes = _push(comm, self.local_points, model.block_nodes[self.local_blocks], (n, 4), np.int64)
        weights = _push(comm, self.local_points, self.local_weights, (n, 4))
        tets = _push(comm, self.local_points, model.cell_tets[self.local_cells], (n,), np.int64)
        self.num_points = n
        self.rest_positions = pts if comm.rank == ROOT else None
        self.outside_distance = distance if comm.rank == ROOT else None
        self.nodes, self.weights, self.tets = nodes, weights, tets
        self.matrix = None
        if comm.rank == ROOT:
            rows = (3 * np.arange(n)[:, None, None] + np.arange(3)[None, None, :]).repeat(4, axis=1)
            cols = 3 * nodes[:, :, None] + np.arange(3)[None, None, :]
            vals = np.broadcast_to(weights[:, :, None], (n, 4, 3))
            self.matrix = scipy.sparse.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())),
                                                  shape=(3 * n, 3 * model.num_nodes))

    @property
    def max_outside_distance(self):
        return None if self.outside_distance is None else float(self.outside_distance.max(initial=0.0))

    def displacements(self):
        """Displacement (n, 3), m, at the skin points on rank 0 (the model's current u)."""
        u_local = compat.function_array(self.model.u).reshape(-1, 3)   # owned + ghost nodes
        local = np.einsum("kj,kjc->kc", self.local_weights, u_local[self.local_blocks])
        return _push(self.model.comm, self.local_points, local, (self.num_points, 3))

    def positions(self):
        """Deformed skin positions (n, 3), m, on rank 0 (None elsewhere)."""
        d = self.displacements()
        return None if d is None else self.rest_positions + d


# ----------------------------------------------------------------------------------------
# One-call driver
# ----------------------------------------------------------------------------------------

@dataclass
class ParallelForwardResult:
    """Everything on rank 0 (arrays None elsewhere), input numbering."""

    displacement: np.ndarray | None                 # (N, 3) m
    iterations: int
    residual_history: list[float]
    skin_positions: np.ndarray | None = None        # (n, 3) m
    dR_dmu_direction: np.ndarray | None = None      # (N, 3) N/Pa
    dR_dlam_direction: np.ndarray | None = None
    seconds: dict = field(default_factory=dict)
    factor_memory_mb: dict = field(default_factory=dict)


def solve_distributed(points, tets, mu, lam, fixed_nodes, forces, *, skin_points=None,
                      sensitivity_direction=None, comm=None, rtol: float = 1e-10,
                      max_iterations: int = 50) -> ParallelForwardResult:
    """Build, solve, sample and differentiate in one collective call (inputs on rank 0)."""
    comm = MPI.COMM_WORLD if comm is None else comm
    seconds = {}
    t = time.perf_counter()
    model = DistributedFleshModel(points, tets, mu, lam, comm=comm)
    solver = DistributedQuasiStaticSolver(model, fixed_nodes)
    seconds["setup"] = time.perf_counter() - t
    t = time.perf_counter()
    res = solver.solve(forces, rtol=rtol, max_iterations=max_iterations)
    seconds["newton"] = time.perf_counter() - t
    out = ParallelForwardResult(res.displacement, res.iterations, res.residual_history,
                                seconds=seconds, factor_memory_mb=res.factor_memory_mb)
    has_skin = comm.bcast(skin_points is not None if comm.rank == ROOT else None, root=ROOT)
    if has_skin:
        t = time.perf_counter()
        out.skin_positions = DistributedSkinSampler(model, skin_points).positions()
        seconds["skin"] = time.perf_counter() - t
    has_dir = comm.bcast(sensitivity_direction is not None if comm.rank == ROOT else None, root=ROOT)
    if has_dir:
        t = time.perf_counter()
        out.dR_dmu_direction = model.sensitivity_product(sensitivity_direction, "mu")
        out.dR_dlam_direction = model.sensitivity_product(sensitivity_direction, "lam")
        seconds["sensitivity"] = time.perf_counter() - t
    solver.destroy()
    return out


# ----------------------------------------------------------------------------------------
# Self-test: the distributed run against the serial code on rank 0
# ----------------------------------------------------------------------------------------

def box_mesh(extent, cells) -> tuple[np.ndarray, np.ndarray]:
    """(points, tets) of a box of hexahedra, each split into 6 positively oriented tets
    along its main diagonal (a conforming Kuhn triangulation). Plain NumPy."""
    nx, ny, nz = cells
    lo, hi = np.asarray(extent[0], float), np.asarray(extent[1], float)
    axes = [np.linspace(lo[d], hi[d], c + 1) for d, c in enumerate(cells)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    points = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])

    def node(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    i, j, k = (a.ravel() for a in np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"))
    unit = np.eye(3, dtype=np.int64)
    tets = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        corner = np.zeros(3, dtype=np.int64)
        verts = [node(i, j, k)]
        for axis in perm:
            corner = corner + unit[axis]
            verts.append(node(i + corner[0], j + corner[1], k + corner[2]))
        tets.append(np.column_stack(verts))
    tets = np.concatenate(tets)
    e = points[tets[:, 1:]] - points[tets[:, :1]]
    flip = np.linalg.det(e) < 0
    tets[flip, 2], tets[flip, 3] = tets[flip, 3].copy(), tets[flip, 2].copy()
    return points, tets


def selftest_problem(cells=(10, 10, 6), num_skin: int = 300, seed: int = 7) -> dict:
    """A 4 x 4 x 2 cm slab, heterogeneous material, clamped bottom, a sheared and pressed
    top, in shuffled node and tet order; skin points inside, on the top face, at mesh
    nodes and just above the top (extrapolated)."""
    from fenics_face.forms import lame_from_youngs

    rng = np.random.default_rng(seed)
    extent = ((0.0, 0.0, 0.0), (0.04, 0.04, 0.02))
    points, tets = box_mesh(extent, cells)
    perm = rng.permutation(len(points))           # new index of old node
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(points))
    points = points[inv]
    tets = perm[tets][rng.permutation(len(tets))]
    E = 6.0e4 * rng.uniform(0.7, 1.3, len(tets))
    mu, lam = (np.array(a) for a in zip(*(lame_from_youngs(e, 0.4) for e in E)))
    z = points[:, 2]
    fixed = np.flatnonzero(z < 1e-9)
    top = np.flatnonzero(z > extent[1][2] - 1e-9)
    forces = np.zeros_like(points)
    x = points[top, 0] / extent[1][0]
    forces[top] = np.column_stack([1.5 * x, 0.8 * np.ones_like(x), -1.0 - x]) * (4.0 / len(top))
    lo, hi = np.asarray(extent[0]), np.asarray(extent[1])
    n_face = n_nodes = n_out = max(num_skin // 15, 1)
    inside = lo + (hi - lo) * rng.uniform(0.02, 0.98, (num_skin - n_face - n_nodes - n_out, 3))
    face = np.column_stack([lo[:2] + (hi - lo)[:2] * rng.uniform(0.05, 0.95, (n_face, 2)), np.full(n_face, hi[2])])
    at_nodes = points[rng.choice(len(points), n_nodes, replace=False)]
    above = np.column_stack([lo[:2] + (hi - lo)[:2] * rng.uniform(0.05, 0.95, (n_out, 2)),
                             np.full(n_out, hi[2] + 2e-4)])
    skin = np.concatenate([inside, face, at_nodes, above])
    return dict(points=points, tets=tets, mu=mu, lam=lam, fixed=fixed, forces=forces, skin=skin,
                direction=rng.standard_normal(len(tets)) * mu,
                weights=rng.standard_normal((len(points), 3)))


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _serial_reference(prob, rtol):
    """The same problem through the serial code (FleshModel on COMM_SELF)."""
    from .model import FleshModel, Material
    from .quasi_static import QuasiStaticSolver
    from .skin import build_sampling_operator

    seconds = {}
    t = time.perf_counter()
    model = FleshModel(prob["points"], prob["tets"], Material(prob["mu"], prob["lam"]), comm=MPI.COMM_SELF)
    solver = QuasiStaticSolver(model, prob["fixed"])
    solver.inexact_directions = False   # plain Newton, the distributed solver's path
    seconds["setup"] = time.perf_counter() - t
    t = time.perf_counter()
    res = solver.solve(model.to_dofs(prob["forces"]), rtol=rtol)
    seconds["newton"] = time.perf_counter() - t
    t = time.perf_counter()
    S = build_sampling_operator(model, prob["skin"])
    skin = S.positions(res.u)
    seconds["skin"] = time.perf_counter() - t
    t = time.perf_counter()
    model.set_displacement(res.u)
    dmu, dlam = model.material_sensitivities()
    w = model.to_dofs(prob["weights"])
    out = dict(u=model.to_nodal(res.u), iterations=res.iterations, skin=skin,
               dmu_v=model.to_nodal(dmu @ prob["direction"]), dlam_v=model.to_nodal(dlam @ prob["direction"]),
               dmu_T=dmu.T @ w, dlam_T=dlam.T @ w, energy=model.energy())
    rhs = dmu @ prob["direction"]
    rhs[solver.constrained_dofs] = 0.0
    out["du_dmu"] = model.to_nodal(-res.factorization().solve(rhs))
    seconds["sensitivity"] = time.perf_counter() - t
    out["seconds"] = seconds
    return out


def selftest(cells=(10, 10, 6), num_skin: int = 300, tol: float = 1e-9, compare: bool = True,
             rtol: float = 1e-10, factorization: str = "lu") -> int:
    """Run the distributed forward solve, sensitivities and skin sampling on COMM_WORLD and
    (``compare``) the serial code on rank 0; print a report on rank 0; 0 if all agree."""
    comm = MPI.COMM_WORLD
    root = comm.rank == ROOT
    rss_start = _rss_mb()
    prob = selftest_problem(cells, num_skin) if root else None
    if root:
        print(f"fenics-face MPI selftest: {comm.size} rank(s), {len(prob['points'])} nodes, "
              f"{len(prob['tets'])} tets, {len(prob['skin'])} skin points, dolfinx {compat.DOLFINX_VERSION}",
              flush=True)
    g = (lambda k: prob[k]) if root else (lambda k: None)
    comm.Barrier()
    seconds = {}
    t_all = time.perf_counter()
    t = time.perf_counter()
    model = DistributedFleshModel(g("points"), g("tets"), g("mu"), g("lam"), comm=comm)
    solver = DistributedQuasiStaticSolver(model, g("fixed"), factorization=factorization)
    seconds["setup"] = time.perf_counter() - t
    t = time.perf_counter()
    res = solver.solve(g("forces"), rtol=rtol)
    seconds["newton"] = time.perf_counter() - t
    t = time.perf_counter()
    sampler = DistributedSkinSampler(model, g("skin"))
    skin = sampler.positions()
    seconds["skin"] = time.perf_counter() - t
    t = time.perf_counter()
    par = dict(u=res.displacement, skin=skin,
               dmu_v=model.sensitivity_product(g("direction"), "mu"),
               dlam_v=model.sensitivity_product(g("direction"), "lam"),
               dmu_T=model.sensitivity_transpose_product(g("weights"), "mu"),
               dlam_T=model.sensitivity_transpose_product(g("weights"), "lam"),
               energy=model.energy())
    dmu_v = par["dmu_v"]
    par["du_dmu"] = solver.tangent_solve(None if dmu_v is None else -dmu_v)
    seconds["sensitivity"] = time.perf_counter() - t
    wall = comm.allreduce(time.perf_counter() - t_all, op=MPI.MAX)
    owned = comm.gather((model.num_owned, compat.num_owned_cells(model.mesh), len(sampler.local_points)), root=ROOT)
    rss = comm.gather((rss_start, _rss_mb()), root=ROOT)
    mem = res.factor_memory_mb
    solver.destroy()

    status = 0
    if root:
        print("partition (owned nodes, owned tets, skin points) per rank: "
              + ", ".join(f"{a}/{b}/{c}" for a, b, c in owned))
        print(f"parallel: Newton {res.iterations} iterations, residuals "
              + " ".join(f"{r:.2e}" for r in res.residual_history))
        print("parallel seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in seconds.items())
              + f", total {wall:.2f} (max over ranks)")
        print("peak RSS per rank, MB (after imports -> after run): "
              + ", ".join(f"{a:.0f} -> {b:.0f}" for a, b in rss))
        print(f"MUMPS {factorization} factor memory, MB: {mem}")
        print(f"max skin extrapolation distance: {sampler.max_outside_distance * 1e3:.3f} mm")
        if compare:
            ref = _serial_reference(prob, rtol)
            print(f"serial  : Newton {ref['iterations']} iterations; seconds: "
                  + ", ".join(f"{k} {v:.2f}" for k, v in ref["seconds"].items())
                  + f", total {sum(ref['seconds'].values()):.2f}")
            X = prob["skin"]
            checks = [
                ("displacement", par["u"], ref["u"]),
                ("skin displacement", par["skin"] - X, ref["skin"] - X),
                ("skin via B", (sampler.matrix @ par["u"].reshape(-1)).reshape(-1, 3), ref["skin"] - X),
                ("dR/dmu . d", par["dmu_v"], ref["dmu_v"]),
                ("dR/dlam . d", par["dlam_v"], ref["dlam_v"]),
                ("dR/dmu^T . w", par["dmu_T"], ref["dmu_T"]),
                ("dR/dlam^T . w", par["dlam_T"], ref["dlam_T"]),
                ("du/dmu . d", par["du_dmu"], ref["du_dmu"]),
                ("energy", par["energy"], ref["energy"]),
            ]
            for name, a, b in checks:
                err = _rel(a, b)
                ok = err <= tol
                status |= 0 if ok else 1
                print(f"compare {name:<18} max rel. difference {err:.2e}  {'OK' if ok else 'FAIL'} (tol {tol:.0e})")
            if res.iterations != ref["iterations"]:
                print(f"note: Newton iteration counts differ ({res.iterations} vs {ref['iterations']})")
        print("SELFTEST PASSED" if status == 0 else "SELFTEST FAILED", flush=True)
    _idle_barrier(comm)   # the other ranks wait here, without spinning, for the serial run
    return comm.bcast(status, root=ROOT)


def _idle_barrier(comm, poll_seconds: float = 0.005) -> None:
    """A barrier that sleeps while it waits (MPI's blocking waits busy-poll a core)."""
    request = comm.Ibarrier()
    while not request.Test():
        time.sleep(poll_seconds)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fenics_face.parallel",
                                 description="MPI-distributed forward model of fenics-face (run under mpirun).")
    ap.add_argument("--selftest", action="store_true",
                    help="solve a box problem on all ranks and compare with the serial code on rank 0")
    ap.add_argument("--cells", type=int, nargs=3, default=(10, 10, 6), metavar=("NX", "NY", "NZ"),
                    help="hexahedra per direction of the test box (6 tets each; default 10 10 6 = 3600 tets)")
    ap.add_argument("--skin", type=int, default=300, help="number of skin points (default 300)")
    ap.add_argument("--tol", type=float, default=1e-9, help="max relative difference to serial (default 1e-9)")
    ap.add_argument("--factorization", choices=("lu", "cholesky"), default="lu",
                    help="MUMPS factorization of the Newton tangent (default lu; cholesky = LDL^T, "
                         "about half the memory)")
    ap.add_argument("--no-compare", action="store_true",
                    help="skip the serial reference (timing / memory runs on big boxes)")
    args = ap.parse_args(argv)
    if not args.selftest:
        ap.print_help()
        return 2
    try:
        return selftest(tuple(args.cells), args.skin, args.tol, compare=not args.no_compare,
                        factorization=args.factorization)
    except FenicsFaceError as exc:
        print(f"rank {MPI.COMM_WORLD.rank}: error: {exc}", file=sys.stderr, flush=True)
        return 1
    except BaseException:
        import traceback

        traceback.print_exc()
        sys.stderr.flush()
        if MPI.COMM_WORLD.size > 1:
            MPI.COMM_WORLD.Abort(1)   # do not leave the other ranks waiting in a collective
        raise


if __name__ == "__main__":
    sys.exit(main())
