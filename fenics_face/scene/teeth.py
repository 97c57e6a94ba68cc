"""The scene's teeth ([teeth]): rigid upper and lower rows, the lower one sculpted per target.

Schema (all lengths in the [skin] units of the npz, m by default)::

    [teeth]
    file = "ict_lips.npz"          # upper_teeth_vertices / _triangles, lower_teeth_vertices / _triangles
                                   # (rest), lower_teeth_S (the sculpt's lower teeth of source shape S)
    rigid_tolerance_m = 0.0005     # a target's lower teeth may leave this much after a rigid fit (m)

Each target's sculpted lower teeth follow its [targets] value with the prefix
``lower_teeth_`` (fenics_face.scene.shape_sums): ``jawOpen = ["jawOpen"]`` gives
``lower_teeth_neutral + (lower_teeth_jawOpen - lower_teeth_neutral)``, a plain string ``"k"``
the array ``lower_teeth_k``. The upper teeth move with the cranium (never), the lower with
the jaw (fenics_face.scene.jaw).

The rest skin must be clear of both rows (``check_clear_of_skin``): no skin vertex inside
a row (winding number, fenics_face.scene.obstacle_penetration) and no skin edge crossing a
teeth triangle or teeth edge crossing a skin triangle (the IPC Toolkit's edge-triangle test).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .obstacle_penetration import penetration_depths
from .shape_sums import shape_sum

__all__ = ["Teeth", "DEFAULT_RIGID_TOLERANCE_M", "TEETH_KEYS", "load_teeth", "check_clear_of_skin"]

#: Largest rigid-fit residual of a target's lower teeth by default (m); ICT's jawOpen leaves 0.23 mm.
DEFAULT_RIGID_TOLERANCE_M = 5e-4
#: [teeth] keys -> kind
TEETH_KEYS = {"file": "str", "rigid_tolerance_m": "float"}


@dataclass(frozen=True)
class Teeth:
    """Rigid teeth rows at rest (m) and each target's sculpted lower teeth (m)."""

    upper_vertices: np.ndarray          # (p, 3) m, with the cranium
    upper_triangles: np.ndarray         # (k, 3) int64
    lower_vertices: np.ndarray          # (q, 3) m, at rest (the rest's jaw pose)
    lower_triangles: np.ndarray         # (l, 3) int64
    lower_by_target: dict = field(default_factory=dict)   # target -> (q, 3) m, the sculpt's lower teeth
    rigid_tolerance_m: float = DEFAULT_RIGID_TOLERANCE_M
    file: Path | None = None            # the npz they came from


def _read_npz(npz_path: Path, where: str) -> dict:
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile / format errors
        raise InputError(where, f"cannot read npz {npz_path}: {exc}") from None


