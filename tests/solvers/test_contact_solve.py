"""Contact in the quasi-static solve (QuasiStaticSolver(..., contact=SurfaceContact)).

The problem (tests/contact_blocks.py): a lower block (bottom held) and an upper block 1 mm
above it, whose top is held and pushed down 2 mm in one solve, so that without contact the
upper block would sink 1 mm into the lower one; the skin is both blocks' boundary, embedded.

References used:

* the pressed state has no intersection, a gap in (0, dhat) (the barrier is active), the
  upper block's bottom above the lower block's top, and the reactions at the two held faces
  balance (the contact forces are equal and opposite);
* the same solve with the step cap removed carries the upper block through the lower one
  (so the intersection check can fail);
* Taylor remainders (order 2) of the solve's own potential, gradient and tangent (the
  symmetric block matrix whose pattern grew with the contact couplings) at the pressed state;
* the force -> skin map x(f) = X + B u(f) through the solve and the factorization the solve
  returns (the adjoint's): its Jacobian B K^-1 P, Taylor order 2 with the contact active;
  the same map with the flesh tangent alone (no contact Hessian) is off by far more;
* a contact with no active pair leaves every digit of a solve as without contact.

Floors: the Newton tolerance (rtol 1e-12 of the forces the residual balances) leaves an
error of about ||K^-1 r|| in u, far below the Taylor remainders at the smallest eps.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg
from mpi4py import MPI

from box_meshes import grid_surface
from contact_blocks import LOWER, UPPER, two_blocks
from fenics_face.errors import InputError, SolverError
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.fem.surface_contact import DEFAULT_DHAT_M, SurfaceContact, barrier_stiffness
from fenics_face.fem.symmetric_matrix import block_pattern, pattern_covers
from fenics_face.solvers.quasi_static import Equilibrium, QuasiStaticSolver
from taylor import assert_taylor_order_two

PUSH_M = 2e-3
RTOL = 1e-12


def _mult(K, v: np.ndarray) -> np.ndarray:
    x, y = K.createVecs()
    x.getArray()[:] = v
    K.mult(x, y)
    return y.getArray().copy()


def _reactions(model, contact, u):
    """Flesh plus contact forces (N) at u, the held dofs' reactions included."""
    model.set_displacement(u)
    return model.internal_force() + contact.gradient(u)


@pytest.fixture(scope="module")
def pressed():
    """(model, contact, solver, result, bottom, top, upper): the blocks after the push."""
    model, contact, bottom, top, upper = two_blocks()
    solver = QuasiStaticSolver(model, np.concatenate([bottom, top]), contact=contact)
    assert contact.rest_collisions() == 0
    prescribed = np.zeros(model.num_dofs)
    prescribed[model.node_dofs(top)[2::3]] = -PUSH_M
    result = solver.solve(prescribed=prescribed, rtol=RTOL)
    return model, contact, solver, result, bottom, top, upper


def test_pressed_blocks_converge_without_passing_through(pressed):
    model, contact, solver, result, bottom, top, upper = pressed
    u, pts = result.u, model.points
    assert result.converged
    assert np.all(u[model.node_dofs(top)[2::3]] == -PUSH_M)
    assert not contact.has_intersections(u)
    gap = contact.minimum_distance(u)
    assert 0 < gap < DEFAULT_DHAT_M, gap
    x = pts + model.to_nodal(u)
    lower_top = np.flatnonzero(np.abs(pts[:, 2] - LOWER[1][2]) < 1e-12)
    under = lower_top[np.all((pts[lower_top, :2] > UPPER[0][0]) & (pts[lower_top, :2] < UPPER[1][0]), axis=1)]
    upper_bottom = upper[np.abs(pts[upper, 2] - UPPER[0][2]) < 1e-12]
    assert x[upper_bottom, 2].min() > x[under, 2].max()         # still above: no passing through
    assert x[lower_top, 2].min() < LOWER[1][2] - 2e-4           # the lower block was pressed in
    f = _reactions(model, contact, u)
    push, hold = -f[model.node_dofs(top)[2::3]].sum(), f[model.node_dofs(bottom)[2::3]].sum()
    # equilibrium to rtol 1e-12 of ~1 N: the balance holds to far better than 1e-8 relative
    assert push > 0.05 and abs(push - hold) < 1e-8 * push, (push, hold)
    # the contact couplings left the tet graph: the matrix was made again for them
    stats = solver.contact_term.stats
    assert stats.pattern_builds >= 1 and stats.steps >= result.iterations


