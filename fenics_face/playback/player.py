r"""Playback of an optimization result: weight tracks in, a simulated face animation out.

The paper (section 4): "when a target i is activated with weight w_i in [0, 1], we apply
the results of the force optimization as displacements of the control nodes scaled by
w_i". Per frame the control nodes of the *active* targets (w_i > 0 at either end of the
frame interval) are prescribed at sum_i w_i u_i, with u_i target i's fitted equilibrium
(``held_field``): its optimized displacement d_i on its own control nodes, as the paper
has it, and on another target's control node the displacement target i's fit gave that
node. The paper's sum of w_i d_i over the targets a node is control for leaves out the
other targets' motion of it, which is not small when the targets' sites differ: in the
rig's quick fit 60 of mouthSmile_L's 130 sites are not the neutral's, and the neutral's fit
moves them by up to 1.2 cm (4.6 mm on average); blending from the neutral, they were
prescribed at 0.05 d at weight 0.05, that far from where the flesh was, and the playback
stopped at the first frame that moved. With one target active both are w_i d_i; a result
without the fitted states plays the paper's rule. The fixed (skull) nodes stay at rest,
every other node is free and
either solves equilibrium (``mode="quasi_static"``: QuasiStaticSolver with the constrained
set fixed + active control nodes, warm-started from the previous frame) or follows the
implicit dynamics of ``fenics_face.playback.dynamics`` (``mode="dynamic"``: backward Euler, or
``"dynamic_midpoint"``), with inertia and an optional colliding sphere.

Kernel control (``control_load = "kernel"`` in the optimization): each site is a mesh node
with a body-force load spread around it. A target at weight w_i holds the site nodes at w_i
times their optimized displacements, as above, and applies w_i times the part of their
loads that acts on the other nodes (``driving_loads``), at the weights of each substep's time
(interpolated between the frames, as the held nodes' path is); at weight 1 that is the
optimized equilibrium exactly. Held constant over a frame's substeps instead, the loads
jumped at every frame's start while the sites moved smoothly: on the lips scene the first
substep of each frame in which the lips close moved the flesh 2.4-2.9 mm where the others
moved 1.0 mm, and was refused (docs/results.md, ninth session). Holding the sites matters:
loaded from rest by the loads alone, a fitted smile can snap to another equilibrium of the
same loads (measured on the ICT Smile: a collapsed mouth corner, 2 cm away on the skin),
while the held sites keep the flesh on the fitted branch.

Frames are numbered from 1 (as in animation packages): frame f is at t = (f - 1) / fps.
Weight tracks per target: a per-frame sequence (one weight per frame) or keyframes
[(frame, weight), ...] interpolated linearly and held outside; ``load_weights_csv``
reads a CSV with header ``frame,<target1>,<target2>,...`` (its rows are keyframes; listing
every frame makes it per-frame). Targets of the result without a track stay at 0.
Units: SI (m, s); penetrations are reported in mm.

Control nodes under the sphere: the control nodes are kinematic (prescribed), so a skin
vertex in a tet with prescribed nodes cannot yield to the sphere and is pierced (on the
synthetic slab, pressing 4 mm onto the Smile's control nodes gave 1.3-3.7 mm penetration).
By default (``release_control_in_contact``) a control node is therefore *released* for the
frames in which a skin vertex of one of its tets comes within ``CONTACT_RELEASE_MARGIN_M`` of
the sphere's surface (checked at the start of each frame, against the sphere's path over the
frame): its displacement constraint is replaced by the force that constraint was exerting
when it let go (the node's internal-force reaction, with the contact's push, less the
kernel loads the node gets anyway; held constant), so the node stays where it was -- the face
keeps its expression -- until the sphere pushes it. When the sphere has
gone, the node is blended back onto its prescribed path over ``RELEASE_BLEND_FRAMES`` frames
(its offset from the path decays linearly), so its motion stays continuous. Per frame,
``released_control_nodes`` counts them. The skull and mandible nodes are never released.

Control nodes pressed into skin contact: the same holds where the skin meets itself or the
teeth (with ``contact``). Blending several targets, the control nodes of one can carry its lip
into the other lip or the teeth, where the skin cannot yield either, and no substep is
collision-free: the rig's playback stopped so, with the time step below 1e-5 s. So a control
node is also released for the frames in which the control nodes' paths over the frame (and
the teeth's) press a skin vertex of one of its tets against another surface into the
barrier's range dhat (a pair outside it whose path enters it, or one inside it that the
paths bring closer; ``SurfaceContact.approaching_skin_vertices``), and blended back as
above when they no longer do. Without a sphere or a contact nothing changes.

The jaw (issue 21; only when playback is given ``mandible_nodes``): each target has a jaw
pose (R_i, t_i), blended with the weights of the moment (``fenics_face.playback.jaw_blend``:
linear in the rotation vector and the translation, as Phace blends jaw parameters); the
mandible nodes are held at R X + t - X of that pose, besides the control nodes at their
w_i-scaled displacements (a node in both follows the jaw), and the contact's lower-teeth
obstacle (``jaw_obstacle``) is posed the same way in every substep, at the weights
interpolated to the substep's time, so the CCD of each substep sees a small motion.

Skin contact (only when playback is given ``contact``, e.g. a SurfaceContact of the skin and
the teeth): every frame is played through the dynamics (quasi-static mode: static
substeps), whose step potential carries the contact's energy, gradient and exact Hessian
and whose line search keeps to its collision-free step (``fenics_face.playback.dynamics``);
a substep that would leave an intersection is refused and halved. The first frame is
reached from rest in static substeps (weights ramped from 0 over one frame time). Per
frame, ``playback.json`` then has ``skin_self_intersections`` (intersecting skin
edge-triangle pairs), ``lip_penetration_mm`` (over those pairs, the larger of the two
depths of the edge's ends behind the triangle's plane on the side they passed to, i.e. the
shorter end's distance to the plane: how far the skin is through itself; 0 without an
intersection), ``teeth_penetration_mm`` (the deepest skin vertex inside a posed obstacle,
``scene.obstacle_penetration``) and ``substeps``.

P2 results play the same way on a degree-2 FleshModel (``[flesh] degree = 2``): the
control nodes are vertices, and besides them only the edge nodes between skull nodes are
held (``fixed_nodes`` are the clamped set; fenics_face.fem.constraints); the edge nodes next to
control nodes are free, as they were in the optimization.
"""
from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..optimize.surface_laplacian import uniform_laplacian
from ..scene.scene_file import PLAYBACK_MODES as MODES
from ..solvers.blas_threads import single_threaded_blas
from ..solvers.quasi_static import QuasiStaticSolver
from .contact_report import skin_contact_report
from .detail_frames import blendshape_mix, check_detail, detailed_skins, mix_comparison, residual_detail, result_sculpts
from .dynamics import DynamicsSettings, FleshDynamics, Sphere
from .export import export_playback, sheet_indices
from .jaw_blend import JawBlend, pose_record, rigid_displacement

