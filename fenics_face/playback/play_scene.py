"""Play an optimization result of a scene: the one code path of `fenics-face play` and
``demos/sphere.py --scene ... --result ...``.

Steps: read ``result.npz``; decide the weight tracks, frame count, fps, mode and collider
(explicit arguments, i.e. command-line options, override the scene's ``[playback]`` and
``[collider]``; then the defaults); check the tracks (before the slow meshing); rebuild
the mesh the result was optimized on (``result.npz`` records ``mesh_size_m`` and
``skin_tolerance_m``), refuse a result made on another mesh or with another displacement
degree than the scene's ``[flesh] degree`` (checked before meshing); play
(``fenics_face.playback.player.play``) and export into the output folder.

Precedence of each choice:
  weights:  ``weights`` (a CSV path: keyframes or a performance, or {target: track}) > ``[playback.weights]`` > each
            target ramping 0 -> 1 -> 0 in turn (half a second each way; ``quick``: 3 frames).
            A performance's shape weights become target weights by the targets'
            compositions (``target_compositions``: ``[playback.shapes]`` > the ``[targets]``
            list > the target's own name; ``fenics_face.playback.performance``)
  frames:   ``frames`` > ``[playback] frames`` (not with a weights CSV) > the last keyframe
            of the weights and of the collider path (whichever is later)
  fps:      ``fps`` > ``[playback] fps`` > 24;  mode: ``mode`` > ``[playback] mode`` > "dynamic"
  mesh:     ``mesh_size_m`` / ``skin_tolerance_m`` > ``quick``'s > result.npz's > the scene's
            (``fenics_face.presets.mesh_overrides``)
  collider: the scene's ``[collider]`` unless ``use_collider=False``; no collider: no contact
            operator is built at all.
  jaw:      a scene with ``[jaw]`` plays its mandible nodes (``node_classes["mandible"]``) at
            the blend of the targets' jaw poses (``fenics_face.playback.jaw_blend``): with
            ``pose = "fitted"`` the poses the fit found, stored in result.npz (a result
            without them is refused: optimize again); with ``pose = "teeth"`` the scene's
            (``scene.jaw_poses``, the rigid fits of the sculpted teeth), which must agree
            with the result's, when it stores them, to ``JAW_POSE_TOLERANCE`` (else the
            teeth changed since the fit: an InputError). A scene with ``[contact]`` plays
            the skin contact the setup's solver carries (``setup.solver.contact``: the skin
            against itself and the teeth, the lower teeth obstacle 1 moving with the jaw).
            A scene without them plays as before.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

#: ``quick`` playback: frames per 0 -> 1 ramp of the default weight tracks (normal: half a second).
QUICK_RAMP_FRAMES = 3
DEFAULT_FPS = 24.0
DEFAULT_MODE = "dynamic"
#: How far (rad for the rotation vector, m for the translation) a scene's teeth pose may be
#: from the pose its result stores: round-off is ~1e-16, a changed sculpt moves the teeth by
#: far more than this.
JAW_POSE_TOLERANCE = 1e-9


def result_file(path) -> Path:
    """``DIR`` or ``DIR/result.npz`` -> the result file."""
    p = Path(path)
    return p if p.suffix == ".npz" else p / "result.npz"


def jaw_poses_to_play(scene, result: dict, result_path) -> dict | None:
    """The jaw pose of each of the result's targets, for playback (module docstring, "jaw").

    Parameters
    ----------
    scene : Scene
        The scene: its ``[jaw]`` (None: no poses) and, for ``pose = "teeth"``, its
        ``jaw_poses``.
    result : dict
        ``load_result``'s dict (its targets' ``jaw_rotation_vector_rad`` and
        ``jaw_translation_m``, when stored).
    result_path : path
        The result file, named in errors.

    Returns
    -------
    dict or None
        target -> (R (3, 3), t (3,) m), or None for a scene without a jaw.

    Raises
    ------
    InputError
        A fitted pose that the result does not store, or a teeth pose that differs from the
        result's.
    """
    from .jaw_blend import rotation_matrix, rotation_vector

    jaw = getattr(scene, "jaw", None)
    if jaw is None:
        return None
    stored = {name: (np.asarray(t["jaw_rotation_vector_rad"], float), np.asarray(t["jaw_translation_m"], float))
              for name, t in result["targets"].items() if "jaw_rotation_vector_rad" in t and "jaw_translation_m" in t}
    if jaw.pose == "fitted":
        missing = [name for name in result["targets"] if name not in stored]
        if missing:
            raise InputError(result_path, f"holds no jaw pose for {', '.join(missing)} (the scene's [jaw] pose is "
                                          f"\"fitted\"; a result written before the poses were stored): optimize "
                                          f"again")
        return {name: (rotation_matrix(r), t) for name, (r, t) in stored.items()}
    poses = {name: (p.rotation, p.translation) for name, p in (scene.jaw_poses or {}).items()
             if name in result["targets"]}
    for name, (r, t) in stored.items():
        R_scene, t_scene = poses.get(name, (np.eye(3), np.zeros(3)))
        gap = max(float(np.abs(rotation_vector(R_scene) - r).max()), float(np.abs(t_scene - t).max()))
        if gap > JAW_POSE_TOLERANCE:
            raise InputError(result_path, f"target {name!r}: the jaw pose of the scene's teeth differs from the "
                                          f"fitted one by {gap:.3g} (rad or m; the teeth changed since the fit): "
                                          f"optimize again")
    return poses


def target_compositions(scene) -> dict[str, tuple[str, ...]]:
    """The source shapes each target is the sum of, for a performance's weights
    (``performance.read_weights_file``): the scene's ``[playback.shapes]`` where it lists a
    target, else the target's ``[targets]`` list (``jawOpen_mouthClose = ["jawOpen",
    "mouthClose"]``); a target with neither (a plain array name) is absent, i.e. the shape of
    its own name.

    Parameters
    ----------
    scene : Scene
        The scene (its ``[targets]`` lists are read from ``scene.source``, the TOML file,
        when it is one).

    Returns
    -------
    dict
        target -> shape names.
    """
    import tomllib

    from ..scene.shape_sums import shape_names

    listed: dict[str, tuple[str, ...]] = {}
    source = Path(str(scene.source))
    if source.suffix == ".toml" and source.is_file():     # load_scene checked it
        with open(source, "rb") as fh:
            table = tomllib.load(fh).get("targets", {})
        for name, value in table.items():
            shapes = shape_names(value, f"{source}: [targets] {name}")
            if name in scene.targets and not isinstance(shapes, str):
                listed[name] = tuple(shapes)
    pb = scene.playback
    if pb is not None and pb.shapes:
        listed.update({name: tuple(v) for name, v in pb.shapes.items()})
    return listed


def sphere_from_scene(scene):
    """The scene's [collider] as a ``dynamics.Sphere`` (None without one)."""
    from .dynamics import Sphere

    c = scene.collider
    if c is None:
        return None
    return Sphere(c.radius_m, [(f, xyz) for f, xyz in c.path], c.stiffness_n_m3,
                  source=f"{scene.source}: [collider]")