def _press(model, solver, top, lateral_m=0.0):
    prescribed = np.zeros(model.num_dofs)
    prescribed[model.node_dofs(top)[2::3]] = -PUSH_M
    prescribed[model.node_dofs(top)[0::3]] = lateral_m
    return solver.solve(prescribed=prescribed, rtol=RTOL).u.copy()


def test_a_solve_does_not_depend_on_the_solves_before_it():
    """The tangent's pattern is the tet graph and the present Hessian's couplings, not every
    coupling seen (ContactTerm.matrix): a press solved after a press shifted sideways (other
    pairs in contact, other couplings) is, bit for bit, the press solved first. (With the
    couplings kept, the factorization's ordering, hence its round-off, changed with the
    solves before; in the ICT rig that turned one target's state from sound to inverted.)"""
    model, contact, bottom, top, _ = two_blocks()
    held = np.concatenate([bottom, top])
    first = _press(model, QuasiStaticSolver(model, held, contact=contact), top)
    solver = QuasiStaticSolver(model, held, contact=contact)
    shifted = _press(model, solver, top, lateral_m=0.5e-3)
    assert np.abs(shifted - first).max() > 1e-4           # another contact state
    np.testing.assert_array_equal(_press(model, solver, top), first)


def test_without_the_step_cap_the_blocks_pass_through(pressed):
    """The check above can fail: with max_step removed, Newton's first steps carry the
    upper block into the lower one (the energy past a crossing is finite again)."""
    model, contact, bottom, top, _ = two_blocks()
    solver = QuasiStaticSolver(model, np.concatenate([bottom, top]), contact=contact)
    prescribed = np.zeros(model.num_dofs)
    prescribed[model.node_dofs(top)[2::3]] = -PUSH_M
    solver.contact_term.max_step = lambda u, du: 1.0
    seen = []
    energy = contact.energy
    contact.energy = lambda u: (seen.append(contact.has_intersections(u)), energy(u))[1]
    try:
        solver.solve(prescribed=prescribed, rtol=RTOL)
    except SolverError:
        pass
    assert any(seen)


