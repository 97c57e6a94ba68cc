"""Newton's early give-up for an optimizer's trial points (QuasiStaticSolver stall_window).

Box 2 x 2 x 1 cm, bottom clamped, E = 60 kPa, nu = 0.4. A converging solve must be
untouched by the option; a solve far outside Newton's basin must stop as soon as its
residual fails to halve over the window, with NewtonStalled and its history. Runs on one
rank or many (CI also runs it under mpirun -n 2)."""
from __future__ import annotations

import numpy as np
import pytest

from fenics_face.errors import NewtonStalled, SolverError
from fenics_face.fem.model import FleshModel, Material
from fenics_face.solvers.quasi_static import QuasiStaticSolver


@pytest.fixture
def box(box_mesh):
    points, tets = (np.array(a) for a in box_mesh)
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4))
    solver = QuasiStaticSolver(model, np.flatnonzero(points[:, 2] < 1e-9))
    top = np.flatnonzero(points[:, 2] > 0.01 - 1e-9)
    centre = top[np.argmin(np.linalg.norm(points[top, :2] - 0.01, axis=1))]
    return model, solver, top, centre


def test_a_converging_solve_is_unchanged_by_the_stall_window(box):
    model, solver, top, _ = box
    f = np.zeros(model.num_dofs)
    f[model.node_dofs(top)[2::3]] = 0.02       # N upwards on each top node: a few % strain
    plain = solver.solve(f)
    watched = solver.solve(f, stall_window=2)
    assert watched.iterations == plain.iterations >= 2
    if model.comm.size == 1:
        np.testing.assert_array_equal(watched.u, plain.u)
    else:   # distributed MUMPS does not repeat its sums in the same order: equal to round-off
        np.testing.assert_allclose(watched.u, plain.u, rtol=0, atol=1e-12 * np.abs(plain.u).max())


def test_a_solve_out_of_its_basin_gives_up_at_the_window(box):
    model, solver, _, centre = box
    f = np.zeros(model.num_dofs)
    f[model.node_dofs([centre])[2::3]] = -100.0   # N into the block at one node: crushes its tets
    window = 3
    with pytest.raises(NewtonStalled) as info:
        solver.solve(f, stall_window=window, max_iterations=50)
    history = info.value.history
    assert "did not halve" in str(info.value)
    assert window <= len(history) - 1 < 50         # gave up early, not at the cap
    assert history[-1] > 0.5 * history[-1 - window]
    # every earlier window did halve, or it would have stopped there
    assert all(history[i] <= 0.5 * history[i - window] for i in range(window, len(history) - 1))
    # without the window the same solve does not converge quickly either
    with pytest.raises(SolverError):
        solver.solve(f, max_iterations=len(history) - 1)
