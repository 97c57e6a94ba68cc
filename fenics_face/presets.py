"""Named presets shared by the demos and the command line (one place for each)."""
from __future__ import annotations

#: ``--quick`` (demo, ``fenics-face optimize|play``): 8 mm tets follow the curved skin less
#: closely, so skin vertices may lie up to 4 mm outside them (extrapolated weights).
QUICK_MESH = {"mesh_size": 0.008, "skin_tolerance": 0.004}          # m
#: ``--quick``: two short outer iterations.
QUICK_SETTINGS = {"outer_iterations": 2, "force_iterations": 4, "material_iterations": 6}


def quick_mesh(scene) -> dict:
    """setup_face overrides for ``--quick``: the coarser of the scene's and QUICK_MESH."""
    return {"mesh_size": max(scene.mesh_size, QUICK_MESH["mesh_size"]),
            "skin_tolerance": max(scene.skin_tolerance, QUICK_MESH["skin_tolerance"])}
