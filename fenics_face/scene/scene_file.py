"""The scene file (TOML): the skin patch, its targets, the flesh, node rules, material.

Schema (strict: unknown keys and wrong types are errors naming file, section and key;
paths are relative to the TOML file's folder; all lengths SI)::

    name = "ict_mouth"
    [skin]
    file = "ict_mouth.npz"        # npz with `vertices`, `triangles` (+ target arrays); or
    # obj = "neutral.obj"         # an OBJ/OBJ.gz (quads are fan-triangulated)
    units = "m"                   # "m" | "cm" | "mm" (of the npz arrays or OBJ files)
    [targets]                     # name -> npz key (skin.file) or OBJ path (skin.obj), or (npz)
    Smile = "smile"               # a list of source shapes: neutral + sum(S - neutral)
    # jawOpen_mouthClose = ["jawOpen", "mouthClose"]   (fenics_face.scene.shape_sums)
    [flesh]
    thickness_m = 0.015           # no skull surface: the skull is the skin's inward offset by this
    mesh_size_m = 0.0048          # gives the Table-1 size on the ICT patch
    degree = 1                    # displacement: 1 (P1) or 2 (P2 on the same tets, against
                                  # locking at nu -> 0.5; slower: fenics_face.fem.model)
    # skull = "skull.obj"         # or .npz (vertices, triangles), in [skin] units, normals towards
                                  # the skin: the flesh is the region between it and the skin
    meshes = ["flesh_4.8mm.npz"]  # stored meshes (fenics_face.scene.shipped_mesh): the one made at the
                                  # scene's mesh size is used instead of meshing (same on every machine)
    max_tets = 1000000            # a mesh size asking for more tets is refused
    # lip_mesh_size_m = 0.0024    # keep the lips of an open mouth apart (no tet joins them) and
                                  # mesh them at this size (fenics_face.scene.flesh_mesh); default:
                                  # none (gaps narrower than a tet are filled)
    [nodes]
    fixed = "skull_layer"
    control = "all"               # or "skin_side" with control_distance_m
    control_distance_m = 0.01
    optimized_distance_m = 0.02
    moving_threshold_m = 1e-4
    skin_tolerance_m = 0.002
    [material]
    youngs_modulus_pa = 60000.0
    poisson_ratio = 0.4
    density_kg_m3 = 1100.0
    [objective]
    normal_weight_m = 0.002       # m per unit normal change; 0 = positions only (no normals computed)
    laplacian_weight = 0.0        # weight of the skin's graph Laplacian (fenics_face.optimize.observations); 0 = none
    [optimization]                # the fit (fenics_face.optimize.formulation): a preset and what differs
    formulation = "sound"         # or "paper"; then only what differs, in its flat keys, e.g.
    # max_control_nodes = 130     # (default: no cap)
    # [optimization.max_control_nodes_by_target]
    # Frown = 53
    [collider]                    # optional: a rigid sphere pressing on the skin in playback
    shape = "sphere"              # the only shape (optional key)
    radius_m = 0.012
    path = [[1, 0.05, -0.05, 0.1], [20, 0.05, -0.05, 0.09]]   # [frame, x, y, z] keyframes, m
    # stiffness_n_m3 = 6e9        # penalty stiffness; default automatic (fenics_face.playback.dynamics)
    [playback]                    # optional: how `fenics-face play` animates the result
    fps = 24.0
    mode = "dynamic"              # "dynamic" | "dynamic_midpoint" | "quasi_static"
    # frames = 36                 # default: the last keyframe of the weights and the path
    # detail = "residual"         # the sculpt's detail on the simulated skin (default "none";
                                  # fenics_face.playback.detail_frames)
    # base = "neutral"            # the target all weights 0 play (a rest pose that is not the
                                  # neutral): base + sum w_i (target_i - base); default: the rest
    [playback.weights]            # target -> [frame, weight] keyframes (weights in [0, 1])
    Smile = [[1, 0.0], [12, 1.0]]
    [playback.shapes]             # optional: a performance (--weights) drives a target by the
    Smile = ["mouthSmile_L", "mouthSmile_R"]   # mean of these shapes (fenics_face.playback.performance)

The mouth (optional, each None in the Scene when absent; schemas in their modules):
``[teeth]`` (fenics_face.scene.teeth: rigid upper and lower rows from an npz, each target's
sculpted lower teeth), ``[jaw]`` (fenics_face.scene.jaw: the mandible part of the skull-side
nodes, each target's jaw pose ``Scene.jaw_poses``), ``[contact]``
(fenics_face.scene.contact_spec: lip and teeth contact).

Only ``name``, ``[skin]`` and ``[targets]`` are required; the rest have the defaults
shown. Without ``[collider]`` no contact is built (``Scene.collider`` is None); without
``[playback]`` (``Scene.playback`` None) `play` uses its command-line defaults. Frames
are numbered from 1 (frame f at t = (f - 1) / fps); keyframes are linearly interpolated
and held before the first / after the last; their frame numbers must increase strictly.
"""
from __future__ import annotations

import math
import time
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..fem.model import check_degree
from ..optimize.formulation import SOUND, Formulation, formulation_of
from ..solvers.blas_threads import single_threaded_blas
from ..typed_values import is_number, typed
from .contact_spec import CONTACT_KEYS, Contact, check_rest, load_contact
from .flesh_mesh import (
    DEFAULT_MAX_TETS,
    FleshMesh,
    build_flesh_mesh,
    classify_nodes,
    distance_outside,
    moving_vertices,
    optimized_tets,
)
from .jaw import JAW_KEYS, Jaw, jaw_band, jaw_poses, load_jaw, select_mandible
from .obj_io import read_obj, triangulate
from .shape_sums import shape_names, shape_sum
from .teeth import TEETH_KEYS, Teeth, check_clear_of_skin, load_teeth