#: With a sphere: a control node is released (free) while a skin vertex of one of its tets
#: comes within this distance (m) of the sphere's surface over the frame (see ``play``).
CONTACT_RELEASE_MARGIN_M = 2e-3
#: A released control node is blended back onto its prescribed path over this many frames.
RELEASE_BLEND_FRAMES = 3
#: weight_one_gap ramps 0 -> 1 over this many quasi-static frames.
WEIGHT_ONE_FRAMES = 20


# ---------------------------------------------------------------------------- weights
def load_weights_csv(path) -> dict[str, list[tuple[float, float]]]:
    """Keyframe tracks {target: [(frame, weight), ...]} from a CSV ``frame,<t1>,<t2>...``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "weight file not found")
    with open(path, newline="", encoding="utf-8") as fh:
        rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
    if not rows or rows[0][0].strip().lower() != "frame" or len(rows[0]) < 2:
        raise InputError(path, "the header must be 'frame,<target1>,<target2>,...'")
    names = [c.strip() for c in rows[0][1:]]
    if len(set(names)) != len(names) or any(not n for n in names):
        raise InputError(path, f"target names in the header must be distinct and non-empty: {names}")
    tracks = {n: [] for n in names}
    for lineno, row in enumerate(rows[1:], start=2):
        if len(row) != len(names) + 1:
            raise InputError(path, f"line {lineno}: expected {len(names) + 1} columns, got {len(row)}")
        try:
            frame = float(row[0])
            values = [float(c) for c in row[1:]]
        except ValueError:
            raise InputError(path, f"line {lineno}: not a number in {row}") from None
        if not (math.isfinite(frame) and frame == int(frame) and frame >= 1):
            raise InputError(path, f"line {lineno}: frame {row[0]!r} must be an integer >= 1")
        for n, w in zip(names, values):
            _check_weight(w, f"{path}: track {n!r}, line {lineno}")
            tracks[n].append((frame, w))
    for n in names:
        _check_track_frames(tracks[n], f"{path}: track {n!r}")
    return tracks


def _check_weight(w, where):
    if not math.isfinite(w):
        raise InputError(where, f"weight {w!r} is NaN or infinite")
    if not 0.0 <= w <= 1.0:
        raise InputError(where, f"weight {w!r} lies outside [0, 1]")


def _check_track_frames(keys, where):
    frames = [f for f, _ in keys]
    if not frames:
        raise InputError(where, "the track is empty")
    if any(b <= a for a, b in zip(frames, frames[1:])):
        raise InputError(where, "keyframe frames must increase strictly")


def weight_matrix(weights_by_target: dict, target_names, num_frames: int | None = None,
                  source: str = "weights") -> tuple[int, np.ndarray]:
    """(num_frames, W) with W[f, i] the weight of target_names[i] at frame f + 1, validated."""
    names = list(target_names)
    per_frame, keyed = {}, {}
    for name, track in weights_by_target.items():
        where = f"{source}: track {name!r}"
        if name not in names:
            raise InputError(where, f"unknown target; the result has {names}")
        try:
            a = np.asarray(track, dtype=float)
        except (TypeError, ValueError):
            raise InputError(where, "a track is a list of weights or of (frame, weight) pairs") from None
        if a.ndim == 1:
            if len(a) == 0:
                raise InputError(where, "the track is empty")
            for w in a:
                _check_weight(float(w), where)
            per_frame[name] = a
        elif a.ndim == 2 and a.shape[1] == 2:
            keys = [(float(f), float(w)) for f, w in a]
            for f, w in keys:
                if not (math.isfinite(f) and f >= 1):
                    raise InputError(where, f"keyframe frame {f!r} must be >= 1")
                _check_weight(w, where)
            _check_track_frames(keys, where)
            keyed[name] = np.array(keys)
        else:
            raise InputError(where, f"a track is a list of weights or of (frame, weight) pairs, got shape {a.shape}")
    if num_frames is None:
        lengths = {len(a) for a in per_frame.values()}
        if len(lengths) > 1:
            raise InputError(source, f"per-frame tracks have different lengths {sorted(lengths)}")
        num_frames = lengths.pop() if lengths else int(max((k[-1, 0] for k in keyed.values()), default=1))
    if num_frames < 1:
        raise InputError(source, f"need at least one frame, got {num_frames}")
    for name, a in per_frame.items():
        if len(a) != num_frames:
            raise InputError(f"{source}: track {name!r}",
                             f"has {len(a)} weights for {num_frames} frames (wrong length)")
    W = np.zeros((num_frames, len(names)))
    frames = np.arange(1, num_frames + 1, dtype=float)
    for name, a in per_frame.items():
        W[:, names.index(name)] = a
    for name, k in keyed.items():
        W[:, names.index(name)] = np.interp(frames, k[:, 0], k[:, 1])
    return num_frames, W


def relative_to_base(W: np.ndarray, target_names, base: str, source: str = "weights") -> np.ndarray:
    """The weights with the ``base`` target's column set to one minus the others' sum.

    With a base target (the scene's ``[playback] base``, e.g. the neutral of a rest pose that
    is not the neutral) a frame plays ``base + sum_i w_i (target_i - base)``: every part of
    playback is linear in the weights, so this is the plain blend with w_base = 1 - sum_i w_i.
    All weights 0 play the base, a single target at weight 1 plays that target.

    Parameters
    ----------
    W : (F, T) numpy.ndarray
        ``weight_matrix``'s weights; the base's column must be 0 (it takes no track).
    target_names : sequence of str
        The T targets, in W's column order.
    base : str
        The base target's name.
    source : str
        Where the tracks came from, for the messages.

    Returns
    -------
    (F, T) numpy.ndarray
        A copy of W; the base's weight may be negative where the others sum past 1.

    Raises
    ------
    InputError
        A base that names no target, or a track given for the base.
    """
    names = list(target_names)
    if base not in names:
        raise InputError(source, f"the playback base {base!r} names no target of the result ({', '.join(names)})")
    i = names.index(base)
    if np.any(W[:, i] != 0.0):
        raise InputError(f"{source}: track {base!r}", "the playback base takes no track: it plays where the "
                                                      "other targets' weights are 0")
    out = np.array(W, dtype=float)
    out[:, i] = 1.0 - (out.sum(axis=1) - out[:, i])
    return out


def ramps_in_turn(target_names, ramp_frames: int = 12) -> dict[str, list[tuple[float, float]]]:
    """Default keyframe tracks: the targets one after the other, each ramping 0 -> 1 over
    ``ramp_frames`` frames and back to 0 over as many (frame 1 is the rest pose); the whole
    animation has ``1 + 2 * ramp_frames * len(target_names)`` frames."""
    r = int(ramp_frames)
    if r < 1:
        raise InputError("ramp_frames", f"{ramp_frames!r} must be >= 1")
    tracks = {}
    for i, name in enumerate(target_names):
        start = 1 + 2 * r * i
        tracks[str(name)] = [(float(start), 0.0), (float(start + r), 1.0), (float(start + 2 * r), 0.0)]
    return tracks


# ---------------------------------------------------------------------------- result
def targets_from_result(result) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (control nodes, (k, 3) control displacements m)} from ``load_result``'s dict
    or an ``OptimizationResult``."""
    out = {}
    targets = result["targets"] if isinstance(result, dict) else result.targets
    for name, t in targets.items():
        if isinstance(t, dict):
            nodes, disp = t["control_nodes"], t["control_displacements_m"]
        else:
            nodes, disp = t.control_nodes, t.control_displacements
        nodes = np.asarray(nodes, dtype=np.int64)
        disp = np.asarray(disp, dtype=float).reshape(-1, 3)
        if len(nodes) != len(disp) or not np.all(np.isfinite(disp)):
            raise InputError(f"result: target {name!r}",
                             "control nodes and displacements do not match or are not finite")
        out[str(name)] = (nodes, disp)
    return out