@dataclass
class ScenePlayback:
    """A checked plan: what will be played (``describe()``), and ``run()`` to play it."""

    scene: object
    result_path: Path
    result: dict
    tracks: dict
    source: str
    num_frames: int
    fps: float
    mode: str
    sphere: object | None
    mesh_kw: dict = field(default_factory=dict)
    default_tracks: bool = False
    jaw_poses: dict | None = None           # target -> (R, t m), ``jaw_poses_to_play``
    detail: str = "none"                 # [playback] detail / --detail (fenics_face.playback.detail_frames)

    @property
    def target_names(self) -> list[str]:
        return list(self.result["targets"])

    @property
    def base(self) -> str | None:
        """The target all weights 0 play (the scene's [playback] base), or None: the rest."""
        return self.scene.playback.base if self.scene.playback is not None else None

    def describe(self) -> str:
        text = (f"scene {self.scene.name}, result {self.result_path} (targets {', '.join(self.target_names)}): "
                f"{self.num_frames} frames at {self.fps:g} fps, {self.mode}")
        if self.default_tracks:
            text += ", each target 0 -> 1 -> 0 in turn"
        elif self.source != "weights":
            text += f", weights from {self.source}"
        if self.base is not None:
            text += f", all weights 0 playing {self.base}"
        if self.sphere is not None:
            text += f", sphere of radius {self.sphere.radius_m * 100:g} cm"
        if getattr(self.scene, "jaw", None) is not None:
            text += ", with the jaw" + (" (the result's fitted poses)" if self.scene.jaw.pose == "fitted" else "")
        if getattr(self.scene, "contact", None) is not None:
            text += ", with skin contact"
        if self.detail != "none":
            text += f", with the sculpts' {self.detail} detail"
        return text

    def build(self, *, log=print):
        """Rebuild the mesh the result was optimized on and check that it is (FaceSetup)."""
        from ..io.result_files import load_result
        from ..pipeline import setup_face

        setup = setup_face(self.scene, **self.mesh_kw, log=log)
        try:
            load_result(self.result_path, setup.model.points, setup.model.tets, degree=setup.model.degree)
        except InputError as exc:
            raise InputError(exc.source, f"{exc.problem}; if it was optimized with --quick or --mesh-size-m, "
                                         f"give play the same option") from None
        return setup

    def run(self, out_dir=None, *, progress=None, log=print, setup=None):
        """Play (on ``setup``, else ``build()``) and export into ``out_dir``; the PlaybackResult."""
        from .dynamics import DynamicsSettings
        from .player import play

        setup = setup or self.build(log=log)
        classes = setup.scene_mesh.node_classes
        mandible = np.flatnonzero(classes["mandible"]) if "mandible" in classes else None
        return play(setup.model, setup.observation.sampler, self.scene.skin_triangles, self.result, self.tracks,
                    fixed_nodes=np.flatnonzero(classes["fixed"]), fps=self.fps,
                    mode=self.mode, sphere=self.sphere, num_frames=self.num_frames,
                    settings=DynamicsSettings(density_kg_m3=self.scene.density), out_dir=out_dir,
                    progress=progress, source=self.source, mandible_nodes=mandible,
                    jaw_poses=self.jaw_poses if mandible is not None else None,
                    contact=getattr(setup.solver, "contact", None), detail=self.detail,
                    base=self.base)