__all__ = ["Scene", "SceneMesh", "ColliderSpec", "PlaybackSpec", "Contact", "load_scene", "build_scene_mesh",
           "flesh_mesh_of", "read_surface", "scene_from_arrays", "DEFAULTS"]

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


# section -> key -> (type, default); type "float" accepts TOML ints too; None default = required/optional
DEFAULTS = {
    "flesh": {"thickness_m": ("float", 0.015), "mesh_size_m": ("float", 0.0048), "skull": ("str", None),
              "degree": ("int", 1), "meshes": ("str_list", ()), "max_tets": ("int", DEFAULT_MAX_TETS),
              "lip_mesh_size_m": ("float", None)},
    "nodes": {
        "fixed": ("str", "skull_layer"),
        "control": ("str", "all"),
        "control_distance_m": ("float", None),
        "optimized_distance_m": ("float", 0.02),
        "moving_threshold_m": ("float", 1e-4),
        "skin_tolerance_m": ("float", 0.002),
    },
    "material": {"youngs_modulus_pa": ("float", 60000.0), "poisson_ratio": ("float", 0.4),
                 "density_kg_m3": ("float", 1100.0)},
    "objective": {"normal_weight_m": ("float", 0.002), "laplacian_weight": ("float", 0.0)},
}
SKIN_KEYS = {"file": "str", "obj": "str", "units": "str"}
#: [collider] and [playback] keys -> type ("keyframes"/"weights" are checked by their own helpers)
COLLIDER_KEYS = {"shape": "str", "radius_m": "float", "path": "keyframes", "stiffness_n_m3": "float"}
PLAYBACK_KEYS = {"fps": "float", "mode": "str", "frames": "int", "weights": "weights", "shapes": "shapes",
                 "detail": "str", "base": "str"}
COLLIDER_SHAPES = ("sphere",)
#: [playback] mode (fenics_face.playback.player plays them)
PLAYBACK_MODES = ("quasi_static", "dynamic", "dynamic_midpoint")
#: [playback] detail: "none" (the simulated skin) or "residual" (plus each sculpt's residual)
PLAYBACK_DETAILS = ("none", "residual")


@dataclass(frozen=True)
class ColliderSpec:
    """The scene's [collider]: a kinematic rigid sphere (radius m, centre keyframes m)."""

    radius_m: float
    path: tuple                      # ((frame, (x, y, z)), ...), frames increasing from >= 1
    stiffness_n_m3: float | None = None   # None: automatic penalty stiffness
    shape: str = "sphere"

    @property
    def last_frame(self) -> int:
        return int(math.ceil(self.path[-1][0]))


@dataclass(frozen=True)
class PlaybackSpec:
    """The scene's [playback]: fps, mode, optional frame count, weight keyframes per target."""

    fps: float | None = None
    mode: str | None = None
    frames: int | None = None
    weights: dict | None = None      # target -> [(frame, weight), ...]; None: not given
    shapes: dict | None = None       # target -> (shape, ...): a performance drives it by their mean
    detail: str | None = None        # one of PLAYBACK_DETAILS; None: not given (the command line's)
    base: str | None = None          # the target all weights 0 play; None: the rest

    @property
    def last_frame(self) -> int | None:
        if not self.weights:
            return None
        return int(math.ceil(max(k[-1][0] for k in self.weights.values())))


@dataclass
class Scene:
    """A validated scene. Lengths in m, moduli in Pa, density in kg/m^3."""

    name: str
    skin_vertices: np.ndarray  # (n, 3) m
    skin_triangles: np.ndarray  # (m, 3) int64
    targets: dict  # name -> (n, 3) m, same vertex order as skin_vertices
    thickness: float = 0.015
    mesh_size: float = 0.0048
    skull: Path | None = None      # the skull surface's file ([flesh] skull), if any
    skull_surface: tuple | None = None   # (vertices (k, 3) m, triangles (l, 3) int64) of that file
    meshes: tuple = ()             # stored flesh meshes ([flesh] meshes, fenics_face.scene.shipped_mesh)
    max_tets: int = DEFAULT_MAX_TETS
    lip_mesh_size: float | None = None   # [flesh] lip_mesh_size_m: lips kept apart, meshed at this size (m)
    degree: int = 1                # displacement degree: 1 (P1) or 2 (P2)
    fixed_rule: str = "skull_layer"
    control_rule: str = "all"
    control_distance: float | None = None
    optimized_distance: float = 0.02
    moving_threshold: float = 1e-4
    skin_tolerance: float = 0.002
    youngs_modulus: float = 60000.0
    poisson_ratio: float = 0.4
    density: float = 1100.0
    normal_weight: float = 0.002   # m: weight of face normals in the objective (0: positions only)
    laplacian_weight: float = 0.0  # weight of the skin's graph Laplacian in the objective (0: none)
    formulation: Formulation = SOUND   # [optimization]: the fit (fenics_face.optimize.formulation)
    source: Path | str = "scene"
    collider: ColliderSpec | None = None    # [collider]; None: no contact is built
    playback: PlaybackSpec | None = None    # [playback]; None: the command line's defaults
    teeth: Teeth | None = None              # [teeth] (fenics_face.scene.teeth); None: no teeth
    jaw: Jaw | None = None                  # [jaw] (fenics_face.scene.jaw); None: every skull-side node fixed
    jaw_poses: dict | None = None           # target -> JawPose (x = R X + t of rest points); None without [jaw]
    contact: Contact | None = None          # [contact]; None: no lip or teeth contact

    def where(self, section: str, key: str) -> str:
        """The InputError source naming a setting of this scene."""
        return f"{self.source}: [{section}] {key}"


