"""Self-verification of the independent scikit-fem Neo-Hookean reference.

These tests establish that ``fenics_face/bench/skfem_reference.py`` is itself correct
(closed-form solutions, Taylor remainder tests, linear-elastic limit, Newton
solve), so that comparing the FEniCSx implementation against it is meaningful.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla
from skfem import Basis, BilinearForm, ElementTetP1, ElementVector, asm
from skfem.helpers import ddot, eye, sym_grad, trace
from skfem.models.elasticity import linear_elasticity

from fenics_face.bench.skfem_reference import (
    NeoHookeanReference,
    d_minus_log1p,
    det3,
    gmsh_box_mesh,
    inv3,
    lame_from_young_poisson,
)

LX, LY, LZ = 0.1, 0.1, 0.02
E_YOUNG, NU = 60e3, 0.4
MU, LAM = lame_from_young_poisson(E_YOUNG, NU)


# ----------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def coarse_mesh():
    """~270-tet gmsh box, fast enough for Taylor tests."""
    return gmsh_box_mesh(LX, LY, LZ, 0.02)


@pytest.fixture(scope="module")
def solve_mesh():
    """~2k-tet gmsh box for the Newton solve tests."""
    return gmsh_box_mesh(LX, LY, LZ, 0.008)


def random_lame(num_tets: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-tet (mu, lam) in Pa, each between half and twice MU / LAM (seeded)."""
    rng = np.random.default_rng(seed)
    return MU * rng.uniform(0.5, 2.0, num_tets), LAM * rng.uniform(0.5, 2.0, num_tets)


@pytest.fixture(scope="module")
def hetero_model(coarse_mesh):
    """Model with heterogeneous per-tet Lamé parameters (seeded)."""
    points, tets = coarse_mesh
    return NeoHookeanReference(points, tets, *random_lame(len(tets), 1234))


def deformed_state(points: np.ndarray, amplitude: float = 1.0) -> np.ndarray:
    """A moderately deformed, smooth, non-homogeneous displacement (strains ~0.1 * amplitude)."""
    X, Y, Z = points.T
    u = np.stack([
        0.05 * X + 0.03 * Z + 0.004 * np.sin(2 * np.pi * Y / LY),
        -0.02 * Y + 0.04 * X + 0.003 * np.cos(2 * np.pi * X / LX) * Z / LZ,
        -0.08 * Z + 0.002 * np.sin(np.pi * X / LX) * np.sin(np.pi * Y / LY),
    ], axis=1)
    return amplitude * u.ravel()


def psi_closed_form(F: np.ndarray, mu: float, lam: float) -> float:
    """Textbook Neo-Hookean energy density for one moderate F (no cancellation issue at O(0.1) strain)."""
    J = np.linalg.det(F)
    I1 = np.trace(F.T @ F)
    return 0.5 * mu * (I1 - 3.0) - mu * np.log(J) + 0.5 * lam * np.log(J) ** 2


def piola_closed_form(F: np.ndarray, mu: float, lam: float) -> np.ndarray:
    """Textbook first Piola stress for one F."""
    FinvT = np.linalg.inv(F).T
    return mu * (F - FinvT) + lam * np.log(np.linalg.det(F)) * FinvT


def observed_orders(eps: np.ndarray, remainders: np.ndarray) -> np.ndarray:
    """Convergence orders log(r_k / r_{k+1}) / log(eps_k / eps_{k+1})."""
    return np.log(remainders[:-1] / remainders[1:]) / np.log(eps[:-1] / eps[1:])


def box_boundary_nodes(points: np.ndarray) -> np.ndarray:
    """Indices of nodes on the box surface."""
    tol = 1e-9
    on = np.zeros(len(points), dtype=bool)
    for axis, length in enumerate((LX, LY, LZ)):
        on |= (np.abs(points[:, axis]) < tol) | (np.abs(points[:, axis] - length) < tol)
    return np.flatnonzero(on)


