"""Fixtures shared by the fenics-face tests: the default box mesh and model, flesh material.

Helper functions live in modules beside this file (``box_meshes``, ``box_face_problem``,
``slab_scene``, ``taylor``, ``shell_scenes``, ``demo_scripts``), importable by name because
pyproject.toml puts tests/ on pytest's ``pythonpath``; nothing imports this file.
"""
from __future__ import annotations

import faulthandler
import sys

import numpy as np
import pytest
from mpi4py import MPI

from box_meshes import box_boundary_nodes, make_box_mesh

#: Under mpirun, the longest a test may take (s) before every thread's stack is printed and
#: the rank exits (mpirun then ends the others): the slowest MPI test takes about 10 s, and a
#: rank waiting in a collective that another rank skipped would otherwise wait for ever.
MPI_TEST_TIMEOUT_S = 180.0


@pytest.fixture(autouse=True)
def _a_hung_rank_ends(request):
    """Under mpirun: a test past MPI_TEST_TIMEOUT_S prints its stacks and ends the run."""
    if MPI.COMM_WORLD.size == 1:
        yield
        return
    faulthandler.dump_traceback_later(MPI_TEST_TIMEOUT_S, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


def pytest_runtest_logreport(report):
    """Under mpirun, a failure on one rank ends the run at once, its traceback printed first:
    the other ranks would wait in the test's next collective."""
    if report.failed and MPI.COMM_WORLD.size > 1:
        sys.stderr.write(f"\n[rank {MPI.COMM_WORLD.rank}] {report.nodeid} failed:\n{report.longreprtext}\n")
        sys.stderr.flush()
        MPI.COMM_WORLD.Abort(1)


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