@dataclass
class SceneMesh:
    """The flesh mesh of a scene with its node classes and regions."""

    mesh: FleshMesh
    node_classes: dict  # fixed / control_candidates / free (+ mandible with [jaw]): bool (N,)
    optimized: np.ndarray  # bool (T,): tets whose material is optimized (#OT)
    moving: np.ndarray  # bool (n,): skin vertices moved by some target
    skin_outside_m: np.ndarray  # (n,) distance of each skin vertex outside the tets (0 inside), m
    counts: dict
    mesh_time_s: float
    stored: Path | None = None  # the stored mesh used (None: meshed now)


# ----------------------------------------------------------------------------- validation helpers


def _where(path, section, key=None):
    return f"{path}: [{section}]" + (f" {key}" if key else "") if section else f"{path}: {key}"


def _typed(path, section, key, value, kind):
    return typed(_where(path, section, key), value, kind)


def _section(path, doc, name, spec):
    raw = doc.get(name, {})
    if not isinstance(raw, dict):
        raise InputError(_where(path, None, name), f"must be a table [{name}], got {type(raw).__name__}")
    unknown = sorted(set(raw) - set(spec))
    if unknown:
        raise InputError(_where(path, name, unknown[0]),
                         f"unknown key (known keys: {', '.join(sorted(spec))})")
    out = {}
    for key, (kind, default) in spec.items():
        out[key] = _typed(path, name, key, raw[key], kind) if key in raw else default
    return out


def _positive(path, section, key, value):
    if not value > 0:
        raise InputError(_where(path, section, key), f"must be positive, got {value!r}")


def _resolve(path: Path, section, key, rel: str) -> Path:
    p = Path(rel)
    if not p.is_absolute():
        p = path.parent / p
    if not p.is_file():
        raise InputError(_where(path, section, key), f"file not found: {p}")
    return p


def _check_array(src, a, n=None):
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(src, f"must be an (n, 3) array, got shape {a.shape}")
    if n is not None and len(a) != n:
        raise InputError(src, f"has {len(a)} vertices, the neutral skin has {n} (vertex count differs)")
    if not np.issubdtype(a.dtype, np.number):
        raise InputError(src, f"must be numeric, got {a.dtype}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise InputError(src, f"contains NaN or infinite values "
                              f"({np.count_nonzero(~np.isfinite(a).all(axis=1))} vertices)")
    return a


def validate_targets(skin_vertices, targets: dict, where) -> dict:
    """Check each target against the neutral: count, finiteness, plausible vertex order.

    ``where(name)`` gives the InputError source for target ``name``. A target whose
    vertices move by more than half the patch size for more than 5% of the vertices is
    taken to have a different vertex order.
    """
    n = len(skin_vertices)
    size = float(np.ptp(skin_vertices, axis=0).max())
    out = {}
    if not targets:
        raise InputError(where(None), "no targets given (need at least one)")
    for name, arr in targets.items():
        a = _check_array(where(name), arr, n)
        d = np.linalg.norm(a - skin_vertices, axis=1)
        far = d > 0.5 * size
        if np.count_nonzero(far) > max(1, 0.05 * n):
            raise InputError(where(name), (
                f"{np.count_nonzero(far)} of {n} vertices move by more than half the patch size "
                f"({0.5 * size * 100:.1f} cm; largest move {d.max() * 100:.1f} cm): vertex order differs from "
                f"the neutral? (or the units are wrong)"))
        out[str(name)] = a
    return out


def check_degenerate_triangles(skin_vertices, triangles, targets: dict, normal_weight: float,
                               skin_where: str, where) -> None:
    """Zero-area triangles: never allowed on the neutral skin (the flesh cannot be meshed
    under them), and not on a target when the objective compares face normals
    (``normal_weight > 0``: a degenerate triangle has no normal). ``where(name)`` gives the
    InputError source for target ``name``; messages name the first bad triangle."""
    from ..optimize.normals import degenerate_triangles

    def describe(bad):
        i = int(bad[0])
        return (f"{len(bad)} degenerate (zero-area) triangle(s), e.g. triangle {i} "
                f"(vertices {', '.join(str(int(k)) for k in triangles[i])})")

    bad = degenerate_triangles(skin_vertices, triangles)
    if len(bad):
        raise InputError(skin_where, f"{describe(bad)}: the flesh cannot be meshed under it"
                                     + ("; face normals are undefined there" if normal_weight > 0 else ""))
    if normal_weight > 0:
        for name, pos in targets.items():
            bad = degenerate_triangles(pos, triangles)
            if len(bad):
                raise InputError(where(name), (
                    f"{describe(bad)} in this target: its face normals are undefined, and "
                    f"[objective] normal_weight_m = {normal_weight:g} compares them "
                    f"(fix the target, or set normal_weight_m = 0 to fit positions only)"))


def _table(path, doc, name, spec) -> dict | None:
    """The raw optional table ``name`` (None if absent), its keys checked against ``spec``."""
    if name not in doc:
        return None
    raw = doc[name]
    if not isinstance(raw, dict):
        raise InputError(_where(path, None, name), f"must be a table [{name}], got {type(raw).__name__}")
    unknown = sorted(set(raw) - set(spec))
    if unknown:
        raise InputError(_where(path, name, unknown[0]), f"unknown key (known keys: {', '.join(sorted(spec))})")
    return raw


