"""Barrier contact of an embedded skin (fenics_face.fem.surface_contact).

References used:

* Taylor remainders (order 2): E(u + h v) - E(u) - h g.v and g(u + h v) - g(u) - h H v fall
  as h^2 when g and H are the exact derivatives (tests/taylor.py), here through the
  project's sampling operator B of two skin sheets embedded in one box, closer than dhat;
* a sum of PSD-projected local Hessians, mapped by B^T (.) B, is PSD;
* two parallel sheets a gap g apart, one moved straight at the other by 3 g, first touch at
  a third of the step: a collision-free step is below 1/3;
* the ICT neutral's lips pass through each other by about 0.14 mm (issue 21), so
  ``has_intersections`` is true on the shipped mouth patch's rest skin.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse

from box_meshes import affine_field, grid_surface
from fenics_face.errors import InputError
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.fem.surface_contact import Obstacle, SurfaceContact, barrier_stiffness
from taylor import assert_taylor_order_two

DHAT = 1e-3                       # m
GAP = 0.5 * DHAT                  # rest gap of the two sheets, m
KAPPA = barrier_stiffness(6.0e4)  # the box model's E
MESHES = Path(__file__).resolve().parents[2] / "meshes"


def two_sheets(z=0.005, gap=GAP, shift=(7e-4, 4e-4)):
    """Two 5 x 5 grids (m), the upper one ``gap`` above the lower and shifted sideways (so
    that vertex-face, edge-edge and the degenerate pairs all occur)."""
    lower, tl = grid_surface(5, 5, z)
    lo, hi = np.array([0.003, 0.003]) + shift, np.array([0.017, 0.017]) + shift
    upper, tu = grid_surface(5, 5, z + gap, lo=lo, hi=hi)
    return np.vstack([lower, upper]), np.vstack([tl, tu[:, ::-1] + len(lower)])


@pytest.fixture(scope="module")
def embedded(box_model):
    """(contact, u0): the two sheets embedded in the box model (B from skin_sampling), at a
    small affine displacement u0 that keeps them closer than dhat."""
    skin, tris = two_sheets()
    B = build_sampling_operator(box_model, skin).global_matrix
    contact = SurfaceContact(skin, tris, B, dhat_m=DHAT, kappa_pa=KAPPA)
    u0 = affine_field(box_model, np.random.default_rng(3))[2]
    return contact, u0


def test_active_pairs_and_positive_energy(embedded):
    contact, u0 = embedded
    assert contact.num_active(u0) > 20
    assert 0.9 * GAP < contact.minimum_distance(u0) < 1.1 * GAP     # the affine u0 strains by ~5 %
    assert contact.energy(u0) > 0 and np.isfinite(contact.energy(u0))
    assert not contact.has_intersections(u0)


def test_taylor_gradient_and_hessian(embedded):
    contact, u0 = embedded
    # nodal 2 um at the largest h: the sheets' gap changes by under 1 %
    v = 2e-5 * np.random.default_rng(7).standard_normal(contact.num_dofs)
    E0, g0 = contact.energy(u0), contact.gradient(u0)
    H0 = contact.hessian(u0)
    # the remainders are far above round-off of E (|E| eps) and g (|g| eps) over TAYLOR_EPS
    assert_taylor_order_two(lambda u: np.array([contact.energy(u)]), u0, np.array([E0]), v,
                            np.array([g0 @ v]), floor=1e-14 * abs(E0))
    assert_taylor_order_two(contact.gradient, u0, g0, v, H0 @ v, floor=1e-14 * np.linalg.norm(g0))


def test_projected_hessian_is_psd(embedded):
    contact, u0 = embedded
    for projection in ("clamp", "abs"):
        H = contact.hessian(u0, projection).toarray()
        assert np.allclose(H, H.T, rtol=0, atol=1e-12 * np.abs(H).max())
        lam = np.linalg.eigvalsh(H)
        assert lam.min() >= -1e-12 * lam.max(), (projection, lam.min(), lam.max())
    lam_exact = np.linalg.eigvalsh(contact.hessian(u0).toarray())
    assert lam_exact.min() < -1e-6 * lam_exact.max()   # the projection had something to do
    with pytest.raises(InputError, match="projection"):
        contact.hessian(u0, "psd")


def free_sheets(gap=GAP):
    """The two sheets with B = I (their vertices are the dofs)."""
    skin, tris = two_sheets(gap=gap)
    return SurfaceContact(skin, tris, scipy.sparse.identity(3 * len(skin), format="csr"),
                          dhat_m=DHAT, kappa_pa=KAPPA), len(skin) // 2


def test_collision_free_step_stops_a_pass_through():
    contact, n = free_sheets(gap=2 * DHAT)
    u = np.zeros(contact.num_dofs)
    du = np.zeros((2 * n, 3))
    du[n:, 2] = -3 * 2 * DHAT                    # the upper sheet straight through the lower one
    du = du.ravel()
    assert not contact.has_intersections(u + du)  # the end state alone looks fine: only CCD sees it
    alpha = contact.collision_free_step(u, du)
    assert 0 < alpha < 1 / 3
    assert not contact.has_intersections(u + alpha * du)
    assert contact.minimum_distance(u + alpha * du) > 0
    # a tilted step whose end state intersects
    du = np.zeros((2 * n, 3))
    du[n:, 2] = -6 * DHAT * (contact.skin_rest[n:, 0] - 0.003) / 0.014
    du = du.ravel()
    assert contact.has_intersections(u + du)
    alpha = contact.collision_free_step(u, du)
    assert 0 < alpha < 1 and not contact.has_intersections(u + alpha * du)
    # a step along the sheets touches nothing
    du = np.zeros((2 * n, 3))
    du[n:, 0] = 1e-3
    assert contact.collision_free_step(u, du.ravel()) == 1.0


def cube(centre, half):
    """A closed axis-aligned cube surface (8 vertices, 12 outward triangles), m."""
    c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    V = np.asarray(centre) + half * c
    T = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, T


def test_obstacles_act_on_skin_only_and_never_on_each_other():
    skin, tris = grid_surface(6, 6, 0.005)
    n = len(skin)
    Vc, Tc = cube((0.01, 0.01, 0.005 + 0.0015), 0.001)             # 0.5 mm above the sheet
    Vd, Td = cube((0.01, 0.01, 0.005 + 0.0025), 0.001)             # overlapping the first cube
    contact = SurfaceContact(skin, tris, scipy.sparse.identity(3 * n, format="csr"), dhat_m=DHAT,
                             kappa_pa=KAPPA, obstacles=[Obstacle(Vc, Tc, "teeth"), Obstacle(Vd, Td, "more")])
    u = np.zeros(3 * n)
    assert not contact.has_intersections(u)                         # the cubes' overlap is filtered out
    assert contact.num_active(u) > 0
    g = contact.gradient(u).reshape(-1, 3)
    assert g.shape == (n, 3) and g[:, 2].sum() > 0                  # pushes the sheet down (E falls as z falls)
    assert contact.hessian(u).shape == (3 * n, 3 * n)
    contact.set_obstacle_pose(0, np.eye(3), np.array([0.0, 0.0, -0.001]))   # the cube into the sheet
    assert contact.has_intersections(u)
    with pytest.raises(InputError, match="'teeth'"):
        contact.set_obstacle_pose(0, 2 * np.eye(3), np.zeros(3))


def test_bad_input_names_the_setting():
    skin, tris = grid_surface(3, 3, 0.0)
    B = scipy.sparse.identity(3 * len(skin), format="csr")
    with pytest.raises(InputError, match="dhat_m"):
        SurfaceContact(skin, tris, B, dhat_m=0.0, kappa_pa=1.0)
    with pytest.raises(InputError, match="embedding"):
        SurfaceContact(skin, tris, B[:-3], kappa_pa=1.0)
    with pytest.raises(InputError, match="triangles"):
        SurfaceContact(skin, tris + 100, B, kappa_pa=1.0)
    with pytest.raises(InputError, match="youngs_modulus_pa"):
        barrier_stiffness(-1.0)


def test_ict_neutral_lips_intersect():
    data = np.load(MESHES / "ict_mouth.npz")
    X, T = data["vertices"], data["triangles"]
    contact = SurfaceContact(X, T, scipy.sparse.identity(3 * len(X), format="csr"), kappa_pa=KAPPA)
    u = np.zeros(contact.num_dofs)
    assert contact.has_intersections(u)
    pairs = contact.intersecting_pairs(u)
    assert len(pairs) > 0
    # the crossing is between the lips: near the mouth (|x| < 2.5 cm, around y = -3.5 cm)
    ends = X[np.unique(contact.mesh.edges[pairs[:, 0]])]
    assert np.abs(ends[:, 0]).max() < 0.026 and np.all(np.abs(ends[:, 1] + 0.035) < 0.01)


def test_short_steps_skip_the_ccd_with_the_same_answer():
    """The proximity bound (``collision_free_fraction``): a step too short to close any pair
    to a tenth of its gap is free without the CCD, and where it could the CCD decides; both
    agree with ipctk's additive CCD of the same path."""
    import ipctk

    contact, n = free_sheets(gap=2 * DHAT)
    u = np.zeros(contact.num_dofs)
    V0 = contact.vertices(u)
    rng = np.random.default_rng(5)
    for scale in (1e-2 * DHAT, 0.3 * DHAT, 0.8 * DHAT, 3 * DHAT):
        du = np.zeros((2 * n, 3))
        du[n:] = scale * rng.uniform(-1, 1, (n, 3))
        du[n:, 2] -= scale                      # the upper sheet towards the lower one
        V1 = contact.vertices(u + du.ravel())
        reference = ipctk.compute_collision_free_stepsize(contact.mesh, V0, V1, narrow_phase_ccd=ipctk.AdditiveCCD())
        assert contact.collision_free_fraction(V0, V1) == reference
    assert contact.collision_free_fraction(V0, V0) == 1.0