def clamped_bottom(points: np.ndarray) -> np.ndarray:
    """All three dofs of the nodes at z = 0."""
    nodes = np.flatnonzero(np.abs(points[:, 2]) < 1e-9)
    return (3 * nodes[:, None] + np.arange(3)).ravel()


def top_center_node(points: np.ndarray) -> int:
    """Node on z = LZ closest to the centre of the top face."""
    top = np.flatnonzero(np.abs(points[:, 2] - LZ) < 1e-9)
    return int(top[np.argmin(np.linalg.norm(points[top, :2] - [LX / 2, LY / 2], axis=1))])


# ------------------------------------------------------------ basic helpers
def test_det_inv_helpers_match_numpy():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((50, 3, 3)) + 2 * np.eye(3)
    # double-precision agreement of two exact formulas for well-conditioned matrices
    assert np.allclose(det3(A), np.linalg.det(A), rtol=1e-12, atol=1e-13)
    assert np.allclose(inv3(A), np.linalg.inv(A), rtol=1e-10, atol=1e-12)


def test_d_minus_log1p_series_matches_direct():
    d = np.concatenate([np.geomspace(1e-12, 0.5, 200), -np.geomspace(1e-12, 0.5, 200)])
    # where the direct form is still accurate (|d| >= 1e-4: cancellation loses <= ~1e-12 rel),
    # the series and direct formula agree
    mask = np.abs(d) >= 1e-4
    assert np.allclose(d_minus_log1p(d[mask]), d[mask] - np.log1p(d[mask]), rtol=1e-10, atol=0)
    # for tiny d the result must equal the leading term d^2/2 (next term is O(d) relative)
    tiny = np.abs(d) < 1e-8
    assert np.allclose(d_minus_log1p(d[tiny]), 0.5 * d[tiny] ** 2, rtol=1e-7, atol=0)
    # continuity across the series/direct switch at |d| = 1e-2 (full double precision)
    for s in (1e-2, -1e-2):
        below, above = d_minus_log1p(np.array([s * (1 - 1e-12), s]))
        assert abs(below - above) <= 1e-10 * abs(above)


def test_mesh_is_contiguous_and_valid(coarse_mesh):
    points, tets = coarse_mesh
    assert points.shape[1] == 3 and tets.shape[1] == 4
    assert set(np.unique(tets)) == set(range(len(points)))  # contiguous, all nodes used
    model = NeoHookeanReference(points, tets, MU, LAM)
    # tet volumes sum to the box volume (gmsh meshes the box exactly)
    assert model.vol.sum() == pytest.approx(LX * LY * LZ, rel=1e-12)


# --------------------------------------------------------- closed-form tests
def test_zero_energy_and_force_at_rest(hetero_model):
    u0 = np.zeros(hetero_model.n_dofs)
    assert hetero_model.energy(u0) == 0.0  # every term is exactly zero for H = 0
    assert np.all(hetero_model.internal_force(u0) == 0.0)


@pytest.mark.parametrize("F", [
    np.diag([1.1, 0.9, 1.25]),
    np.array([[1.05, 0.2, 0.0], [0.0, 0.97, 0.1], [0.05, 0.0, 1.1]]),  # general sheared F
])
def test_homogeneous_deformation_closed_form(solve_mesh, F):
    points, tets = solve_mesh  # fine enough to have interior nodes
    model = NeoHookeanReference(points, tets, MU, LAM)
    u = (points @ (F - np.eye(3)).T).ravel()  # u = (F - I) X
    volume = LX * LY * LZ

    # P1 reproduces linear fields exactly: every element sees the same F
    assert np.allclose(model.displacement_gradient(u), F - np.eye(3), rtol=0, atol=1e-13)
    # Pi = V Psi(F); summing ~2k element energies costs ~1e-14 rel
    assert model.energy(u) == pytest.approx(volume * psi_closed_form(F, MU, LAM), rel=1e-12)

    f = model.internal_force(u).reshape(-1, 3)
    P = piola_closed_form(F, MU, LAM)
    # exact discrete identity: sum_a f_a (x) X_a = sum_e vol_e P (sum_a grad phi_a (x) X_a) = V P
    assert np.allclose(f.T @ points, volume * P, rtol=0, atol=1e-11 * np.abs(volume * P).max())
    # constant stress is divergence-free: interior nodal forces vanish to round-off
    interior = np.setdiff1d(np.arange(len(points)), box_boundary_nodes(points))
    assert interior.size > 0
    assert np.abs(f[interior]).max() <= 1e-11 * np.abs(f).max()