def _keyframes(path, section, key, value, width: int, what: str) -> list[tuple[float, tuple]]:
    """[[frame, v1, ..., v_width], ...] -> [(frame, (v1, ...)), ...]: numbers, frames >= 1
    and strictly increasing. ``what`` describes one row in messages, e.g. "[frame, x, y, z]"."""
    src = _where(path, section, key)
    if not isinstance(value, list) or not value:
        raise InputError(src, f"must be a non-empty list of {what} keyframes, got {value!r}")
    rows = []
    for i, row in enumerate(value, start=1):
        if not isinstance(row, list) or len(row) != width + 1:
            raise InputError(src, f"keyframe {i}: must be {what}, got {row!r}")
        if not all(is_number(x) for x in row):
            raise InputError(src, f"keyframe {i}: {row!r} must hold finite numbers only")
        if row[0] < 1:
            raise InputError(src, f"keyframe {i}: frame {row[0]!r} must be >= 1 (frames are numbered from 1)")
        rows.append((float(row[0]), tuple(float(x) for x in row[1:])))
    for i in range(1, len(rows)):
        if not rows[i][0] > rows[i - 1][0]:
            raise InputError(src, f"keyframe {i + 1}: frame {rows[i][0]:g} does not come after frame "
                                  f"{rows[i - 1][0]:g} (frames must increase strictly)")
    return rows


def _typed_table(path, doc, name, spec) -> dict | None:
    """The optional table ``name`` with its values checked against ``spec``'s kinds
    ("vector" values are left to their section's parser)."""
    raw = _table(path, doc, name, spec)
    if raw is None:
        return None
    return {k: v if spec[k] == "vector" else _typed(path, name, k, v, spec[k]) for k, v in raw.items()}


def _load_mouth(path, doc, verts, tris) -> dict:
    """[teeth], [jaw] (with each target's jaw pose) and [contact]: the Scene fields they set,
    None where a section is absent. The rest skin must be clear of the teeth."""
    raw_targets = {k: shape_names(v, _where(path, "targets", k)) for k, v in doc["targets"].items()}
    teeth = load_teeth(_typed_table(path, doc, "teeth", TEETH_KEYS), raw_targets, base=path.parent,
                       where=lambda key: _where(path, "teeth", key), scale=UNITS[doc["skin"].get("units", "m")])
    if teeth is not None:
        check_clear_of_skin(verts, tris, teeth, _where(path, "teeth", "file"))
    jaw = load_jaw(_typed_table(path, doc, "jaw", JAW_KEYS), lambda key: _where(path, "jaw", key),
                   has_teeth=teeth is not None)
    poses = jaw_poses(jaw, teeth, raw_targets, lambda target: _where(path, "targets", target))
    contact = load_contact(_typed_table(path, doc, "contact", CONTACT_KEYS), lambda key: _where(path, "contact", key),
                           has_teeth=teeth is not None)
    if contact is not None:
        check_rest(contact, verts, tris, teeth, lambda key: _where(path, "contact", key))
    return dict(teeth=teeth, jaw=jaw, jaw_poses=poses, contact=contact)


def _load_collider(path, doc) -> ColliderSpec | None:
    raw = _table(path, doc, "collider", COLLIDER_KEYS)
    if raw is None:
        return None
    for key in ("radius_m", "path"):
        if key not in raw:
            raise InputError(_where(path, "collider", key), "missing (a [collider] needs radius_m and path)")
    shape = _typed(path, "collider", "shape", raw["shape"], "str") if "shape" in raw else "sphere"
    if shape not in COLLIDER_SHAPES:
        raise InputError(_where(path, "collider", "shape"),
                         f"unknown shape {shape!r} (known: {', '.join(COLLIDER_SHAPES)})")
    radius = _typed(path, "collider", "radius_m", raw["radius_m"], "float")
    _positive(path, "collider", "radius_m", radius)
    stiffness = None
    if "stiffness_n_m3" in raw:
        stiffness = _typed(path, "collider", "stiffness_n_m3", raw["stiffness_n_m3"], "float")
        _positive(path, "collider", "stiffness_n_m3", stiffness)
    keys = _keyframes(path, "collider", "path", raw["path"], 3, "[frame, x, y, z] (metres)")
    return ColliderSpec(radius_m=radius, path=tuple(keys), stiffness_n_m3=stiffness, shape=shape)


def _load_playback(path, doc, targets) -> PlaybackSpec | None:
    raw = _table(path, doc, "playback", PLAYBACK_KEYS)
    if raw is None:
        return None
    fps = mode = frames = weights = None
    if "fps" in raw:
        fps = _typed(path, "playback", "fps", raw["fps"], "float")
        _positive(path, "playback", "fps", fps)
    if "mode" in raw:
        mode = _typed(path, "playback", "mode", raw["mode"], "str")
        if mode not in PLAYBACK_MODES:
            raise InputError(_where(path, "playback", "mode"),
                             f"unknown mode {mode!r} (known: {', '.join(PLAYBACK_MODES)})")
    if "frames" in raw:
        frames = _typed(path, "playback", "frames", raw["frames"], "int")
        if frames < 1:
            raise InputError(_where(path, "playback", "frames"), f"must be >= 1, got {frames!r}")
    if "weights" in raw:
        table = raw["weights"]
        if not isinstance(table, dict):
            raise InputError(_where(path, "playback", "weights"),
                             f"must be a table [playback.weights] of target = [[frame, weight], ...], "
                             f"got {type(table).__name__}")
        weights = {}
        for name, value in table.items():
            key = f"weights.{name}"
            if name not in targets:
                raise InputError(_where(path, "playback", key), f"names no target (targets: {', '.join(targets)})")
            keys = _keyframes(path, "playback", key, value, 1, "[frame, weight]")
            for i, (f, (w,)) in enumerate(keys, start=1):
                if not 0.0 <= w <= 1.0:
                    raise InputError(_where(path, "playback", key),
                                     f"keyframe {i} (frame {f:g}): weight {w!r} lies outside [0, 1]")
            weights[name] = [(f, w) for f, (w,) in keys]
    shapes = _playback_shapes(path, raw["shapes"], targets) if "shapes" in raw else None
    detail = None
    if "detail" in raw:
        detail = _typed(path, "playback", "detail", raw["detail"], "str")
        if detail not in PLAYBACK_DETAILS:
            raise InputError(_where(path, "playback", "detail"),
                             f"unknown detail {detail!r} (known: {', '.join(PLAYBACK_DETAILS)})")
    base = None
    if "base" in raw:
        base = _typed(path, "playback", "base", raw["base"], "str")
        if base not in targets:
            raise InputError(_where(path, "playback", "base"), f"names no target (targets: {', '.join(targets)})")
        if weights and base in weights:
            raise InputError(_where(path, "playback", f"weights.{base}"),
                             "the base takes no track: it plays where the other targets' weights are 0")
    return PlaybackSpec(fps=fps, mode=mode, frames=frames, weights=weights, shapes=shapes, detail=detail, base=base)


