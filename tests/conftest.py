"""Fixtures shared by the fenics-face tests: the default box mesh and model, flesh material.

Helper functions live in modules beside this file (``box_meshes``, ``box_face_problem``,
``slab_scene``, ``taylor``, ``shell_scenes``, ``demo_scripts``), importable by name because
pyproject.toml puts tests/ on pytest's ``pythonpath``; nothing imports this file.
"""
from __future__ import annotations

import numpy as np
import pytest

from box_meshes import box_boundary_nodes, make_box_mesh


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


@pytest.fixture(scope="module")
def box_model(box_mesh):
    """A P1 flesh model of ``box_mesh`` on this rank alone (E = 60 kPa, nu = 0.4)."""
    from mpi4py import MPI

    from fenics_face.fem.model import FleshModel, Material

    points, tets = box_mesh
    return FleshModel(np.array(points), np.array(tets), Material.uniform(len(tets), 6.0e4, 0.4), comm=MPI.COMM_SELF)
