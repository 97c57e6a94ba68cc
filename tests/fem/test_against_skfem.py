"""fenics-face (DOLFINx) against the independent scikit-fem / NumPy reference.

Both implement the same compressible Neo-Hookean P1 tetrahedral model; here they run on
one gmsh box mesh with heterogeneous per-tet Lamé parameters, and must agree on the
equilibrium under point loads (clearly nonlinear: strains of 5-10 %), the energy, the
internal force, the tangent and the material sensitivities at deformed states.

Orderings: the reference numbers dofs 3 * node + component in input node order; DOLFINx
reorders nodes. ``perm = model.node_dofs(arange(N))`` maps one to the other: for a DOLFINx
dof array ``v``, ``v[perm]`` is in the reference order. Tets (material-sensitivity
columns) are in input order in both.

``test_comparisons_can_fail`` checks that each tolerance is tight enough to see a small
error (a 1e-9 relative change of the state, a 1e-6 change of one tet's modulus, or a
wrong numbering), so none of the agreement tests passes vacuously.

The model is on one rank (COMM_SELF): under mpirun every rank compares its own copy.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse
from mpi4py import MPI

from fenics_face.bench.skfem_reference import NeoHookeanReference, gmsh_box_mesh, lame_from_young_poisson
from fenics_face.fem.model import FleshModel, Material
from fenics_face.solvers.quasi_static import QuasiStaticSolver

LX, LY, LZ = 0.04, 0.04, 0.015  # box (m)
H_MESH = 0.0035  # gmsh mesh size (m): ~900 nodes, ~3,400 tets
NU = 0.4
FORCE_N = 1.0  # magnitude of each point load's vertical part (N)
RTOL_SOLVE = 1e-10

# --- tolerances (each justified where it is used) ---
TOL_U = 1e-8
TOL_ENERGY = 1e-12
TOL_FORCE = 1e-12
TOL_TANGENT = 1e-12
TOL_SENSITIVITY = 1e-12


# ----------------------------------------------------------------- helpers
def rel_l2(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def rel_fro(A, B) -> float:
    """||A - B||_F / ||B||_F for sparse matrices (the sparsity patterns may differ)."""
    D = (scipy.sparse.csr_matrix(A) - scipy.sparse.csr_matrix(B)).tocsr()
    return float(np.linalg.norm(D.data) / np.linalg.norm(scipy.sparse.csr_matrix(B).data))


def youngs_field(centroids: np.ndarray) -> np.ndarray:
    """Smooth E (Pa) over the box, spanning ~30-120 kPa."""
    x, y, z = centroids.T
    return 75e3 + 45e3 * np.sin(2 * np.pi * x / LX) * np.cos(np.pi * y / LY) * (1.0 - 0.2 * z / LZ)


def smooth_state(points: np.ndarray) -> np.ndarray:
    """A smooth non-homogeneous displacement (input node order, (N, 3)), strains ~5-10 %."""
    X, Y, Z = points.T
    return np.stack([
        0.025 * X + 0.015 * Z + 0.0008 * np.sin(2 * np.pi * Y / LY),
        -0.01 * Y + 0.02 * X + 0.0005 * np.cos(2 * np.pi * X / LX) * Z / LZ,
        -0.04 * Z + 0.0004 * np.sin(np.pi * X / LX) * np.sin(np.pi * Y / LY),
    ], axis=1)


# ----------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def problem():
    points, tets = gmsh_box_mesh(LX, LY, LZ, H_MESH)
    E = youngs_field(points[tets].mean(axis=1))
    mu, lam = lame_from_young_poisson(E, NU)
    model = FleshModel(points, tets, Material(mu, lam), comm=MPI.COMM_SELF)
    ref = NeoHookeanReference(points, tets, mu, lam)
    N = len(points)
    perm = model.node_dofs(np.arange(N))

    bottom = np.flatnonzero(np.abs(points[:, 2]) < 1e-9)
    fixed_dofs = (3 * bottom[:, None] + np.arange(3)).ravel()
    top = np.flatnonzero(np.abs(points[:, 2] - LZ) < 1e-9)
    forces = np.zeros((N, 3))
    for (a, b), direction in zip([(0.3, 0.3), (0.7, 0.35), (0.5, 0.7)],
                                 [(0.3, 0.0, -1.0), (0.0, 0.4, -1.0), (-0.2, 0.1, -0.8)]):
        node = top[np.argmin(np.hypot(points[top, 0] - a * LX, points[top, 1] - b * LY))]
        forces[node] += FORCE_N * np.asarray(direction)

    solver = QuasiStaticSolver(model, bottom)
    res = solver.solve(model.to_dofs(forces), rtol=RTOL_SOLVE)
    u_ref, ref_iterations, ref_history = ref.solve(fixed_dofs, 0.0, forces.ravel(), rtol=RTOL_SOLVE)

    return dict(points=points, tets=tets, mu=mu, lam=lam, model=model, ref=ref, perm=perm,
                fixed_dofs=fixed_dofs, forces=forces.ravel(), main=res, u_ref=u_ref,
                ref_iterations=ref_iterations, ref_history=ref_history)


STATES = ["equilibrium", "smooth"]


def state_dofs(problem, which: str) -> tuple[np.ndarray, np.ndarray]:
    """(DOLFINx dof array, reference-order vector) of the same displacement field."""
    model = problem["model"]
    if which == "equilibrium":
        u_main = problem["main"].u
    else:
        u_main = model.to_dofs(smooth_state(problem["points"]))
    return u_main, u_main[problem["perm"]]


# ----------------------------------------------------------------- the comparisons
def test_numbering_is_a_permutation(problem):
    perm, model = problem["perm"], problem["model"]
    assert np.array_equal(np.sort(perm), np.arange(model.num_dofs))
    nodal = problem["points"] * [1.0, 2.0, 3.0]
    assert np.array_equal(model.to_dofs(nodal)[perm], nodal.ravel())


def test_load_case_is_clearly_nonlinear(problem):
    """Guards the meaning of the displacement test: large enough strains, several Newton steps."""
    ref, u = problem["ref"], problem["u_ref"]
    strain = np.linalg.norm(ref.displacement_gradient(u), ord=2, axis=(1, 2))
    assert 0.03 <= strain.mean() <= 0.15, strain.mean()
    assert np.percentile(strain, 90) >= 0.05
    assert problem["main"].iterations >= 4 and problem["ref_iterations"] >= 4
    # the linear-elastic response differs from the nonlinear one by far more than TOL_U
    free = np.setdiff1d(np.arange(ref.n_dofs), problem["fixed_dofs"])
    K0 = ref.linear_elastic_stiffness()[free][:, free].tocsc()
    u_lin = np.zeros(ref.n_dofs)
    u_lin[free] = scipy.sparse.linalg.spsolve(K0, problem["forces"][free])
    assert rel_l2(u_lin, u) > 1e-2


def test_equilibrium_displacements_agree(problem):
    u_main = problem["main"].u[problem["perm"]]
    u_ref = problem["u_ref"]
    # Each solve stops at ||R_free|| <= 1e-10 * ||f|| (||f|| = 1.7 N), so the solutions differ
    # by <= ||K_ff^-1|| (|R_a| + |R_b|) = (1 / 4.8 N/m) * 3.4e-10 N = 7e-11 m against
    # ||u|| = 8.9e-3 m: <= 8e-9 relative even if both stopped right at the tolerance (Newton's
    # last quadratic step actually lands at ~1e-15 N, i.e. ~1e-13 relative).
    assert rel_l2(u_main, u_ref) <= TOL_U
    # and each solution is an equilibrium of the *other* implementation
    ref, free = problem["ref"], np.setdiff1d(np.arange(problem["ref"].n_dofs), problem["fixed_dofs"])
    r_cross = ref.internal_force(u_main)[free] - problem["forces"][free]
    assert np.linalg.norm(r_cross) <= 10 * RTOL_SOLVE * np.linalg.norm(problem["forces"])


@pytest.mark.parametrize("which", STATES)
def test_energy_agrees(problem, which):
    model, ref = problem["model"], problem["ref"]
    u_main, u_ref = state_dofs(problem, which)
    model.set_displacement(u_main)
    # Both sum T ~ 3.4e3 positive element energies, each evaluated cancellation-free to a
    # few ulp: relative error <= ~T * eps ~ 4e-13 in the worst case (~sqrt(T) eps typical).
    assert model.energy() == pytest.approx(ref.energy(u_ref), rel=TOL_ENERGY, abs=0.0)


def test_total_potential_at_each_own_equilibrium(problem):
    """Pi - f.u is stationary at equilibrium: the two solutions' potentials agree to O(du^2)."""
    model, ref = problem["model"], problem["ref"]
    u_main = problem["main"].u
    model.set_displacement(u_main)
    f_main = model.to_dofs(problem["forces"].reshape(-1, 3))
    pot_main = model.energy() - f_main @ u_main
    pot_ref = ref.energy(problem["u_ref"]) - problem["forces"] @ problem["u_ref"]
    # second-order in (du / u ~ 1e-8) plus the energy round-off above
    assert pot_main == pytest.approx(pot_ref, rel=TOL_ENERGY, abs=0.0)