def _playback_shapes(path, table, targets) -> dict[str, tuple[str, ...]]:
    """[playback.shapes]: target = ["shape", ...] (fenics_face.playback.performance)."""
    if not isinstance(table, dict):
        raise InputError(_where(path, "playback", "shapes"),
                         f"must be a table [playback.shapes] of target = [\"shape\", ...], got {type(table).__name__}")
    shapes = {}
    for name, value in table.items():
        key = f"shapes.{name}"
        if name not in targets:
            raise InputError(_where(path, "playback", key), f"names no target (targets: {', '.join(targets)})")
        if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
            raise InputError(_where(path, "playback", key), f"must be a non-empty list of shape names, got {value!r}")
        shapes[name] = tuple(value)
    return shapes


# ----------------------------------------------------------------------------- loading


def read_surface(path: Path, scale: float, where: str) -> tuple:
    """(vertices m, triangles int64) of a surface file: OBJ/OBJ.gz (quads fan-triangulated) or
    .npz with ``vertices`` and ``triangles``; ``scale``: metres per file unit."""
    path = Path(path)
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in ("vertices", "triangles") if k in z.files}
        except Exception as exc:
            raise InputError(where, f"cannot read npz {path}: {exc}") from None
        for k in ("vertices", "triangles"):
            if k not in arrays:
                raise InputError(where, f"{path} has no array {k!r}")
        v, tris = arrays["vertices"], np.asarray(arrays["triangles"])
    else:
        v, polys = read_obj(path)
        tris = triangulate(polys)
    v = _check_array(f"{path}: vertices", v) * scale
    if tris.ndim != 2 or tris.shape[1] != 3 or not np.issubdtype(tris.dtype, np.integer) or len(tris) == 0:
        raise InputError(f"{path}: triangles",
                         f"must be a non-empty (m, 3) integer array, got {tris.shape} {tris.dtype}")
    tris = tris.astype(np.int64)
    if tris.min() < 0 or tris.max() >= len(v):
        raise InputError(f"{path}: triangles", f"indices must lie in [0, {len(v) - 1}]")
    return v, tris


def with_targets(scene: Scene, names, where: str = "--targets") -> Scene:
    """``scene`` with only the targets ``names`` (in the scene's order), and every per-target
    setting (control-site caps, jaw poses, sculpted teeth, playback tracks and base) of the
    others dropped: the scene as if its file listed only those targets.

    Parameters
    ----------
    scene : Scene
        A loaded scene.
    names : iterable of str
        Some of its targets (at least one).
    where : str
        What named them, for the message.

    Returns
    -------
    Scene
        A new scene (``scene`` itself is unchanged).

    Raises
    ------
    InputError
        No name, or a name that is not a target of the scene.
    """
    wanted = list(dict.fromkeys(names))
    if not wanted:
        raise InputError(where, "names no target (need at least one)")
    unknown = [name for name in wanted if name not in scene.targets]
    if unknown:
        raise InputError(where, f"{', '.join(map(repr, unknown))}: not a target of {scene.source} "
                                f"(targets: {', '.join(scene.targets)})")
    kept = [name for name in scene.targets if name in wanted]

    def only(mapping):
        return None if mapping is None else {k: v for k, v in mapping.items() if k in kept}

    search = scene.formulation.search
    caps = tuple((k, v) for k, v in search.max_control_nodes_by_target if k in kept)
    formulation = replace(scene.formulation, search=replace(search, max_control_nodes_by_target=caps))
    teeth = scene.teeth
    if teeth is not None:
        teeth = replace(teeth, lower_by_target=only(teeth.lower_by_target))
    playback = scene.playback
    if playback is not None:
        playback = replace(playback, weights=only(playback.weights), shapes=only(playback.shapes),
                           base=playback.base if playback.base in kept else None)
    return replace(scene, targets={name: scene.targets[name] for name in kept}, formulation=formulation,
                   teeth=teeth, jaw_poses=only(scene.jaw_poses), playback=playback)


def load_scene(path, *, stored_meshes: bool = True) -> Scene:
    """Read and validate a scene TOML, one parser per section.

    Parameters
    ----------
    path : path
        The scene file.
    stored_meshes : bool
        False leaves ``[flesh] meshes`` out (to make them anew).

    Returns
    -------
    Scene

    Raises
    ------
    InputError
        Naming the file, section and key.
    """
    path = Path(path)
    doc = _read_toml(path)
    name = _load_top(path, doc)
    verts, tris, targets, skin_key = _load_skin(path, doc)
    flesh = _load_flesh(path, doc, scale=UNITS[doc["skin"].get("units", "m")], stored_meshes=stored_meshes)
    nodes = _load_nodes(path, doc)
    material = _load_material(path, doc)
    objective = _load_objective(path, doc)
    check_degenerate_triangles(verts, tris, targets, objective["normal_weight"], _where(path, "skin", skin_key),
                               lambda tn: _where(path, "targets", tn))
    formulation = _load_optimization(path, doc, verts, tris, targets)
    mouth = _load_mouth(path, doc, verts, tris)
    return Scene(name=name, skin_vertices=verts, skin_triangles=tris, targets=targets, **flesh, **nodes,
                 **material, **objective, formulation=formulation, source=path,
                 collider=_load_collider(path, doc), playback=_load_playback(path, doc, targets), **mouth)