def test_tet_orientation_and_node_numbering_invariance(coarse_mesh):
    points, tets = coarse_mesh
    mu, lam = random_lame(len(tets), 7)
    rng = np.random.default_rng(8)
    u = deformed_state(points)
    base = NeoHookeanReference(points, tets, mu, lam)

    # flip orientation of every other tet (swap local nodes 0 and 1)
    flipped = tets.copy()
    flipped[::2, [0, 1]] = flipped[::2, [1, 0]]
    other = NeoHookeanReference(points, flipped, mu, lam)
    # same element quantities up to summation-order round-off
    assert other.energy(u) == pytest.approx(base.energy(u), rel=1e-13)
    force = base.internal_force(u)
    assert np.allclose(other.internal_force(u), force, rtol=0, atol=1e-12 * np.abs(force).max())
    assert abs(other.tangent(u) - base.tangent(u)).max() <= 1e-12 * abs(base.tangent(u)).max()

    # renumber nodes: node i of the original is node perm_inv[i] of the permuted mesh
    perm = rng.permutation(len(points))  # new node k is old node perm[k]
    perm_inv = np.argsort(perm)
    renum = NeoHookeanReference(points[perm], perm_inv[tets], mu, lam)
    u_new = u.reshape(-1, 3)[perm].ravel()
    dof_map = (3 * perm[:, None] + np.arange(3)).ravel()  # new dof -> old dof
    assert renum.energy(u_new) == pytest.approx(base.energy(u), rel=1e-13)
    assert np.allclose(renum.internal_force(u_new), base.internal_force(u)[dof_map], rtol=0,
                       atol=1e-12 * np.abs(base.internal_force(u)).max())
    K_old = base.tangent(u)[dof_map][:, dof_map]
    assert abs(renum.tangent(u_new) - K_old).max() <= 1e-12 * abs(K_old).max()


def test_inverted_deformation_is_rejected(coarse_mesh):
    points, tets = coarse_mesh
    model = NeoHookeanReference(points, tets, MU, LAM)
    u = (-2.0 * points).ravel()  # F = -I, J = -1
    with pytest.raises(ValueError, match="J <= 0"):
        model.energy(u)


# ------------------------------------------------------------ Taylor tests
EPS = np.array([1e-2, 3e-3, 1e-3, 3e-4, 1e-4])


def test_taylor_internal_force_vs_energy(hetero_model):
    model = hetero_model
    rng = np.random.default_rng(11)
    u = deformed_state(model.points)
    v = 2e-3 * rng.standard_normal(model.n_dofs)  # |grad v| ~ 0.1 on this mesh
    E0, g = model.energy(u), model.internal_force(u)
    rem = np.array([abs(model.energy(u + e * v) - E0 - e * g @ v) for e in EPS])
    # second-order remainder => energy gradient consistent with energy
    assert observed_orders(EPS, rem).min() >= 1.9
    # and the first-order term dominates (the test is not vacuous)
    assert abs(EPS[-1] * g @ v) > 10 * rem[-1]


def test_taylor_tangent_vs_internal_force(hetero_model):
    model = hetero_model
    rng = np.random.default_rng(12)
    u = deformed_state(model.points)
    v = 2e-3 * rng.standard_normal(model.n_dofs)
    f0, K = model.internal_force(u), model.tangent(u)
    Kv = K @ v
    rem = np.array([np.linalg.norm(model.internal_force(u + e * v) - f0 - e * Kv) for e in EPS])
    assert observed_orders(EPS, rem).min() >= 1.9
    assert EPS[-1] * np.linalg.norm(Kv) > 10 * rem[-1]
    # tangent of a hyperelastic energy is symmetric (to round-off)
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()


