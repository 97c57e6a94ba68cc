"""Numerical-stability cases of the forward solver and the force LM (fenics_face.bench.stability).

Each case ends converged (no NaN) or with a specific SolverError, never a raw exception or
NaN, and each test pins which of the two every one of its cases reaches. The meshes are the
benchmark's, made coarser so the file runs in well under a minute.
"""
from __future__ import annotations

import numpy as np
import pytest

from fenics_face.bench import stability as bs
from fenics_face.forms import J_MIN

SOLVER_ERRORS = {"NewtonDiverged", "LineSearchFailed", "MaxIterationsReached"}
SMALL_BLOCK = (4, 4, 2)


def outcomes(rows) -> dict:
    """Case name -> outcome ("converged" or the SolverError's class name)."""
    return {r.case: r.outcome for r in rows}


def assert_clean(rows):
    """Every row converged or raised a named SolverError; converged rows are finite."""
    for r in rows:
        assert r.outcome == "converged" or r.outcome in SOLVER_ERRORS, (r.case, r.outcome, r.note)
        if r.converged:
            assert np.isfinite(r.residual_N) and np.isfinite(r.min_J) and np.isfinite(r.max_disp_m), r.case


def test_poisson_sweep_converges_up_to_0499_and_p1_is_too_stiff():
    rows = bs.poisson_sweep(levels=(2, 4), ratios=bs.POISSON_RATIOS, p2_level=2)
    assert_clean(rows)
    assert all(r.converged for r in rows), [(r.case, r.outcome) for r in rows]
    # a 1.7 % tip deflection: no element comes near inversion
    assert all(r.min_J > 0.9 for r in rows)
    by = {(nu, lvl): r for r in rows for nu in bs.POISSON_RATIOS for lvl in ("12.50mm", "6.25mm")
          if r.case == f"poisson nu={nu} h={lvl}"}
    for nu in bs.POISSON_RATIOS:
        coarse, fine = by[(nu, "12.50mm")], by[(nu, "6.25mm")]
        # conforming P1 is stiffer than the (nearly converged) P2 solution, and refining
        # moves it towards P2: both errors vs P2 lie in (0, 1) and shrink with h
        assert 0.0 < fine.extra["error_vs_p2"] < coarse.extra["error_vs_p2"] < 1.0, nu
        assert abs(fine.extra["tip_m"]) > abs(coarse.extra["tip_m"]), nu
    # volumetric locking: the P1 error grows with nu (the documented limitation)
    errs = [by[(nu, "6.25mm")].extra["error_vs_p2"] for nu in bs.POISSON_RATIOS]
    assert errs == sorted(errs) and errs[-1] > 0.5


def test_youngs_modulus_extremes():
    rows = bs.youngs_sweep(cells=(3, 3, 2), values=(1e2, 1e5, 1e9))
    assert_clean(rows)
    scaled = [r for r in rows if "E-scaled" in r.case]
    assert all(r.converged for r in scaled)
    for r in scaled:
        if r.reference:
            # Psi is proportional to E at fixed nu, so u(E-scaled load) is E-independent;
            # Newton's rtol 1e-10 bounds the difference (measured ~1e-15)
            assert r.error_vs_reference < 1e-9, r.case
    fixed = {r.case: r for r in rows if "load=0.1N" in r.case}
    # 0.1 N on 4 cm^2 of 100 Pa is a nominal strain of 2.5: beyond the default 50 iterations,
    # reached with more (the benchmark retries with 400 and says so in the note)
    soft = fixed["youngs E=1e+02Pa load=0.1N"]
    assert soft.outcome == "MaxIterationsReached" and "converged after" in soft.note, (soft.outcome, soft.note)
    assert fixed["youngs E=1e+05Pa load=0.1N"].converged
    stiff = fixed["youngs E=1e+09Pa load=0.1N"]
    assert stiff.converged
    # 0.1 N on 4 cm^2 of a 1 GPa block: strain 2.5e-7, displacement ~ strain * thickness
    assert 1e-10 < stiff.max_disp_m < 1e-7


def test_neighbour_contrast_1e4_respects_energy_bounds():
    rows = bs.contrast_cases(cells=SMALL_BLOCK, contrast=1e4)
    assert_clean(rows)
    assert all(r.converged for r in rows)
    mixed = [r for r in rows if r.reference]
    assert len(mixed) == 3
    for r in mixed:
        # W_soft <= W_mixed <= W_stiff pointwise, so the minimum potentials are ordered;
        # 1e-9 leaves room for Newton's residual tolerance
        assert -1e-9 <= r.error_vs_reference <= 1.0 + 1e-9, (r.case, r.extra["bounds"])