def _read_toml(path: Path) -> dict:
    if not path.is_file():
        raise InputError(path, "scene file not found")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, f"not valid TOML: {exc}") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc}") from None


def _load_top(path: Path, doc: dict) -> str:
    """The top level: known sections only, and the scene's name."""
    known_top = {"name", "skin", "targets", "collider", "playback", "optimization", "teeth", "jaw", "contact",
                 *DEFAULTS}
    unknown = sorted(set(doc) - known_top)
    if unknown:
        raise InputError(_where(path, None, unknown[0]),
                         f"unknown key or section (known: {', '.join(sorted(known_top))})")
    if "name" not in doc:
        raise InputError(_where(path, None, "name"), "missing (the scene needs a name)")
    return _typed(path, None, "name", doc["name"], "str")


def _load_skin(path: Path, doc: dict) -> tuple:
    """[skin] and [targets]: (vertices m, triangles, targets, the [skin] key used)."""
    if "skin" not in doc or not isinstance(doc["skin"], dict):
        raise InputError(_where(path, "skin"), "missing table [skin] (with file = ... or obj = ...)")
    skin = doc["skin"]
    unknown = sorted(set(skin) - set(SKIN_KEYS))
    if unknown:
        raise InputError(_where(path, "skin", unknown[0]), f"unknown key (known keys: {', '.join(sorted(SKIN_KEYS))})")
    for k, kind in SKIN_KEYS.items():
        if k in skin:
            _typed(path, "skin", k, skin[k], kind)
    if ("file" in skin) == ("obj" in skin):
        raise InputError(_where(path, "skin"), "give exactly one of file = \"....npz\" or obj = \"....obj\"")
    units = skin.get("units", "m")
    if units not in UNITS:
        raise InputError(_where(path, "skin", "units"), f"must be one of {', '.join(UNITS)}, got {units!r}")
    raw_targets = doc.get("targets")
    if not isinstance(raw_targets, dict) or not raw_targets:
        raise InputError(_where(path, "targets"), "missing or empty table [targets] (name = npz key or OBJ path)")
    raw_targets = {k: shape_names(val, _where(path, "targets", k)) for k, val in raw_targets.items()}
    read = _skin_from_npz if "file" in skin else _skin_from_obj
    verts, tris, tgt = read(path, skin, raw_targets, UNITS[units])
    tris = tris.astype(np.int64)
    if len(tris) == 0 or len(verts) == 0:
        raise InputError(_where(path, "skin"), "the skin patch is empty")
    if tris.min() < 0 or tris.max() >= len(verts):
        raise InputError(_where(path, "skin"), f"triangle indices must lie in [0, {len(verts) - 1}]")
    targets = validate_targets(verts, tgt, lambda tn: _where(path, "targets", tn))
    return verts, tris, targets, "file" if "file" in skin else "obj"


def _skin_from_npz(path: Path, skin: dict, raw_targets: dict, scale: float) -> tuple:
    """(vertices m, triangles, targets m) from [skin] file = an npz."""
    npz_path = _resolve(path, "skin", "file", skin["file"])
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile / format errors
        raise InputError(_where(path, "skin", "file"), f"cannot read npz {npz_path}: {exc}") from None
    for k in ("vertices", "triangles"):
        if k not in arrays:
            raise InputError(_where(path, "skin", "file"), f"{npz_path} has no array {k!r}")
    verts = _check_array(f"{npz_path}: vertices", arrays["vertices"]) * scale
    tris = np.asarray(arrays["triangles"])
    if tris.ndim != 2 or tris.shape[1] != 3 or not np.issubdtype(tris.dtype, np.integer):
        raise InputError(f"{npz_path}: triangles", f"must be an (m, 3) integer array, got {tris.shape} {tris.dtype}")
    tgt = {}
    for tname, names in raw_targets.items():
        where = _where(path, "targets", tname)
        tgt[tname] = _check_array(where, shape_sum(arrays, names, file=npz_path, where=where)) * scale
    return verts, tris, tgt


def _skin_from_obj(path: Path, skin: dict, raw_targets: dict, scale: float) -> tuple:
    """(vertices m, triangles, targets m) from [skin] obj = an OBJ and one OBJ per target."""
    obj_path = _resolve(path, "skin", "obj", skin["obj"])
    v, polys = read_obj(obj_path)
    verts = v * scale
    tgt = {}
    for tname, rel in raw_targets.items():
        if not isinstance(rel, str):
            raise InputError(_where(path, "targets", tname), "a list of source shapes needs [skin] file = an npz "
                                                             "with a 'neutral' array (an OBJ skin names one file)")
        tp = _resolve(path, "targets", tname, rel)
        tv, _ = read_obj(tp)
        tgt[tname] = _check_array(_where(path, "targets", tname), tv, len(verts)) * scale
    return verts, triangulate(polys), tgt