def test_material_sensitivities_vs_internal_force(hetero_model):
    """R is *linear* in (mu, lam), so the Taylor remainder is at round-off for every eps.

    An order-2 test would be vacuous here; instead the remainder must be
    at round-off relative to the first-order term for all eps.
    """
    model = hetero_model
    rng = np.random.default_rng(13)
    u = deformed_state(model.points)
    d_mu = model.mu * rng.standard_normal(model.n_tets)
    d_lam = model.lam * rng.standard_normal(model.n_tets)
    S_mu, S_lam = model.material_sensitivities(u)
    assert S_mu.shape == (model.n_dofs, model.n_tets) and S_lam.shape == (model.n_dofs, model.n_tets)
    f0 = model.internal_force(u)
    lin = S_mu @ d_mu + S_lam @ d_lam
    for e in EPS:
        perturbed = NeoHookeanReference(model.points, model.tets, model.mu + e * d_mu, model.lam + e * d_lam)
        rem = np.linalg.norm(perturbed.internal_force(u) - f0 - e * lin)
        # subtraction of O(|f0|) quantities: round-off ~1e-15 |f0|
        assert rem <= 1e-12 * np.linalg.norm(f0) + 1e-10 * e * np.linalg.norm(lin)
    # Euler identity for a degree-1 homogeneous function of (mu, lam)
    assert np.allclose(S_mu @ model.mu + S_lam @ model.lam, f0, rtol=0, atol=1e-12 * np.abs(f0).max())


def test_material_sensitivities_match_energy_derivative(hetero_model):
    """d/du of dPi/dmu_e = vol_e A_e / 2 equals column e of dR/dmu (mixed second derivative check)."""
    model = hetero_model
    rng = np.random.default_rng(14)
    u = deformed_state(model.points)
    v = 2e-3 * rng.standard_normal(model.n_dofs)
    S_mu, S_lam = model.material_sensitivities(u)

    def dpi_dmat(w):
        kin = model._kinematics(w)
        A, B = model._psi_parts(kin)
        return 0.5 * model.vol * A, 0.5 * model.vol * B

    a0, b0 = dpi_dmat(u)
    rem_mu, rem_lam = [], []
    for e in EPS:
        a1, b1 = dpi_dmat(u + e * v)
        rem_mu.append(np.linalg.norm(a1 - a0 - e * (S_mu.T @ v)))
        rem_lam.append(np.linalg.norm(b1 - b0 - e * (S_lam.T @ v)))
    assert observed_orders(EPS, np.array(rem_mu)).min() >= 1.9
    assert observed_orders(EPS, np.array(rem_lam)).min() >= 1.9


# ------------------------------------------------------- linear-elastic limit
def skfem_linear_elasticity(model: NeoHookeanReference) -> "np.ndarray":
    """Small-strain stiffness assembled by skfem's own form machinery (per-tet Lamé)."""
    basis = Basis(model.mesh, ElementVector(ElementTetP1()), intorder=1)

    @BilinearForm
    def lin_elast(u, v, w):
        eps_u, eps_v = sym_grad(u), sym_grad(v)
        sigma = 2.0 * w["mu"] * eps_u + w["lam"] * eye(trace(eps_u), 3)
        return ddot(sigma, eps_v)

    nqp = basis.X.shape[-1]
    mu_q = np.repeat(model.mu[:, None], nqp, axis=1)
    lam_q = np.repeat(model.lam[:, None], nqp, axis=1)
    return asm(lin_elast, basis, mu=mu_q, lam=lam_q)


