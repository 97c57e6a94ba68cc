"""Two flesh blocks pressed together do not pass through each other (surface_contact with
the project's FleshModel).

A lower block (1 x 1 x 0.5 cm, bottom fixed) and a smaller upper block (0.6 x 0.6 x 0.5 cm)
1 mm above it, whose top is pushed down 2 mm in one load step: without contact the upper
block would simply translate and sink 1 mm into the lower one, and the first Newton step
does carry it there (with the collision-free step replaced by 1 this test fails on the
intersection check). The load step minimises elastic plus contact energy by Newton (the
exact contact Hessian, the PSD-projected one when that gives no descent direction) with
the collision-free line search and Armijo backtracking.

References used: the end state has no intersection and a positive gap below dhat (the
barrier is active), the lower block is pressed in, and the reaction forces at the two
Dirichlet faces balance (the contact forces are equal and opposite on the two blocks);
at that state the flesh-plus-contact gradient and tangent pass the Taylor test.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg

from contact_blocks import UPPER, two_blocks
from fenics_face.fem.surface_contact import DEFAULT_DHAT_M
from taylor import assert_taylor_order_two

LOWER_TOP_Z = 0.005
PUSH_M, STEPS = 2e-3, 1          # one load step: the collision-free step is what stops the pass


def total(model, contact, u):
    """(energy J, gradient N) of flesh plus contact at u."""
    model.set_displacement(u)
    return model.energy() + contact.energy(u), model.internal_force() + contact.gradient(u)


def newton(model, contact, u, free, tol_n=1e-9, max_iter=40):
    """Minimise flesh + contact energy over the ``free`` dofs from an intersection-free u."""
    for _ in range(max_iter):
        Pi, r = total(model, contact, u)
        if np.linalg.norm(r[free]) < tol_n:
            return u
        du = np.zeros_like(u)
        for projection in ("none", "clamp"):      # exact Newton; the PSD one if not a descent
            K = (model.tangent_scipy() + contact.hessian(u, projection)).tocsc()
            du[free] = scipy.sparse.linalg.spsolve(K[free][:, free], -r[free])
            if r @ du < 0:
                break
        alpha = min(1.0, contact.collision_free_step(u, du))
        while total(model, contact, u + alpha * du)[0] > Pi + 1e-4 * alpha * (r @ du) and alpha > 1e-12:
            alpha *= 0.5
        u = u + alpha * du
    raise AssertionError(f"Newton did not converge: |r| = {np.linalg.norm(r[free])}")


@pytest.fixture(scope="module")
def pressed():
    """(model, contact, u, bottom, top, upper, free): the blocks after the load step."""
    model, contact, bottom, top, upper = two_blocks()
    pts = model.points
    fixed = np.concatenate([model.node_dofs(bottom), model.node_dofs(top)])
    free = np.setdiff1d(np.arange(model.num_dofs), fixed)
    upper_dofs = model.node_dofs(upper)[2::3]
    ramp = (pts[upper, 2] - UPPER[0][2]) / (UPPER[1][2] - UPPER[0][2])   # 0 at the upper block's bottom
    u = np.zeros(model.num_dofs)
    assert contact.rest_collisions() == 0
    for _ in range(STEPS):
        u[upper_dofs] -= PUSH_M / STEPS * ramp      # top moved, the bottom face not: no crossing
        assert not contact.has_intersections(u)
        u = newton(model, contact, u, free)
    return model, contact, u, bottom, top, upper, free


def test_pressed_blocks_do_not_pass_through(pressed):
    model, contact, u, bottom, top, upper, free = pressed
    pts = model.points
    assert np.isclose(u[model.node_dofs(top)[2::3]], -PUSH_M).all()
    assert not contact.has_intersections(u)
    gap = contact.minimum_distance(u)
    assert 0 < gap < DEFAULT_DHAT_M, gap
    x = pts + model.to_nodal(u)
    lower_top = np.flatnonzero(np.abs(pts[:, 2] - LOWER_TOP_Z) < 1e-12)
    under = lower_top[np.all((pts[lower_top, :2] > 0.002) & (pts[lower_top, :2] < 0.008), axis=1)]
    upper_bottom = upper[np.abs(pts[upper, 2] - UPPER[0][2]) < 1e-12]
    assert x[upper_bottom, 2].min() > x[under, 2].max()               # still above: no passing through
    assert x[lower_top, 2].min() < LOWER_TOP_Z - 2e-4                 # the lower block was pressed in
    # reactions balance: what pushes the top down is what the fixed bottom holds up
    model.set_displacement(u)
    f = model.internal_force() + contact.gradient(u)
    # (dPi/du at the top is negative: the blocks push the top back up)
    push, hold = -f[model.node_dofs(top)[2::3]].sum(), f[model.node_dofs(bottom)[2::3]].sum()
    assert push > 0.05 and abs(push - hold) < 1e-6 * push, (push, hold)


def test_taylor_flesh_plus_contact(pressed):
    """The contact energy inside the flesh energy, at the pressed state (active pairs): the
    gradient and the tangent K + B^T H B pass the order-2 Taylor test."""
    model, contact, u, *_ = pressed
    assert contact.num_active(u) > 10
    # every dof (at equilibrium r vanishes on the free ones; the reactions make r . v non-zero)
    v = 2e-6 * np.random.default_rng(5).standard_normal(model.num_dofs)
    Pi, r = total(model, contact, u)
    model.set_displacement(u)
    K = model.tangent_scipy() + contact.hessian(u)
    assert_taylor_order_two(lambda w: np.array([total(model, contact, w)[0]]), u, np.array([Pi]), v,
                            np.array([r @ v]), floor=1e-13 * abs(Pi))
    assert_taylor_order_two(lambda w: total(model, contact, w)[1], u, r, v, K @ v,
                            floor=1e-13 * np.linalg.norm(r))