def _load_flesh(path: Path, doc: dict, *, scale: float, stored_meshes: bool) -> dict:
    """[flesh]: the Scene fields it sets."""
    fl = _section(path, doc, "flesh", DEFAULTS["flesh"])
    _positive(path, "flesh", "thickness_m", fl["thickness_m"])
    _positive(path, "flesh", "mesh_size_m", fl["mesh_size_m"])
    degree = check_degree(fl["degree"], _where(path, "flesh", "degree"))
    skull = skull_surface = None
    if fl["skull"] is not None:
        skull = _resolve(path, "flesh", "skull", fl["skull"])
        skull_surface = read_surface(skull, scale, _where(path, "flesh", "skull"))
    meshes = tuple(_resolve(path, "flesh", "meshes", m) for m in fl["meshes"]) if stored_meshes else ()
    if fl["max_tets"] < 1:
        raise InputError(_where(path, "flesh", "max_tets"), f"must be >= 1, got {fl['max_tets']!r}")
    lip = fl["lip_mesh_size_m"]
    if lip is not None:
        _positive(path, "flesh", "lip_mesh_size_m", lip)
        if lip > fl["mesh_size_m"]:
            raise InputError(_where(path, "flesh", "lip_mesh_size_m"),
                             f"must not exceed mesh_size_m ({fl['mesh_size_m']!r}), got {lip!r}")
    return dict(thickness=fl["thickness_m"], mesh_size=fl["mesh_size_m"], skull=skull, skull_surface=skull_surface,
                meshes=meshes, max_tets=fl["max_tets"], degree=degree, lip_mesh_size=lip)


def _load_nodes(path: Path, doc: dict) -> dict:
    """[nodes]: the Scene fields it sets."""
    nd = _section(path, doc, "nodes", DEFAULTS["nodes"])
    if nd["fixed"] not in ("skull_layer",):
        raise InputError(_where(path, "nodes", "fixed"), f"unknown rule {nd['fixed']!r} (known: 'skull_layer')")
    if nd["control"] not in ("all", "skin_side"):
        raise InputError(_where(path, "nodes", "control"),
                         f"unknown rule {nd['control']!r} (known: 'all', 'skin_side')")
    if nd["control"] == "skin_side":
        if nd["control_distance_m"] is None:
            raise InputError(_where(path, "nodes", "control_distance_m"), "required when control = \"skin_side\"")
        _positive(path, "nodes", "control_distance_m", nd["control_distance_m"])
    for k in ("optimized_distance_m", "moving_threshold_m", "skin_tolerance_m"):
        if nd[k] < 0:
            raise InputError(_where(path, "nodes", k), f"must not be negative, got {nd[k]!r}")
    return dict(fixed_rule=nd["fixed"], control_rule=nd["control"], control_distance=nd["control_distance_m"],
                optimized_distance=nd["optimized_distance_m"], moving_threshold=nd["moving_threshold_m"],
                skin_tolerance=nd["skin_tolerance_m"])


def _load_material(path: Path, doc: dict) -> dict:
    """[material]: the Scene fields it sets."""
    mt = _section(path, doc, "material", DEFAULTS["material"])
    if not mt["youngs_modulus_pa"] > 0:
        raise InputError(_where(path, "material", "youngs_modulus_pa"),
                         f"must be positive, got {mt['youngs_modulus_pa']!r}")
    if not -1.0 < mt["poisson_ratio"] < 0.5:
        raise InputError(_where(path, "material", "poisson_ratio"),
                         f"must lie in (-1, 0.5), got {mt['poisson_ratio']!r}")
    _positive(path, "material", "density_kg_m3", mt["density_kg_m3"])
    return dict(youngs_modulus=mt["youngs_modulus_pa"], poisson_ratio=mt["poisson_ratio"],
                density=mt["density_kg_m3"])


def _load_objective(path: Path, doc: dict) -> dict:
    """[objective]: the Scene fields it sets."""
    ob = _section(path, doc, "objective", DEFAULTS["objective"])
    for key in ("normal_weight_m", "laplacian_weight"):
        if ob[key] < 0:
            raise InputError(_where(path, "objective", key), f"must not be negative, got {ob[key]!r}")
    return dict(normal_weight=ob["normal_weight_m"], laplacian_weight=ob["laplacian_weight"])


def _load_optimization(path: Path, doc: dict, verts: np.ndarray, tris: np.ndarray, targets: dict) -> Formulation:
    """[optimization]: a preset (``formulation``, default "sound") and what differs
    (fenics_face.optimize.formulation), checked against the skin and the targets."""
    raw = doc.get("optimization", {})
    if not isinstance(raw, dict):
        raise InputError(_where(path, None, "optimization"),
                         f"must be a table [optimization], got {type(raw).__name__}")
    if "formulation" in raw:
        _typed(path, "optimization", "formulation", raw["formulation"], "str")
    formulation = formulation_of(raw, _where(path, "optimization"))
    patch_size = float(np.ptp(verts[np.unique(tris)], axis=0).max())
    control = formulation.control
    if control.control_load == "kernel" and control.control_radius_m > patch_size:
        raise InputError(_where(path, "optimization", "control_radius_m"),
                         f"{control.control_radius_m!r} m is larger than the skin patch ({patch_size:.3f} m across)")
    for tname, _ in formulation.search.max_control_nodes_by_target:
        if tname not in targets:
            raise InputError(_where(path, "optimization", f"max_control_nodes_by_target.{tname}"),
                             f"names no target (targets: {', '.join(targets)})")
    return formulation


