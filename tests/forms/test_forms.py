r"""Form-level tests of the Neo-Hookean energy (fenics_face.forms) and of FleshModel / Newton.

What is checked, and against what:

* closed forms computed in NumPy (and mpmath where double precision is not enough) of
  Psi = mu/2 (I1 - 3) - mu log J + lam/2 (log J)^2 and of its inversion extension;
* Taylor-remainder orders for every ``ufl.derivative`` the model compiles (residual,
  tangent, material sensitivities);
* the paper's eq. 2 identities, on a UFL transcription of the paper's Psi(I1, I3) and,
  by finite differences in the invariants, on the project's cancellation-free energy;
* linear elasticity at rest and at tiny strain, the P1 patch test through the Newton
  solver, and the solver's failure modes.

Tolerances are expressed in units of the double-precision epsilon ``EPS`` or derived from
the physics (a nonlinear correction of relative size ~strain); each has a one-line reason.
"""
from __future__ import annotations

import math

import dolfinx.fem
import dolfinx.fem.petsc
import dolfinx.mesh
import mpmath  # the 50-digit references (Debian's python3-mpmath, installed by setup.sh)
import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg
import ufl
from mpi4py import MPI
from petsc4py import PETSc

from fenics_face.errors import InputError, MaxIterationsReached, SolverError
from fenics_face.fem import compat
from fenics_face.fem.model import FleshModel, Material
from fenics_face.forms import (
    J_MIN,
    SERIES_RADIUS,
    energy_density,
    lame_from_youngs,
    log_jacobian,
    volume_change,
)
from fenics_face.solvers.quasi_static import QuasiStaticSolver

EPS = np.finfo(np.float64).eps
MU, LAM = lame_from_youngs(6.0e4, 0.4)  # typical flesh: E = 60 kPa, nu = 0.4


# =============================================================================== references


def psi_numpy(F, mu, lam):
    """The paper's eq. 2 in plain NumPy (fine wherever strains are not tiny)."""
    F = np.asarray(F, dtype=np.float64)
    J = np.linalg.det(F)
    I1 = np.trace(F.T @ F)
    return 0.5 * mu * (I1 - 3.0) - mu * np.log(J) + 0.5 * lam * np.log(J) ** 2


def log_extended(J):
    """log J with the documented quadratic extension below J_MIN (NumPy reference)."""
    if J >= J_MIN:
        return math.log(J)
    s = J - J_MIN
    return math.log(J_MIN) + s / J_MIN - s**2 / (2.0 * J_MIN**2)


def psi_extended_numpy(F, mu, lam):
    """Eq. 2 with log J replaced by its C^2 extension below J_MIN."""
    F = np.asarray(F, dtype=np.float64)
    lj = log_extended(float(np.linalg.det(F)))
    return 0.5 * mu * (np.trace(F.T @ F) - 3.0) - mu * lj + 0.5 * lam * lj**2


def psi_mpmath(H, mu, lam, dps=50):
    """Eq. 2 at F = I + H in 50-digit arithmetic: the exact reference at tiny strains."""
    with mpmath.workdps(dps):
        F = mpmath.eye(3) + mpmath.matrix(np.asarray(H, dtype=np.float64).tolist())
        J = mpmath.det(F)
        I1 = sum(F[i, j] ** 2 for i in range(3) for j in range(3))
        lj = mpmath.log(J)
        return mpmath.mpf(mu) / 2 * (I1 - 3) - mu * lj + mpmath.mpf(lam) / 2 * lj**2


def tet_geometry(points, tets):
    """Per-tet volumes (T,) and P1 basis gradients (T, 4, 3) in the reference frame X."""
    X = points[tets]  # (T, 4, 3)
    D = np.transpose(X[:, 1:] - X[:, :1], (0, 2, 1))  # columns X_a - X_0
    vol = np.abs(np.linalg.det(D)) / 6.0
    Dinv = np.linalg.inv(D)  # rows: grad phi_1..3
    grads = np.concatenate([-Dinv.sum(axis=1, keepdims=True), Dinv], axis=1)
    return vol, grads


def tet_displacement_gradients(points, tets, u_nodal):
    """H_e = sum_a u_a (x) grad phi_a, per tet (T, 3, 3) (kept apart from I: tiny strains)."""
    _, grads = tet_geometry(points, tets)
    return np.einsum("tai,taj->tij", u_nodal[tets], grads)


def tet_deformation_gradients(points, tets, u_nodal):
    """F_e = I + H_e, per tet (T, 3, 3)."""
    return np.eye(3) + tet_displacement_gradients(points, tets, u_nodal)


# ================================================================================= helpers


def taylor_verdict(eps, remainders, noise, *, min_order=1.8, min_resolved=4):
    """Judge a Taylor-remainder sequence at eps = 2^-k.

    A remainder is "resolved" when it is above 100 x its round-off level ``noise`` (below
    that its value is noise, not truncation error). Between consecutive resolved points the
    observed order log2(r_k / r_{k+1}) must be >= min_order, and at least ``min_resolved``
    points must be resolved (so that the check is not vacuous). Returns (ok, orders, resolved).
    """
    eps = np.asarray(eps, dtype=float)
    r = np.asarray(remainders, dtype=float)
    noise = np.broadcast_to(np.asarray(noise, dtype=float), r.shape)
    resolved = r > 100.0 * noise
    orders = np.log(r[:-1] / r[1:]) / np.log(eps[:-1] / eps[1:])
    pair = resolved[:-1] & resolved[1:]
    ok = bool(resolved.sum() >= min_resolved and np.all(orders[pair] >= min_order))
    return ok, orders, resolved


def boundary_nodes(points):
    lo, hi = points.min(axis=0), points.max(axis=0)
    tol = 1e-9 * float(np.max(hi - lo))
    return np.flatnonzero(np.any((np.abs(points - lo) < tol) | (np.abs(points - hi) < tol), axis=1))


def affine_nodal(points, F):
    """u = (F - I) X at every node (N, 3)."""
    return points @ (np.asarray(F) - np.eye(3)).T


def smooth_displacement(points, strain, rng):
    """A smooth, non-affine displacement with strains of about ``strain``."""
    L = float(np.max(points.max(axis=0) - points.min(axis=0)))
    A = rng.standard_normal((3, 3))
    A *= strain / np.linalg.norm(A, 2)
    k = 2.0 * np.pi / L
    wiggle = np.stack([np.sin(k * points[:, 1]) * np.cos(k * points[:, 2]),
                       np.sin(k * points[:, 2] + 0.3) * np.cos(k * points[:, 0]),
                       np.sin(k * points[:, 0] + 0.7) * np.cos(k * points[:, 1])], axis=1)
    return points @ A.T + 0.5 * strain / k * wiggle


