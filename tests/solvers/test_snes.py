"""PETSc's SNES as the quasi-static Newton (``QuasiStaticSolver(..., nonlinear="snes")``).

What is checked, and against what:

* SNES (inexact: KSP cg preconditioned by a lagged factorization; plain: KSP preonly +
  cholesky) reaches the hand-written Newton's equilibrium within the bound the two
  residuals allow: |u_snes - u_hand| <= 2 |K^-1| (|R_snes| + |R_hand|), |K^-1| = 1 /
  the smallest eigenvalue of the tangent at the equilibrium (x2 for the nonlinearity), and
  that bound is far below |u| (the residual tolerance 1e-10 makes it so);
* its convergence test is the hand-written one's: the final residual is within rtol *
  scale and the iteration before it was not;
* on the residual norm (``any_equilibrium``) it converges to the same equilibrium;
* a solve in legs (on the energy, then on ||g||^2) gives each leg a KSP of its own SNES
  (SNES points its KSP's Eisenstat-Walker hooks at itself: a KSP handed to the next leg's
  SNES read the destroyed one, a use-after-free that valgrind showed and that crashed
  mpirun runs now and then) and carries the factorization, the preconditioner, over;
* the stall window and the iteration cap end it with their named errors;
* a wrong ``nonlinear`` is refused.

Mesh: a 3 x 3 x 1.5 cm block of 6 x 6 x 3 hexes (6 tets each), bottom clamped, E = 60 kPa,
nu = 0.4, a (0.05, 0.05, -0.3) N point load at the top centre, on each rank alone
(COMM_SELF); under mpirun the SNES path is refused on a distributed model (test).
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg
from mpi4py import MPI

from box_meshes import make_box_mesh
from fenics_face.errors import InputError, MaxIterationsReached, NewtonStalled
from fenics_face.fem import compat
from fenics_face.fem.model import FleshModel, Material
from fenics_face.solvers.newton import EnergySearch, Newton, TangentDescent, _SnesSolve
from fenics_face.solvers.quasi_static import Equilibrium, QuasiStaticSolver, default_nonlinear

EXTENT = ((0.0, 0.0, 0.0), (0.03, 0.03, 0.015))
LOAD_N = (0.05, 0.05, -0.3)
RTOL = 1e-10


def _problem(comm):
    points, tets = make_box_mesh(EXTENT, (6, 6, 3))
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4), comm=comm)
    bottom = np.flatnonzero(points[:, 2] < 1e-9)
    top = np.flatnonzero(points[:, 2] > 0.015 - 1e-9)
    centre = top[np.argmin(np.linalg.norm(points[top, :2] - 0.015, axis=1))]
    nodal = np.zeros((len(points), 3))
    nodal[centre] = LOAD_N
    f = model.to_dofs(nodal)
    return model, bottom, f


@pytest.fixture(scope="module")
def block():
    return _problem(MPI.COMM_SELF)


@pytest.fixture(scope="module")
def smallest_eigenvalue():
    """The smallest eigenvalue (N/m) of the tangent at the equilibrium, on this rank alone."""
    model, bottom, f = _problem(MPI.COMM_SELF)
    solver = QuasiStaticSolver(model, bottom, nonlinear="hand")
    u = solver.solve(f, rtol=RTOL).u
    model.set_displacement(u)
    K = compat.petsc_to_scipy(solver.assemble_tangent().convert("aij")).tocsc()
    lam = scipy.sparse.linalg.eigsh(K, k=1, sigma=0.0, which="LM", return_eigenvectors=False)[0]
    assert lam > 0.0
    return float(lam)


def _norm(comm, a):
    return float(np.sqrt(comm.allreduce(float(a @ a), op=MPI.SUM)))


def _solve(model, bottom, f, nonlinear, inexact, **kwargs):
    solver = QuasiStaticSolver(model, bottom, nonlinear=nonlinear)
    solver.inexact_directions = inexact
    return solver.solve(f, rtol=RTOL, **kwargs)


@pytest.mark.parametrize("inexact", [True, False], ids=["cg-lagged", "preonly-cholesky"])
def test_snes_reaches_the_hand_written_newtons_equilibrium(block, smallest_eigenvalue, inexact):
    model, bottom, f = block
    hand = _solve(model, bottom, f, "hand", inexact)
    snes = _solve(model, bottom, f, "snes", inexact)
    assert snes.converged and snes.iterations >= 3 and snes.factorizations >= 1
    if inexact:
        assert snes.cg_iterations > 0 and snes.factorizations < snes.iterations
    else:
        assert snes.cg_iterations == 0 and snes.factorizations == snes.iterations
    bound = 2.0 * (snes.residual_history[-1] + hand.residual_history[-1]) / smallest_eigenvalue
    u_norm = _norm(model.comm, hand.u)
    assert _norm(model.comm, snes.u - hand.u) <= bound
    assert bound < 1e-6 * u_norm               # and the bound is a tight one


def test_snes_stops_where_the_hand_written_test_does(block):
    model, bottom, f = block
    snes = _solve(model, bottom, f, "snes", True)
    solver = QuasiStaticSolver(model, bottom)
    grad = Equilibrium(solver, f).gradient(snes.u)
    assert _norm(model.comm, grad.g) == pytest.approx(snes.residual_history[-1], rel=1e-12)
    assert snes.residual_history[-1] <= RTOL * grad.scale < snes.residual_history[-2]


def test_snes_on_the_residual_norm_finds_the_same_equilibrium(block, smallest_eigenvalue):
    model, bottom, f = block
    hand = _solve(model, bottom, f, "hand", True)
    snes = _solve(model, bottom, f, "snes", True, any_equilibrium=True)
    bound = 2.0 * (snes.residual_history[-1] + hand.residual_history[-1]) / smallest_eigenvalue
    assert _norm(model.comm, snes.u - hand.u) <= bound


def test_each_leg_has_its_own_ksp_and_the_last_legs_factorization(block, monkeypatch):
    model, bottom, f = block
    legs = []
    make_snes = _SnesSolve._snes

    def recording(self, K, P, f, pc):
        snes = make_snes(self, K, P, f, pc)
        ksp = snes.getKSP()
        legs.append((ksp, ksp.getPC(), pc))       # (held: no handle is freed and reused)
        return snes

    monkeypatch.setattr(_SnesSolve, "_snes", recording)
    result = _solve(model, bottom, f, "snes", True)
    assert result.converged and len(legs) >= 2       # on the energy, then on ||g||^2
    assert legs[0][2] is None
    for (ksp_before, pc_before, _), (ksp, pc, carried) in zip(legs, legs[1:]):
        assert ksp.handle != ksp_before.handle        # a KSP never moves to another SNES
        assert carried.handle == pc_before.handle == pc.handle   # the factorization does


def test_snes_gives_up_with_the_named_errors(block):
    model, bottom, f = block
    with pytest.raises(MaxIterationsReached):
        _solve(model, bottom, f, "snes", True, max_iterations=2)
    crush = 300.0 * f                             # ~90 N on one node: crushes its tets
    with pytest.raises(NewtonStalled) as info:
        _solve(model, bottom, crush, "snes", False, stall_window=3, max_iterations=50)
    history = info.value.history
    assert 3 <= len(history) - 1 < 50 and history[-1] > 0.5 * history[-4]


def test_snes_is_refused_on_a_distributed_model():
    model, bottom, _ = _problem(MPI.COMM_WORLD)
    if model.comm.size == 1:
        assert QuasiStaticSolver(model, bottom, nonlinear="snes").nonlinear == "snes"
    else:
        with pytest.raises(InputError, match="one rank only"):
            QuasiStaticSolver(model, bottom, nonlinear="snes")


def test_a_wrong_nonlinear_is_refused(monkeypatch):
    with pytest.raises(ValueError, match="nonlinear"):
        Newton(TangentDescent(), EnergySearch(), nonlinear="scipy")
    monkeypatch.setenv("FENICS_FACE_NONLINEAR", "SNES!")
    with pytest.raises(InputError, match="FENICS_FACE_NONLINEAR"):
        default_nonlinear()
    monkeypatch.setenv("FENICS_FACE_NONLINEAR", "snes")
    assert default_nonlinear() == "snes"
