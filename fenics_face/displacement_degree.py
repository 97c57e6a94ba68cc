"""The displacement degree of a scene (``[flesh] degree``): which model and solver it builds.

    degree = 1   P1 (fenics_face.model.FleshModel + fenics_face.quasi_static.QuasiStaticSolver),
                 the default: fast, but it locks as nu -> 0.5 (docs/stability.md);
    degree = 2   P2 on the same straight tets (fenics_face.higher_order.P2FleshModel and its
                 solver, which also holds the edge nodes between clamped vertices).

Both models expose the same interface (``fenics_face.model.CompiledFlesh``: dof arrays,
``node_dofs`` of the vertices the control forces act on, residual, tangent, material
sensitivities per tet), so the forward maps, the optimizer and playback take either. The
P2 module is imported only when a scene asks for it.
"""
from __future__ import annotations

import numpy as np

from .errors import InputError

DEGREES = (1, 2)


def check_degree(degree, source: str = "degree") -> int:
    """``degree`` as an int, or an InputError naming ``source``."""
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or int(degree) not in DEGREES:
        raise InputError(source, f"must be 1 (P1, linear displacement) or 2 (P2, quadratic), got {degree!r}")
    return int(degree)


def build_model(points: np.ndarray, tets: np.ndarray, material, degree: int = 1):
    """The flesh model of this displacement degree (P1 FleshModel or P2FleshModel)."""
    if check_degree(degree) == 1:
        from .model import FleshModel

        return FleshModel(points, tets, material)
    from mpi4py import MPI

    from .higher_order import P2FleshModel

    # COMM_WORLD, like FleshModel's default: under mpirun the serial model stops with a
    # clear error instead of every rank running the whole problem
    return P2FleshModel(points, tets, material, comm=MPI.COMM_WORLD)


def build_solver(model, constrained_nodes: np.ndarray, clamped_nodes: np.ndarray | None = None):
    """The quasi-static Newton solver of ``model`` with ``constrained_nodes`` prescribed.

    ``clamped_nodes`` (P2 only; default: all the constrained nodes): the edge nodes between
    two of them are held too. Playback passes the fixed skull layer, so that the edges
    next to driven control nodes stay free (fenics_face.higher_order)."""
    if model.degree == 1:
        from .quasi_static import QuasiStaticSolver

        return QuasiStaticSolver(model, constrained_nodes)
    return model.solver(constrained_nodes, clamped_nodes)