def test_inverting_loads_are_carried_or_refused_never_nan():
    rows = bs.inversion_cases(cells=SMALL_BLOCK, crush_fractions=(0.5, 0.9), corner_forces_n=(2.0, 10.0))
    rows += bs.point_force_cases(cells=SMALL_BLOCK, forces_n=(100.0,))
    assert_clean(rows)
    # 10 N on a corner (F / (E h^2) = 6.7) needs more than the default 50 iterations (the
    # benchmark's retry with 400 converges); every other case reaches its equilibrium
    assert outcomes(rows) == {
        "invert corner crush 0.5*thickness (prescribed)": "converged",
        "invert corner crush 0.9*thickness (prescribed)": "converged",
        "invert corner force 2N": "converged",
        "invert corner force 10N": "MaxIterationsReached",
        "point force 100N top centre": "converged",
    }
    by = {r.case: r for r in rows}
    assert "converged after" in by["invert corner force 10N"].note
    # the deepest prescribed crush starts from inverted tets (J < 0) ...
    assert [r.extra["start_min_J"] < 0 for r in rows if "crush" in r.case] == [False, True]
    # ... and the invertible model carries it, and the 100 N point force, to an equilibrium
    # with inverted tets (J < 0 < J_MIN), where the extended energy is still defined
    for case in ("invert corner crush 0.9*thickness (prescribed)", "point force 100N top centre"):
        assert by[case].min_J < 0.0 < J_MIN, (case, by[case].min_J)


def test_sliver_tets_converge_close_to_the_unperturbed_mesh():
    rows = bs.sliver_cases(cells=SMALL_BLOCK, count=3, strains=(0.01, 0.1))
    assert_clean(rows)
    for r in rows:
        assert r.min_radius_ratio < 0.01  # the mesh really has slivers
        assert r.converged, (r.case, r.outcome)
        # moving 3 interior nodes changes the discretization only locally: the top-face
        # mean displacement stays within the coarse mesh's discretization error (~ few %)
        assert r.error_vs_reference < 0.1, r.case


def test_near_zero_loads_match_linear_elasticity():
    loads = (1e-9, 1e-12, 1e-15)
    rows = {r.case: r for r in bs.tiny_load_cases(cells=SMALL_BLOCK, loads_n=loads)}
    assert_clean(rows.values())
    for load in loads:
        for kind in ("traction", "node"):
            r = rows[f"tiny load {load:.0e}N {kind}"]
            assert r.converged
            # the nonlinear correction is O(strain) ~ 1e-10 here; round-off ~ 1e-15. A solver
            # with an absolute residual floor returns u = 0 for the 1e-15 N load (error 1).
            assert r.error_vs_reference < 1e-8, r.case
            # tolerances are relative to the load, whatever its size (rtol = 1e-10)
            assert r.residual_N <= 1e-10 * load, r.case


def test_large_force_at_a_single_node():
    rows = bs.point_force_cases(cells=SMALL_BLOCK, forces_n=(1.0, 10.0, 100.0))
    assert_clean(rows)
    # the equilibrium is reached within the default 50 iterations up to 67 E h^2 (100 N)
    assert all(r.converged for r in rows), outcomes(rows)
    disp = [r.max_disp_m for r in rows]
    assert 0.0 < disp[0] < disp[1] < disp[2], disp   # a larger force moves the node further


@pytest.mark.parametrize("youngs_pa", [1e7, 1e3])
def test_force_lm_cost_never_increases(youngs_pa):
    row = bs.lm_force_case(youngs_pa, cells=(6, 6, 2))
    assert not row.outcome.startswith("crash"), row.note
    costs = row.extra["costs"]
    assert len(costs) >= 3
    # LM accepts a step only if it lowers the cost (gain ratio > 0): strictly decreasing
    assert all(b < a for a, b in zip(costs, costs[1:])), costs
    assert np.all(np.isfinite(row.extra["x"])) and row.extra["material_ok"]
    # the target is exactly reachable: the fit must remove almost all of the cost
    assert costs[-1] < 1e-4 * costs[0]
