"""A small synthetic mouth scene (test helper): the shell cap (shell_scenes) with source shapes
relative to a neutral, two teeth "rows" (closed boxes in front of the skin) and a jaw whose
lower teeth move by a known rotation per source shape, written as mouth.npz + scene.toml.

The cap is part of a sphere of radius 0.08 m about the origin around +z; the flesh is 1 cm
thick, so the skull-side nodes lie near radius 0.07 m, and the plane y = 0 (normal -y)
splits them into a lower half (the mandible) and an upper half (the cranium).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from fenics_face.scene.analytic_scene import analytic_target, shell_patch

#: The jaw hinge (m) and the known motions of the lower teeth per source shape: (axis, angle deg, t m)
HINGE = np.array([0.0, 0.0, 0.06])
MOTIONS = {"jawOpen": ((1.0, 0.0, 0.0), 8.0, (0.0, -0.001, 0.0)),
           "jawLeft": ((0.0, 1.0, 0.0), 2.0, (0.0005, 0.0, 0.0))}

SCENE = """name = "mouth"
[skin]
file = "mouth.npz"
[targets]
Bump = ["bump"]
Open = ["jawOpen"]
OpenBump = ["jawOpen", "bump"]
[flesh]
thickness_m = 0.01
mesh_size_m = 0.01
[nodes]
optimized_distance_m = 0.01
skin_tolerance_m = 0.005
[teeth]
file = "mouth.npz"
rigid_tolerance_m = 0.0005
[jaw]
mandible = "plane"
plane_point_m = [0.0, 0.0, 0.0]
plane_normal = [0.0, -1.0, 0.0]
pose = "teeth"
[contact]
self = true
teeth = true
dhat_m = 0.0002
kappa_scale = 1.0
"""


def rotation(axis, angle_deg: float) -> np.ndarray:
    """Rodrigues' rotation about ``axis`` by ``angle_deg``."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.radians(angle_deg)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def motion(shape: str) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of ``shape``'s lower teeth about HINGE: x = R X + t."""
    axis, angle, shift = MOTIONS[shape]
    R = rotation(axis, angle)
    return R, HINGE - R @ HINGE + np.asarray(shift)


def box(centre, half) -> tuple[np.ndarray, np.ndarray]:
    """A closed box (8 vertices, 12 outward triangles), m."""
    c, h = np.asarray(centre, dtype=float), np.asarray(half, dtype=float)
    v = c + h * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    t = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.int32)
    return v, t


def mouth_arrays(rings: int = 6, upper_centre=(0.0, 0.012, 0.09), lower_centre=(0.0, -0.012, 0.09)) -> dict:
    """The npz's arrays: skin (vertices, triangles, neutral, bump, jawOpen, jawLeft) and teeth."""
    v, t = shell_patch(n=rings)
    uv, ut = box(upper_centre, (0.006, 0.003, 0.002))
    lv, lt = box(lower_centre, (0.006, 0.003, 0.002))
    arrays = {"vertices": v, "triangles": t, "neutral": v.copy(), "bump": analytic_target(v),
              "upper_teeth_vertices": uv, "upper_teeth_triangles": ut,
              "lower_teeth_vertices": lv, "lower_teeth_triangles": lt,
              "lower_teeth_neutral": lv.copy(), "lower_teeth_bump": lv.copy()}
    for shape in MOTIONS:
        R, tr = motion(shape)
        arrays[shape] = v + 0.3 * ((v @ R.T + tr) - v) * (v[:, 1:2] < 0)    # the chin follows a little
        arrays[f"lower_teeth_{shape}"] = lv @ R.T + tr
    return arrays


def make_mouth_scene(folder: Path, *, edits=(), arrays: dict | None = None) -> Path:
    """Write mouth.npz + scene.toml into ``folder``; ``edits`` are (old, new) text replacements,
    ``arrays`` replaces or adds npz arrays (a value None drops the array)."""
    folder.mkdir(parents=True, exist_ok=True)
    data = mouth_arrays()
    for k, val in (arrays or {}).items():
        if val is None:
            data.pop(k, None)
        else:
            data[k] = val
    np.savez(folder / "mouth.npz", **data)
    text = SCENE
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new)
    (folder / "scene.toml").write_text(text)
    return folder / "scene.toml"
