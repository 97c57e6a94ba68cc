"""Shared fixtures for the fenics-face tests: small tetrahedral meshes as plain NumPy arrays.

Meshes are returned as ``(points, tets)``: points (N, 3) float64 in metres, tets (T, 4)
int64 node indices, the same input format ``fenics_face.fem.model.FleshModel`` takes. They are
built with DOLFINx's ``create_box`` (serial), so they need no gmsh and no files.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

#: Extent (m) and cell counts of the default box: a 2 cm x 2 cm x 1 cm slab of "flesh".
BOX_EXTENT = ((0.0, 0.0, 0.0), (0.02, 0.02, 0.01))
BOX_CELLS = (4, 4, 2)


def make_box_mesh(extent=BOX_EXTENT, cells=BOX_CELLS) -> tuple[np.ndarray, np.ndarray]:
    """(points, tets) of a box split into 6 tets per hexahedron (every node used)."""
    from mpi4py import MPI

    import dolfinx.mesh

    mesh = dolfinx.mesh.create_box(
        MPI.COMM_SELF, [list(extent[0]), list(extent[1])], list(cells),
        dolfinx.mesh.CellType.tetrahedron)
    points = np.array(mesh.geometry.x[:, :3], dtype=np.float64)
    tets = np.array(mesh.geometry.dofmap.array.reshape(-1, 4), dtype=np.int64)
    return points, tets


def box_boundary_nodes(points: np.ndarray, extent=BOX_EXTENT) -> np.ndarray:
    """Indices of the nodes on the surface of an axis-aligned box mesh."""
    lo, hi = np.asarray(extent[0]), np.asarray(extent[1])
    tol = 1e-9 * float(np.max(hi - lo))
    on = np.any((np.abs(points - lo) < tol) | (np.abs(points - hi) < tol), axis=1)
    return np.flatnonzero(on)


@pytest.fixture(scope="session")
def box_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The default 2 x 2 x 1 cm box, 4 x 4 x 2 hexes -> 75 nodes, 192 tets. Treat as read-only."""
    points, tets = make_box_mesh()
    points.setflags(write=False)
    tets.setflags(write=False)
    return points, tets


@pytest.fixture(scope="session")
def box_boundary(box_mesh) -> np.ndarray:
    """Surface node indices of ``box_mesh``."""
    return box_boundary_nodes(box_mesh[0])


@pytest.fixture(scope="session")
def flesh_lame() -> tuple[float, float]:
    """Typical flesh Lamé parameters (Pa): E = 60 kPa, nu = 0.4."""
    from fenics_face.forms import lame_from_youngs

    return lame_from_youngs(6.0e4, 0.4)


def load_demo(name: str):
    """demos/<name>.py imported as a module (the demos are scripts, not package modules)."""
    spec = importlib.util.spec_from_file_location(f"{name}_demo", REPO / "demos" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
