"""The jaw ([jaw]): which skull-side nodes are the mandible, and each target's jaw pose.

Schema::

    [jaw]
    mandible = "plane"                 # the only rule: skull-side nodes on the normal's side of a plane
    plane_point_m = [0.0, -0.04, 0.08] # a point of the plane (m)
    plane_normal = [0.0, -0.6, 0.8]    # towards the mandible (any length)
    gap_m = 0.01                       # skull-side nodes closer than gap_m / 2 to the plane are
                                       # neither: free flesh between the bones (default 0)
    bone_reach_m = 0.03                # mandible-side nodes farther than this from the rest lower
                                       # teeth are not bone either: free (default: no limit)
    soft_reach_m = 0.06                # with bone_reach_m: mandible-side nodes farther than this
                                       # are held with the cranium (the neck; default: none, all free)
    pose = "teeth"                     # "teeth": each target's pose is the rigid fit of its sculpted
                                       # lower teeth ([teeth]); "fitted": an unknown of the force fit

A pose maps rest points X to the target: x = R X + t (R a rotation, t in m). ``pose =
"teeth"`` takes it from ``fit_rigid(rest lower teeth, the target's lower teeth)``
(fenics_face.scene.rigid_fit); a largest residual past [teeth] rigid_tolerance_m means the
target's teeth do not move rigidly, an InputError naming the file and the target. With
``pose = "fitted"`` each target starts at the identity (``teeth_residual_m`` None).

The skull-side nodes (the mesh's inner surface, ``FleshMesh.skull_nodes``) are split into the
mandible (``(x - plane_point_m) . plane_normal > gap_m / 2``), the cranium (below ``-gap_m / 2``,
held fixed) and, between them, a band of free nodes: where the offset skull surface crosses the
mouth (the teeth rows, the cheeks' flesh over the gap between the jaws) there is no bone, and
holding nodes a few millimetres apart on both bones would shear the tets between them by the
jaw's whole motion there (a 7.5 degree closing moves the front of the mandible by 1 cm).
With ``bone_reach_m`` the mandible is also bounded: a skull-side node on its side farther than
that from every rest lower-teeth vertex (the floor of the mouth, the neck under the chin: soft
tissue that the rigid jaw does not carry) is free as well. Held with the jaw, those nodes
drag the skin under the chin by the jaw's whole motion, where the sculpt moves it a quarter
of that (docs/results.md, the lips scene's fit). On a whole face the mandible's side of the
plane also holds the neck, which hangs from the spine, not from the jaw: with ``soft_reach_m``
the skull-side nodes on that side farther than it from the rest lower teeth are held fixed
with the cranium, and only those between the two reaches (the floor of the mouth) are free.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.spatial

from ..errors import InputError
from ..typed_values import is_number, typed
from .rigid_fit import fit_rigid

__all__ = ["Jaw", "JawPose", "JAW_KEYS", "MANDIBLE_RULES", "POSE_SOURCES", "load_jaw", "jaw_poses",
           "select_mandible"]

#: [jaw] keys -> kind ("vector" is three finite numbers)
JAW_KEYS = {"mandible": "str", "plane_point_m": "vector", "plane_normal": "vector", "pose": "str", "gap_m": "float",
            "bone_reach_m": "float", "soft_reach_m": "float"}
MANDIBLE_RULES = ("plane",)
#: where each target's jaw pose comes from
POSE_SOURCES = ("teeth", "fitted")


@dataclass(frozen=True)
class Jaw:
    """How the mandible is found among the skull-side nodes, and where the poses come from."""

    mandible: str                  # "plane"
    plane_point_m: np.ndarray      # (3,) m
    plane_normal: np.ndarray       # (3,) unit, towards the mandible
    pose: str = "teeth"            # "teeth" | "fitted"
    gap_m: float = 0.0             # m: the band of free skull-side nodes about the plane (module docstring)
    bone_reach_m: float | None = None   # m: mandible nodes at most this far from the rest lower teeth
    soft_reach_m: float | None = None   # m: mandible-side nodes farther than this are held with the cranium


@dataclass(frozen=True)
class JawPose:
    """A rigid jaw motion x = R X + t of rest points X."""

    rotation: np.ndarray                   # (3, 3), det +1
    translation: np.ndarray                # (3,) m
    teeth_residual_m: float | None = None  # largest residual of the teeth's rigid fit (m); None: not fitted to teeth

    @classmethod
    def identity(cls) -> JawPose:
        """The rest pose."""
        return cls(np.eye(3), np.zeros(3), None)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """R X + t for rest points X (n, 3), m."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation


def _vector(where: str, value) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 3 or not all(is_number(x) for x in value):
        raise InputError(where, f"must be three finite numbers [x, y, z], got {value!r}")
    return np.array(value, dtype=np.float64)


def load_jaw(raw: dict | None, where, *, has_teeth: bool) -> Jaw | None:
    """The [jaw] table read.

    Parameters
    ----------
    raw : dict or None
        The table's keys (unknown keys already refused); None: no jaw.
    where : callable
        ``where(key)`` names ``[jaw] key`` of the scene file in errors.
    has_teeth : bool
        Whether the scene has [teeth] (``pose = "teeth"`` needs them).

    Returns
    -------
    Jaw or None

    Raises
    ------
    InputError
        A missing, mistyped or unknown value, naming the key.
    """
    if raw is None:
        return None
    mandible = typed(where("mandible"), raw.get("mandible", "plane"), "str")
    if mandible not in MANDIBLE_RULES:
        raise InputError(where("mandible"), f"unknown rule {mandible!r} (known: {', '.join(MANDIBLE_RULES)})")
    for key in ("plane_point_m", "plane_normal"):
        if key not in raw:
            raise InputError(where(key), f"missing (mandible = {mandible!r} needs plane_point_m and plane_normal)")
    point = _vector(where("plane_point_m"), raw["plane_point_m"])
    normal = _vector(where("plane_normal"), raw["plane_normal"])
    length = float(np.linalg.norm(normal))
    if not length > 0:
        raise InputError(where("plane_normal"), f"must not be zero, got {raw['plane_normal']!r}")
    pose = typed(where("pose"), raw.get("pose", "teeth"), "str")
    if pose not in POSE_SOURCES:
        raise InputError(where("pose"), f"unknown pose source {pose!r} (known: {', '.join(POSE_SOURCES)})")
    if pose == "teeth" and not has_teeth:
        raise InputError(where("pose"), "pose = \"teeth\" needs a [teeth] section (or pose = \"fitted\")")
    gap = raw.get("gap_m", 0.0)
    if not (is_number(gap) and gap >= 0):
        raise InputError(where("gap_m"), f"must be a length >= 0 in m, got {gap!r}")
    reach = raw.get("bone_reach_m")
    if reach is not None and not (is_number(reach) and reach > 0):
        raise InputError(where("bone_reach_m"), f"must be a length > 0 in m, got {reach!r}")
    if reach is not None and not has_teeth:
        raise InputError(where("bone_reach_m"), "is measured from the lower teeth: it needs a [teeth] section")
    soft = raw.get("soft_reach_m")
    if soft is not None:
        if reach is None:
            raise InputError(where("soft_reach_m"), "needs bone_reach_m (the free nodes lie between the two reaches)")
        if not (is_number(soft) and soft > reach):
            raise InputError(where("soft_reach_m"), f"must be a length in m larger than bone_reach_m ({reach!r} m), "
                                                    f"got {soft!r}")
    return Jaw(mandible, point, normal / length, pose, float(gap), None if reach is None else float(reach),
               None if soft is None else float(soft))