def prepare_playback(scene, result, *, weights=None, fps: float | None = None, mode: str | None = None,
                     frames: int | None = None, quick: bool = False, mesh_size_m: float | None = None,
                     skin_tolerance_m: float | None = None, use_collider: bool = True,
                     detail: str | None = None) -> ScenePlayback:
    """Load the result and check every choice (module docstring) without meshing.

    Parameters
    ----------
    scene : Scene
        The scene the result was optimized on.
    result : path
        A result folder or its result.npz.
    weights : dict or path, optional
        {target: track} or a weight CSV: ``frame``, ``time_s`` or Live Link Face
        (``fenics_face.playback.performance.read_weights_file``, with the targets'
        compositions, ``target_compositions``); default: the scene's [playback.weights],
        else ramps.
    fps, mode, frames : optional
        Instead of the scene's [playback] (then the defaults).
    quick : bool
        The coarse mesh of ``optimize --quick`` and QUICK_RAMP_FRAMES-frame default ramps.
    mesh_size_m, skin_tolerance_m : float, optional
        The mesh (m) instead of the one result.npz records (``presets.mesh_overrides``).
    use_collider : bool
        Play the scene's [collider] sphere, if any.
    detail : str, optional
        "none" or "residual" instead of the scene's [playback] detail (then "none").

    Returns
    -------
    ScenePlayback

    Raises
    ------
    InputError
        A result, track, mode or fps that cannot be played on this scene.
    """
    from ..io.result_files import check_result_degree, load_result
    from ..presets import mesh_overrides
    from ..scene.scene_file import with_targets
    from .detail_frames import check_detail
    from .performance import read_weights_file
    from .player import MODES, ramps_in_turn, relative_to_base, weight_matrix

    result_path = result_file(result)
    res = load_result(result_path)
    check_result_degree(result_path, res, scene.degree, f"{scene.source}: [flesh] degree")
    names = list(res["targets"])
    if set(names) < set(scene.targets):       # a fit of some of the scene's targets (optimize --targets)
        scene = with_targets(scene, names, f"{result_path}: targets")
    pb = scene.playback
    base = pb.base if pb is not None else None
    fps = float(fps if fps is not None else (pb.fps if pb and pb.fps is not None else DEFAULT_FPS))
    if not (math.isfinite(fps) and fps > 0):
        raise InputError("fps", f"{fps!r} must be > 0")
    mode = mode if mode is not None else (pb.mode if pb and pb.mode is not None else DEFAULT_MODE)
    if mode not in MODES:
        raise InputError("playback mode", f"{mode!r}; use one of {MODES}")
    default_tracks = False
    if weights is not None and not isinstance(weights, dict):
        source = str(weights)
        tracks = read_weights_file(weights, names, fps=fps, compositions=target_compositions(scene))
    elif weights is not None:
        source, tracks = "weights", weights
    elif pb is not None and pb.weights:
        source, tracks = f"{scene.source}: [playback] weights", dict(pb.weights)
    else:
        ramp = QUICK_RAMP_FRAMES if quick else max(1, round(0.5 * fps))
        played = [name for name in names if name != base]
        source, tracks, default_tracks = "default weights", ramps_in_turn(played, ramp), True
    sphere = sphere_from_scene(scene) if use_collider else None
    from_file = weights is not None and not isinstance(weights, dict)
    if frames is None and pb is not None and pb.frames is not None and not from_file:
        frames = pb.frames                    # a weight file plays to its own end
    if frames is None:
        n_weights, _ = weight_matrix(tracks, names, None, source)
        frames = max(n_weights, scene.collider.last_frame if sphere is not None else 1)
    num_frames, W = weight_matrix(tracks, names, int(frames), source)    # every track checked
    if base is not None:
        relative_to_base(W, names, base, source)
    # without options, rebuild the mesh the result was optimized on (result.npz records it)
    recorded = {key: float(res[f"{key}_m"]) for key in ("mesh_size", "skin_tolerance") if f"{key}_m" in res}
    kw = mesh_overrides(scene, quick=quick, mesh_size_m=mesh_size_m, skin_tolerance_m=skin_tolerance_m,
                        recorded=recorded)
    detail = check_detail(detail if detail is not None else (pb.detail if pb and pb.detail else "none"))
    return ScenePlayback(scene, result_path, res, tracks, source, num_frames, fps, mode, sphere, kw, default_tracks,
                         jaw_poses_to_play(scene, res, result_path), detail)


def play_scene(scene, result, out_dir=None, *, progress=None, log=print, **options):
    """``prepare_playback(scene, result, **options).run(out_dir)``; ``scene``: a Scene or a
    TOML path. Returns the PlaybackResult."""
    from ..scene.scene_file import load_scene

    if not hasattr(scene, "skin_vertices"):
        scene = load_scene(scene)
    plan = prepare_playback(scene, result, **options)
    log(plan.describe())
    return plan.run(out_dir, progress=progress, log=log)
