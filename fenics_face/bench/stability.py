"""Numerical-stability study of the forward solver and the force optimizer.

    python -m fenics_face.bench.stability --out DIR [--quick]
    fenics-face bench stability --out DIR [--quick]

Runs the quasi-static Newton solver (``QuasiStaticSolver``) and the force
Levenberg–Marquardt fit on hard but legal inputs and records, per case, whether Newton
reached its tolerance (relative residual 1e-10) or which ``SolverError`` it raised, how
many iterations it took, the final residual (N) and the wall time, plus a case-specific
accuracy figure. Writes ``DIR/stability.csv`` (atomically) and prints the table.

Cases (all SI; meshes are structured boxes split 6 tets per hexahedron):

* ``poisson``: a 0.1 x 0.025 x 0.025 m cantilever clamped at x = 0 under a 0.01 N
  downward traction on its tip face, nu = 0.3 ... 0.499, on meshes h, h/2, h/3. The
  tip deflection (mean over the tip face) is compared with the h/3 P1 solution and, when
  scikit-fem is installed, with a P2 linear-elastic solution on the h/2 mesh (locking of
  P1 tetrahedra near incompressibility). The h and h/2 meshes are solved again with a P2
  displacement (``FleshModel(degree=2)``, rows ``poisson P2 ...``) against the same
  reference.
* ``youngs``: a 0.02 x 0.02 x 0.01 m block clamped at its bottom with a top traction,
  E = 1e2 ... 1e9 Pa; loads scaled with E (2 % nominal strain: the dimensionless
  displacement must not depend on E) and a fixed 0.1 N load.
* ``contrast``: the same block with per-tet E differing by 1e4 between neighbours (a
  checkerboard of hexes, alternating tets, a stiff central inclusion). Checked against
  the exact bound Pi*(all soft) <= Pi*(mixed) <= Pi*(all stiff) of the minimum potential.
* ``invert``: a prescribed displacement that crushes a top corner into the block, and
  large point forces at a corner node: elements pass J < J_MIN (the model's quadratic
  log extension) or invert (J < 0).
* ``sliver``: the block with interior nodes moved almost onto the opposite face of one
  of their tets (radius ratio < 0.01, dihedral angles < 1 degree).
* ``tiny_load``: loads of 1e-9 N and below, against the linear-elastic solution of the
  same mesh (the tangent at rest).
* ``point_force``: 1 ... 100 N on the top centre node.
* ``lm_force``: a force LM fit (``FaceProblem.force_map``) on a stiff (1e7 Pa) and a soft
  (1e3 Pa) slab; the cost of accepted iterates must never increase.
"""
from __future__ import annotations

import argparse
import csv
import io
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SolverError
from ..fem.compat import box_tet_mesh
from ..fem.tet_geometry import volume_ratios
from ..scene.tet_quality import tet_measures

#: Newton's relative residual tolerance used throughout (the solver's default).
RTOL = 1e-10

COLUMNS = ("case", "iterations", "residual_N", "time_s", "outcome", "error_vs_reference",
           "reference", "min_J", "max_disp_m", "min_radius_ratio", "note")


@dataclass
class Row:
    """One measured case. ``outcome`` is ``converged`` or the error class name."""

    case: str
    iterations: int = -1
    residual_N: float = math.nan
    time_s: float = math.nan
    outcome: str = ""
    error_vs_reference: float = math.nan
    reference: str = ""
    min_J: float = math.nan
    max_disp_m: float = math.nan
    min_radius_ratio: float = math.nan
    note: str = ""
    extra: dict = field(default_factory=dict, repr=False)  # raw values for the tests

    @property
    def converged(self) -> bool:
        return self.outcome == "converged"


# ----------------------------------------------------------------------------- meshes
def face_triangles(points: np.ndarray, tets: np.ndarray, on_face: np.ndarray) -> np.ndarray:
    """Boundary triangles (k, 3) whose three nodes all satisfy the node mask ``on_face``."""
    tris = []
    for skip in range(4):
        tri = np.delete(tets, skip, axis=1)
        tris.append(tri[np.all(on_face[tri], axis=1)])
    tri = np.concatenate(tris)
    return np.unique(np.sort(tri, axis=1), axis=0)


def traction_forces(points: np.ndarray, tri: np.ndarray, total: np.ndarray) -> np.ndarray:
    """Consistent P1 nodal forces (N, 3) of a uniform traction with resultant ``total`` (N)."""
    X = points[tri]
    areas = 0.5 * np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1)
    t = np.asarray(total, float) / areas.sum()
    f = np.zeros((len(points), 3))
    for k in range(3):
        np.add.at(f, tri[:, k], (areas / 3.0)[:, None] * t)
    return f