def fitted_displacement(model, result, name: str) -> np.ndarray:
    """Target ``name``'s fitted equilibrium (dof array, m) from ``load_result``'s dict (its
    vertex displacements; P2 edge nodes interpolated) or an ``OptimizationResult``."""
    targets = result["targets"] if isinstance(result, dict) else result.targets
    t = targets[name]
    if not isinstance(t, dict):
        return np.array(t.u, copy=True)
    if "vertex_displacements_m" not in t:
        raise InputError(f"result: target {name!r}", "has no fitted displacement for the playback base "
                                                     "(optimize again)")
    return model.to_dofs(np.asarray(t["vertex_displacements_m"], dtype=np.float64), interpolate=True)


def held_field(model, result, name: str, dofs: np.ndarray, d: np.ndarray) -> np.ndarray:
    """What target ``name`` at weight 1 holds a held node at (dof array, m): its fitted
    equilibrium (``fitted_displacement``), exactly its control displacements ``d`` on its
    own control dofs ``dofs``; for a result without the fitted states, ``d`` there and 0
    elsewhere (the paper's rule). Module docstring: why the fitted state."""
    t = (result["targets"] if isinstance(result, dict) else result.targets)[name]
    fitted = "vertex_displacements_m" in t if isinstance(t, dict) else getattr(t, "u", None) is not None
    field = fitted_displacement(model, result, name) if fitted else np.zeros(model.num_dofs)
    field[dofs] = d
    return field


def driving_loads(model, result, fixed_nodes) -> dict[str, np.ndarray] | None:
    """For a result whose control sites are kernel loads (``control_load = "kernel"``): per
    target the load dof array (N) its sites apply at weight 1 on the nodes other than the
    sites themselves (those are held: module docstring). None for a result whose sites are
    nodal forces or held nodes (the paper's playback: displacements only)."""
    control = {k: result[k] for k in ("control_load", "control_radius_m") if k in result} \
        if isinstance(result, dict) else dict(getattr(result, "control", {}))
    if str(control.get("control_load", "point")) != "kernel":
        return None
    from ..optimize.control_loads import ControlLoads

    loads = ControlLoads(model, model.node_dofs(np.asarray(fixed_nodes, dtype=np.int64)),
                         float(control["control_radius_m"]))
    targets = result["targets"] if isinstance(result, dict) else result.targets
    out = {}
    for name, t in targets.items():
        nodes, forces = (t["control_nodes"], t["forces_n"]) if isinstance(t, dict) else (t.control_nodes, t.forces)
        nodes = np.asarray(nodes, dtype=np.int64)
        forces = np.asarray(forces, dtype=float).reshape(-1, 3)
        if len(forces) != len(nodes) or not np.all(np.isfinite(forces)):
            raise InputError(f"result: target {name!r}", "control sites and forces do not match or are not finite")
        f = loads.loads(nodes, forces)
        f[model.node_dofs(nodes)] = 0.0           # the sites are held: their own share is a reaction
        out[str(name)] = f
    return out