@pytest.mark.parametrize("which", STATES)
def test_internal_force_agrees(problem, which):
    model, ref, perm = problem["model"], problem["ref"], problem["perm"]
    u_main, u_ref = state_dofs(problem, which)
    model.set_displacement(u_main)
    # Element forces are O(strain) and both evaluate F - F^-T (or its derivative form)
    # without O(1) cancellation; assembly adds <= ~20 terms per dof: a few ulp -> ~1e-15.
    assert rel_l2(model.internal_force()[perm], ref.internal_force(u_ref)) <= TOL_FORCE


@pytest.mark.parametrize("which", STATES)
def test_tangent_agrees(problem, which):
    model, ref, perm = problem["model"], problem["ref"], problem["perm"]
    u_main, u_ref = state_dofs(problem, which)
    model.set_displacement(u_main)
    K = model.tangent_scipy()[perm][:, perm]  # no BCs: the full 3N x 3N tangent
    # Entries are O(mu vol |grad phi|^2) sums of <= ~20 element terms, each a few ulp off
    # (no small-difference cancellation in the second derivative): ~1e-15 relative.
    assert rel_fro(K, ref.tangent(u_ref)) <= TOL_TANGENT
    assert K.shape == (ref.n_dofs, ref.n_dofs)


@pytest.mark.parametrize("which", STATES)
def test_material_sensitivities_agree(problem, which):
    model, ref, perm = problem["model"], problem["ref"], problem["perm"]
    u_main, u_ref = state_dofs(problem, which)
    model.set_displacement(u_main)
    dmu, dlam = model.material_sensitivities()
    ref_mu, ref_lam = ref.material_sensitivities(u_ref)
    assert dmu.shape == ref_mu.shape == (ref.n_dofs, ref.n_tets)
    # Each column is one tet's O(strain) force per unit modulus, no O(1) cancellation at
    # 5-10 % strain (<= ~1.5 digits lost even in a direct form): ~1e-15 relative.
    assert rel_fro(dmu[perm], ref_mu) <= TOL_SENSITIVITY
    assert rel_fro(dlam[perm], ref_lam) <= TOL_SENSITIVITY