def _row(arrays: dict, name: str, npz_path: Path, where: str, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(vertices m, triangles int64) of ``{name}_teeth_vertices`` / ``_triangles``."""
    for k in (f"{name}_teeth_vertices", f"{name}_teeth_triangles"):
        if k not in arrays:
            raise InputError(where, f"{npz_path} has no array {k!r}")
    v = np.asarray(arrays[f"{name}_teeth_vertices"])
    t = np.asarray(arrays[f"{name}_teeth_triangles"])
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3 or not np.issubdtype(v.dtype, np.number) \
            or not np.all(np.isfinite(v)):
        raise InputError(where, f"{name}_teeth_vertices of {npz_path} must be a finite (q, 3) array, got {v.shape}")
    if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0 or not np.issubdtype(t.dtype, np.integer) \
            or t.min() < 0 or t.max() >= len(v):
        raise InputError(where, f"{name}_teeth_triangles of {npz_path} must be a non-empty (l, 3) integer array "
                                f"indexing its {len(v)} vertices")
    return v.astype(np.float64) * scale, t.astype(np.int64)


def load_teeth(raw: dict | None, targets: dict, *, base: Path, where, scale: float = 1.0) -> Teeth | None:
    """The [teeth] table read: rows at rest and every target's lower teeth.

    Parameters
    ----------
    raw : dict or None
        The table's keys (checked against ``TEETH_KEYS``); None: no teeth.
    targets : dict
        Target name -> its [targets] value (``shape_names``' result).
    base : path
        The folder relative paths start from (the scene file's).
    where : callable
        ``where(key)`` names ``[teeth] key`` of the scene file in errors.
    scale : float
        Metres per unit of the arrays ([skin] units).

    Returns
    -------
    Teeth or None

    Raises
    ------
    InputError
        A missing key, file or array; a bad tolerance; lower teeth of the wrong shape.
    """
    if raw is None:
        return None
    if "file" not in raw:
        raise InputError(where("file"), "missing (the npz with the teeth arrays)")
    tol = raw.get("rigid_tolerance_m", DEFAULT_RIGID_TOLERANCE_M)
    if not tol > 0:
        raise InputError(where("rigid_tolerance_m"), f"must be positive, got {tol!r}")
    npz_path = Path(raw["file"]) if Path(raw["file"]).is_absolute() else Path(base) / raw["file"]
    if not npz_path.is_file():
        raise InputError(where("file"), f"file not found: {npz_path}")
    arrays = _read_npz(npz_path, where("file"))
    upper = _row(arrays, "upper", npz_path, where("file"), scale)
    lower = _row(arrays, "lower", npz_path, where("file"), scale)
    by_target = {}
    for name, names in targets.items():
        src = f"{where('file')} (lower teeth of target {name})"
        a = np.asarray(shape_sum(arrays, names, file=npz_path, where=src, prefix="lower_teeth_"), dtype=np.float64)
        if a.shape != lower[0].shape or not np.all(np.isfinite(a)):
            raise InputError(src, f"must be a finite {lower[0].shape} array like lower_teeth_vertices, "
                                  f"got shape {a.shape}")
        by_target[name] = a * scale
    return Teeth(upper[0], upper[1], lower[0], lower[1], by_target, float(tol), npz_path)


def _crossings(skin_v: np.ndarray, skin_t: np.ndarray, teeth_v: np.ndarray, teeth_t: np.ndarray) -> np.ndarray:
    """Skin vertices at the skin-teeth edge-triangle crossings (either's edge through the
    other's triangle); empty when none cross."""
    import ipctk

    V = np.asfortranarray(np.vstack([skin_v, teeth_v]))
    F = np.vstack([skin_t, teeth_t + len(skin_v)]).astype(np.int32)
    E = ipctk.edges(np.asfortranarray(F))
    patch = np.r_[np.zeros(len(skin_v)), np.ones(len(teeth_v))].astype(np.int32).reshape(-1, 1)
    mesh = ipctk.CollisionMesh(V, E, np.asfortranarray(F))
    mesh.can_collide = ipctk.make_vertex_patches_filter(patch)   # skin-teeth pairs only
    if not ipctk.has_intersections(mesh, V):
        return np.zeros(0, dtype=np.int64)
    broad = ipctk.HashGrid()
    broad.can_vertices_collide = mesh.can_collide
    broad.build(V, mesh.edges, mesh.faces, 1e-6 * float(np.ptp(V, axis=0).max()))
    hits = []
    for cand in broad.detect_edge_face_candidates():
        e, f = mesh.edges[cand.edge_id], mesh.faces[cand.face_id]
        if ipctk.is_edge_intersecting_triangle(V[e[0]], V[e[1]], V[f[0]], V[f[1]], V[f[2]]):
            hits.append(min(int(e[0]), int(f[0])))          # the skin vertex of the pair
    return np.unique(np.asarray(hits, dtype=np.int64))


def check_clear_of_skin(skin_vertices: np.ndarray, skin_triangles: np.ndarray, teeth: Teeth, where: str) -> None:
    """Raise when the rest skin crosses a teeth row (inside it, or triangles through it).

    Parameters
    ----------
    skin_vertices, skin_triangles : arrays
        The rest skin (m).
    teeth : Teeth
        Both rows at rest.
    where : str
        Names the [teeth] file setting in the error.

    Raises
    ------
    InputError
        Skin vertices inside a row (their count and the deepest, mm) or skin-teeth crossings.
    """
    for row, v, t in (("upper", teeth.upper_vertices, teeth.upper_triangles),
                      ("lower", teeth.lower_vertices, teeth.lower_triangles)):
        depth = penetration_depths(skin_vertices, v, t)
        inside = np.flatnonzero(depth > 0)
        if len(inside):
            i = int(inside[np.argmax(depth[inside])])
            raise InputError(where, f"the rest skin crosses the {row} teeth: {len(inside)} skin vertices inside "
                                    f"them, deepest {1e3 * depth[i]:.3g} mm (skin vertex {i} at "
                                    f"{np.round(skin_vertices[i], 4).tolist()} m)")
        hits = _crossings(np.asarray(skin_vertices, dtype=np.float64), np.asarray(skin_triangles), v, t)
        if len(hits):
            raise InputError(where, f"the rest skin crosses the {row} teeth: skin triangles at {len(hits)} skin "
                                    f"vertices pass through them (e.g. skin vertex {int(hits[0])} at "
                                    f"{np.round(skin_vertices[hits[0]], 4).tolist()} m)")