def weight_one_gap(model, sampler, result, fixed_nodes, name: str, **jaw) -> float:
    """Largest distance (m) between the skin of target ``name`` at weight 1 (every other
    target at 0), solved quasi-statically as playback drives it, and the skin the optimizer
    reported for it (``target<i>_skin_m`` of result.npz): how exactly playback reproduces the fit.
    The weight ramps over WEIGHT_ONE_FRAMES quasi-static frames, each warm-started from the last;
    ``jaw``: play's ``mandible_nodes``, ``jaw_poses``, ``contact`` (and the triangles as
    ``skin_triangles``) for a scene with a jaw."""
    data = result["targets"][name] if isinstance(result, dict) else result.targets[name]
    fitted = data["skin_m"] if isinstance(data, dict) else data.skin_positions
    names = list(result["targets"] if isinstance(result, dict) else result.targets)
    ramp = {n: [(1, 1.0 / WEIGHT_ONE_FRAMES * (n == name)), (WEIGHT_ONE_FRAMES, float(n == name))] for n in names}
    triangles = jaw.pop("skin_triangles", None)
    played = play(model, sampler, triangles, result, ramp, fixed_nodes=fixed_nodes, mode="quasi_static",
                  num_frames=WEIGHT_ONE_FRAMES, **jaw)
    return float(np.linalg.norm(played.skin_positions[-1] - np.asarray(fitted), axis=1).max())


@dataclass
class PlaybackResult:
    frames: list[dict]                 # per frame: frame, time_s, weights, max_penetration_mm, ...
    displacements: np.ndarray          # (F, dofs) m
    skin_positions: np.ndarray         # (F, n, 3) m
    sphere_centres: np.ndarray | None  # (F, 3) m
    sphere_radius_m: float | None
    max_penetration_mm: float          # over the frames (the bar: < 0.5 mm)
    max_substep_penetration_mm: float  # over every substep
    wall_seconds: float
    mode: str
    fps: float
    contact_built: bool
    penalty_stiffness_n_m3: float | None
    target_names: list[str] = field(default_factory=list)
    rest_skin: np.ndarray | None = None   # (n, 3) m
    jaw_poses: list | None = None         # per frame (R (3, 3), t (3,) m) of the jaw, with a jaw
    teeth: list | None = None             # [(name, rest vertices (m), triangles, moves with the jaw)]
    detail: str = "none"                  # "residual": skin_positions carry the sculpts' detail
    physics_skin: np.ndarray | None = None    # (F, n, 3) m, the skin without the detail (detail on)
    blendshape_mix: np.ndarray | None = None  # (F, n, 3) m, rest + sum w_i (sculpt_i - rest) (sculpts known)

    def summary(self) -> dict:
        """The playback.json dict: the frames' rows and the run's figures."""
        out = {"frames": self.frames, "max_penetration_mm": self.max_penetration_mm,
               "max_substep_penetration_mm": self.max_substep_penetration_mm,
               "wall_seconds": self.wall_seconds, "mode": self.mode, "fps": self.fps,
               "contact": self.contact_built, "penalty_stiffness_n_m3": self.penalty_stiffness_n_m3,
               "sphere_radius_m": self.sphere_radius_m, "targets": self.target_names,
               "units": {"time": "s", "penetration": "mm", "stiffness": "N/m^3", "positions": "m"}}
        if self.frames and "skin_self_intersections" in self.frames[0]:       # skin contact played
            out["skin_contact"] = True            # ("contact" is the sphere's)
            for key in ("skin_self_intersections", "lip_penetration_mm", "teeth_penetration_mm", "substeps"):
                if key in self.frames[0]:
                    out[f"max_{key}"] = max(r[key] for r in self.frames)
        if self.detail != "none":
            out["detail"] = self.detail
            for key in ("physics_to_mix_max_cm", "detailed_to_mix_max_cm"):
                out[f"max_{key}"] = max((r[key] for r in self.frames), default=0.0)
        return out


def _check_playback(model, result, mode: str, fps: float) -> None:
    """Refuse a mode, an fps or a result degree that playback cannot use (InputError)."""
    if mode not in MODES:
        raise InputError("playback mode", f"{mode!r}; use one of {MODES}")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise InputError("fps", f"{fps!r} must be > 0")
    if isinstance(result, dict) and "degree" in result and int(result["degree"]) != model.degree:
        raise InputError("result", f"was optimized with P{int(result['degree'])} displacement, the model is "
                                   f"P{model.degree}: set [flesh] degree = {int(result['degree'])} in the scene")


def _set_result_material(model, result) -> None:
    """The model's material from the result's mu/lam (a result without them leaves it)."""
    if isinstance(result, dict) and "mu" in result:
        from ..fem.model import Material
        model.set_material(Material(np.asarray(result["mu"], float), np.asarray(result["lam"], float)))
    elif hasattr(result, "material"):
        model.set_material(result.material)


def _scheme_settings(settings: DynamicsSettings | None, mode: str) -> DynamicsSettings:
    """The dynamics settings with the time scheme ``mode`` asks for."""
    s = settings or DynamicsSettings()
    if mode == "dynamic_midpoint":
        s = DynamicsSettings(**{**s.__dict__, "scheme": "midpoint"})
    elif mode == "dynamic":
        s = DynamicsSettings(**{**s.__dict__, "scheme": "backward_euler"}) if s.scheme != "backward_euler" else s
    return s