def test_a_long_free_step_is_capped_at_the_trust_length():
    """A step along the sheets crosses nothing but moves every vertex 10 max_move_m: the
    step is cut to max_move_m of motion (a tenth), and a step below the cap is whole."""
    contact, n = free_sheets(gap=2 * DHAT)
    u = np.zeros(contact.num_dofs)
    assert contact.max_move_m == pytest.approx(2 * contact.mean_edge_m)
    du = np.zeros((2 * n, 3))
    du[n:, 0] = 10 * contact.max_move_m
    assert contact.collision_free_step(u, du.ravel()) == pytest.approx(0.1, rel=1e-12)
    du[n:, 0] = 0.5 * contact.max_move_m
    assert contact.collision_free_step(u, du.ravel()) == 1.0


def test_the_kept_broad_phase_finds_every_pair_a_fresh_one_finds():
    """The broad phase is run again only when a vertex has moved more than the margin (dhat)
    from where it last ran (``SurfaceContact._pairs_within``). The upper sheet, 1.5 dhat
    above the lower (no pair active), is pressed down by 0.3, 0.6, 0.9 dhat (the first broad
    phase's candidates serve), 1.2 dhat (past the margin: a new broad phase), then moved
    back up 0.25 dhat and sideways (the new one serves). At every state the active pairs,
    the energy and the gradient equal a fresh contact's to round-off. A broad phase inflated
    by dhat / 2 alone, as a fresh build's is, would miss the pairs at 0.6 and 0.9 dhat: no
    pair was closer than 1.5 dhat where it ran."""
    contact, n = free_sheets(gap=1.5 * DHAT)
    u = np.zeros(contact.num_dofs)
    assert contact.num_active(u) == 0
    runs = contact.broad_phase_runs
    upper = np.zeros((2 * n, 3))
    upper[n:] = 1.0
    states, expected_runs = [], []
    for k in (1, 2, 3, 4):
        states.append(u + (upper * [0.0, 0.0, -0.3 * k * DHAT]).ravel())
        expected_runs.append(runs + (k == 4))
    states.append(states[-1] + (upper * [0.05 * DHAT, 0.0, 0.25 * DHAT]).ravel())
    expected_runs.append(runs + 1)
    # the same pairs' terms summed in another order: a few hundred terms of relative
    # round-off 2.2e-16 each, far below this
    round_off = 1e-12
    active = []
    for v, want in zip(states, expected_runs):
        fresh, _ = free_sheets(gap=1.5 * DHAT)
        active.append(contact.num_active(v))
        assert active[-1] == fresh.num_active(v)
        assert contact.energy(v) == pytest.approx(fresh.energy(v), rel=round_off, abs=0.0)
        g, g_fresh = contact.gradient(v), fresh.gradient(v)
        assert np.abs(g - g_fresh).max() <= round_off * np.abs(g_fresh).max(initial=0.0)
        assert contact.broad_phase_runs == want
    assert active[0] == 0 and active[1] > 20 and active[2] > 20    # gaps 1.2, 0.9, 0.6 dhat