def test_tangent_at_rest_equals_linear_elasticity(hetero_model, coarse_mesh):
    K0 = hetero_model.tangent(np.zeros(hetero_model.n_dofs))
    K_lin = skfem_linear_elasticity(hetero_model)  # skfem ElementVector dofs are node-major too
    # same bilinear form, different assembly path: agreement to round-off
    assert abs(K0 - K_lin).max() <= 1e-10 * abs(K_lin).max()

    # also against skfem's built-in model for uniform parameters
    points, tets = coarse_mesh
    uniform = NeoHookeanReference(points, tets, MU, LAM)
    basis = Basis(uniform.mesh, ElementVector(ElementTetP1()))
    K_model = asm(linear_elasticity(Lambda=LAM, Mu=MU), basis)
    K0u = uniform.tangent(np.zeros(uniform.n_dofs))
    assert abs(K0u - K_model).max() <= 1e-10 * abs(K_model).max()


def small_strain_field(points: np.ndarray, strain: float) -> np.ndarray:
    """Smooth displacement with strains of order ``strain``."""
    rng = np.random.default_rng(21)
    L = rng.standard_normal((3, 3))
    return (strain * (points @ L.T + 0.003 * np.sin(points / 0.03))).ravel()


@pytest.mark.parametrize("strain, rtol", [
    (1e-6, 1e-5),  # brief's level: deviation is the O(strain) ~1e-6 nonlinear correction
    (1e-9, 1e-6),  # far below: only the cancellation-free formulas can reach this
])
def test_small_strain_matches_linear_elasticity(hetero_model, strain, rtol):
    model = hetero_model
    K0 = model.tangent(np.zeros(model.n_dofs))
    u = small_strain_field(model.points, strain)
    E_lin = 0.5 * u @ (K0 @ u)
    f_lin = K0 @ u
    assert model.energy(u) == pytest.approx(E_lin, rel=rtol)
    assert np.linalg.norm(model.internal_force(u) - f_lin) <= rtol * np.linalg.norm(f_lin)


def test_naive_energy_formula_would_fail_at_tiny_strain(hetero_model):
    """Documents why the cancellation-free energy is needed.

    Observed with the naive mu/2 (tr(F^T F) - 3 - 2 log det F) + lam/2 (log det F)^2
    on this mesh/field: relative error vs the linear energy ~4e-7 at strain 1e-6
    (luckily small; expected ~eps_mach / strain^2 ~ 1e-4), ~3e-2 at strain 1e-8,
    and O(1) or worse at 1e-9 -- whereas the reference stays at the O(strain)
    physical deviation (1.7e-6 at 1e-6, 1.2e-8 at 1e-8).
    """
    model = hetero_model
    u = small_strain_field(model.points, 1e-9)
    K0 = model.tangent(np.zeros(model.n_dofs))
    E_lin = 0.5 * u @ (K0 @ u)
    F = model.displacement_gradient(u) + np.eye(3)
    J = np.linalg.det(F)
    I1 = np.einsum("eij,eij->e", F, F)
    naive = np.dot(model.vol, 0.5 * model.mu * (I1 - 3 - 2 * np.log(J)) + 0.5 * model.lam * np.log(J) ** 2)
    naive_error = abs(naive - E_lin) / E_lin
    reference_error = abs(model.energy(u) - E_lin) / E_lin
    assert naive_error > 1e-2  # round-off eps_mach / strain^2 ~ 1e2 dominates
    assert reference_error < 1e-6