class Player:
    """The playback of a result's weight tracks, frame by frame (the arguments of ``play``).

    Construction checks the inputs, sets the model's material from the result and builds
    the dynamics (none for quasi-static playback without a sphere). ``run`` plays every
    frame: ``frame(k)`` holds the active control nodes at their weighted displacements
    (``prescribed``), releases those under the sphere or pressed into skin contact
    (``release_in_contact``, module docstring) and solves the frame (one quasi-static solve, the static first frame, or
    ``FleshDynamics.advance`` over its substeps). ``outcome`` gathers the PlaybackResult.

    Parameters
    ----------
    model, sampler, skin_triangles, result, weights_by_target, fixed_nodes, fps, mode, sphere,
    num_frames, settings, source, release_control_in_contact, mandible_nodes, jaw_poses, contact,
    jaw_obstacle
        As for ``play``.

    Raises
    ------
    InputError
        A mode, fps, weight track or result that cannot be played.
    """

    def __init__(self, model, sampler, skin_triangles, result, weights_by_target, *, fixed_nodes,
                 fps: float = 24.0, mode: str = "dynamic", sphere: Sphere | None = None,
                 num_frames: int | None = None, settings: DynamicsSettings | None = None,
                 source: str = "weights", release_control_in_contact: bool = True,
                 mandible_nodes=None, jaw_poses=None, contact=None, jaw_obstacle: int | None = 1,
                 detail: str = "none", sculpts: dict | None = None, base: str | None = None):
        _check_playback(model, result, mode, fps)
        self.detail = check_detail(detail)
        _set_result_material(model, result)
        self.model, self.sampler, self.skin_triangles = model, sampler, skin_triangles
        self.fps, self.mode, self.sphere = fps, mode, sphere
        targets = targets_from_result(result)
        self.names = list(targets)
        if isinstance(weights_by_target, (str, Path)):
            source = str(weights_by_target)
            weights_by_target = load_weights_csv(weights_by_target)
        self.num_frames, self.W = weight_matrix(weights_by_target, self.names, num_frames, source)
        # the weights before frame 1 (the approach ramps from them): the rest, or the base's fit
        self.start_weights = np.zeros(len(self.names))
        if base is not None:
            self.W = relative_to_base(self.W, self.names, base, source)
            self.start_weights[self.names.index(base)] = 1.0
        self.fixed = np.unique(np.asarray(fixed_nodes, dtype=np.int64))
        self.n = model.num_dofs
        self._set_jaw(mandible_nodes, jaw_poses, contact, jaw_obstacle, source)
        # the control nodes are held at the weighted sum of the targets' fitted states; kernel
        # sites add their loads on the flesh around them (module docstring)
        self.loads = driving_loads(model, result, self.held)
        self.disp_dofs = []
        for name in self.names:
            nodes, d = targets[name]
            dofs, positions = model.node_dof_positions(nodes)
            self.disp_dofs.append((nodes, dofs, d.reshape(-1)[positions]))
        self.held_fields = [held_field(model, result, name, dofs, d)
                            for name, (_, dofs, d) in zip(self.names, self.disp_dofs)]
        # control nodes under the sphere or pressed into skin contact (module docstring):
        # skin vertex -> the nodes of its tet
        self.release = (sphere is not None or contact is not None) and release_control_in_contact \
            and sampler is not None
        if self.release:
            self.vertex_nodes = model.tets[sampler.tets]       # (n_skin, 4) the nodes of each vertex's tet
            control_all = np.unique(np.concatenate([nodes for nodes, _, _ in self.disp_dofs]
                                                   + [np.zeros(0, np.int64)]))
            self.control_all = np.setdiff1d(control_all, self.held)
            self.control_dofs = model.node_dofs(self.control_all)
        self.blend = {}     # re-engaging node -> (offset (3,) m from its path, time s the blend began)
        self.blend_time = RELEASE_BLEND_FRAMES / fps
        s = _scheme_settings(settings, mode)
        use_dynamics = mode != "quasi_static" or sphere is not None or contact is not None
        self.dyn = FleshDynamics(model, s, sampler=sampler, skin_triangles=skin_triangles, sphere=sphere, fps=fps,
                                 clamped_nodes=self.held, contact=contact) if use_dynamics else None
        if contact is not None and self.jaw is not None and jaw_obstacle is not None:
            self.dyn.obstacle_poses = lambda tt: {jaw_obstacle: self.jaw.pose(self.weights_at(tt))}
        self.solvers = {}                       # quasi-static solvers by the set of active targets
        self.frames, self.U = [], np.zeros((self.num_frames, self.n))
        self.centres = np.zeros((self.num_frames, 3)) if sphere is not None else None
        # the displacement of the last frame played (m); before frame 1 the base's fitted state
        self.u = np.zeros(self.n) if base is None else fitted_displacement(model, result, base)
        self.h_hint = None                      # the last substep length (s), where the next frame starts
        self.worst_sub = 0.0                    # the deepest penetration (m) over every substep
        self.released = np.zeros(0, dtype=np.int64)
        self.hold = np.zeros(self.n)            # the held reaction forces of the released control nodes (N)
        self.jaw_frames = []                    # per frame the jaw's (R, t), with a jaw
        self._set_detail(result, sculpts)

    def _set_detail(self, result, sculpts) -> None:
        """The sculpts (for the blendshape mix) and, with detail on, the targets' residuals
        (``fenics_face.playback.detail_frames``), checked before anything is played."""
        self.sculpts = result_sculpts(result, sculpts) if self.sampler is not None else None
        self.residuals = None
        if self.detail == "none":
            return
        if self.sampler is None or self.skin_triangles is None or self.sculpts is None:
            raise InputError("playback detail", f"{self.detail!r} needs the skin and every target's sculpt "
                                                f"(a result saved with its sculpts, or play's sculpts)")
        self.residuals = residual_detail(self.model, self.sampler, result, self.sculpts)

    def _set_jaw(self, mandible_nodes, jaw_poses, contact, jaw_obstacle, source) -> None:
        """The jaw (module docstring): ``mandible`` nodes, their dofs and rest points, the
        poses' blend; ``held`` = the skull and mandible nodes; the contact and its jaw obstacle."""
        self.contact, self.jaw, self.jaw_obstacle = contact, None, jaw_obstacle
        self.mandible = np.zeros(0, dtype=np.int64)
        if mandible_nodes is not None and len(mandible_nodes):
            self.mandible = np.setdiff1d(np.unique(np.asarray(mandible_nodes, dtype=np.int64)), self.fixed)
            self.jaw = JawBlend(self.names, jaw_poses or {}, f"{source}: jaw poses")
            dofs, positions = self.model.node_dof_positions(self.mandible)
            self.mandible_dofs, self.mandible_positions = dofs, positions
            self.mandible_rest = self.model.points[self.mandible]
        elif jaw_poses:
            raise InputError(f"{source}: jaw poses", "jaw poses need the mandible nodes they move")
        if contact is not None and jaw_obstacle is not None and self.jaw is not None:
            if not 0 <= jaw_obstacle < len(contact.obstacles):
                raise InputError("contact", f"the jaw's obstacle {jaw_obstacle} is not one of the contact's "
                                            f"{len(contact.obstacles)} obstacles")
        self.held = np.union1d(self.fixed, self.mandible)

    # ------------------------------------------------------------------ what the weights ask for
    def prescribed(self, w: np.ndarray) -> np.ndarray:
        """The dof displacements (m) of the held nodes at target weights ``w``: sum_i w_i
        times target i's ``held_field`` (module docstring), the mandible at the blended pose."""
        p = np.zeros(self.n)
        for wi, per_weight in zip(w, self.held_fields):
            if wi != 0.0:
                p += wi * per_weight
        if self.jaw is not None:          # the mandible at the blended pose (a control node there follows it)
            R, t = self.jaw.pose(w)
            p[self.mandible_dofs] = rigid_displacement(self.mandible_rest, R, t).reshape(-1)[self.mandible_positions]
        return p

    def driving(self, w: np.ndarray) -> np.ndarray | None:
        """The control loads (N) at weights ``w`` (None when the sites are displacements)."""
        if self.loads is None:
            return None
        return sum(wi * self.loads[name] for wi, name in zip(w, self.names))

    def constrained(self, active: np.ndarray) -> np.ndarray:
        """The held nodes: the fixed ones, the mandible's and the control nodes of the ``active`` targets."""
        parts = [self.held] + [self.disp_dofs[i][0] for i in np.flatnonzero(active)]
        return np.unique(np.concatenate(parts))

    def weights_at(self, t: float) -> np.ndarray:
        """The target weights at time ``t`` (s), linear between frames, held after the last;
        before frame 1 (t < 0) ramped from ``start_weights`` at t = -1 / fps (the first frame's
        approach: from the rest, or from the base target's fitted state)."""
        F, W = self.num_frames, self.W
        x = t * self.fps  # 0-based fractional frame
        if x < 0:
            a = max(0.0, 1.0 + x)
            return (1.0 - a) * self.start_weights + a * W[0]
        k = min(int(math.floor(x)), F - 1)
        if k >= F - 1:
            return W[F - 1]
        a = x - k
        return (1 - a) * W[k] + a * W[k + 1]

    def blend_offsets(self, tt: float) -> np.ndarray:
        """The re-engaging nodes' offsets (m) from their paths at time ``tt`` (s), decaying to 0."""
        p = np.zeros(self.n)
        for node, (off, tb) in self.blend.items():
            p[self.model.node_dofs([node])] = off * max(0.0, 1.0 - (tt - tb) / self.blend_time)
        return p

    def path(self, tt: float) -> np.ndarray:
        """Where the held nodes are at time ``tt`` (s) within a frame: weights and blends."""
        return self.prescribed(self.weights_at(tt)) + (self.blend_offsets(tt) if self.blend else 0.0)

    # ------------------------------------------------------------------ the sphere
    def near_sphere(self, u_now: np.ndarray, t0: float, t1: float) -> np.ndarray:
        """Control nodes of the tets whose skin vertices come within the margin of the
        sphere's surface while its centre moves from c(t0) to c(t1)."""
        sphere, fps = self.sphere, self.fps
        x = self.sampler.positions(u_now)
        c0, c1 = sphere.centre_at(t0, fps), sphere.centre_at(t1, fps)
        seg = c1 - c0
        a = np.clip(((x - c0) @ seg) / max(float(seg @ seg), 1e-300), 0.0, 1.0) if seg.any() else np.zeros(len(x))
        dist = np.linalg.norm(x - (c0 + a[:, None] * seg), axis=1)
        near = np.flatnonzero(dist < sphere.radius_m + CONTACT_RELEASE_MARGIN_M)
        if len(near) == 0:
            return np.zeros(0, dtype=np.int64)
        nodes = self.vertex_nodes[near].ravel()
        return np.intersect1d(nodes, self.control_all)

    # ------------------------------------------------------------------ skin contact
    def pressed_into_contact(self, u_now: np.ndarray, t0: float, t1: float) -> np.ndarray:
        """Control nodes of the tets whose skin vertices the control nodes' paths (and the
        teeth's) from t0 to t1 press against another surface, the skin or an obstacle, into
        the contact's barrier distance dhat (``SurfaceContact.approaching_skin_vertices``)."""
        c, dyn = self.contact, self.dyn
        move = np.zeros(self.n)
        move[self.control_dofs] = (self.path(t1) - self.path(t0))[self.control_dofs]
        dyn.pose_obstacles(t0)
        V0 = c.vertices(u_now)
        dyn.pose_obstacles(t1)
        V1 = c.vertices(u_now + move)
        dyn.pose_obstacles(t0)
        pressed = c.approaching_skin_vertices(V0, V1, c.dhat_m)
        return np.intersect1d(self.vertex_nodes[pressed].ravel(), self.control_all)

    def release_in_contact(self, k: int, t: float, cn: np.ndarray, row: dict) -> np.ndarray:
        """Frame ``k`` at ``t`` (s): release the control nodes near the sphere or pressed into
        skin contact over the frame (held by their reaction force), blend back those no
        longer so; the held nodes ``cn`` without them."""
        model = self.model
        t_prev = (k - 1) / self.fps if k else t
        now = np.zeros(0, dtype=np.int64)
        if self.sphere is not None:
            now = self.near_sphere(self.u, t_prev, t)
        if self.contact is not None and k:
            now = np.union1d(now, self.pressed_into_contact(self.u, t_prev, t))
        now = np.intersect1d(now, cn)
        p_prev = self.prescribed(self.weights_at(t_prev)) + self.blend_offsets(t_prev)
        for node in np.setdiff1d(self.released, now):          # no longer near or pressed: blend back
            dofs = model.node_dofs([node])
            self.blend[int(node)] = ((self.u - p_prev)[dofs], t_prev)
            self.hold[dofs] = 0.0
        new_release = np.setdiff1d(now, self.released)
        if len(new_release):                                   # hold them with their reaction force
            model.set_displacement(self.u)
            reaction = model.internal_force()
            if self.contact is not None:                       # the contact's push on them too
                reaction = reaction + self.contact.gradient(self.u)
            if self.loads is not None:                         # less the kernel loads they already get
                reaction = reaction - self.driving(self.weights_at(t_prev))
            dofs = model.node_dofs(new_release)
            self.hold[dofs] = reaction[dofs]
        for node in now:
            self.blend.pop(int(node), None)
        for node in [nd for nd, (_, tb) in self.blend.items() if t_prev - tb >= self.blend_time]:
            del self.blend[node]
        self.released = now
        self.dyn.external_force = self.hold if len(self.released) else None
        row["released_control_nodes"] = int(len(self.released))
        return np.setdiff1d(cn, self.released)

    # ------------------------------------------------------------------ one frame
    def frame(self, k: int) -> dict:
        """Play frame ``k`` (0-based); the frame's row of PlaybackResult.frames."""
        self.model.free_petsc_garbage()     # the last frame's solvers' factorizations
        t = k / self.fps
        w_now = self.W[k]
        w_prev = self.W[k - 1] if k else self.W[k]
        active = (w_now > 0) | (w_prev > 0)
        cn = self.constrained(active)
        t0 = time.perf_counter()
        row = {"frame": k + 1, "time_s": t, "weights": {nm: float(x) for nm, x in zip(self.names, w_now)}}
        if self.release:
            cn = self.release_in_contact(k, t, cn, row)
        if self.loads is not None and self.dyn is not None:
            # the kernel loads at the weights of each substep's time, as the held nodes' path,
            # with the released nodes' reactions
            hold = self.hold.copy() if self.release and len(self.released) else 0.0
            self.dyn.external_force = lambda tt: self.driving(self.weights_at(tt)) + hold
        if self.mode == "quasi_static" and self.sphere is None and self.contact is None:
            self._solve_quasi_static(active, cn, w_now, row)
        elif k == 0:
            self._settle_first_frame(cn, w_now, row)
        else:
            self._advance(t, cn, row)
        self._record(k, t, row)
        row["wall_seconds"] = time.perf_counter() - t0
        return row

    def _solve_quasi_static(self, active, cn, w_now, row) -> None:
        """Equilibrium at the frame's weights, warm-started from the last frame."""
        key = tuple(np.flatnonzero(active))
        if key not in self.solvers:
            self.solvers[key] = QuasiStaticSolver(self.model, cn, clamped_nodes=self.held)
        res = self.solvers[key].solve(self.driving(w_now), u0=self.u, prescribed=self.prescribed(w_now))
        self.u = res.u
        row.update(substeps=1, newton_iterations=res.iterations)

    def _settle_first_frame(self, cn, w_now, row) -> None:
        """The first frame is an equilibrium (possibly with the sphere already pressing in):
        a static solve with a generous Newton cap, ending at t = 0 (the sphere at frame 1)."""
        dyn = self.dyn
        dyn.t = -1.0 / self.fps
        dyn.u = self.u.copy()               # the rest, or the base's fitted state
        if self.contact is not None:      # from rest in static substeps that keep out of crossings
            dyn.pose_obstacles(dyn.t)
            adv = dyn.advance(0.0, self.path, cn, scheme="static")
            row.update(substeps=adv.substeps, rejected_substeps=adv.rejected, newton_iterations=adv.newton_iterations)
        else:
            info = dyn.step(1.0 / self.fps, self.prescribed(w_now), cn, scheme="static", max_iterations=200)
            row.update(substeps=1, newton_iterations=info.iterations)
        dyn.t, dyn.v = 0.0, np.zeros(self.n)
        self.u = dyn.u

    def _advance(self, t, cn, row) -> None:
        """The dynamics (or static substeps, for quasi-static with a sphere) up to ``t`` (s)."""
        dyn = self.dyn
        scheme = "static" if self.mode == "quasi_static" else None
        adv = dyn.advance(t, self.path, cn, scheme=scheme, h_hint=self.h_hint)
        if scheme == "static":
            dyn.v[:] = 0.0
        self.h_hint = adv.last_step_s
        self.u = dyn.u
        self.worst_sub = max(self.worst_sub, adv.max_penetration_m)
        row.update(substeps=adv.substeps, rejected_substeps=adv.rejected, newton_iterations=adv.newton_iterations)

    def _record(self, k, t, row) -> None:
        """Keep frame ``k``'s displacement; its penetration (mm), sphere centre and energy in ``row``."""
        self.U[k] = self.u
        pen = 0.0
        if self.sphere is not None:
            self.centres[k] = self.sphere.centre_at(t, self.fps)
            pen = self.dyn.skin_penetration(self.u, t)
            row["sphere_centre_m"] = self.centres[k].tolist()
        self.worst_sub = max(self.worst_sub, pen)
        row["max_penetration_mm"] = 1e3 * pen
        if self.jaw is not None:
            R, tr = self.jaw.pose(self.W[k])
            self.jaw_frames.append((R, tr))
            row["jaw_pose"] = pose_record(R, tr)
        if self.contact is not None:
            row.update(skin_contact_report(self.contact, self.u))
        if self.dyn is not None and self.mode != "quasi_static":
            row["energy_j"] = self.dyn.total_energy(t)

    # ------------------------------------------------------------------ all frames
    def run(self, progress=None) -> None:
        """Play every frame; ``progress(frame, num_frames, row)`` after each."""
        for k in range(self.num_frames):
            row = self.frame(k)
            self.frames.append(row)
            if progress is not None:
                progress(k + 1, self.num_frames, row)

    def outcome(self, t_start: float) -> PlaybackResult:
        """The frames played, as a PlaybackResult (wall time from ``t_start``, perf_counter s)."""
        F, sampler, dyn, sphere = self.num_frames, self.sampler, self.dyn, self.sphere
        skin = np.stack([sampler.positions(x) for x in self.U]) if sampler is not None else np.zeros((F, 0, 3))
        detailed, mix = self._with_detail(skin)
        physics = None
        if detailed is not None:                  # the detailed skin is the played one
            physics, skin = skin, detailed
        contact = dyn is not None and dyn.contact is not None
        teeth = None
        if self.contact is not None and self.contact.obstacles:
            moves = [self.jaw is not None and i == self.jaw_obstacle for i in range(len(self.contact.obstacles))]
            teeth = [(ob.name, np.asarray(ob.vertices) if m else ob.positions(), np.asarray(ob.triangles), m)
                     for ob, m in zip(self.contact.obstacles, moves)]
        return PlaybackResult(
            self.frames, self.U, skin, self.centres, sphere.radius_m if sphere else None,
            max((r["max_penetration_mm"] for r in self.frames), default=0.0), 1e3 * self.worst_sub,
            time.perf_counter() - t_start, self.mode, float(self.fps), bool(contact),
            dyn.contact.stiffness if contact else None, self.names,
            sampler.rest_positions if sampler is not None else None,
            self.jaw_frames if self.jaw is not None else None, teeth, self.detail,
            physics, mix)

    def _with_detail(self, skin: np.ndarray):
        """(the detailed skins or None, the blendshape mixes or None) of the frames played;
        with detail on, each frame's row gets its ``mix_comparison`` (collective)."""
        mix = blendshape_mix(self.sampler.rest_positions, self.sculpts, self.names, self.W) \
            if self.sculpts is not None else None
        if self.residuals is None:
            return None, mix
        detailed = detailed_skins(self.model, self.residuals, self.names, self.W, self.U, skin)
        rest, tri = self.sampler.rest_positions, self.skin_triangles
        L = uniform_laplacian(tri, len(rest))
        for row, y, x, xd in zip(self.frames, mix, skin, detailed):
            row.update(mix_comparison(rest, tri, y, x, xd, laplacian=L))
        return detailed, mix