def test_the_pairs_a_motion_presses_together():
    """approaching_skin_vertices (the playback's release of pressed control sites): the two
    blocks 1 mm apart; the upper one moved down 0.5 mm comes within a 0.5 mm gap (its bottom
    and the lower block's top are found), 0.4 mm does not, 2 mm through the lower one does,
    and up or, from inside the gap, apart does not."""
    from contact_blocks import two_blocks

    model, contact, *_ = two_blocks()
    V0 = contact.vertices(np.zeros(model.num_dofs))
    n = contact.num_skin
    upper = V0[:n, 2] >= 0.006 - 1e-12

    def pressed(start, dz):
        V1 = start.copy()
        V1[:n][upper, 2] += dz
        return contact.approaching_skin_vertices(start, V1, 0.5e-3)

    found = pressed(V0, -0.5e-3)
    assert set(np.round(V0[found, 2], 6)) == {0.005, 0.006}
    assert len(pressed(V0, -0.4e-3)) == 0 and len(pressed(V0, 1e-3)) == 0
    assert len(pressed(V0, -2e-3)) >= len(found) // 2
    inside = V0.copy()
    inside[:n][upper, 2] -= 0.9e-3                       # 0.1 mm apart
    assert len(pressed(inside, 0.05e-3)) == 0 and len(pressed(inside, -0.05e-3)) > 0
