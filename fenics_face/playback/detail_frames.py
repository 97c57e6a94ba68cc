r"""The sculpt's detail on the played skin, and each frame against the plain blendshape mix.

With ``detail = "residual"`` (``[playback] detail``, ``fenics-face play --detail``) every
played frame's skin gets the blended residuals of the fitted targets, carried by the
flesh's local rotations (``fenics_face.playback.residual_detail``):

    x_k^detail = x_k(u) + R_k(u) sum_i w_i d_i,k

where u is the frame's displacement and w its weights; the residuals d_i come from each
target's fitted nodal displacement, fitted skin and sculpt (``result.npz``'s
``target<i>_vertex_displacements_m``, ``_skin_m``, ``_sculpt_m``). At weight 1 of a single
target, played quasi-statically without a collider, the detailed skin is that sculpt.

What an artist compares it with is the plain blendshape mix of the same weights,

    y(w) = X + sum_i w_i (Y_i - X)        (X the rest skin, Y_i the sculpts)

and per frame this module reports the physics-only skin's and the detailed skin's distance
to it (max and mean over the vertices, cm) and their Laplacian error ratio against it
(``fenics_face.optimize.surface_laplacian.laplacian_error_ratio``: 0 = the mix's surface
detail, 1 = none of it; None for a mix that is the rest shape, e.g. all weights 0).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..optimize.surface_laplacian import laplacian_error_ratio, uniform_laplacian
from ..scene.scene_file import PLAYBACK_DETAILS as DETAILS
from .residual_detail import ResidualDetail

__all__ = ["DETAILS", "check_detail", "result_sculpts", "blendshape_mix", "frame_tets", "residual_detail",
           "detailed_skins", "mix_comparison"]


def check_detail(detail: str) -> str:
    """``detail`` if it is one of DETAILS.

    Raises
    ------
    InputError
        Another value.
    """
    if detail not in DETAILS:
        raise InputError("playback detail", f"{detail!r}; use one of {DETAILS}")
    return detail


def _target_entries(result) -> dict:
    return result["targets"] if isinstance(result, dict) else result.targets


def result_sculpts(result, sculpts: dict | None = None) -> dict | None:
    """Each target's sculpt (n_skin, 3) m: ``sculpts`` when given, else the result's ``sculpt_m``.

    Parameters
    ----------
    result : dict or OptimizationResult
        ``load_result``'s dict or the optimizer's result.
    sculpts : dict, optional
        Target name -> sculpted skin positions (n_skin, 3), m.

    Returns
    -------
    dict or None
        Target name -> sculpt for every target of the result; None when some target has none.
    """
    out = {}
    for name, t in _target_entries(result).items():
        if sculpts is not None and name in sculpts:
            out[str(name)] = np.asarray(sculpts[name], dtype=np.float64)
        elif isinstance(t, dict) and "sculpt_m" in t:
            out[str(name)] = np.asarray(t["sculpt_m"], dtype=np.float64)
        else:
            return None
    return out


def blendshape_mix(rest: np.ndarray, sculpts: dict, names, W: np.ndarray) -> np.ndarray:
    """The plain blendshape mix X + sum_i w_i (Y_i - X) of every frame's weights (F, n, 3), m.

    Parameters
    ----------
    rest : numpy.ndarray
        The rest skin X (n, 3), m.
    sculpts : dict
        Target name -> sculpt Y_i (n, 3), m.
    names : sequence of str
        The targets in the order of W's columns.
    W : numpy.ndarray
        (F, len(names)) weights.

    Returns
    -------
    numpy.ndarray
        (F, n, 3).
    """
    rest = np.asarray(rest, dtype=np.float64)
    deltas = np.stack([sculpts[name] - rest for name in names])          # (targets, n, 3)
    return rest[None] + np.einsum("fi,inj->fnj", np.asarray(W, dtype=np.float64), deltas)


#: barycentric slack (dimensionless) within which a skin vertex counts as inside a tet (``frame_tets``)
INSIDE_TOLERANCE = 1e-9


def frame_tets(points: np.ndarray, tets: np.ndarray, positions: np.ndarray, hint: np.ndarray) -> np.ndarray:
    """The tet whose rotation carries each skin vertex's detail, the same on any number of ranks.

    A vertex on a face or edge shared by several tets is held by any of them, and the sampler
    picks one by rank (same positions, other rotations): here it is the lowest-numbered input
    tet that holds the vertex (barycentric coordinates >= -INSIDE_TOLERANCE, of the most
    inside ones); a vertex outside the mesh keeps ``hint``'s tet.

    Parameters
    ----------
    points : numpy.ndarray
        Flesh nodes at rest (N, 3), m.
    tets : numpy.ndarray
        Tets (T, 4 or 10): their first four entries are the corners.
    positions : numpy.ndarray
        The skin at rest (n, 3), m.
    hint : numpy.ndarray
        The sampler's tet of each vertex (n,).

    Returns
    -------
    numpy.ndarray
        (n,) input tet ids.
    """
    corners = np.asarray(tets)[:, :4]
    order = np.argsort(corners.ravel(), kind="stable")
    starts = np.searchsorted(corners.ravel()[order], np.arange(len(points) + 1))
    tet_of = order // 4                                  # node -> its tets: tet_of[starts[n]:starts[n + 1]]
    out = np.asarray(hint, dtype=np.int64).copy()
    for k, (p, t) in enumerate(zip(np.asarray(positions, dtype=np.float64), out)):
        cand = np.unique(np.concatenate([tet_of[starts[n]:starts[n + 1]] for n in corners[t]]))
        X = points[corners[cand]]
        D = np.stack([X[:, 1] - X[:, 0], X[:, 2] - X[:, 0], X[:, 3] - X[:, 0]], axis=2)
        lam = np.linalg.solve(D, (p - X[:, 0])[:, :, None])[:, :, 0]
        score = np.minimum(1.0 - lam.sum(axis=1), lam.min(axis=1))
        best = score.max()
        if best >= -INSIDE_TOLERANCE:
            out[k] = cand[score >= min(best, 0.0) - INSIDE_TOLERANCE].min()
    return out


def residual_detail(model, sampler, result, sculpts: dict) -> ResidualDetail:
    """The ResidualDetail of every target of ``result`` (collective: ``model.to_nodal``).

    Parameters
    ----------
    model : FleshModel
        The model played (its input points and tets; the corners of a P2 tet).
    sampler : SamplingOperator
        The skin's sampling operator (its rest skin; ``tets``: each skin vertex's tet, made
        the same on any number of ranks by ``frame_tets``).
    result : dict or OptimizationResult
        Each target's fitted displacement (``vertex_displacements_m`` (N, 3), or the
        outcome's dof array ``u``); the fitted skin is ``sampler``'s at that displacement
        (a P2 result file: its ``skin_m``), so the residual matches the skin played on any
        number of ranks.
    sculpts : dict
        Target name -> sculpt (n_skin, 3), m (``result_sculpts``).

    Returns
    -------
    ResidualDetail

    Raises
    ------
    InputError
        A target without its fitted displacement, fitted skin or sculpt.
    """
    fitted = {}
    for name, t in _target_entries(result).items():
        if isinstance(t, dict):
            if "vertex_displacements_m" not in t or "skin_m" not in t:
                raise InputError(f"result: target {name!r}", "has no fitted displacement and skin for the "
                                                             "residual detail (optimize again)")
            u = np.asarray(t["vertex_displacements_m"], dtype=np.float64)
            # P1: the fitted skin as this run's sampler sees the fit (its tets on K ranks may
            # differ from the fit's for a vertex outside the mesh); P2: the stored skin
            skin = sampler.positions(model.to_dofs(u)) if model.degree == 1 else t["skin_m"]
        else:
            u, skin = model.to_nodal(t.u), sampler.positions(t.u)
        if name not in sculpts:
            raise InputError(f"result: target {name!r}", "has no sculpt for the residual detail")
        fitted[str(name)] = (u, skin, sculpts[name])
    skin_tets = frame_tets(model.points, model.tets, sampler.rest_positions, sampler.tets)
    return ResidualDetail.from_fit(model.points, model.tets, skin_tets, fitted)


def detailed_skins(model, detail: ResidualDetail, names, W: np.ndarray, displacements: np.ndarray,
                   skins: np.ndarray) -> np.ndarray:
    """Every frame's skin with the detail added (F, n, 3), m (collective: ``model.to_nodal``).

    Parameters
    ----------
    model : FleshModel
        The model played.
    detail : ResidualDetail
        The targets' residuals.
    names : sequence of str
        The targets in the order of W's columns.
    W : numpy.ndarray
        (F, len(names)) weights.
    displacements : numpy.ndarray
        (F, dofs) this rank's displacement dof arrays, m.
    skins : numpy.ndarray
        (F, n, 3) the physics-only skins, m.

    Returns
    -------
    numpy.ndarray
        (F, n, 3).
    """
    out = np.empty_like(skins)
    for k, (w, u, x) in enumerate(zip(W, displacements, skins)):
        out[k] = x + detail.offsets(model.to_nodal(u), {name: float(wi) for name, wi in zip(names, w)})
    return out


def mix_comparison(rest: np.ndarray, triangles: np.ndarray, mix: np.ndarray, physics: np.ndarray,
                   detailed: np.ndarray, laplacian=None) -> dict:
    """One frame's physics-only and detailed skins against the blendshape mix (module docstring).

    Parameters
    ----------
    rest : numpy.ndarray
        The rest skin (n, 3), m.
    triangles : numpy.ndarray
        The skin's triangles (m, 3).
    mix, physics, detailed : numpy.ndarray
        The frame's blendshape mix, physics-only skin and detailed skin (n, 3), m.
    laplacian : scipy.sparse.csr_matrix, optional
        ``uniform_laplacian(triangles, len(rest))``, built once for many frames.

    Returns
    -------
    dict
        ``physics_to_mix_max_cm``, ``physics_to_mix_mean_cm``, ``physics_laplacian_ratio`` and the
        same three ``detailed_...`` (a ratio is None when the mix is the rest shape).
    """
    L = uniform_laplacian(triangles, len(rest)) if laplacian is None else laplacian
    row = {}
    for label, skin in (("physics", physics), ("detailed", detailed)):
        d = 100.0 * np.linalg.norm(skin - mix, axis=1)
        row[f"{label}_to_mix_max_cm"] = float(d.max()) if len(d) else 0.0
        row[f"{label}_to_mix_mean_cm"] = float(d.mean()) if len(d) else 0.0
        ratio = laplacian_error_ratio(rest, mix, skin, triangles, laplacian=L)
        row[f"{label}_laplacian_ratio"] = ratio if np.isfinite(ratio) else None
    return row
