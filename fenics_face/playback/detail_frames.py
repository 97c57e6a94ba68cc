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

__all__ = ["DETAILS", "check_detail", "result_sculpts", "blendshape_mix", "residual_detail", "detailed_skins",
           "mix_comparison"]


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


def residual_detail(model, sampler, result, sculpts: dict) -> ResidualDetail:
    """The ResidualDetail of every target of ``result`` (collective: ``model.to_nodal``).

    Parameters
    ----------
    model : FleshModel
        The model played (its input points and tets; the corners of a P2 tet).
    sampler : SamplingOperator
        The skin's sampling operator (``tets``: each skin vertex's tet).
    result : dict or OptimizationResult
        Each target's fitted displacement (``vertex_displacements_m`` (N, 3), or the
        outcome's dof array ``u``) and fitted skin (``skin_m`` / ``skin_positions``).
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
            u, skin = t["vertex_displacements_m"], t["skin_m"]
        else:
            u, skin = model.to_nodal(t.u), t.skin_positions
        if name not in sculpts:
            raise InputError(f"result: target {name!r}", "has no sculpt for the residual detail")
        fitted[str(name)] = (u, skin, sculpts[name])
    return ResidualDetail.from_fit(model.points, model.tets, sampler.tets, fitted)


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