# ----------------------------------------------------------------- the tests can fail
def test_comparisons_can_fail(problem):
    """Each metric above exceeds its tolerance for a small, deliberate discrepancy."""
    model, ref, perm = problem["model"], problem["ref"], problem["perm"]
    u_main, u_ref = state_dofs(problem, "smooth")
    model.set_displacement(u_main)
    energy, force, K = model.energy(), model.internal_force()[perm], model.tangent_scipy()[perm][:, perm]
    dmu, dlam = (S[perm] for S in model.material_sensitivities())

    # (a) the reference at a state 1e-9 (relative) away
    u_off = u_ref * (1.0 + 1e-9)
    assert abs(energy / ref.energy(u_off) - 1.0) > TOL_ENERGY
    assert rel_l2(force, ref.internal_force(u_off)) > TOL_FORCE
    assert rel_fro(K, ref.tangent(u_off)) > TOL_TANGENT
    off_mu, off_lam = ref.material_sensitivities(u_off)
    assert rel_fro(dmu, off_mu) > TOL_SENSITIVITY and rel_fro(dlam, off_lam) > TOL_SENSITIVITY

    # (b) one tet's mu and lambda off by 1e-6 (relative)
    e = int(np.argmax(ref.vol))
    mu, lam = problem["mu"].copy(), problem["lam"].copy()
    mu[e] *= 1.0 + 1e-6
    lam[e] *= 1.0 + 1e-6
    bad = NeoHookeanReference(problem["points"], problem["tets"], mu, lam)
    assert abs(energy / bad.energy(u_ref) - 1.0) > TOL_ENERGY
    assert rel_l2(force, bad.internal_force(u_ref)) > TOL_FORCE
    assert rel_fro(K, bad.tangent(u_ref)) > TOL_TANGENT

    # (c) a wrong numbering: identity instead of the dof permutation, two tet columns swapped
    assert not np.array_equal(perm, np.arange(len(perm)))  # DOLFINx does reorder the nodes
    assert rel_l2(model.internal_force(), ref.internal_force(u_ref)) > TOL_FORCE
    ref_mu, _ = ref.material_sensitivities(u_ref)
    swap = np.arange(ref.n_tets)
    swap[[0, 1]] = [1, 0]
    assert rel_fro(dmu[:, swap], ref_mu) > TOL_SENSITIVITY

    # (d) displacements: the equilibrium under 1e-6 (relative) more load
    res = QuasiStaticSolver(model, np.flatnonzero(np.abs(problem["points"][:, 2]) < 1e-9)).solve(
        model.to_dofs(problem["forces"].reshape(-1, 3)) * (1.0 + 1e-6), rtol=RTOL_SOLVE)
    assert rel_l2(res.u[perm], problem["u_ref"]) > TOL_U