def heterogeneous_material(num_tets, seed=7):
    """Per-tet Lamé parameters spread over a factor ~3 around the flesh values."""
    rng = np.random.default_rng(seed)
    return Material(MU * rng.uniform(0.5, 1.5, num_tets), LAM * rng.uniform(0.5, 1.5, num_tets))


# ================================================================================ fixtures


@pytest.fixture(scope="module")
def mesh_arrays(box_mesh):
    """The shared box, renumbered at random: nodes, tets, and vertices inside each tet.

    create_box hands out arrays already in DOLFINx's order, on which a numbering bug in
    FleshModel (input node / input tet <-> dof) would be invisible; shuffled, it is not.
    """
    points, tets = np.array(box_mesh[0]), np.array(box_mesh[1])
    rng = np.random.default_rng(1234)
    node_perm = rng.permutation(len(points))  # old node i -> new node node_perm[i]
    new_points = np.empty_like(points)
    new_points[node_perm] = points
    new_tets = node_perm[tets][rng.permutation(len(tets))]
    new_tets = np.array([t[rng.permutation(4)] for t in new_tets])
    return new_points, new_tets


@pytest.fixture(scope="module")
def model(mesh_arrays):
    """One FleshModel for the module (the JIT compiles once); tests set their own state."""
    points, tets = mesh_arrays
    return FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4))


@pytest.fixture
def uniform_model(model):
    model.set_material(Material.uniform(model.num_tets, 6.0e4, 0.4))
    model.set_displacement(np.zeros(model.num_dofs))
    return model


@pytest.fixture
def hetero_model(model):
    model.set_material(heterogeneous_material(model.num_tets))
    model.set_displacement(np.zeros(model.num_dofs))
    return model


@pytest.fixture(scope="module")
def rest_tangent(model):
    """Tangent at rest (uniform material) as CSR, assembled once."""
    model.set_material(Material.uniform(model.num_tets, 6.0e4, 0.4))
    model.set_displacement(np.zeros(model.num_dofs))
    return model.tangent_scipy()


class PointEnergy:
    """The project's UFL energy density (and friends) at a homogeneous H = grad u.

    u = H X with H a dolfinx Constant, so ``ufl.grad(u)`` is exactly H and nothing is
    discretized; all quantities are compiled into one dolfinx Expression, evaluated at one
    point. mu, lam are ``ufl.variable`` so that their derivatives can be taken with ufl.diff.
    """

    NAMES = ("psi", "psi_naive", "psi_paper", "d2_I1_mu", "d2_I3_mu", "d2_I3_lam", "d2_I1_lam",
             "dpsi_dmu", "dpsi_dlam", "log_j", "d")

    def __init__(self):
        mesh = dolfinx.mesh.create_unit_cube(MPI.COMM_SELF, 1, 1, 1, dolfinx.mesh.CellType.tetrahedron)
        self.H = dolfinx.fem.Constant(mesh, np.zeros((3, 3)))
        self.mu = dolfinx.fem.Constant(mesh, PETSc.ScalarType(MU))
        self.lam = dolfinx.fem.Constant(mesh, PETSc.ScalarType(LAM))
        mu_v, lam_v = ufl.variable(self.mu), ufl.variable(self.lam)
        u = ufl.dot(self.H, ufl.SpatialCoordinate(mesh))
        psi = energy_density(u, mu_v, lam_v)
        # The naive transcription of eq. 2 (what the project's form must improve on).
        F = ufl.Identity(3) + self.H
        J = ufl.det(F)
        psi_naive = mu_v / 2 * (ufl.tr(F.T * F) - 3) - mu_v * ufl.ln(J) + lam_v / 2 * ufl.ln(J) ** 2
        # The paper's Psi as a function of the invariants I1 = tr C, I3 = det C.
        C = F.T * F
        I1, I3 = ufl.variable(ufl.tr(C)), ufl.variable(ufl.det(C))
        log_sqrt_I3 = ufl.ln(ufl.sqrt(I3))
        psi_paper = mu_v / 2 * (I1 - 3) - mu_v * log_sqrt_I3 + lam_v / 2 * log_sqrt_I3**2
        quantities = {
            "psi": psi,
            "psi_naive": psi_naive,
            "psi_paper": psi_paper,
            "d2_I1_mu": ufl.diff(ufl.diff(psi_paper, I1), mu_v),
            "d2_I3_mu": ufl.diff(ufl.diff(psi_paper, I3), mu_v),
            "d2_I3_lam": ufl.diff(ufl.diff(psi_paper, I3), lam_v),
            "d2_I1_lam": ufl.diff(ufl.diff(psi_paper, I1), lam_v),
            "dpsi_dmu": ufl.diff(psi, mu_v),
            "dpsi_dlam": ufl.diff(psi, lam_v),
            "log_j": log_jacobian(ufl.grad(u)),
            "d": volume_change(ufl.grad(u)),
        }
        assert tuple(quantities) == self.NAMES
        self.expr = dolfinx.fem.Expression(ufl.as_vector(list(quantities.values())),
                                           np.array([[0.25, 0.25, 0.25]]))
        self.cells = np.array([0], dtype=np.int32)

    def __call__(self, H, mu=MU, lam=LAM) -> dict:
        self.H.value[:] = np.asarray(H, dtype=np.float64)
        self.mu.value = mu
        self.lam.value = lam
        vals = np.asarray(self.expr.eval(self.cells)).reshape(-1)
        return dict(zip(self.NAMES, vals))


@pytest.fixture(scope="module")
def point():
    return PointEnergy()


# ===================================================================== 1. rest: zero exactly


def test_rest_state_has_zero_energy_and_residual(hetero_model):
    m = hetero_model
    m.set_displacement(np.zeros(m.num_dofs))
    L = 0.02
    # At H = 0 every term of the cancellation-free form is exactly 0 (no O(1) term appears),
    # so allow only ~eps times the natural scales mu*V (energy) and mu*L^2 (force).
    assert abs(m.energy()) <= EPS * MU * L**3
    r = m.internal_force()
    assert np.all(np.isfinite(r))
    assert np.max(np.abs(r)) <= EPS * MU * L**2


# ================================================== 2. closed-form energy, homogeneous F


