"""Named presets shared by the demos and the command line (one place for each), and the one
rule that turns the mesh options (``--quick``, ``--mesh-size-m``, ``--skin-tolerance-m``, a
result's recorded mesh) into setup_face's ``mesh_size`` / ``skin_tolerance``.

This module imports nothing of fenics_face: every layer may use it.
"""
from __future__ import annotations

#: ``--quick`` (demo, ``fenics-face optimize|play``): 8 mm tets follow the curved skin less
#: closely, so skin vertices may lie up to 4 mm outside them (extrapolated weights).
QUICK_MESH = {"mesh_size": 0.008, "skin_tolerance": 0.004}          # m
#: ``--quick``: two short outer iterations.
QUICK_SETTINGS = {"outer_iterations": 2, "force_iterations": 4, "material_iterations": 6}


def quick_mesh(scene) -> dict:
    """setup_face overrides for ``--quick``: the coarser of the scene's and QUICK_MESH.

    Parameters
    ----------
    scene : Scene
        Its ``mesh_size`` and ``skin_tolerance`` (m).

    Returns
    -------
    dict
        ``{"mesh_size": m, "skin_tolerance": m}``.
    """
    return {"mesh_size": max(scene.mesh_size, QUICK_MESH["mesh_size"]),
            "skin_tolerance": max(scene.skin_tolerance, QUICK_MESH["skin_tolerance"])}


def mesh_overrides(scene, *, quick: bool = False, mesh_size_m: float | None = None,
                   skin_tolerance_m: float | None = None, recorded: dict | None = None) -> dict:
    """setup_face's ``mesh_size`` / ``skin_tolerance`` overrides of a scene's mesh (m).

    Each value is, in this order of precedence: the explicit one (``--mesh-size-m``,
    ``--skin-tolerance-m``); ``quick``'s (``quick_mesh``); the ``recorded`` one (the mesh a
    result was optimized on); else none (the scene's own).

    Parameters
    ----------
    scene : Scene
        The scene whose mesh is overridden (for ``quick``).
    quick : bool
        The coarse mesh of ``--quick``.
    mesh_size_m, skin_tolerance_m : float, optional
        Explicit values (m).
    recorded : dict, optional
        ``{"mesh_size": m, "skin_tolerance": m}`` (either may be missing), e.g. from result.npz.

    Returns
    -------
    dict
        Keyword arguments for ``setup_face`` (and the Scene fields of the same names).
    """
    kw = quick_mesh(scene) if quick else {}
    if mesh_size_m is not None:
        kw["mesh_size"] = mesh_size_m
    if skin_tolerance_m is not None:
        kw["skin_tolerance"] = skin_tolerance_m
    for key, value in (recorded or {}).items():
        kw.setdefault(key, value)
    return kw