def face_mean(points: np.ndarray, tri: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Area-weighted mean over the triangles of a P1 nodal field (exact for P1)."""
    X = points[tri]
    areas = 0.5 * np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1)
    return (areas[:, None] * values[tri].mean(axis=1)).sum(axis=0) / areas.sum()


# ----------------------------------------------------------------------------- runner
RETRY_ITERATIONS = 400


def _record_failure(row, exc: SolverError, t0: float) -> None:
    """Fill ``row`` for a solve that stopped with a named SolverError."""
    row.time_s = time.perf_counter() - t0
    row.outcome = type(exc).__name__
    row.iterations = max(len(exc.history) - 1, 0)
    row.residual_N = exc.history[-1] if exc.history else math.nan
    row.note = str(exc)[:120]


def _solve_row(name: str, model, fixed: np.ndarray, forces_nodal=None, *, prescribed_nodal=None,
               max_iterations: int = 50, retry: bool = True):
    """Solve once; returns (Row, u_nodal or None). Never lets a raw exception escape.

    A MaxIterationsReached at the default cap of 50 is retried once with a cap of
    RETRY_ITERATIONS; the row keeps the first outcome and notes the retry's.
    """
    from ..errors import MaxIterationsReached
    from ..solvers.quasi_static import QuasiStaticSolver

    row = Row(name)
    t0 = time.perf_counter()
    try:
        solver = QuasiStaticSolver(model, fixed)
        f = None if forces_nodal is None else model.to_dofs(forces_nodal)
        p = None if prescribed_nodal is None else model.to_dofs(prescribed_nodal)
        res = solver.solve(f, prescribed=p, rtol=RTOL, max_iterations=max_iterations)
    except SolverError as exc:
        _record_failure(row, exc, t0)
        if retry and isinstance(exc, MaxIterationsReached):
            again, _ = _solve_row(name, model, fixed, forces_nodal, prescribed_nodal=prescribed_nodal,
                                  max_iterations=RETRY_ITERATIONS, retry=False)
            row.extra["retry"] = again
            row.note = (f"with max_iterations={RETRY_ITERATIONS}: {again.outcome} after "
                        f"{again.iterations} iterations, residual {again.residual_N:.3g} N"
                        + (f", min J {again.min_J:.3g}" if again.converged else ""))
        return row, None
    except Exception as exc:  # a core bug: recorded, not raised, so the study completes
        row.time_s = time.perf_counter() - t0
        row.outcome = f"crash:{type(exc).__name__}"
        row.note = str(exc)[:160]
        return row, None
    row.time_s = time.perf_counter() - t0
    row.iterations = res.iterations
    row.residual_N = res.residual_history[-1]
    u = model.to_nodal(res.u)
    if not np.all(np.isfinite(u)):
        row.outcome = "NaN"
        return row, None
    row.outcome = "converged"
    row.max_disp_m = float(np.linalg.norm(u, axis=1).max())
    J = volume_ratios(model.points, model.tets, u)
    row.min_J = float(J.min())
    row.extra["potential_J"] = model.energy() - float((forces_nodal if forces_nodal is not None
                                                        else np.zeros_like(u)).ravel() @ u.ravel())
    row.extra["residual_history"] = list(res.residual_history)
    return row, u


def _add_note(row: Row, text: str) -> None:
    row.note = "; ".join(t for t in (text, row.note) if t)


def _model(points, tets, E, nu):
    from ..fem.model import FleshModel, Material

    return FleshModel(points, tets, Material.uniform(len(tets), E, nu))


# ----------------------------------------------------------------------------- cases
CANTILEVER = ((0.0, 0.0, 0.0), (0.1, 0.025, 0.025))
CANTILEVER_LOAD_N = np.array([0.0, 0.0, -0.01])
POISSON_RATIOS = (0.3, 0.45, 0.49, 0.499)
FLESH_E = 6.0e4


def _cantilever(n: int):
    points, tets = box_tet_mesh(CANTILEVER, (4 * n, n, n))
    L = CANTILEVER[1][0]
    tip = face_triangles(points, tets, np.abs(points[:, 0] - L) < 1e-9)
    fixed = np.flatnonzero(points[:, 0] < 1e-9)
    return points, tets, fixed, tip


def p2_cantilever_tip(n: int, nu: float, E: float = FLESH_E) -> float | None:
    """Tip deflection (m, mean over the tip face) of the P2 linear-elastic cantilever on a
    (4n, n, n) mesh with scikit-fem (``skfem_reference.linear_p2_cantilever_tip``), or None
    if scikit-fem is not installed."""
    try:
        from .skfem_reference import linear_p2_cantilever_tip
    except ImportError as exc:
        if exc.name != "skfem":
            raise
        return None
    return linear_p2_cantilever_tip(CANTILEVER, (4 * n, n, n), CANTILEVER_LOAD_N, E, nu)


def _tip_mean(model, points, tip, u_dofs) -> float:
    """Tip-face mean of u_z for a field of degree <= 2: on a straight triangle the mean of a
    quadratic is the mean of its three edge-midpoint values (sampled through the skin
    sampling operator, i.e. the model's own basis)."""
    from ..fem.skin_sampling import build_sampling_operator

    X = points[tip]
    midpoints = 0.5 * (X + np.roll(X, -1, axis=1))                        # (T, 3 edges, 3)
    sampler = build_sampling_operator(model, midpoints.reshape(-1, 3))
    sampled = sampler.positions(u_dofs)
    uz = (sampled - midpoints.reshape(-1, 3))[:, 2].reshape(-1, 3).mean(axis=1)
    areas = 0.5 * np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1)
    return float((areas * uz).sum() / areas.sum())


def _p2_cantilever_row(name: str, n: int, nu: float) -> Row:
    """The nonlinear cantilever with P2 displacement (FleshModel degree 2) on the (4n, n, n)
    mesh, the tip load on the vertex nodes as for P1. min_J is that of the vertex
    displacements (the P1 interpolant); max_disp is over every node (edges included)."""
    from ..fem.model import FleshModel, Material
    from ..solvers.quasi_static import QuasiStaticSolver

    points, tets, fixed, tip = _cantilever(n)
    row = Row(name)
    t0 = time.perf_counter()
    try:
        model = FleshModel(points, tets, Material.uniform(len(tets), FLESH_E, nu), degree=2)
        f = model.to_dofs(traction_forces(points, tip, CANTILEVER_LOAD_N))
        res = QuasiStaticSolver(model, fixed).solve(f, rtol=RTOL)
    except SolverError as exc:
        _record_failure(row, exc, t0)
        return row
    row.time_s = time.perf_counter() - t0
    row.iterations, row.residual_N = res.iterations, res.residual_history[-1]
    if not np.all(np.isfinite(res.u)):
        row.outcome = "NaN"
        return row
    row.outcome = "converged"
    row.max_disp_m = float(np.linalg.norm(res.u.reshape(-1, 3), axis=1).max())
    row.min_J = float(volume_ratios(points, tets, model.to_nodal(res.u)).min())
    row.extra["tip_m"] = _tip_mean(model, points, tip, res.u)
    row.extra["residual_history"] = list(res.residual_history)
    return row


def poisson_sweep(levels=(3, 6, 9), ratios=POISSON_RATIOS, p2_level: int | None = 6,
                  p2_levels=None) -> list[Row]:
    """Cantilever at each nu on meshes (4n, n, n) for n in ``levels``; the last is the reference.

    ``p2_levels`` (default: the two coarsest levels) are solved again with a P2
    displacement (rows ``poisson P2 ...``), compared with the same P2 linear reference."""
    p2_levels = tuple(levels[:2]) if p2_levels is None else tuple(p2_levels)
    meshes = {n: _cantilever(n) for n in levels}
    n_ref = levels[-1]
    coarse = meshes[levels[0]][0]
    rows = []
    for nu in ratios:
        sols = {}
        level_rows = {}
        for n in levels:
            points, tets, fixed, tip = meshes[n]
            h_mm = 1e3 * CANTILEVER[1][1] / n
            model = _model(points, tets, FLESH_E, nu)
            f = traction_forces(points, tip, CANTILEVER_LOAD_N)
            row, u = _solve_row(f"poisson nu={nu} h={h_mm:.2f}mm", model, fixed, f)
            if u is not None:
                row.extra["tip_m"] = float(face_mean(points, tip, u)[2])
                # displacement at the coarse mesh's nodes (present in every refinement)
                idx = _match_nodes(coarse, points)
                sols[n] = u[idx]
            level_rows[n] = row
            rows.append(row)
        p2 = p2_cantilever_tip(p2_level, nu) if p2_level else None
        ref = level_rows[n_ref]
        for n in levels:
            row = level_rows[n]
            if not row.converged:
                continue
            notes = [f"tip {1e3 * row.extra['tip_m']:.4f} mm"]
            if ref.converged and n != n_ref:
                row.error_vs_reference = abs(row.extra["tip_m"] / ref.extra["tip_m"] - 1.0)
                row.reference = f"P1 h/{n_ref // levels[0]} tip"
                l2 = np.linalg.norm(sols[n] - sols[n_ref]) / np.linalg.norm(sols[n_ref])
                row.extra["l2_common"] = float(l2)
                notes.append(f"L2 at common nodes vs h/{n_ref // levels[0]} {l2:.3g}")
            if p2 is not None:
                row.extra["error_vs_p2"] = abs(row.extra["tip_m"] / p2 - 1.0)
                notes.append(f"vs P2 linear (h/{p2_level // levels[0]}, tip {1e3 * p2:.4f} mm) "
                             f"{row.extra['error_vs_p2']:.3g}")
                if n == n_ref:
                    row.error_vs_reference = row.extra["error_vs_p2"]
                    row.reference = f"P2 linear h/{p2_level // levels[0]} tip"
            row.note = "; ".join(notes)
        for n in p2_levels:
            h_mm = 1e3 * CANTILEVER[1][1] / n
            row = _p2_cantilever_row(f"poisson P2 nu={nu} h={h_mm:.2f}mm", n, nu)
            rows.append(row)
            if not row.converged:
                continue
            notes = [f"P2 nonlinear; tip {1e3 * row.extra['tip_m']:.4f} mm"]
            if p2 is not None:
                row.extra["error_vs_p2"] = abs(row.extra["tip_m"] / p2 - 1.0)
                row.error_vs_reference = row.extra["error_vs_p2"]
                row.reference = f"P2 linear h/{p2_level // levels[0]} tip"
                p1 = level_rows.get(n)
                if p1 is not None and "error_vs_p2" in p1.extra:
                    notes.append(f"P1 on this mesh {p1.extra['error_vs_p2']:.3g}")
            row.note = "; ".join(notes)
    return rows


def _match_nodes(coarse: np.ndarray, fine: np.ndarray) -> np.ndarray:
    """Index in ``fine`` of each ``coarse`` point (the meshes are nested at these nodes)."""
    from scipy.spatial import cKDTree

    d, idx = cKDTree(fine).query(coarse)
    if d.max() > 1e-9:
        raise ValueError("coarse nodes are not nodes of the refined mesh")
    return idx


BLOCK = ((0.0, 0.0, 0.0), (0.02, 0.02, 0.01))
BLOCK_NU = 0.45
LOAD_DIRECTION = np.array([0.3, 0.2, -1.0]) / np.linalg.norm([0.3, 0.2, -1.0])
YOUNGS_VALUES = (1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9)
FIXED_LOAD_N = 0.1
SCALED_STRAIN = 0.02


def _block(cells):
    points, tets = box_tet_mesh(BLOCK, cells)
    lz = BLOCK[1][2]
    top = face_triangles(points, tets, np.abs(points[:, 2] - lz) < 1e-12)
    fixed = np.flatnonzero(points[:, 2] < 1e-12)
    return points, tets, fixed, top


def _top_area():
    (x0, y0, _), (x1, y1, _) = BLOCK
    return (x1 - x0) * (y1 - y0)


def youngs_sweep(cells=(6, 6, 3), values=YOUNGS_VALUES) -> list[Row]:
    points, tets, fixed, top = _block(cells)
    rows = []
    scaled = {}
    for E in values:
        f = traction_forces(points, top, SCALED_STRAIN * E * _top_area() * LOAD_DIRECTION)
        row, u = _solve_row(f"youngs E={E:.0e}Pa load=E-scaled", _model(points, tets, E, BLOCK_NU), fixed, f)
        if u is not None:
            scaled[E] = u  # Psi is linear in E at fixed nu: u(c E, E) does not depend on E
        rows.append(row)
    E_ref = 1e5 if 1e5 in scaled else next(iter(scaled), None)
    for row, E in zip(rows, values):
        if E in scaled and E_ref is not None and E != E_ref:
            row.error_vs_reference = float(np.linalg.norm(scaled[E] - scaled[E_ref]) / np.linalg.norm(scaled[E_ref]))
            row.reference = f"u at E={E_ref:.0e}"
    for E in values:
        f = traction_forces(points, top, FIXED_LOAD_N * LOAD_DIRECTION)
        row, u = _solve_row(f"youngs E={E:.0e}Pa load={FIXED_LOAD_N}N", _model(points, tets, E, BLOCK_NU), fixed, f)
        _add_note(row, f"nominal strain {FIXED_LOAD_N / (E * _top_area()):.2g}")
        rows.append(row)
    return rows


def contrast_patterns(points: np.ndarray, tets: np.ndarray, cells) -> dict[str, np.ndarray]:
    """Boolean 'stiff' masks per tet: hex checkerboard, alternating tets, central inclusion."""
    lo, hi = np.asarray(BLOCK[0]), np.asarray(BLOCK[1])
    centroid = points[tets].mean(axis=1)
    ijk = np.floor((centroid - lo) / (hi - lo) * np.asarray(cells)).astype(int)
    rel = (centroid - lo) / (hi - lo)
    return {
        "checkerboard-hex": (ijk.sum(axis=1) % 2) == 0,
        "alternating-tets": (np.arange(len(tets)) % 2) == 0,
        "inclusion": np.all(np.abs(rel - 0.5) < 0.25, axis=1),
    }


def _contrast_fraction(tets: np.ndarray, stiff: np.ndarray) -> float:
    """Fraction of interior faces between a stiff and a soft tet."""
    faces = np.concatenate([np.sort(np.delete(tets, k, axis=1), axis=1) for k in range(4)])
    owner = np.tile(np.arange(len(tets)), 4)
    order = np.lexsort(faces.T[::-1])
    faces, owner = faces[order], owner[order]
    same = np.all(faces[1:] == faces[:-1], axis=1)
    a, b = owner[:-1][same], owner[1:][same]
    return float(np.mean(stiff[a] != stiff[b]))


def contrast_cases(cells=(8, 8, 4), contrast: float = 1e4) -> list[Row]:
    from fenics_face.forms import lame_from_youngs

    from ..fem.model import FleshModel, Material

    points, tets, fixed, top = _block(cells)
    f = traction_forces(points, top, 0.01 * FLESH_E * _top_area() * LOAD_DIRECTION)
    mu, lam = lame_from_youngs(FLESH_E, BLOCK_NU)
    bounds = {}
    rows = []
    for label, scale in (("all-soft", 1.0), ("all-stiff", contrast)):
        row, u = _solve_row(f"contrast {label} E={FLESH_E * scale:.0e}Pa",
                            _model(points, tets, FLESH_E * scale, BLOCK_NU), fixed, f)
        bounds[label] = row.extra.get("potential_J", math.nan)
        rows.append(row)
    for name, stiff in contrast_patterns(points, tets, cells).items():
        factor = np.where(stiff, contrast, 1.0)
        model = FleshModel(points, tets, Material(mu * factor, lam * factor))
        row, u = _solve_row(f"contrast {contrast:.0e} {name}", model, fixed, f)
        frac = _contrast_fraction(tets, stiff)
        _add_note(row, f"{100 * frac:.0f}% of interior faces stiff-soft")
        if row.converged:
            pot = row.extra["potential_J"]
            lo_, hi_ = bounds["all-soft"], bounds["all-stiff"]
            row.extra["bounds"] = (lo_, pot, hi_)
            # how far inside [Pi_soft, Pi_stiff] the mixed potential lies (0..1 when the bound holds)
            row.error_vs_reference = (pot - lo_) / (hi_ - lo_)
            row.reference = "(Pi-Pi_soft)/(Pi_stiff-Pi_soft) in [0,1]"
        rows.append(row)
    return rows


def inversion_cases(cells=(6, 6, 3), crush_fractions=(0.5, 0.9), corner_forces_n=(2.0, 10.0, 50.0)) -> list[Row]:
    from fenics_face.forms import J_MIN

    points, tets, fixed, top = _block(cells)
    hi = np.asarray(BLOCK[1])
    corner = int(np.argmin(np.linalg.norm(points - hi, axis=1)))
    rows = []
    for frac in crush_fractions:
        # the corner is pushed diagonally into the block by frac of its thickness, per axis
        p = np.zeros((len(points), 3))
        p[corner] = -frac * hi[2] * np.array([1.0, 1.0, 1.0])
        model = _model(points, tets, FLESH_E, BLOCK_NU)
        J0 = volume_ratios(points, tets, p).min()
        row, u = _solve_row(f"invert corner crush {frac:g}*thickness (prescribed)", model,
                            np.append(fixed, corner), prescribed_nodal=p)
        _add_note(row, f"start min J {J0:.3g}; J_MIN {J_MIN}")
        row.extra["start_min_J"] = float(J0)
        row.extra["below_j_min"] = bool(row.converged and row.min_J < J_MIN)
        rows.append(row)
    for F in corner_forces_n:
        f = np.zeros((len(points), 3))
        f[corner] = -F * np.ones(3) / math.sqrt(3.0)
        model = _model(points, tets, FLESH_E, BLOCK_NU)
        row, u = _solve_row(f"invert corner force {F:g}N", model, fixed, f)
        h = BLOCK[1][0] / cells[0]
        _add_note(row, f"F/(E h^2) = {F / (FLESH_E * h * h):.3g}")
        rows.append(row)
    return rows


def point_force_cases(cells=(6, 6, 3), forces_n=(1.0, 10.0, 100.0)) -> list[Row]:
    points, tets, fixed, top = _block(cells)
    hi = np.asarray(BLOCK[1])
    centre = int(np.argmin(np.linalg.norm(points - [hi[0] / 2, hi[1] / 2, hi[2]], axis=1)))
    h = BLOCK[1][0] / cells[0]
    rows = []
    for F in forces_n:
        f = np.zeros((len(points), 3))
        f[centre] = [0.0, 0.0, -F]
        row, u = _solve_row(f"point force {F:g}N top centre", _model(points, tets, FLESH_E, BLOCK_NU), fixed, f)
        _add_note(row, f"F/(E h^2) = {F / (FLESH_E * h * h):.3g}")
        rows.append(row)
    return rows


def make_slivers(points: np.ndarray, tets: np.ndarray, fixed_mask: np.ndarray, count: int,
                 height_fraction: float = 1e-3, seed: int = 0) -> tuple[np.ndarray, list[int]]:
    """Move ``count`` interior nodes to ``height_fraction`` of their height above the opposite
    face of one of their tets (keeping every tet positive), making that tet a sliver."""
    rng = np.random.default_rng(seed)
    pts = points.copy()
    lo, hi = points.min(axis=0), points.max(axis=0)
    interior = np.flatnonzero(np.all((points > lo + 1e-9) & (points < hi - 1e-9), axis=1) & ~fixed_mask)
    moved: list[int] = []
    touched = np.zeros(len(points), dtype=bool)
    for node in rng.permutation(interior):
        if len(moved) == count:
            break
        if touched[node]:
            continue
        star = np.flatnonzero(np.any(tets == node, axis=1))
        for e in rng.permutation(star):
            others = [v for v in tets[e] if v != node]
            a, b, c = pts[others]
            n = np.cross(b - a, c - a)
            n /= np.linalg.norm(n)
            height = float((pts[node] - a) @ n)
            # keep the in-plane position: only the normal distance shrinks
            trial = pts.copy()
            trial[node] = pts[node] - (1.0 - height_fraction) * height * n
            X = trial[tets[star]]
            vol = np.linalg.det(X[:, 1:] - X[:, :1])
            vol0 = np.linalg.det(pts[tets[star]][:, 1:] - pts[tets[star]][:, :1])
            if np.all(np.sign(vol) == np.sign(vol0)):
                pts = trial
                moved.append(int(node))
                touched[np.unique(tets[star])] = True
                break
    return pts, moved


def sliver_cases(cells=(6, 6, 3), count: int = 6, strains=(0.01, 0.1)) -> list[Row]:
    points, tets, fixed, top = _block(cells)
    fixed_mask = np.zeros(len(points), dtype=bool)
    fixed_mask[fixed] = True
    pts, moved = make_slivers(points, tets, fixed_mask, count)
    _, dih, _, rr = tet_measures(pts, tets)
    rows = []
    for strain in strains:
        f = traction_forces(points, top, strain * FLESH_E * _top_area() * LOAD_DIRECTION)
        _, u_ok = _solve_row("base", _model(points, tets, FLESH_E, BLOCK_NU), fixed, f)
        row, u = _solve_row(f"sliver x{len(moved)} strain {strain:g}", _model(pts, tets, FLESH_E, BLOCK_NU), fixed, f)
        row.min_radius_ratio = float(rr.min())
        _add_note(row, f"{int(np.sum(rr < 0.01))} tets with radius ratio < 0.01; min dihedral {dih.min():.3g} deg")
        if u is not None and u_ok is not None:
            row.error_vs_reference = float(np.linalg.norm(face_mean(points, top, u) - face_mean(points, top, u_ok))
                                           / np.linalg.norm(face_mean(points, top, u_ok)))
            row.reference = "top-face mean disp, unperturbed mesh"
        rows.append(row)
    return rows


def tiny_load_cases(cells=(6, 6, 3), loads_n=(1e-9, 1e-12, 1e-15)) -> list[Row]:
    """Near-zero loads against the linear solution K0^-1 f of the same mesh."""
    import scipy.sparse.linalg as spla

    points, tets, fixed, top = _block(cells)
    model = _model(points, tets, FLESH_E, BLOCK_NU)
    model.set_displacement(np.zeros(model.num_dofs))
    K0 = model.tangent_scipy().tocsc()
    free = np.ones(model.num_dofs, dtype=bool)
    free[model.node_dofs(fixed)] = False
    lu = spla.splu(K0[free][:, free])
    hi = np.asarray(BLOCK[1])
    centre = int(np.argmin(np.linalg.norm(points - [hi[0] / 2, hi[1] / 2, hi[2]], axis=1)))
    rows = []
    for load in loads_n:
        for kind in ("traction", "node"):
            if kind == "traction":
                f = traction_forces(points, top, load * LOAD_DIRECTION)
            else:
                f = np.zeros((len(points), 3))
                f[centre] = load * LOAD_DIRECTION
            fd = model.to_dofs(f)
            u_lin = np.zeros(model.num_dofs)
            u_lin[free] = lu.solve(fd[free])
            row, u = _solve_row(f"tiny load {load:.0e}N {kind}", model, fixed, f)
            if u is not None:
                ul = model.to_nodal(u_lin)
                row.error_vs_reference = float(np.linalg.norm(u - ul) / np.linalg.norm(ul))
                row.reference = "linear elastic K0^-1 f"
                _add_note(row, f"final residual / norm(f) = {row.residual_N / np.linalg.norm(fd):.2g}")
            rows.append(row)
    return rows


SLAB = ((0.0, 0.0, 0.0), (0.04, 0.04, 0.01))


def lm_force_case(E: float, cells=(8, 8, 2), skin_n: int = 12, iterations: int = 10, seed: int = 1) -> Row:
    """Force LM (dense Jacobian) on a slab whose target was made by known forces."""
    from ..fem.skin_sampling import build_sampling_operator
    from ..optimize.formulation import PAPER
    from ..optimize.forward_maps import FaceProblem
    from ..optimize.observations import SkinObservation
    from ..solvers.levenberg_marquardt import CONVERGED_STATUSES, levenberg_marquardt
    from ..solvers.quasi_static import QuasiStaticSolver

    t0 = time.perf_counter()
    points, tets = box_tet_mesh(SLAB, cells)
    (x0, y0, _), (x1, y1, z1) = SLAB
    fixed = np.flatnonzero(points[:, 2] < 1e-12)
    g = np.linspace(x0 + 1e-3, x1 - 1e-3, skin_n)
    gx, gy = np.meshgrid(g, np.linspace(y0 + 1e-3, y1 - 1e-3, skin_n))
    skin = np.column_stack([gx.ravel(), gy.ravel(), np.full(skin_n * skin_n, z1 - 1e-4)])
    tri = np.array([[i * skin_n + j, i * skin_n + j + 1, (i + 1) * skin_n + j + 1]
                    for i in range(skin_n - 1) for j in range(skin_n - 1)]
                   + [[i * skin_n + j, (i + 1) * skin_n + j + 1, (i + 1) * skin_n + j]
                      for i in range(skin_n - 1) for j in range(skin_n - 1)], dtype=np.int64)
    model = _model(points, tets, E, 0.4)
    solver = QuasiStaticSolver(model, fixed)
    sampler = build_sampling_operator(model, skin)
    obs = SkinObservation(sampler, tri, 0.002)
    rng = np.random.default_rng(seed)
    top = np.flatnonzero((points[:, 2] > z1 - 1e-9) & (np.abs(points[:, 0] - 0.02) < 0.012)
                         & (np.abs(points[:, 1] - 0.02) < 0.012))
    nodes = np.sort(rng.choice(top, 3, replace=False))
    # point forces on the nodes, as the force map of the paper's formulation
    probe = FaceProblem(model, solver, obs, {}, optimized_tets=np.zeros(len(tets), dtype=bool),
                        formulation=PAPER)
    f_true = np.zeros((len(points), 3))
    f_true[nodes] = 0.5 * probe.force_scale * rng.normal(size=(3, 3))  # ~0.5 mm motion
    u_true = solver.solve(model.to_dofs(f_true), rtol=RTOL).u
    target = sampler.positions(u_true)
    problem = FaceProblem(model, solver, obs, {"T": target}, optimized_tets=np.zeros(len(tets), dtype=bool),
                          formulation=PAPER)
    state = problem.targets["T"]
    residual, jacobian, _ = problem.force_map(state, nodes)
    row = Row(f"lm_force E={E:.0e}Pa")
    try:
        res = levenberg_marquardt(residual, jacobian, np.zeros(3 * len(nodes)), rtol=1e-12, atol=1e-20,
                                  regularization=1e-4, max_iterations=iterations)
    except Exception as exc:  # a core bug: recorded, not raised
        row.outcome = f"crash:{type(exc).__name__}"
        row.note = str(exc)[:160]
        row.time_s = time.perf_counter() - t0
        return row
    costs = [h["cost"] for h in res.history]
    row.time_s = time.perf_counter() - t0
    row.iterations = res.iterations
    row.residual_N = state.result.residual_history[-1] if state.result is not None else math.nan
    row.outcome = "converged" if res.status in CONVERGED_STATUSES else f"lm_{res.status}"
    z_true = f_true[nodes].reshape(-1) / problem.force_scale
    row.error_vs_reference = float(np.linalg.norm(res.x - z_true) / np.linalg.norm(z_true))
    row.reference = "recovered vs true forces"
    increases = sum(b > a for a, b in zip(costs, costs[1:]))
    row.note = (f"cost {costs[0]:.3g} -> {costs[-1]:.3g} over {res.accepted} accepted steps; "
                f"{increases} increases; status {res.status}")
    row.extra.update(costs=costs, x=res.x, status=res.status, force_scale=problem.force_scale,
                     material_ok=bool(np.all(model.material.mu > 0) and np.all(model.material.lam > 0)))
    return row


# ----------------------------------------------------------------------------- output
def _fmt(value) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return ""
        return f"{value:.3g}"
    return str(value)


def to_csv(rows: list[Row]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([repr(getattr(r, c)) if isinstance(getattr(r, c), float) and not math.isnan(getattr(r, c))
                    else ("" if isinstance(getattr(r, c), float) else getattr(r, c)) for c in COLUMNS])
    return buf.getvalue()


def to_text(rows: list[Row], markdown: bool = False) -> str:
    cols = COLUMNS[:-1] if not markdown else COLUMNS
    table = [[_fmt(getattr(r, c)) for c in cols] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(t) + " |" for t in table]
        return "\n".join(lines) + "\n"
    widths = [max(len(c), *(len(t[i]) for t in table)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths))]
    lines += ["  ".join(v.ljust(w) for v, w in zip(t, widths)) for t in table]
    return "\n".join(lines) + "\n"


def run_all(quick: bool = False, log=print) -> list[Row]:
    if quick:
        plan = [
            ("poisson", lambda: poisson_sweep(levels=(2, 4, 6), p2_level=4)),
            ("youngs", lambda: youngs_sweep(cells=(4, 4, 2))),
            ("contrast", lambda: contrast_cases(cells=(4, 4, 2))),
            ("invert", lambda: inversion_cases(cells=(4, 4, 2))),
            ("sliver", lambda: sliver_cases(cells=(4, 4, 2), count=3)),
            ("tiny_load", lambda: tiny_load_cases(cells=(4, 4, 2))),
            ("point_force", lambda: point_force_cases(cells=(4, 4, 2))),
            ("lm_force", lambda: [lm_force_case(1e7, cells=(6, 6, 2)), lm_force_case(1e3, cells=(6, 6, 2))]),
        ]
    else:
        plan = [
            ("poisson", lambda: poisson_sweep()),
            ("youngs", lambda: youngs_sweep()),
            ("contrast", lambda: contrast_cases()),
            ("invert", lambda: inversion_cases()),
            ("sliver", lambda: sliver_cases()),
            ("tiny_load", lambda: tiny_load_cases()),
            ("point_force", lambda: point_force_cases()),
            ("lm_force", lambda: [lm_force_case(1e7), lm_force_case(1e3)]),
        ]
    rows: list[Row] = []
    for name, fn in plan:
        t0 = time.perf_counter()
        out = fn()
        log(f"[{name}] {len(out)} cases, {time.perf_counter() - t0:.1f} s")
        rows += out
    return rows


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog or "fenics-face bench stability",
        description="Numerical-stability study: Newton outcome, iterations, final residual and an "
                    "accuracy figure for nearly incompressible, very soft/stiff, high-contrast, "
                    "inverting, sliver, near-zero and point-load cases, plus force-LM cost "
                    "monotonicity. Writes DIR/stability.csv.")
    p.add_argument("--out", required=True, help="output folder for stability.csv")
    p.add_argument("--quick", action="store_true", help="coarser meshes (about 10x faster)")
    p.add_argument("--markdown", action="store_true", help="also print the table as Markdown")
    return p


def main(argv=None, prog: str | None = None) -> int:
    from ..atomic_files import write_text

    args = build_parser(prog).parse_args(argv)
    t0 = time.perf_counter()
    rows = run_all(quick=args.quick)
    out = Path(args.out) / "stability.csv"
    write_text(out, to_csv(rows))
    print(to_text(rows))
    if args.markdown:
        print(to_text(rows, markdown=True))
    bad = [r.case for r in rows if r.outcome.startswith(("crash", "NaN"))]
    print(f"{len(rows)} cases in {time.perf_counter() - t0:.1f} s; wrote {out}")
    if bad:
        print(f"core failures (crash or NaN): {', '.join(bad)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m fenics_face.bench.stability"))