HOMOGENEOUS_F = {
    "stretch": np.diag([1.2, 0.9, 1.05]),
    "compression": np.diag([0.8, 0.7, 0.75]),
    "simple_shear": np.array([[1.0, 0.3, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
    "general": np.eye(3) + 0.3 * np.random.default_rng(3).standard_normal((3, 3)),
    "near_J_MIN": np.diag([0.6, 0.6, 0.6]),  # J = 0.216, just above J_MIN
}


@pytest.mark.parametrize("name", list(HOMOGENEOUS_F))
def test_energy_closed_form_homogeneous(uniform_model, mesh_arrays, name):
    F = HOMOGENEOUS_F[name]
    assert np.linalg.det(F) > J_MIN
    m = uniform_model
    points, tets = mesh_arrays
    m.set_displacement(m.to_dofs(affine_nodal(points, F)))
    vol = tet_geometry(points, tets)[0].sum()
    expected = vol * psi_numpy(F, MU, LAM)
    # ~30 flops per tet, a 192-term sum of positive terms, grad u from nodal differences:
    # a few hundred eps at most; 1e-12 = 4500 eps still catches any wrong term or coefficient.
    assert m.energy() == pytest.approx(expected, rel=1e-12)


def test_energy_closed_form_per_tet_heterogeneous(hetero_model, mesh_arrays):
    """Random non-affine u and per-tet mu, lam: Pi = sum_e V_e Psi(F_e; mu_e, lam_e).

    Each tet has its own F_e and its own material, so this also checks that FleshModel maps
    input nodes and input tets to DOLFINx dofs correctly.
    """
    m = hetero_model
    points, tets = mesh_arrays
    rng = np.random.default_rng(11)
    u = 0.001 * rng.standard_normal(points.shape)  # 1 mm on 2.5-5 mm edges: strains ~ 0.3
    Fe = tet_deformation_gradients(points, tets, u)
    assert np.min(np.linalg.det(Fe)) > 0.0
    vol = tet_geometry(points, tets)[0]
    expected = sum(v * psi_extended_numpy(F, mu, lam) for v, F, mu, lam in zip(vol, Fe, m.material.mu, m.material.lam))
    m.set_displacement(m.to_dofs(u))
    assert m.energy() == pytest.approx(expected, rel=1e-12)  # same reasoning as above


# ========================================================== 3. Taylor-remainder tests


KS = np.arange(2, 22)
EPSILONS = 2.0 ** -KS.astype(float)


@pytest.fixture(params=["smooth", "inverted"])
def deformed_state(request, hetero_model, mesh_arrays):
    """Heterogeneous material, a deformed state and a random direction v.

    "smooth": smooth displacement with strains ~8 %. "inverted": random nodal noise that
    inverts 3 tets and puts 7 below J_MIN, so the extension branch is differentiated too.
    """
    m = hetero_model
    points, tets = mesh_arrays
    if request.param == "smooth":
        rng = np.random.default_rng(2024)
        u_nodal = smooth_displacement(points, 0.08, rng)
    else:
        rng = np.random.default_rng(99)
        u_nodal = 0.0012 * rng.standard_normal(points.shape)
        J = np.linalg.det(tet_deformation_gradients(points, tets, u_nodal))
        assert np.sum(J < 0) >= 1 and np.sum(J < J_MIN) >= 3
    u = m.to_dofs(u_nodal)
    v = m.to_dofs(0.0005 * rng.standard_normal(points.shape))  # 0.5 mm: strains ~0.1 at eps = 1/4
    m.set_displacement(u)
    return m, u, v


def test_taylor_residual_is_gradient_of_energy(deformed_state):
    m, u, v = deformed_state
    m.set_displacement(u)
    E0, R0 = m.energy(), m.internal_force()
    slope = float(R0 @ v)
    energies = []
    for e in EPSILONS:
        m.set_displacement(u + e * v)
        energies.append(m.energy())
    energies = np.array(energies)
    # Round-off of an energy evaluation: a few eps of the energy itself (sum of positive terms).
    noise = 16 * EPS * (abs(E0) + np.abs(energies))
    rem = np.abs(energies - E0 - EPSILONS * slope)
    ok, orders, resolved = taylor_verdict(EPSILONS, rem, noise)
    assert ok, f"orders {orders}, resolved {resolved}"
    # The test can fail: a 0.1 % wrong gradient gives order 1.
    wrong = np.abs(energies - E0 - EPSILONS * 1.001 * slope)
    assert not taylor_verdict(EPSILONS, wrong, noise)[0]


def test_taylor_tangent_is_derivative_of_residual(deformed_state):
    m, u, v = deformed_state
    m.set_displacement(u)
    R0, K = m.internal_force(), m.tangent_scipy()
    Kv = K @ v
    element_scale = np.linalg.norm(abs(K) @ np.abs(u))  # force magnitude before cancellation
    Rs = []
    for e in EPSILONS:
        m.set_displacement(u + e * v)
        Rs.append(m.internal_force())
    # Round-off of assembled forces: a few eps of the element-level force magnitude, bounded
    # by |K| |u| (the residual itself may be small through cancellation between elements).
    noise = [16 * EPS * (np.linalg.norm(R0) + np.linalg.norm(R) + element_scale) for R in Rs]

    def remainders(Kv_):
        return [np.linalg.norm(R - R0 - e * Kv_) for e, R in zip(EPSILONS, Rs)]

    ok, orders, resolved = taylor_verdict(EPSILONS, remainders(Kv), noise)
    assert ok, f"orders {orders}, resolved {resolved}"
    # The test can fail: a tangent 0.1 % off gives order 1 (a transpose would be invisible,
    # K is symmetric; that is checked separately).
    assert not taylor_verdict(EPSILONS, remainders(1.001 * Kv), noise)[0]


def test_tangent_is_symmetric(deformed_state):
    m, u, _ = deformed_state
    m.set_displacement(u)
    K = m.tangent_scipy()
    # A Hessian: symmetric up to the round-off of its entries (a few eps of |K|).
    assert scipy.sparse.linalg.norm(K - K.T) <= 64 * EPS * scipy.sparse.linalg.norm(K)


@pytest.mark.parametrize("which", ["mu", "lam"])
def test_taylor_material_sensitivities(deformed_state, which):
    m, u, _ = deformed_state
    base = m.material
    m.set_displacement(u)
    R0 = m.internal_force()
    S = m.material_sensitivities()[0 if which == "mu" else 1]
    assert S.shape == (m.num_dofs, m.num_tets)
    rng = np.random.default_rng(5)
    p0 = base.mu if which == "mu" else base.lam
    dp = p0 * rng.uniform(-0.5, 0.5, m.num_tets)  # a relative perturbation per tet
    Sdp = S @ dp
    Rs = []
    try:
        for e in EPSILONS:
            p = p0 + e * dp
            m.set_material(Material(p, base.lam) if which == "mu" else Material(base.mu, p))
            Rs.append(m.internal_force())
    finally:
        m.set_material(base)
    # R is linear in mu and lam: the remainder is pure round-off of the two assemblies and of
    # S dp, a few eps of the forces involved (64 eps: up to ~24 tets meet at a node).
    noise = np.array([64 * EPS * (np.linalg.norm(R0) + np.linalg.norm(R) + e * np.linalg.norm(Sdp))
                      for e, R in zip(EPSILONS, Rs)])

    def remainders(Sdp_):
        return np.array([np.linalg.norm(R - R0 - e * Sdp_) for e, R in zip(EPSILONS, Rs)])

    rem = remainders(Sdp)
    # The Taylor test is exact for a linear parameter: either the remainder is at round-off
    # everywhere, or (if round-off were larger than estimated) it still shows order >= 1.9.
    ok, orders, _ = taylor_verdict(EPSILONS, rem, noise, min_order=1.9, min_resolved=0)
    assert np.all(rem <= 100 * noise) or ok, f"remainders {rem}, noise {noise}, orders {orders}"
    # Not vacuous: the first-order term is far above round-off over the whole range ...
    assert np.all(EPSILONS * np.linalg.norm(Sdp) > 1e4 * noise)
    # ... so a sensitivity 0.1 % off is caught (remainder above round-off, order 1).
    wrong = remainders(1.001 * Sdp)
    assert not (np.all(wrong <= 100 * noise)
                or taylor_verdict(EPSILONS, wrong, noise, min_order=1.9, min_resolved=0)[0])


# ======================================================= 4. the paper's eq. 2 identities


IDENTITY_F = [
    np.diag([1.1, 0.95, 1.02]),
    np.array([[1.0, 0.4, 0.1], [0.0, 0.9, 0.0], [0.2, 0.0, 1.3]]),
    np.eye(3) + 0.25 * np.random.default_rng(17).standard_normal((3, 3)),
    np.diag([0.7, 0.7, 0.6]),
]


@pytest.mark.parametrize("k", range(len(IDENTITY_F)))
def test_eq2_identities_on_paper_psi(point, k):
    F = IDENTITY_F[k]
    assert np.linalg.det(F) > J_MIN
    q = point(F - np.eye(3))
    I3 = np.linalg.det(F.T @ F)
    # The derivatives are a handful of flops on O(1) numbers: ~10 eps relative.
    assert q["d2_I1_mu"] == pytest.approx(0.5, rel=1e-14)
    assert q["d2_I1_lam"] == 0.0
    assert q["d2_I3_mu"] == pytest.approx(-1.0 / (2.0 * I3), rel=1e-14)
    assert q["d2_I3_lam"] == pytest.approx(math.log(I3) / (4.0 * I3), rel=1e-13, abs=1e-15)


@pytest.mark.parametrize("k", range(len(IDENTITY_F)))
def test_project_energy_equals_paper_psi(point, k):
    """energy_density(u) == Psi(I1(F), I3(F)) == NumPy eq. 2, so the identities transfer."""
    F = IDENTITY_F[k]
    for mu, lam in [(MU, LAM), (1.0, 0.0), (0.0, 1.0)]:
        q = point(F - np.eye(3), mu, lam)
        ref = psi_numpy(F, mu, lam)
        # Strains here are O(0.1-0.5): no cancellation in either form, agree to ~100 eps.
        assert q["psi"] == pytest.approx(q["psi_paper"], rel=1e-13, abs=1e-13 * abs(mu + lam))
        assert q["psi"] == pytest.approx(ref, rel=1e-13, abs=1e-13 * abs(mu + lam))
    # Psi is linear in (mu, lam): its partial derivatives are the unit-coefficient energies.
    q = point(F - np.eye(3))
    J = np.linalg.det(F)
    assert q["dpsi_dmu"] == pytest.approx(0.5 * (np.trace(F.T @ F) - 3) - np.log(J), rel=1e-13)
    assert q["dpsi_dlam"] == pytest.approx(0.5 * np.log(J) ** 2, rel=1e-13)


def _diag_from_invariants(I1, I3, a0):
    """F = diag(a, a, c) with tr C = I1, det C = I3, on the branch of a near a0."""
    a = a0
    for _ in range(60):  # Newton on f(a) = 2 a^2 + I3 / a^4 - I1
        f = 2 * a * a + I3 / a**4 - I1
        a -= f / (4 * a - 4 * I3 / a**5)
    c = math.sqrt(I3) / (a * a)
    assert abs(2 * a * a + c * c - I1) < 1e-13 * I1 and abs((a * a * c) ** 2 - I3) < 1e-13 * I3
    return np.diag([a - 1.0, a - 1.0, c - 1.0])


@pytest.mark.parametrize("a0, c0", [(1.1, 0.9), (0.9, 1.25), (0.8, 0.6)])
def test_eq2_identities_on_project_energy_by_fd_in_invariants(point, a0, c0):
    """The identities for the project's own energy_density, by central differences in (I1, I3).

    dPsi/dmu and dPsi/dlam come from ufl.diff of energy_density (exact: Psi is linear in
    them); their derivatives in I1, I3 are taken along F = diag(a, a, c)(I1, I3).
    """
    I1 = 2 * a0**2 + c0**2
    I3 = (a0 * a0 * c0) ** 2

    def q(i1, i3):
        return point(_diag_from_invariants(i1, i3, a0))

    h1, h3 = 1e-4 * I1, 1e-4 * I3
    d_mu_dI1 = (q(I1 + h1, I3)["dpsi_dmu"] - q(I1 - h1, I3)["dpsi_dmu"]) / (2 * h1)
    d_mu_dI3 = (q(I1, I3 + h3)["dpsi_dmu"] - q(I1, I3 - h3)["dpsi_dmu"]) / (2 * h3)
    d_lam_dI1 = (q(I1 + h1, I3)["dpsi_dlam"] - q(I1 - h1, I3)["dpsi_dlam"]) / (2 * h1)
    d_lam_dI3 = (q(I1, I3 + h3)["dpsi_dlam"] - q(I1, I3 - h3)["dpsi_dlam"]) / (2 * h3)
    # Central differences: truncation (h/I)^2 ~ 1e-8, round-off eps / 1e-4 ~ 1e-12 -> 1e-6.
    assert d_mu_dI1 == pytest.approx(0.5, rel=1e-6)
    assert d_mu_dI3 == pytest.approx(-1.0 / (2 * I3), rel=1e-6)
    assert d_lam_dI3 == pytest.approx(math.log(I3) / (4 * I3), rel=1e-6)
    assert abs(d_lam_dI1) <= 1e-6 * abs(math.log(I3) / (4 * I3))  # lam term has no I1


def test_eq2_identities_reach_the_model_sensitivities(hetero_model, mesh_arrays):
    """Through P = 2 Psi_1 F + 2 Psi_3 I3 F^-T the identities give dP/dmu = F - F^-T and
    dP/dlam = log J F^-T; column e of dR/dmu (dR/dlam) is V_e P_mu : grad phi_a on tet e."""
    m = hetero_model
    points, tets = mesh_arrays
    rng = np.random.default_rng(23)
    u = 0.0004 * rng.standard_normal(points.shape)  # strains ~0.1: every J well above J_MIN
    Fe = tet_deformation_gradients(points, tets, u)
    assert np.all(np.linalg.det(Fe) > J_MIN)
    vol, grads = tet_geometry(points, tets)
    FinvT = np.transpose(np.linalg.inv(Fe), (0, 2, 1))
    # log J without cancellation (some tets have J - 1 ~ 1e-5): d from the invariants of H.
    He = tet_displacement_gradients(points, tets, u)
    trH = np.trace(He, axis1=1, axis2=2)
    d = trH + 0.5 * (trH**2 - np.einsum("tij,tji->t", He, He)) + np.linalg.det(He)
    logJ = np.log1p(d)
    P_mu = Fe - FinvT
    P_lam = logJ[:, None, None] * FinvT
    # Size of each P before cancellation (d = J - 1 is a sum of O(|H|) terms): the round-off
    # of both the reference and the model is a few hundred eps of V_e |P| |grad phi|.
    norm = lambda M: np.linalg.norm(M, axis=(1, 2))  # noqa: E731
    size_mu = norm(Fe) + norm(FinvT)
    size_lam = np.maximum(np.abs(logJ), norm(He)) * norm(FinvT)
    grad_size = np.max(np.linalg.norm(grads, axis=2), axis=1)
    m.set_displacement(m.to_dofs(u))
    S_mu, S_lam = m.material_sensitivities()
    for S, P, size in [(S_mu, P_mu, size_mu), (S_lam, P_lam, size_lam)]:
        contrib = vol[:, None, None] * np.einsum("tij,taj->tai", P, grads)  # (T, 4, 3)
        ref = np.zeros((m.num_nodes, 3, m.num_tets))
        for a in range(4):
            ref[tets[:, a], :, np.arange(m.num_tets)] += contrib[:, a, :]
        ref_dofs = np.stack([m.to_dofs(ref[:, :, e]) for e in range(m.num_tets)], axis=1)
        scale = (vol * size * grad_size)[None, :]
        # ~20 flops per entry, d conditioned like |H| / |d|: 1e-13 = 450 eps of that scale.
        assert np.all(np.abs(S.toarray() - ref_dofs) <= 1e-13 * scale)


# ============================================= 5. tangent at rest = linear elasticity


def test_rest_tangent_equals_linear_elasticity(hetero_model):
    m = hetero_model
    m.set_displacement(np.zeros(m.num_dofs))
    K = m.tangent_scipy()
    u, v = ufl.TrialFunction(m.V), ufl.TestFunction(m.V)
    eps_ = lambda w: ufl.sym(ufl.grad(w))  # noqa: E731
    dx = ufl.dx(domain=m.mesh, metadata={"quadrature_degree": 0})
    a = (2 * m.mu * ufl.inner(eps_(u), eps_(v)) + m.lam * ufl.div(u) * ufl.div(v)) * dx
    A = dolfinx.fem.petsc.assemble_matrix(dolfinx.fem.form(a))
    A.assemble()
    K_lin = compat.petsc_to_scipy(A)
    # Same quadrature, same sparsity; entries differ only by round-off (~10 eps each).
    assert scipy.sparse.linalg.norm(K - K_lin) <= 1e-12 * scipy.sparse.linalg.norm(K_lin)


# ===================================================== 6. P1 patch test through Newton


def test_newton_reproduces_affine_displacement(uniform_model, mesh_arrays):
    m = uniform_model
    points, _ = mesh_arrays
    F = np.array([[1.08, 0.05, -0.03], [0.02, 0.94, 0.04], [-0.05, 0.03, 1.06]])
    exact = affine_nodal(points, F)
    bnd = boundary_nodes(points)
    interior = np.setdiff1d(np.arange(len(points)), bnd)
    assert len(interior) > 0
    solver = QuasiStaticSolver(m, bnd)
    res = solver.solve(prescribed=m.to_dofs(exact), rtol=1e-12)
    got = m.to_nodal(res.u)
    assert np.all(np.isfinite(got))
    # Homogeneous F is an exact discrete equilibrium; Newton to a 1e-12 relative residual
    # leaves an error ~1e-12 x (condition of K, small on this 75-node mesh) in u: 1e-10 is slack.
    err = np.max(np.abs(got[interior] - exact[interior]))
    assert err <= 1e-10 * np.max(np.abs(exact))
    np.testing.assert_array_equal(got[bnd], exact[bnd])


# ========================================================== 7. small-strain accuracy


@pytest.fixture(scope="module")
def naive_energy_form(model):
    """The plain eq. 2 transcription on the model's own fields (for comparison only)."""
    F = ufl.Identity(3) + ufl.grad(model.u)
    J = ufl.det(F)
    psi = model.mu / 2 * (ufl.tr(F.T * F) - 3) - model.mu * ufl.ln(J) + model.lam / 2 * ufl.ln(J) ** 2
    return dolfinx.fem.form(psi * ufl.dx(domain=model.mesh, metadata={"quadrature_degree": 1}))


def _small_strain_state(model, points, strain, seed=31):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((3, 3))
    A /= np.linalg.norm(A)
    return model.to_dofs(points @ (strain * A).T), strain * A


def test_small_strain_energy_matches_linear_elasticity(uniform_model, mesh_arrays, rest_tangent,
                                                       naive_energy_form):
    m = uniform_model
    points, tets = mesh_arrays

    def errors(strain):
        u, _ = _small_strain_state(m, points, strain)
        m.set_displacement(u)
        K0u = rest_tangent @ u
        E_lin = 0.5 * float(u @ K0u)
        err = abs(m.energy() - E_lin) / E_lin
        err_naive = abs(compat.assemble_scalar(naive_energy_form) - E_lin) / E_lin
        err_force = np.linalg.norm(m.internal_force() - K0u) / np.linalg.norm(K0u)
        return err, err_naive, err_force

    strain = 1e-6
    err, err_naive, err_force = errors(strain)
    # Psi - Psi_lin = O(|H|^3) with O(1) coefficients (lam/mu = 4): relative c x strain, c ~ 0.5
    # for this A; 2 x strain allows a coefficient 4x larger and is still 50x below the naive error.
    assert err <= 2 * strain
    # The naive form loses ~eps / strain^2 ~ 1e-4 to cancellation; the project's is >= 100x closer.
    assert err_naive >= 100 * err, (err, err_naive)
    # Same argument one order down: R - K0 u = O(strain^2), relative c x strain.
    assert err_force <= 2 * strain
    # The deviation really is the O(strain) physics, not round-off: it scales with the strain.
    err10, _, err_force10 = errors(10 * strain)
    assert err10 / err == pytest.approx(10.0, rel=1e-3)  # next term is O(strain^2): 1e-5 relative
    assert err_force10 / err_force == pytest.approx(10.0, rel=1e-3)


def test_small_strain_energy_matches_exact_reference(uniform_model, mesh_arrays, naive_energy_form):
    """At strain 1e-6 the project's energy keeps ~full relative accuracy (mpmath reference)."""
    m = uniform_model
    points, tets = mesh_arrays
    for strain in (1e-6, 1e-8):
        u, H = _small_strain_state(m, points, strain)
        m.set_displacement(u)
        # Use the per-tet H the mesh actually sees (nodal rounding), exact arithmetic after that.
        He = tet_displacement_gradients(points, tets, m.to_nodal(u))
        vol = tet_geometry(points, tets)[0]
        exact = float(sum(v * psi_mpmath(h, MU, LAM) for v, h in zip(vol, He)))
        err = abs(m.energy() - exact) / exact
        err_naive = abs(compat.assemble_scalar(naive_energy_form) - exact) / exact
        # Cancellation-free: a few flops per term plus the 192-term sum -> ~1e3 eps.
        assert err <= 1e3 * EPS, (strain, err)
        assert err_naive > 1e3 * err  # while the naive one has lost digits (~eps/strain^2)


@pytest.mark.parametrize("direction", ["uniaxial", "general"])
def test_series_switch_is_seamless(point, direction):
    """|d| just below and just above SERIES_RADIUS: continuous, equal to eq. 2 (naive/mpmath)."""
    if direction == "uniaxial":
        B = np.diag([0.0, 0.0, 1.0])  # d = t exactly
    else:
        B = np.array([[0.4, 0.3, -0.1], [0.2, 0.5, 0.3], [-0.2, 0.1, 0.6]])
    # Find t with d(t B) = SERIES_RADIUS, by bisection on the project's own d.
    lo, hi = 0.0, 1.0
    while point(hi * B)["d"] < SERIES_RADIUS:
        hi *= 2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if point(mid * B)["d"] < SERIES_RADIUS:
            lo = mid
        else:
            hi = mid
    t0 = lo
    delta = 1e-9 * t0
    q_below, q_above = point((t0 - delta) * B), point((t0 + delta) * B)
    assert q_below["d"] < SERIES_RADIUS <= q_above["d"]  # really on both sides of the switch
    for t, q in [(t0 - delta, q_below), (t0 + delta, q_above)]:
        # At strain 1e-3 the naive formula has lost only ~eps / 1e-6 ~ 1e-10 relative.
        assert q["psi"] == pytest.approx(q["psi_naive"], rel=1e-10)
        exact = float(psi_mpmath(t * B, MU, LAM))
        # Above the switch g = d - log1p(d) loses eps / d ~ 2e-13 relative; below it the
        # series is exact to 3e-16: both within 1e-12 of the truth.
        assert q["psi"] == pytest.approx(exact, rel=1e-12)
    # Continuity: the jump, after the exact change over 2 delta is removed, is <= 1e-12 Psi.
    exact_change = float(psi_mpmath((t0 + delta) * B, MU, LAM) - psi_mpmath((t0 - delta) * B, MU, LAM))
    jump = (q_above["psi"] - q_below["psi"]) - exact_change
    assert abs(jump) <= 1e-12 * q_above["psi"]


def _exact_first_piola(H, mu, lam, dps=50):
    """P = mu (F - F^-T) + lam log J F^-T at F = I + H, in 50-digit arithmetic."""
    with mpmath.workdps(dps):
        F = mpmath.eye(3) + mpmath.matrix(np.asarray(H, dtype=np.float64).tolist())
        FinvT = (F**-1).T
        P = mu * (F - FinvT) + lam * mpmath.log(mpmath.det(F)) * FinvT
        return np.array(P.tolist(), dtype=np.float64)


@pytest.mark.parametrize("d", [1e-8, 1e-6, 0.999e-3, 1.001e-3, 1e-2])
def test_internal_force_keeps_relative_accuracy(uniform_model, mesh_arrays, d):
    """Homogeneous F with J - 1 = d (both sides of the series switch): R = int P : grad v dx."""
    m = uniform_model
    points, tets = mesh_arrays
    B = np.array([[0.4, 0.3, -0.1], [0.2, 0.5, 0.3], [-0.2, 0.1, 0.6]])
    H = d / np.trace(B) * B  # d = tr H + O(|H|^2): J - 1 within 0.2 % of d
    u = points @ H.T  # not via F = I + H, whose rounding would be eps / |H| relative
    m.set_displacement(m.to_dofs(u))
    vol, grads = tet_geometry(points, tets)
    P = _exact_first_piola(H, MU, LAM)
    ref = np.zeros_like(points)
    np.add.at(ref, tets, vol[:, None, None] * grads @ P.T)
    got = m.to_nodal(m.internal_force())
    # Cancellation-free: g'(d) costs eps / d relative above the switch (~2e-13 at d = 1e-3),
    # the series is exact below it; 1e-12 ~ 4500 eps covers both plus the per-node sums.
    assert np.linalg.norm(got - ref) <= 1e-12 * np.linalg.norm(ref)


# =============================================================== 8. inversion extension


def _psi_of_J(point, J):
    return point(np.diag([0.0, 0.0, J - 1.0]))["psi"]


@pytest.mark.parametrize("J", [J_MIN * (1 + 1e-6), J_MIN * (1 - 1e-6), 0.0, -0.5])
def test_inversion_energy_residual_tangent_finite(uniform_model, mesh_arrays, point, J):
    m = uniform_model
    points, tets = mesh_arrays
    F = np.diag([1.0, 1.0, J])
    m.set_displacement(m.to_dofs(affine_nodal(points, F)))
    E = m.energy()
    r = m.internal_force()
    K = m.tangent_scipy()
    assert math.isfinite(E) and np.all(np.isfinite(r)) and np.all(np.isfinite(K.data))
    vol = tet_geometry(points, tets)[0].sum()
    # The model follows the documented extension (NumPy closed form): ~1e3 eps as in test 2.
    assert E == pytest.approx(vol * psi_extended_numpy(F, MU, LAM), rel=1e-12)
    assert point(F - np.eye(3))["psi"] == pytest.approx(psi_extended_numpy(F, MU, LAM), rel=1e-13)


def test_inversion_extension_is_C1_across_J_MIN(point):
    """Value and slope of J -> Psi(diag(1, 1, J)) from the left and right of J_MIN agree."""
    h = 1e-3 * J_MIN
    s = np.arange(1, 6, dtype=float)

    def one_sided(sign):
        vals = np.array([_psi_of_J(point, J_MIN + sign * k * h) for k in s])
        p = np.polyfit(sign * s, vals, 4)  # quartic in (J - J_MIN) / h, evaluated at 0
        return np.polyval(p, 0.0), np.polyval(np.polyder(p), 0.0) / h, np.polyval(np.polyder(p, 2), 0.0) / h**2

    vL, dL, cL = one_sided(-1.0)
    vR, dR, cR = one_sided(+1.0)
    # Fit truncation ~ (5h)^5 Psi^(5) and round-off eps Psi / h for the slope: << 1e-6.
    assert vL == pytest.approx(vR, rel=1e-9)
    assert dL == pytest.approx(dR, rel=1e-6)
    # The extension is C^2 by design; curvature from FD has round-off eps / h^2 ~ 1e-9 relative.
    assert cL == pytest.approx(cR, rel=1e-4)
    # And it is the value of eq. 2 at J_MIN.
    assert vR == pytest.approx(psi_numpy(np.diag([1, 1, J_MIN]), MU, LAM), rel=1e-12)


def test_inversion_barrier_pushes_back(point):
    """Below J_MIN (through J = 0 and beyond) the energy keeps growing as J decreases."""
    Js = np.concatenate([np.linspace(-3.0, J_MIN, 60, endpoint=False), [J_MIN * (1 - 1e-6)]])
    psis = np.array([_psi_of_J(point, J) for J in Js])
    assert np.all(np.isfinite(psis))
    assert np.all(np.diff(psis) < 0), "Psi must decrease monotonically as J rises to J_MIN"
    h = 1e-6
    slopes = np.array([(_psi_of_J(point, J + h) - _psi_of_J(point, J - h)) / (2 * h) for J in Js])
    assert np.all(slopes < 0)
    assert _psi_of_J(point, -0.5) > _psi_of_J(point, 0.0) > _psi_of_J(point, J_MIN)


# ========================================================= 9. Newton on inverted starts


def _assert_equilibrium(solver, m, res, forces=None, rtol=1e-10):
    """Check a converged solve independently: finite, and the residual at ``res.u`` is below ``rtol``."""
    assert np.all(np.isfinite(res.u))
    assert all(math.isfinite(h) for h in res.residual_history)
    m.set_displacement(res.u)
    r_int = m.internal_force()
    f = np.zeros(m.num_dofs) if forces is None else forces.copy()
    f[solver.constrained_dofs] = 0.0
    r = r_int - f
    r[solver.constrained_dofs] = 0.0
    scale = max(np.linalg.norm(f), np.linalg.norm(r_int))
    assert np.linalg.norm(r) <= rtol * scale + 1e-14


def _assert_iteration_cap(raised, cap):
    """A MaxIterationsReached that names its cap and kept the residual of every iteration."""
    err = raised.value
    assert f"cap of {cap} iterations" in str(err)
    assert len(err.history) == cap + 1 and all(math.isfinite(h) for h in err.history)


def _bottom_top(points):
    z = points[:, 2]
    return np.flatnonzero(z < 1e-9), np.flatnonzero(z > z.max() - 1e-9)


def _pushed_solve(m, points, tets, push):
    """Bottom held, top pushed down by ``push`` thicknesses from an inverted start."""
    bottom, top = _bottom_top(points)
    solver = QuasiStaticSolver(m, np.concatenate([bottom, top]))
    presc = np.zeros_like(points)
    presc[top, 2] = -push * 0.01
    prescribed = m.to_dofs(presc)
    # The start (interior at rest, top pushed through the middle layer) has inverted tets.
    start = np.zeros(m.num_dofs)
    start[solver.constrained_dofs] = prescribed[solver.constrained_dofs]
    assert np.min(np.linalg.det(tet_deformation_gradients(points, tets, m.to_nodal(start)))) < 0
    return solver, prescribed


def test_newton_from_inverted_start_recovers(uniform_model, mesh_arrays):
    """The top pushed down 0.6 of the thickness: Newton converges and un-inverts every tet (J >= 0.38)."""
    points, tets = mesh_arrays
    solver, prescribed = _pushed_solve(uniform_model, points, tets, 0.6)
    res = solver.solve(prescribed=prescribed)
    _assert_equilibrium(solver, uniform_model, res)
    assert np.min(np.linalg.det(tet_deformation_gradients(points, tets, uniform_model.to_nodal(res.u)))) >= 0.38


def test_newton_from_inverted_start_through_the_bottom(uniform_model, mesh_arrays):
    """The top pushed 1.2 thicknesses, through the held bottom: the extended energy has an
    equilibrium there, with the tets between top and bottom turned inside out (J < 0).

    Newton needs 44 iterations with OpenBLAS's Haswell kernels and 52 with its others (the
    path through inverted states amplifies round-off), so the default cap of 50 would make
    the outcome depend on the CPU; 200 iterations reach it on both."""
    points, tets = mesh_arrays
    solver, prescribed = _pushed_solve(uniform_model, points, tets, 1.2)
    res = solver.solve(prescribed=prescribed, max_iterations=200)
    _assert_equilibrium(solver, uniform_model, res)
    assert res.iterations > 30      # far harder than the 0.6 push (18 iterations)
    J = np.linalg.det(tet_deformation_gradients(points, tets, uniform_model.to_nodal(res.u)))
    assert J.min() < 0.0 and np.count_nonzero(J < 0.0) > len(J) // 10


def _point_force(m, points, newtons):
    """Bottom held, ``newtons`` N down on the top node nearest the centre of the 2 cm block."""
    bottom, top = _bottom_top(points)
    centre = top[np.argmin(np.linalg.norm(points[top, :2] - 0.01, axis=1))]
    f = np.zeros_like(points)
    f[centre, 2] = -newtons
    return QuasiStaticSolver(m, bottom), m.to_dofs(f)


def test_newton_crushing_point_force(uniform_model, mesh_arrays):
    """50 N on one node of 60 kPa flesh is crushing: Newton converges to a state with inverted tets."""
    points, tets = mesh_arrays
    solver, forces = _point_force(uniform_model, points, 50.0)
    res = solver.solve(forces=forces, max_iterations=40)
    _assert_equilibrium(solver, uniform_model, res, forces=forces)
    assert np.min(np.linalg.det(tet_deformation_gradients(points, tets, uniform_model.to_nodal(res.u)))) < 0


def test_newton_point_force_beyond_reach(uniform_model, mesh_arrays):
    """200 N on one node is beyond what Newton reaches: the iteration cap (40)."""
    points, _ = mesh_arrays
    solver, forces = _point_force(uniform_model, points, 200.0)
    with pytest.raises(MaxIterationsReached) as raised:
        solver.solve(forces=forces, max_iterations=40)
    _assert_iteration_cap(raised, 40)


def test_newton_overflowing_prescription_raises_solver_error(uniform_model, mesh_arrays):
    """A finite but absurd prescription (1e60 m) overflows the energy: SolverError, no NaN."""
    m = uniform_model
    points, _ = mesh_arrays
    bottom, top = _bottom_top(points)
    solver = QuasiStaticSolver(m, np.concatenate([bottom, top]))
    presc = np.zeros_like(points)
    presc[top, 2] = -1e60
    with pytest.raises(SolverError):
        solver.solve(prescribed=m.to_dofs(presc))


# ================================================================= 10. Newton basics


def test_newton_converges_quadratically(uniform_model, mesh_arrays):
    m = uniform_model
    points, _ = mesh_arrays
    bottom, top = _bottom_top(points)
    solver = QuasiStaticSolver(m, bottom)
    f = np.zeros_like(points)
    f[top] = np.array([0.4, 0.0, -0.4]) / len(top)  # 0.4 N each way on 4 cm^2: strains ~8 %
    forces = m.to_dofs(f)
    res = solver.solve(forces=forces)
    _assert_equilibrium(solver, m, res, forces=forces)
    h = np.asarray(res.residual_history)
    assert res.iterations <= 8
    # Quadratic convergence: r_{k+1} <= C r_k^2 / r_0 with C = O(1) once r_k << r_0. The
    # last step is left out: its (inexact) direction is solved only to half the
    # convergence tolerance (quasi_static.py), so it stops at the tolerance by design.
    rel = h / h[0]
    floor = 1e3 * EPS  # below this the residual is round-off and no rate is defined
    tail = [(a, b) for a, b in zip(rel[:-2], rel[1:-1]) if a < 1e-1 and b > floor]
    assert tail, f"no asymptotic steps in history {h}"
    assert all(b <= 10.0 * a * a for a, b in tail), f"history {h}"
    # ... and plain Newton (every direction exact) keeps the rate to the last step
    solver.inexact_directions = False
    exact = np.asarray(solver.solve(m.to_dofs(f)).residual_history)
    rel = exact / exact[0]
    tail = [(a, b) for a, b in zip(rel[:-1], rel[1:]) if a < 1e-1 and b > floor]
    assert tail and all(b <= 10.0 * a * a for a, b in tail), f"history {exact}"


def test_solver_rejects_bad_forces(uniform_model, mesh_arrays):
    m = uniform_model
    points, _ = mesh_arrays
    bottom, _ = _bottom_top(points)
    solver = QuasiStaticSolver(m, bottom)
    with pytest.raises(InputError):
        solver.solve(np.zeros(m.num_dofs - 3))
    with pytest.raises(InputError):
        solver.solve(np.zeros((m.num_nodes, 3)))  # nodal layout instead of a dof array
    bad = np.zeros(m.num_dofs)
    bad[5] = np.nan
    with pytest.raises(InputError):
        solver.solve(bad)


def test_solver_rejects_bad_prescribed_and_u0(uniform_model, mesh_arrays):
    """Wrong-shaped ``prescribed`` / ``u0`` are bad input too: InputError, never silence.

    errors.py promises that every error a user can provoke with bad input is a
    FenicsFaceError; a too-long prescribed array must not be silently truncated.
    """
    m = uniform_model
    points, _ = mesh_arrays
    bottom, _ = _bottom_top(points)
    solver = QuasiStaticSolver(m, bottom)
    n = m.num_dofs
    for bad in (np.zeros(n + 3), np.zeros(n - 3), np.zeros((m.num_nodes, 3))):
        with pytest.raises(InputError):
            solver.solve(prescribed=bad)
        with pytest.raises(InputError):
            solver.solve(u0=bad)


def test_newton_tangent_matrix_equals_the_full_tangent(uniform_model, mesh_arrays):
    """The solver's symmetric block matrix (no couplings of constrained nodes) holds the
    same operator as the full tangent assembled with the same boundary conditions."""
    m = uniform_model
    points, _ = mesh_arrays
    bottom, _ = _bottom_top(points)
    rng = np.random.default_rng(3)
    solver = QuasiStaticSolver(m, bottom)
    u = 1e-3 * rng.standard_normal(m.num_dofs)
    u[solver.constrained_dofs] = 0.0
    m.set_displacement(u)
    K = solver.assemble_tangent()
    assert K.getType() == "seqsbaij" and K.getBlockSize() == 3
    full = PETSc.Mat()
    K.convert("aij", full)
    got = compat.petsc_to_scipy(full)
    ref = compat.petsc_to_scipy(m.assemble_tangent(solver.bcs))
    assert scipy.sparse.linalg.norm(got - ref) <= 1e-14 * scipy.sparse.linalg.norm(ref)
    # constrained rows: identity, and only the node's own 3 x 3 block stored
    rows = got[solver.constrained_dofs]
    assert rows.nnz == 3 * len(solver.constrained_dofs)
    np.testing.assert_array_equal(rows[:, solver.constrained_dofs].diagonal(), 1.0)
    assert got.nnz < ref.nnz