def test_taylor_of_the_solves_potential_gradient_and_tangent(pressed):
    """The solve's own problem (Equilibrium) at the pressed state: potential, gradient and
    tangent (in the grown symmetric block matrix) are consistent to order 2."""
    model, contact, solver, result, *_ = pressed
    problem = Equilibrium(solver, np.zeros(model.num_dofs))
    rng = np.random.default_rng(5)
    # off the equilibrium by 20 um (the gap is ~170 um), where the gradient on the free dofs
    # is not zero (else a 1 % wrong g.v would not show); a 1 um nodal direction at the largest eps
    u = result.u + 2e-5 * rng.standard_normal(model.num_dofs) * problem.free
    assert contact.num_active(u) > 10 and not contact.has_intersections(u)
    H = problem.contact.hessian(u)
    assert not pattern_covers(model.block_graph, block_pattern(H, 3, model.num_dofs // 3))
    v = 1e-5 * rng.standard_normal(model.num_dofs) * problem.free
    Pi, g = problem.potential(u), problem.gradient(u).g
    Kv = _mult(problem.tangent(u), v)
    assert_taylor_order_two(lambda w: np.array([problem.potential(w)]), u, np.array([Pi]), v,
                            np.array([g @ v]), floor=1e-13 * abs(Pi))
    gradient_size = np.linalg.norm(_reactions(model, contact, u))
    assert_taylor_order_two(lambda w: problem.gradient(w).g, u, g, v, Kv, floor=1e-13 * gradient_size)


def test_the_projected_tangent_adds_a_positive_semidefinite_contact_part(pressed):
    """Newton's other matrix (quasi_static.ProjectedTangent): the flesh tangent plus the
    contact Hessian with each pair's part clamped to positive semi-definite (ipctk). Its
    difference from the exact tangent is that of the two Hessians, and the clamped one has
    no negative eigenvalue (to the round-off of its largest, 1e-12 relative)."""
    model, contact, solver, result, *_ = pressed
    problem = Equilibrium(solver, np.zeros(model.num_dofs))
    u = result.u
    assert problem.projected_tangent.differs(u) and not problem.projected_tangent.differs(np.zeros(model.num_dofs))
    rng = np.random.default_rng(7)
    v = rng.standard_normal(model.num_dofs) * problem.free
    exact, clamped = problem.contact.hessian(u), problem.contact.hessian(u, "clamp")
    Kv = _mult(problem.tangent(u), v)
    Pv = _mult(problem.projected_tangent(u), v)
    np.testing.assert_allclose(Pv - Kv, clamped @ v - exact @ v, rtol=0, atol=1e-9 * np.abs(Kv).max())
    active = np.flatnonzero(np.abs(clamped).sum(axis=1).A1 > 0)
    eig = np.linalg.eigvalsh(clamped.toarray()[np.ix_(active, active)])
    assert eig.min() > -1e-12 * eig.max()
    assert np.linalg.eigvalsh(exact.toarray()[np.ix_(active, active)]).min() < -1e-6 * eig.max()   # not so


def test_projected_directions_alone_reach_the_same_minimum(pressed, monkeypatch):
    """Projected directions to the end (Newton.EXACT_NEAR = 0) solve the push to the
    default's equilibrium, a minimum (no negative pivot of the exact tangent): the residual is
    exact either way, only the path differs. Both are within rtol 1e-12 of the ~1 N
    reactions, so the states agree far below 1e-12 m. (Exact directions alone reach a
    minimum of the same energy, to 12 digits, 82 um away: the blocks are symmetric.)"""
    from fenics_face.solvers.newton import Newton

    _, _, _, result, bottom, top, _ = pressed
    assert result.factorization().negative_pivots() == 0
    monkeypatch.setattr(Newton, "EXACT_NEAR", 0.0)
    fresh, contact, *_ = two_blocks()
    solver = QuasiStaticSolver(fresh, np.concatenate([bottom, top]), contact=contact)
    prescribed = np.zeros(fresh.num_dofs)
    prescribed[fresh.node_dofs(top)[2::3]] = -PUSH_M
    other = solver.solve(prescribed=prescribed, rtol=RTOL, max_iterations=200)
    assert other.converged and other.factorization().negative_pivots() == 0
    np.testing.assert_allclose(other.u, result.u, rtol=0, atol=1e-12)


def test_the_returned_factorization_has_the_contact_hessian(pressed):
    """result.factorization() (the adjoint's) solves with K_flesh + B^T H B on the free
    dofs, even after the contact changed (its Hessian at u is kept with the result)."""
    model, contact, solver, result, *_ = pressed
    u, free = result.u, solver.free_mask
    model.set_displacement(u)
    K = (model.tangent_scipy() + contact.hessian(u)).tocsc()[free][:, free]
    b = np.random.default_rng(2).standard_normal(model.num_dofs)
    b[~free] = 0.0
    expected = scipy.sparse.linalg.spsolve(K, b[free])
    potential = contact.potential
    contact.potential = type(potential)(contact.dhat_m, 3 * contact.kappa_pa, use_physical_barrier=True)
    try:
        x = result.factorization().solve(b)
    finally:
        contact.potential = potential
    assert np.abs(x[free] - expected).max() < 1e-9 * np.abs(expected).max()
    assert np.all(x[~free] == 0.0)


def test_force_to_skin_map_with_contact_is_taylor_exact(pressed):
    """d(skin)/d(forces) = B K^-1 P with the solve's factorization, K with the contact Hessian."""
    model, contact, solver, result, _, _, upper = pressed
    pts = model.points
    middle = upper[np.abs(pts[upper, 2] - 0.5 * (UPPER[0][2] + UPPER[1][2])) < 1e-12]
    dofs = model.node_dofs(middle)
    rng = np.random.default_rng(11)
    f0 = np.zeros(model.num_dofs)
    f0[dofs] = 0.02 * rng.standard_normal(len(dofs))
    prescribed = result.u.copy()

    def solve(f, u0):
        return solver.solve(f, u0=u0, prescribed=prescribed, rtol=RTOL)

    base = solve(f0, result.u)
    assert contact.num_active(base.u) > 10
    B = contact.embedding
    q = np.zeros(model.num_dofs)
    q[dofs] = 0.002 * rng.standard_normal(len(dofs))      # eps = 0.1: skin moves ~5 um of the ~170 um gap
    Jq = B @ base.factorization().solve(q)
    state = {"u": base.u}

    def skin(f):
        state["u"] = solve(f, state["u"]).u
        return B @ state["u"]

    model.set_displacement(base.u)
    r = model.internal_force() + contact.gradient(base.u) - f0
    r[solver.constrained_dofs] = 0.0
    floor = np.linalg.norm(B @ base.factorization().solve(r))
    assert_taylor_order_two(skin, f0, B @ base.u, q, Jq, floor=max(floor, 1e-15 * np.linalg.norm(B @ base.u)))
    # without the contact Hessian the Jacobian is far off (the contact is stiff)
    K_flesh = model.tangent_scipy().tocsc()[solver.free_mask][:, solver.free_mask]
    du_flesh = np.zeros(model.num_dofs)
    du_flesh[solver.free_mask] = scipy.sparse.linalg.spsolve(K_flesh, q[solver.free_mask])
    assert np.linalg.norm(B @ du_flesh - Jq) > 0.1 * np.linalg.norm(Jq)


def test_a_contact_without_pairs_changes_no_digit(box_model):
    """contact=None and a contact with no pair within dhat take the same path to the same digits."""
    points = box_model.points
    bottom = np.flatnonzero(points[:, 2] < 1e-9)
    top = np.flatnonzero(points[:, 2] > points[:, 2].max() - 1e-9)
    forces = np.zeros((box_model.num_nodes, 3))
    forces[top] = [0.05, -0.02, 0.3]
    f = box_model.to_dofs(forces)
    skin, tris = grid_surface(5, 5, 0.005)
    B = build_sampling_operator(box_model, skin).global_matrix
    contact = SurfaceContact(skin, tris, B, kappa_pa=barrier_stiffness(6.0e4))
    solver = QuasiStaticSolver(box_model, bottom)
    plain = solver.solve(f)
    solver.contact = contact
    with_contact = solver.solve(f)
    assert contact.num_active(with_contact.u) == 0 and solver.contact_term.stats.steps > 0
    solver.contact = None
    again = solver.solve(f)
    for other in (with_contact, again):
        assert np.array_equal(other.u, plain.u)
        assert other.residual_history == plain.residual_history
        assert (other.factorizations, other.cg_iterations) == (plain.factorizations, plain.cg_iterations)


def test_a_start_through_a_surface_is_refused(pressed):
    model, contact, bottom, top, _ = two_blocks()
    solver = QuasiStaticSolver(model, np.concatenate([bottom, top]), contact=contact)
    prescribed = np.zeros(model.num_dofs)
    prescribed[model.node_dofs(top)[2::3]] = -PUSH_M
    sunk = np.zeros(model.num_dofs)
    sunk[model.node_dofs(np.arange(model.num_nodes))[2::3]] = -PUSH_M * (model.points[:, 2] > 0.0055)
    with pytest.raises(SolverError, match="intersection-free"):
        solver.solve(prescribed=prescribed, u0=sunk)


def test_contact_is_refused_with_snes_and_under_mpirun():
    model, contact, bottom, top, _ = two_blocks()
    with pytest.raises(InputError, match="hand-written Newton"):
        QuasiStaticSolver(model, bottom, nonlinear="snes", contact=contact)
    if MPI.COMM_WORLD.size > 1:
        from box_meshes import make_box_mesh
        from fenics_face.fem.model import FleshModel, Material

        points, tets = make_box_mesh()
        distributed = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4), comm=MPI.COMM_WORLD)
        with pytest.raises(InputError, match="one rank only"):
            QuasiStaticSolver(distributed, np.flatnonzero(points[:, 2] < 1e-9), contact=contact)