@single_threaded_blas()           # one BLAS thread, unless the environment sets them
def play(model, sampler, skin_triangles, result, weights_by_target, *, fixed_nodes, fps: float = 24.0,
         mode: str = "dynamic", sphere: Sphere | None = None, num_frames: int | None = None,
         settings: DynamicsSettings | None = None, out_dir=None, progress=None,
         source: str = "weights", release_control_in_contact: bool = True, mandible_nodes=None,
         jaw_poses=None, contact=None, jaw_obstacle: int | None = 1, detail: str = "none",
         sculpts: dict | None = None, sheet_frames=None, base: str | None = None) -> PlaybackResult:
    """Play weight tracks through the optimized face; optionally export to ``out_dir``.

    Parameters
    ----------
    model : FleshModel
        Of either degree; its material is set from ``result`` when that holds mu/lam (a
        result that records another displacement degree is refused).
    sampler : SamplingOperator or None
        The skin's sampling operator.
    skin_triangles : (m, 3) int array or None
        The skin triangles (contact and export).
    result : dict or OptimizationResult
        ``load_result``'s dict or the optimizer's result.
    weights_by_target : dict or path
        {target: per-frame list | [(frame, w), ...]}, or a CSV path (``load_weights_csv``).
    fixed_nodes : int array
        The skull nodes (input ids).
    fps : float
        Frames per second.
    mode : str
        "quasi_static", "dynamic" or "dynamic_midpoint".
    sphere : Sphere, optional
        A rigid sphere pressing on the skin.
    num_frames : int, optional
        The frame count (default: from the tracks).
    settings : DynamicsSettings, optional
        Density, damping, substep control (the scheme follows ``mode``).
    out_dir : path, optional
        Export the animation there (``fenics_face.playback.export``).
    progress : callable, optional
        ``progress(frame, num_frames, row)`` after each frame.
    source : str
        Where the tracks came from, for the messages.
    release_control_in_contact : bool
        Free the control nodes under the sphere (module docstring).
    mandible_nodes : int array, optional
        The jaw's skull-side nodes (input ids), held at the blended jaw pose (module docstring).
    jaw_poses : mapping, optional
        target -> its jaw pose (``rotation`` (3, 3), ``translation`` (3,) m, or a pair); a
        target without one leaves the jaw at rest.
    contact : SurfaceContact-like, optional
        The skin's barrier contact with itself and the teeth (module docstring).
    jaw_obstacle : int, optional
        The index of the contact's obstacle that moves with the jaw (the lower teeth).
    detail : str
        "none" (default) or "residual": the skin carries the sculpts' residuals (``detail_frames``).
    sculpts : dict, optional
        Target -> sculpt (n_skin, 3) m, for a result without them (the mix and the residuals).
    sheet_frames : sequence of int, optional
        The contact sheet's frames, from 1 (default: ``export.default_sheet_frames``).
    base : str, optional
        The target all weights 0 play (``relative_to_base``); default: the rest.

    Returns
    -------
    PlaybackResult

    Raises
    ------
    InputError
        A mode, fps, weight track, result or jaw that cannot be played, contact on several ranks, or
        a detail without the sculpts it needs.
    """
    t_start = time.perf_counter()
    player = Player(model, sampler, skin_triangles, result, weights_by_target, fixed_nodes=fixed_nodes, fps=fps,
                    mode=mode, sphere=sphere, num_frames=num_frames, settings=settings, source=source,
                    release_control_in_contact=release_control_in_contact, mandible_nodes=mandible_nodes,
                    jaw_poses=jaw_poses, contact=contact, jaw_obstacle=jaw_obstacle, detail=detail,
                    sculpts=sculpts, base=base)
    if sheet_frames is not None:
        sheet_indices(sheet_frames, player.num_frames)       # checked before the playback
    player.run(progress)
    result_obj = player.outcome(t_start)
    if out_dir is not None:
        export_playback(out_dir, model, result_obj, skin_triangles, sheet_frames=sheet_frames)
        result_obj.wall_seconds = time.perf_counter() - t_start
    return result_obj