# --------------------------------------------------------------- Newton solve
def test_solve_clamped_box_point_load(solve_mesh):
    points, tets = solve_mesh
    model = NeoHookeanReference(points, tets, MU, LAM)
    fixed = clamped_bottom(points)
    node = top_center_node(points)
    forces = np.zeros(model.n_dofs)
    forces[3 * node + 2] = -1.0  # 1 N downward point load
    forces[3 * node + 0] = 0.5   # plus a lateral component (non-symmetric state)
    u, iterations, history = model.solve(fixed, np.zeros(fixed.size), forces, rtol=1e-10)

    assert np.all(np.isfinite(u))
    assert np.all(u[fixed] == 0.0)
    assert 1 <= iterations <= 15 and len(history) == iterations + 1
    # large-deformation regime actually reached (strains ~O(0.1) near the load)
    assert np.abs(u).max() > 1e-3
    # independent residual evaluation: free residual at the convergence target
    R = model.internal_force(u) - forces
    free = np.setdiff1d(np.arange(model.n_dofs), fixed)
    assert np.linalg.norm(R[free]) <= 1e-10 * np.linalg.norm(forces) * (1 + 1e-6)
    assert history[-1] == pytest.approx(np.linalg.norm(R[free]), rel=1e-12)
    # global equilibrium: reactions on the clamped face balance the applied load
    reactions = R[fixed].reshape(-1, 3).sum(axis=0)
    assert np.allclose(reactions, -forces.reshape(-1, 3).sum(axis=0), rtol=0, atol=1e-9)
    # quadratic convergence in the final steps
    assert history[-1] <= 1e-4 * history[-2] or history[-1] <= 1e-14 * history[0]


def test_solve_tiny_load_matches_linear_solution(solve_mesh):
    points, tets = solve_mesh
    model = NeoHookeanReference(points, tets, MU, LAM)
    fixed = clamped_bottom(points)
    free = np.setdiff1d(np.arange(model.n_dofs), fixed)
    forces = np.zeros(model.n_dofs)
    forces[3 * top_center_node(points) + 2] = -1e-6  # 1 uN: strains ~1e-7
    u, _, _ = model.solve(fixed, np.zeros(fixed.size), forces, rtol=1e-12)
    K0 = model.tangent(np.zeros(model.n_dofs)).tocsr()
    u_lin = np.zeros(model.n_dofs)
    u_lin[free] = spla.spsolve(K0[free][:, free].tocsc(), forces[free])
    # nonlinear correction is O(strain) ~1e-6 relative
    assert np.linalg.norm(u - u_lin) <= 1e-5 * np.linalg.norm(u_lin)


def test_solve_nonzero_dirichlet_reproduces_homogeneous_stretch(coarse_mesh):
    points, tets = coarse_mesh
    rng = np.random.default_rng(5)
    model = NeoHookeanReference(points, tets, MU * rng.uniform(0.5, 2, len(tets)), LAM)
    F = np.array([[1.15, 0.05, 0.0], [0.0, 0.95, 0.1], [0.02, 0.0, 0.9]])
    u_exact = (points @ (F - np.eye(3)).T).ravel()
    bnodes = box_boundary_nodes(points)
    fixed = (3 * bnodes[:, None] + np.arange(3)).ravel()
    u, iterations, _ = model.solve(fixed, u_exact[fixed], np.zeros(model.n_dofs))
    # heterogeneous mu: the solution is not homogeneous, but Dirichlet values must be
    # attained exactly and the free residual must vanish
    assert np.allclose(u[fixed], u_exact[fixed], rtol=0, atol=1e-15)
    R = model.internal_force(u)
    free = np.setdiff1d(np.arange(model.n_dofs), fixed)
    assert np.linalg.norm(R[free]) <= 1e-10 * np.linalg.norm(R[fixed])
    # homogeneous material: the exact homogeneous solution is recovered
    uniform = NeoHookeanReference(points, tets, MU, LAM)
    u2, _, _ = uniform.solve(fixed, u_exact[fixed], np.zeros(uniform.n_dofs))
    # conditioning ~1e4 times eps on O(1e-2) displacements
    assert np.abs(u2 - u_exact).max() <= 1e-12


def test_solve_failure_raises(solve_mesh):
    points, tets = solve_mesh
    model = NeoHookeanReference(points, tets, MU, LAM)
    fixed = clamped_bottom(points)
    forces = np.zeros(model.n_dofs)
    forces[3 * top_center_node(points) + 2] = -1.0
    with pytest.raises(RuntimeError, match="did not converge"):
        model.solve(fixed, np.zeros(fixed.size), forces, max_iterations=1)
