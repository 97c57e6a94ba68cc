"""Is a fitted state a plausible piece of flesh? The health report of an optimization result.

Per target: the smallest tet volume ratio J = det F (corner-based, ``tet_geometry``), the
number of inverted tets (J <= 0) and of crushed ones (J < CRUSHED_J), the largest principal
stretch and the number of torn tets (stretched beyond TORN_STRETCH), the largest control
force (N), how lumpy the skin is against the sculpt (``surface_laplacian``), and the
largest flesh displacement against the sculpt's largest skin move (flesh under a skin
moves less than it, or little more: a node far beyond is flesh the fit has torn loose);
and, where the caller has the model (``fenics-face optimize``, not ``check``), the number
of unstable modes of the state with its control sites held (``unstable_modes_sites_held``). For the
material: the ranges of mu, lambda (Pa) and nu over all tets, and of mu against its
start. For a scene with a mouth (``contact_health``): the number of intersecting skin
edge / triangle pairs of the fitted skin (``skin_self_intersections``) and, with teeth, the
deepest skin vertex inside the posed teeth (``teeth_penetration_mm``); any of either is a
problem. ``problems`` lists, in words, every figure outside soft-tissue plausibility, so
that a caller can print them loudly; an empty list is a healthy state.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ..fem.tet_geometry import largest_stretches, volume_ratios
from ..optimize.surface_laplacian import laplacian_error_ratio

#: a tet whose volume ratio falls below this is crushed (70 % of its volume gone)
CRUSHED_J = 0.3
#: a tet stretched beyond this in some direction is torn
TORN_STRETCH = 3.0
#: a flesh node moving more than this times the sculpt's largest skin move is implausible
FLESH_OVER_SKIN = 1.5
#: soft tissue: nu inside this range (P1 tets lock towards 0.5), mu within this factor of its start
NU_RANGE = (0.3, 0.49)
MU_FACTOR = 10.0


TARGET_KEYS = ("min_J", "inverted_tets", "tets_below_J_0_3", "max_stretch", "tets_above_stretch_3",
               "largest_control_force_n", "laplacian_error_ratio", "max_flesh_displacement_m",
               "max_sculpt_displacement_m")
OPTIONAL_TARGET_KEYS = ("unstable_modes_sites_held",      # where the model was at hand
                        "largest_site_reaction_n",        # held kernel sites: the hold beyond the kernel load
                        "skin_self_intersections",        # a scene with contact or teeth (contact_health)
                        "teeth_penetration_mm")           # a scene with teeth
MATERIAL_KEYS = ("mu_pa", "lambda_pa", "nu", "mu_over_start")


def _span(a) -> list[float]:
    return [float(np.min(a)), float(np.max(a))]


def target_health(points: np.ndarray, tets: np.ndarray, u_nodal: np.ndarray, forces: np.ndarray,
                  rest_skin: np.ndarray, target_skin: np.ndarray, simulated_skin: np.ndarray,
                  skin_triangles: np.ndarray) -> dict:
    """Health figures of one target's state.

    Parameters
    ----------
    points : numpy.ndarray
        Rest node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Node indices per tet, shape (T, 4).
    u_nodal : numpy.ndarray
        Vertex displacements (m), shape (N, 3).
    forces : numpy.ndarray
        Control forces (N), shape (k, 3).
    rest_skin, target_skin, simulated_skin : numpy.ndarray
        Skin vertices at rest, sculpted and simulated (m), shape (n, 3) each.
    skin_triangles : numpy.ndarray
        The skin's triangles, shape (t, 3).

    Returns
    -------
    dict
        min_J, inverted_tets, tets_below_J_0_3, max_stretch, tets_above_stretch_3,
        largest_control_force_n, laplacian_error_ratio, max_flesh_displacement_m,
        max_sculpt_displacement_m.
    """
    J = volume_ratios(points, tets, u_nodal)
    stretch = largest_stretches(points, tets, u_nodal)
    f = np.linalg.norm(np.asarray(forces).reshape(-1, 3), axis=1)
    return {
        "min_J": float(J.min()),
        "inverted_tets": int(np.count_nonzero(J <= 0.0)),
        "tets_below_J_0_3": int(np.count_nonzero(J < CRUSHED_J)),
        "max_stretch": float(stretch.max()),
        "tets_above_stretch_3": int(np.count_nonzero(stretch > TORN_STRETCH)),
        "largest_control_force_n": float(f.max(initial=0.0)),
        "laplacian_error_ratio": laplacian_error_ratio(rest_skin, target_skin, simulated_skin, skin_triangles),
        "max_flesh_displacement_m": float(np.linalg.norm(u_nodal, axis=1).max()),
        "max_sculpt_displacement_m": float(np.linalg.norm(np.asarray(target_skin) - rest_skin, axis=1).max()),
    }


def material_health(mu: np.ndarray, lam: np.ndarray, mu_start: np.ndarray) -> dict:
    """The ranges of a fitted material.

    Parameters
    ----------
    mu, lam : numpy.ndarray
        Per-tet Lamé parameters (Pa).
    mu_start : numpy.ndarray
        The start shear modulus per tet (Pa).

    Returns
    -------
    dict
        mu_pa, lambda_pa, nu and mu_over_start, each [min, max].
    """
    nu = lam / (2.0 * (lam + mu))
    return {"mu_pa": _span(mu), "lambda_pa": _span(lam), "nu": _span(nu), "mu_over_start": _span(mu / mu_start)}


def problems(health: dict) -> list[str]:
    """Every figure of a health report that is not plausible flesh.

    Parameters
    ----------
    health : dict
        ``{"targets": {name: target_health(...)}, "material": material_health(...)}``.

    Returns
    -------
    list of str
        One sentence per implausible figure; empty when healthy.
    """
    out = []
    for name, h in health["targets"].items():
        if h["inverted_tets"]:
            out.append(f"{name}: {h['inverted_tets']} tets are INVERTED (min J = {h['min_J']:.3f})")
        if h["tets_below_J_0_3"]:
            out.append(f"{name}: {h['tets_below_J_0_3']} tets are crushed below J = {CRUSHED_J} "
                       f"(min J = {h['min_J']:.3f})")
        if h["tets_above_stretch_3"]:
            out.append(f"{name}: {h['tets_above_stretch_3']} tets are torn, stretched beyond {TORN_STRETCH:g} x "
                       f"(largest stretch {h['max_stretch']:.2f})")
        if h.get("unstable_modes_sites_held"):
            out.append(f"{name}: the state is UNSTABLE with its control sites held ({h['unstable_modes_sites_held']} "
                       f"negative tangent eigenvalues): playback would snap away from it")
        if h.get("skin_self_intersections"):
            out.append(f"{name}: the skin PASSES THROUGH ITSELF ({h['skin_self_intersections']} intersecting "
                       f"edge / triangle pairs)")
        if h.get("teeth_penetration_mm"):
            out.append(f"{name}: a skin vertex is {h['teeth_penetration_mm']:.3f} mm INSIDE THE TEETH")
        if h["max_flesh_displacement_m"] > FLESH_OVER_SKIN * h["max_sculpt_displacement_m"]:
            out.append(f"{name}: a flesh node moves {100 * h['max_flesh_displacement_m']:.2f} cm, more than "
                       f"{FLESH_OVER_SKIN:g} x the sculpt's largest skin move "
                       f"({100 * h['max_sculpt_displacement_m']:.2f} cm)")
    m = health["material"]
    if m["nu"][0] < NU_RANGE[0] - 1e-9 or m["nu"][1] > NU_RANGE[1] + 1e-9:
        out.append(f"Poisson ratio spans {m['nu'][0]:.4f} .. {m['nu'][1]:.4f}, outside soft tissue's "
                   f"[{NU_RANGE[0]}, {NU_RANGE[1]}] (towards 0.5, P1 tets lock)")
    lo, hi = m["mu_over_start"]
    if lo < 1.0 / MU_FACTOR or hi > MU_FACTOR:
        out.append(f"mu spans {lo:.3g} .. {hi:.3g} times its start, beyond a factor {MU_FACTOR:g}")
    return out


def format_health(health: dict) -> str:
    """The report as lines of text; problems are printed last, in capitals.

    Parameters
    ----------
    health : dict
        A health report (``health_report``).

    Returns
    -------
    str
    """
    lines = []
    for name, h in health["targets"].items():
        lines.append(f"{name}: min J {h['min_J']:.3f}, inverted tets {h['inverted_tets']}, tets below J = "
                     f"{CRUSHED_J} {h['tets_below_J_0_3']}, largest stretch {h['max_stretch']:.2f}, "
                     f"largest control force {h['largest_control_force_n']:.3g} N, "
                     f"Laplacian error ratio {h['laplacian_error_ratio']:.3f}, largest flesh move "
                     f"{100 * h['max_flesh_displacement_m']:.2f} cm "
                     f"(sculpt {100 * h['max_sculpt_displacement_m']:.2f} cm)"
                     + (f", unstable modes with the sites held {h['unstable_modes_sites_held']}"
                        if "unstable_modes_sites_held" in h else "")
                     + (f", largest site reaction {h['largest_site_reaction_n']:.3g} N"
                        if "largest_site_reaction_n" in h else "")
                     + (f", skin self-intersections {h['skin_self_intersections']}"
                        if "skin_self_intersections" in h else "")
                     + (f", teeth penetration {h['teeth_penetration_mm']:.3f} mm"
                        if "teeth_penetration_mm" in h else ""))
    m = health["material"]
    lines.append(f"material: mu {m['mu_pa'][0]:.4g} .. {m['mu_pa'][1]:.4g} Pa ({m['mu_over_start'][0]:.3g} .. "
                 f"{m['mu_over_start'][1]:.3g} x start), lambda {m['lambda_pa'][0]:.4g} .. {m['lambda_pa'][1]:.4g} Pa, "
                 f"nu {m['nu'][0]:.4f} .. {m['nu'][1]:.4f}")
    found = problems(health)
    lines += [f"WARNING: {p}" for p in found] if found else ["healthy: no tet inverted or crushed, "
                                                             "materials inside the soft-tissue range"]
    return "\n".join(lines)


def skin_self_intersections(positions: np.ndarray, triangles: np.ndarray) -> int:
    """The number of (edge, triangle) pairs of a triangle surface that cross (sharing a
    vertex is adjacency, not a crossing): 0 for a skin that does not pass through itself.

    Parameters
    ----------
    positions : numpy.ndarray
        The surface's vertices (m), shape (n, 3).
    triangles : numpy.ndarray
        Its triangles, shape (m, 3).

    Returns
    -------
    int
    """
    import scipy.sparse

    from ..fem.surface_contact import SurfaceContact

    V = np.asarray(positions, dtype=np.float64)
    # the skin alone, embedded by the identity: its intersection test at u = 0
    surface = SurfaceContact(V, triangles, scipy.sparse.identity(V.size, format="csr"), kappa_pa=1.0)
    return int(len(surface.intersecting_pairs(np.zeros(V.size))))


def contact_health(skin_positions: np.ndarray, skin_triangles: np.ndarray, teeth: list | None = None) -> dict:
    """The fitted skin against itself and the teeth.

    Parameters
    ----------
    skin_positions : numpy.ndarray
        The fitted skin (m), shape (n, 3).
    skin_triangles : numpy.ndarray
        Its triangles.
    teeth : list of (vertices, triangles), optional
        The teeth surfaces at the target's pose (m; upper, lower); None: no teeth.

    Returns
    -------
    dict
        ``skin_self_intersections`` (int) and, with teeth, ``teeth_penetration_mm`` (the
        deepest skin vertex inside any of them, ``obstacle_penetration.max_penetration_mm``).
    """
    out = {"skin_self_intersections": skin_self_intersections(skin_positions, skin_triangles)}
    if teeth:
        from ..scene.obstacle_penetration import max_penetration_mm

        out["teeth_penetration_mm"] = float(max(max_penetration_mm(skin_positions, V, T) for V, T in teeth))
    return out


def health_report(points: np.ndarray, tets: np.ndarray, rest_skin: np.ndarray, skin_triangles: np.ndarray,
                  targets: dict, mu: ArrayLike, lam: ArrayLike, mu_start: ArrayLike) -> dict:
    """The whole health report of a fit.

    Parameters
    ----------
    points, tets : numpy.ndarray
        The flesh mesh (m; (N, 3) and (T, 4)).
    rest_skin : numpy.ndarray
        The skin at rest (m), shape (n, 3).
    skin_triangles : numpy.ndarray
        The skin's triangles.
    targets : dict
        Name -> (vertex displacements (N, 3) m, control forces (k, 3) N, sculpted skin
        (n, 3) m, simulated skin (n, 3) m).
    mu, lam, mu_start : array_like
        The fitted Lamé parameters and the start shear modulus per tet (Pa).

    Returns
    -------
    dict
        ``{"targets": {name: target_health(...)}, "material": material_health(...)}``.
    """
    return {"targets": {name: target_health(points, tets, u, f, rest_skin, sculpt, sim, skin_triangles)
                        for name, (u, f, sculpt, sim) in targets.items()},
            "material": material_health(np.asarray(mu), np.asarray(lam), np.asarray(mu_start))}


def result_file_health(data: dict, source: str = "result") -> dict:
    """The health report of a loaded ``result.npz``.

    Parameters
    ----------
    data : dict
        ``result_files.load_result``'s dict.
    source : str
        What an error names (the file).

    Returns
    -------
    dict
        As ``health_report``.

    Raises
    ------
    InputError
        The file holds no state to check (written by an older fenics-face).
    """
    from ..errors import InputError

    needed = ["skin_rest_m", "skin_triangles", "mu_start_pa"]
    missing = [k for k in needed if k not in data]
    missing += [f"{name}: {k}" for name, t in data["targets"].items()
                for k in ("vertex_displacements_m", "skin_m", "sculpt_m") if k not in t]
    if missing:
        raise InputError(source, f"holds no state to check (missing {', '.join(missing)}): it was written by "
                                 f"an older fenics-face; optimize again")
    targets = {name: (t["vertex_displacements_m"], t["forces_n"], t["sculpt_m"], t["skin_m"])
               for name, t in data["targets"].items()}
    return health_report(data["points"], data["tets"], data["skin_rest_m"], data["skin_triangles"], targets,
                         data["mu"], data["lam"], data["mu_start_pa"])


def from_summary(summary: dict) -> dict:
    """The health report held in a summary.json dict.

    Parameters
    ----------
    summary : dict
        ``report.summary_dict``'s dict (with health figures).

    Returns
    -------
    dict
        As ``health_report``.
    """
    return {"targets": {t["name"]: {k: t[k] for k in TARGET_KEYS + OPTIONAL_TARGET_KEYS if k in t}
                        for t in summary["targets"]},
            "material": {k: summary[k] for k in MATERIAL_KEYS}}