def jaw_poses(jaw: Jaw | None, teeth, target_names, where) -> dict | None:
    """Each target's jaw pose.

    Parameters
    ----------
    jaw : Jaw or None
        None: no poses (returns None).
    teeth : Teeth or None
        The rest lower teeth and each target's (``pose = "teeth"``).
    target_names : iterable of str
        The targets.
    where : callable
        ``where(target)`` names the target in errors (the scene file and the target).

    Returns
    -------
    dict or None
        Target -> JawPose.

    Raises
    ------
    InputError
        A target whose lower teeth do not move rigidly (residual past [teeth] rigid_tolerance_m),
        or without lower teeth.
    """
    if jaw is None:
        return None
    if jaw.pose == "fitted":
        return {name: JawPose.identity() for name in target_names}
    poses = {}
    for name in target_names:
        if teeth is None or name not in teeth.lower_by_target:
            raise InputError(where(name), "pose = \"teeth\" needs this target's sculpted lower teeth ([teeth])")
        fit = fit_rigid(teeth.lower_vertices, teeth.lower_by_target[name], tolerance_m=teeth.rigid_tolerance_m,
                        source=f"{where(name)}: lower teeth")
        poses[name] = JawPose(fit.rotation, fit.translation, fit.max_residual_m)
    return poses


def select_mandible(jaw: Jaw, points: np.ndarray, skull_side: np.ndarray, where: str) -> np.ndarray:
    """The mandible nodes: skull-side nodes on the normal's side of [jaw]'s plane.

    Parameters
    ----------
    jaw : Jaw
        The plane.
    points : (N, 3) array
        The mesh nodes (m).
    skull_side : bool (N,) array
        The skull-side nodes (the mesh's inner surface).
    where : str
        Names the [jaw] setting in errors.

    Returns
    -------
    bool (N,) array
        The mandible nodes (a subset of ``skull_side``).

    Raises
    ------
    InputError
        When the plane selects no skull-side node, or all of them (no cranium is left).
    """
    side = (np.asarray(points, dtype=np.float64) - jaw.plane_point_m) @ jaw.plane_normal > 0.5 * jaw.gap_m
    skull_side = np.asarray(skull_side, dtype=bool)
    mandible = skull_side & side
    k, total = int(np.count_nonzero(mandible)), int(np.count_nonzero(skull_side))
    if k == 0 or k == total:
        plane = (f"the plane through {np.round(jaw.plane_point_m, 4).tolist()} m with normal "
                 f"{np.round(jaw.plane_normal, 3).tolist()}")
        raise InputError(where, f"{plane} selects {'none' if k == 0 else 'all'} of the {total} skull-side nodes "
                                f"(the mandible must be some of them, the cranium the others)")
    return mandible


def jaw_band(jaw: Jaw, points: np.ndarray, skull_side: np.ndarray,
             lower_teeth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(free, held): the mandible-side and band nodes that are not bone, bool (N,) each.

    Free: the skull-side nodes within ``gap_m / 2`` of [jaw]'s plane, and with ``bone_reach_m``
    those on the mandible's side farther than it from every vertex of ``lower_teeth`` (the rest
    lower teeth, m) but, with ``soft_reach_m``, not farther than that. Held (with the cranium):
    the mandible-side nodes farther than ``soft_reach_m``."""
    points = np.asarray(points, dtype=np.float64)
    skull_side = np.asarray(skull_side, dtype=bool)
    distance = (points - jaw.plane_point_m) @ jaw.plane_normal
    free = skull_side & (np.abs(distance) <= 0.5 * jaw.gap_m) & (jaw.gap_m > 0)
    held = np.zeros_like(free)
    if jaw.bone_reach_m is not None and lower_teeth is not None:
        reach = scipy.spatial.cKDTree(np.asarray(lower_teeth, dtype=np.float64)).query(points)[0]
        side = skull_side & (distance > 0.5 * jaw.gap_m)
        if jaw.soft_reach_m is not None:
            held = side & (reach > jaw.soft_reach_m)
        free |= side & (reach > jaw.bone_reach_m) & ~held
    return free, held