def scene_from_arrays(name, skin_vertices, skin_triangles, targets: dict, **settings) -> Scene:
    """A Scene built in code (e.g. the analytic shell), validated like a TOML one."""
    v = _check_array(f"{name}: skin vertices", skin_vertices)
    t = np.asarray(skin_triangles, dtype=np.int64)
    tg = validate_targets(v, targets, lambda tn: f"{name}: [targets] {tn}")
    if "degree" in settings:
        settings["degree"] = check_degree(settings["degree"], f"{name}: [flesh] degree")
    check_degenerate_triangles(v, t, tg, settings.get("normal_weight", Scene.normal_weight),
                               f"{name}: skin triangles", lambda tn: f"{name}: [targets] {tn}")
    if settings.get("teeth") is not None:
        check_clear_of_skin(v, t, settings["teeth"], f"{name}: [teeth] file")
    if settings.get("contact") is not None:
        check_rest(settings["contact"], v, t, settings.get("teeth"), lambda key: f"{name}: [contact] {key}")
    if settings.get("jaw") is not None and "jaw_poses" not in settings:
        settings["jaw_poses"] = jaw_poses(settings["jaw"], settings.get("teeth"), tg,
                                          lambda tn: f"{name}: [targets] {tn}")
    return Scene(name=name, skin_vertices=v, skin_triangles=t, targets=tg, source=name, **settings)


# ----------------------------------------------------------------------------- meshing


def flesh_mesh_of(scene: Scene, *, remesh: bool = False) -> tuple[FleshMesh, Path | None]:
    """The scene's flesh mesh and the stored file it came from: the stored mesh made at the scene's
    mesh size (``[flesh] meshes``, checked against the skin and the settings), else (or with
    ``remesh``) a new one from ``build_flesh_mesh``."""
    from .shipped_mesh import load_flesh_mesh, select_stored_mesh

    where = scene.where("flesh", "meshes")
    if not remesh and scene.meshes:
        chosen = select_stored_mesh(scene.meshes, scene.mesh_size, scene.thickness, scene.skull_surface is not None,
                                    where, lip_mesh_size=scene.lip_mesh_size)
        if chosen is not None:
            return load_flesh_mesh(chosen, scene.skin_vertices, scene.skin_triangles, scene.skull_surface), chosen
    mesh = build_flesh_mesh(scene.skin_vertices, scene.skin_triangles, thickness=scene.thickness,
                            mesh_size=scene.mesh_size, skull=scene.skull_surface, max_tets=scene.max_tets,
                            source=f"{scene.source}: [flesh]", lip_mesh_size=scene.lip_mesh_size,
                            skull_source=scene.where("flesh", "skull") if scene.skull is not None else None)
    return mesh, None


@single_threaded_blas()       # batched 3x3 algebra: OpenBLAS threads only cost here (and stall on a busy machine)
def build_scene_mesh(scene: Scene, *, remesh: bool = False) -> SceneMesh:
    """Flesh mesh (stored or new, ``flesh_mesh_of``) + node classes + optimized region (+ a check
    that the skin lies in the tets).

    With [jaw] the skull-side nodes split into ``node_classes["fixed"]`` (the cranium) and
    ``node_classes["mandible"]`` (fenics_face.scene.jaw.select_mandible; ``counts["mandible_nodes"]``);
    a plane selecting none or all of them is an InputError naming [jaw] mandible.
    """
    t0 = time.perf_counter()
    mesh, stored = flesh_mesh_of(scene, remesh=remesh)
    classes = classify_nodes(mesh, fixed=scene.fixed_rule, control=scene.control_rule,
                             control_distance=scene.control_distance, skin_vertices=scene.skin_vertices)
    if scene.jaw is not None:       # the skull side split: cranium (fixed) and mandible
        classes["mandible"] = select_mandible(scene.jaw, mesh.points, classes["fixed"], scene.where("jaw", "mandible"))
        band, neck = jaw_band(scene.jaw, mesh.points, classes["fixed"],  # free: no bone between the jaws,
                              None if scene.teeth is None else scene.teeth.lower_vertices)   # nor beyond its reach
        classes["mandible"] = classes["mandible"] & ~band & ~neck          # neck: held with the cranium
        classes["fixed"] = classes["fixed"] & ~classes["mandible"] & ~band
        classes["free"] = classes["free"] | band
    moving = moving_vertices(scene.skin_vertices, scene.targets, scene.moving_threshold)
    opt = optimized_tets(mesh, scene.skin_vertices, moving, scene.optimized_distance)
    outside = distance_outside(mesh.points, mesh.tets, scene.skin_vertices)
    bad = outside > scene.skin_tolerance
    if bad.any():
        what = f"the stored mesh {stored}" if stored is not None else "the tet mesh"
        raise InputError(scene.where("nodes", "skin_tolerance_m"), (
            f"{np.count_nonzero(bad)} skin vertices lie outside {what} by more than "
            f"{scene.skin_tolerance * 1000:.2f} mm (largest {outside.max() * 1000:.2f} mm); "
            + ("it does not fit the scene's skin: regenerate it" if stored is not None else
               "use a smaller [flesh] mesh_size_m or a larger tolerance")))
    elapsed = time.perf_counter() - t0
    size_cm = float(np.ptp(scene.skin_vertices[np.unique(scene.skin_triangles)], axis=0).max()) * 100.0
    counts = {
        "surface_vertices": int(len(scene.skin_vertices)),
        "nodes": int(len(mesh.points)),
        "tets": int(len(mesh.tets)),
        "optimized_tets": int(np.count_nonzero(opt)),
        "size_cm": round(size_cm, 2),
    }
    if "mandible" in classes:
        counts["mandible_nodes"] = int(np.count_nonzero(classes["mandible"]))
    if scene.lip_mesh_size is not None:
        from .lip_check import lip_separation

        counts.update(lip_separation(mesh.points, mesh.tets, scene.skin_vertices, scene.skin_triangles,
                                     max_gap=scene.mesh_size, lip_size=scene.lip_mesh_size,
                                     depth=scene.thickness,
                                     teeth=None if scene.teeth is None else
                                     np.vstack([scene.teeth.upper_vertices, scene.teeth.lower_vertices])))
    return SceneMesh(mesh=mesh, node_classes=classes, optimized=opt, moving=moving, skin_outside_m=outside,
                     counts=counts, mesh_time_s=elapsed, stored=stored)
