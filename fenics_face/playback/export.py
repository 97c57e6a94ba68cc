r"""Writing a playback to disk: XDMF time series, OBJ per frame, USD, a PNG strip, JSON.

All files are written atomically (a reader never sees a half-written file):

  playback.xdmf/.h5      the displacement (m) of the flesh at each frame time (s), ParaView
  frames/frame_0001.obj  the deformed skin per frame (m), 1-based frame numbers
  playback.usda          the skin as a UsdGeomMesh /Face/Skin with time-sampled points, in
                         CENTIMETRES (metersPerUnit = 0.01, the USD/DCC convention),
                         timeCodesPerSecond = framesPerSecond = fps, time code = frame number;
                         /Face/Skin is the simulated skin, with ``detail = "residual"`` the
                         detailed one (the physics-only skin is then /Face/SkinPhysicsOnly,
                         invisible); when the result holds the sculpts, /Face/BlendshapeMix is
                         the plain blendshape mix rest + sum w_i (sculpt_i - rest) of the same
                         weights (time-sampled, for comparison); each mesh's USD documentation
                         says which it is; a UsdGeomSphere
                         with time-sampled translate for the collider; with teeth (a scene
                         with contact) /Face/UpperTeeth (static) and the jaw /Face/Jaw, an
                         Xform whose time-sampled transform is the frame's jaw pose, holding
                         /Face/Jaw/LowerTeeth at rest (the teeth that move with the jaw)
  playback_strip.png     a few frames, skin coloured by displacement magnitude (cm), with the
                         sphere's outline, and (with a sphere in contact) a row of sections through
                         the sphere's deepest press showing the dent (matplotlib, Agg)
  contact_sheet.png      chosen frames as shaded faces with the teeth, one camera
                         (``shaded_render.write_contact_sheet``; default ``sheet_frames``: 8
                         evenly spaced and the frame of deepest contact), titled with the
                         frame number and time (s)
  playback.json          {"frames": [...], "max_penetration_mm", "wall_seconds", ...}
"""
from __future__ import annotations

import re
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..atomic_files import atomic_directory_files, atomic_path, write_json
from ..fem import compat
from ..fem.xdmf_output import write_xdmf_time_series
from ..scene.obj_io import write_obj

if TYPE_CHECKING:
    from ..fem.model import FleshModel
    from .player import PlaybackResult


def write_xdmf(folder: Path, model: FleshModel, result: PlaybackResult) -> None:
    """playback.xdmf (+ .h5) in ``folder``: the displacement at every frame (collective).

    Parameters
    ----------
    folder : pathlib.Path
        The output folder.
    model : FleshModel
        The flesh model played.
    result : PlaybackResult
        The played frames.
    """
    u = compat.function(model.V, "displacement_m")
    times = [r["time_s"] for r in result.frames]
    with atomic_directory_files(folder, model.comm) as tmp:
        write_xdmf_time_series(tmp / "playback.xdmf", model.mesh, u, result.displacements, times)


def write_objs(folder: Path, result: PlaybackResult, triangles: np.ndarray) -> None:
    """One OBJ of the skin per frame, ``frame_0001.obj`` and on, in ``folder``.

    Parameters
    ----------
    folder : pathlib.Path
        The output folder.
    result : PlaybackResult
        The played frames.
    triangles : numpy.ndarray
        The skin's triangles, shape (t, 3).
    """
    for k, x in enumerate(result.skin_positions):
        write_obj(folder / f"frame_{k + 1:04d}.obj", x, triangles)


def write_usd(path: Path, result: PlaybackResult, triangles: np.ndarray) -> None:
    """A USD stage of the skin's animation (cm, y up), with the sphere when there is one.

    Parameters
    ----------
    path : pathlib.Path
        The .usda file (written atomically).
    result : PlaybackResult
        The played frames.
    triangles : numpy.ndarray
        The skin's triangles, shape (t, 3).
    """
    from pxr import Gf, Usd, UsdGeom

    path = Path(path)
    F = len(result.skin_positions)
    with atomic_path(path) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
        UsdGeom.SetStageMetersPerUnit(stage, 0.01)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        stage.SetTimeCodesPerSecond(result.fps)
        stage.SetFramesPerSecond(result.fps)
        stage.SetStartTimeCode(1)
        stage.SetEndTimeCode(F)
        root = UsdGeom.Xform.Define(stage, "/Face")
        stage.SetDefaultPrim(root.GetPrim())
        for prim_path, frames, doc, visible in skin_meshes(result):
            mesh = _time_sampled_mesh(stage, prim_path, triangles, frames)
            mesh.GetPrim().SetDocumentation(doc)
            if not visible:
                mesh.CreateVisibilityAttr(UsdGeom.Tokens.invisible)
        stage.GetRootLayer().documentation = " ".join(doc for _, _, doc, _ in skin_meshes(result))
        if result.teeth is not None or result.jaw_poses is not None:
            _write_jaw(stage, result)
        if result.sphere_centres is not None:
            sph = UsdGeom.Sphere.Define(stage, "/Face/Collider")
            sph.CreateRadiusAttr(100.0 * result.sphere_radius_m)
            op = sph.AddTranslateOp()
            for k, c in enumerate(result.sphere_centres):
                op.Set(Gf.Vec3d(*(100.0 * c)), Usd.TimeCode(k + 1))
        stage.GetRootLayer().Save()


def skin_meshes(result: PlaybackResult) -> list[tuple[str, np.ndarray, str, bool]]:
    """The skin meshes of the USD stage: (prim path, (F, n, 3) positions m, documentation, visible).

    Parameters
    ----------
    result : PlaybackResult
        The played frames.

    Returns
    -------
    list of tuple
        /Face/Skin (the simulated skin: the detailed one with detail on), then with detail on
        /Face/SkinPhysicsOnly (hidden), then /Face/BlendshapeMix when the mix is known.
    """
    detailed = result.detail != "none" and result.physics_skin is not None
    skin_doc = ("/Face/Skin: the simulated skin" + (f" with the sculpts' {result.detail} detail on top of the "
                                                     f"physics (detail = {result.detail!r})." if detailed
                                                     else ", physics only (no detail)."))
    out = [("/Face/Skin", result.skin_positions, skin_doc, True)]
    if detailed:
        out.append(("/Face/SkinPhysicsOnly", result.physics_skin,
                    "/Face/SkinPhysicsOnly: the simulated skin without the detail (hidden).", False))
    if result.blendshape_mix is not None:
        out.append(("/Face/BlendshapeMix", result.blendshape_mix,
                    "/Face/BlendshapeMix: the plain blendshape mix rest + sum_i w_i (sculpt_i - rest) of "
                    "the same weights, no simulation (for comparison).", True))
    return out


def _time_sampled_mesh(stage, prim_path: str, triangles: np.ndarray, frames: np.ndarray):
    """A UsdGeom.Mesh at ``prim_path`` whose points (cm) are sampled at time codes 1, 2, ..."""
    from pxr import Usd, UsdGeom, Vt

    mesh = UsdGeom.Mesh.Define(stage, prim_path)
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(tri)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(tri.ravel().tolist()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    pts = mesh.CreatePointsAttr()
    for k, x in enumerate(frames):
        pts.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(100.0 * x, dtype=np.float32)), Usd.TimeCode(k + 1))
    return mesh


def jaw_matrix_cm(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The USD 4 x 4 transform (row vectors, cm) of a jaw pose x = R X + t (m).

    Parameters
    ----------
    rotation, translation : numpy.ndarray
        The pose: (3, 3) and (3,) m.

    Returns
    -------
    numpy.ndarray
        Shape (4, 4): [[R^T, 0], [100 t, 1]] (USD multiplies row vectors from the left).
    """
    M = np.eye(4)
    M[:3, :3] = np.asarray(rotation, dtype=float).T
    M[3, :3] = 100.0 * np.asarray(translation, dtype=float)
    return M


def prim_name(name: str, fallback: str) -> str:
    """A USD prim name from an obstacle's name: its words in CamelCase ("upper teeth",
    "upper_teeth" -> "UpperTeeth"), ``fallback`` when it has none.

    Parameters
    ----------
    name : str
        The obstacle's name.
    fallback : str
        A valid prim name.

    Returns
    -------
    str
        Letters, digits and underscores, not starting with a digit.
    """
    label = "".join(w[:1].upper() + w[1:] for w in re.split(r"[^A-Za-z0-9]+", str(name)) if w)
    if not label:
        return fallback
    return f"_{label}" if label[0].isdigit() else label


def _write_jaw(stage, result: PlaybackResult) -> None:
    """The teeth meshes (cm) and the jaw Xform with its per-frame transform (``write_usd``)."""
    from pxr import Gf, Usd, UsdGeom, Vt

    jaw = UsdGeom.Xform.Define(stage, "/Face/Jaw")
    if result.jaw_poses is not None:
        op = jaw.AddTransformOp()
        for k, (R, t) in enumerate(result.jaw_poses):
            op.Set(Gf.Matrix4d(jaw_matrix_cm(R, t).tolist()), Usd.TimeCode(k + 1))
    used = set()
    for i, (name, vertices, triangles, moves) in enumerate(result.teeth or []):
        label = "LowerTeeth" if moves else prim_name(name, f"Obstacle{i}")
        if label in used:
            label = f"{label}{i}"
        used.add(label)
        mesh = UsdGeom.Mesh.Define(stage, f"/Face/Jaw/{label}" if moves else f"/Face/{label}")
        tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(tri)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(tri.ravel().tolist()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(100.0 * np.asarray(vertices),
                                                                            dtype=np.float32)))


def deepest_contact_frame(result: PlaybackResult, triangles: np.ndarray | None = None) -> int | None:
    """The frame where the sphere touches the most skin vertices (within 0.1 mm of its surface).

    Parameters
    ----------
    result : PlaybackResult
        The played frames.
    triangles : numpy.ndarray, optional
        Not used.

    Returns
    -------
    int or None
        0-based; the first such frame on ties; None without a sphere or without contact.
    """
    if result.sphere_centres is None:
        return None
    r = result.sphere_radius_m
    counts = [np.count_nonzero(np.linalg.norm(x - c, axis=1) < r + 1e-4)
              for x, c in zip(result.skin_positions, result.sphere_centres)]
    k = int(np.argmax(counts))
    return k if counts[k] > 0 else None


def strip_frames(result: PlaybackResult, num_panels: int) -> np.ndarray:
    """The frames shown in the strip: evenly spread, the nearest one replaced by the deepest press.

    So the sphere's dent is always shown.

    Parameters
    ----------
    result : PlaybackResult
        The played frames.
    num_panels : int
        How many frames at most.

    Returns
    -------
    numpy.ndarray
        0-based frame numbers, increasing.
    """
    F = len(result.skin_positions)
    picks = np.unique(np.linspace(0, F - 1, min(num_panels, F)).round().astype(int))
    deep = deepest_contact_frame(result)
    if deep is not None and deep not in picks:
        inner = picks[1:-1] if len(picks) > 2 else picks
        j = int(np.argmin(np.abs(inner - deep)))
        inner[j] = deep
        picks = np.unique(picks)
    return picks


def _section(x, tri, origin, e1, e2):
    """Segments (s, 2, 2) where the plane through ``origin`` spanned by unit e1, e2 cuts the
    triangulated surface x, in plane coordinates (m)."""
    m = np.cross(e1, e2)
    d = (x - origin) @ m
    dt = d[tri]                                          # (T, 3) signed distances
    cut = (dt.min(axis=1) < 0) & (dt.max(axis=1) > 0)
    segs = []
    for t, dd in zip(tri[cut], dt[cut]):
        pts = []
        for i, j in ((0, 1), (1, 2), (2, 0)):
            if (dd[i] < 0) != (dd[j] < 0):
                a = dd[i] / (dd[i] - dd[j])
                pts.append(x[t[i]] + a * (x[t[j]] - x[t[i]]))
        if len(pts) == 2:
            segs.append(pts)
    if not segs:
        return np.zeros((0, 2, 2))
    q = np.asarray(segs) - origin
    return np.stack([q @ e1, q @ e2], axis=-1)


def _section_plane(result, triangles, k):
    """(origin, e1, e2): the plane through the sphere centre at frame k containing the skin
    normal there (e2, towards the sphere) and, as far as possible, the up-axis y (e1): a
    vertical cut through the dent. The normal is that of the skin before the sphere first
    touches it (area-weighted over the triangles within a radius of the nearest vertex),
    so the dent itself does not tilt the cut."""
    c = result.sphere_centres[k]
    r = result.sphere_radius_m
    touch = [np.linalg.norm(x - cc, axis=1).min() < r + 1e-4
             for x, cc in zip(result.skin_positions, result.sphere_centres)]
    before = max(0, (touch.index(True) if True in touch else 1) - 1)
    x = result.skin_positions[before]
    nearest = x[int(np.argmin(np.linalg.norm(x - c, axis=1)))]
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    m = np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]])    # 2 x area x normal
    close = np.linalg.norm(x[tri].mean(axis=1) - nearest, axis=1) < r
    a = m[close].sum(axis=0) if np.any(close) else c - nearest
    if a @ (c - nearest) < 0:
        a = -a
    a = a / max(np.linalg.norm(a), 1e-300)
    up = np.array([0.0, 1.0, 0.0])
    if abs(up @ a) > 0.95:
        up = np.array([1.0, 0.0, 0.0])
    e1 = up - (up @ a) * a
    e1 /= np.linalg.norm(e1)
    return c, e1, a


def write_strip(path: Path, result: PlaybackResult, triangles: np.ndarray, num_panels: int = 6) -> None:
    """The PNG strip of the playback.

    Top row: a few frames viewed along the skin's thinnest axis, coloured by |displacement|
    (cm), the sphere's outline dashed. With a sphere in contact, a second row: the vertical
    section through the sphere at its deepest press (plane fixed for all panels), the skin's
    profile at that frame (black) over its frame-1 profile (grey) and the sphere (red): the dent.

    Parameters
    ----------
    path : pathlib.Path
        The PNG (written atomically).
    result : PlaybackResult
        The played frames.
    triangles : numpy.ndarray
        The skin's triangles, shape (t, 3).
    num_panels : int
        Frames in the top row.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.tri import Triangulation

    rest = result.rest_skin
    picks = strip_frames(result, num_panels)
    deep = deepest_contact_frame(result)
    extent = np.ptp(rest, axis=0)
    depth = int(np.argmin(extent))              # view along the thinnest axis of the skin
    a, b = [i for i in range(3) if i != depth]
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    mags = [100.0 * np.linalg.norm(result.skin_positions[k] - rest, axis=1) for k in picks]
    vmax = max(float(max(m.max() for m in mags)), 1e-6)
    rows = 2 if deep is not None else 1
    fig, axes = plt.subplots(rows, len(picks), figsize=(3.0 * len(picks), 3.3 * rows), squeeze=False)
    for col, (ax, k, m) in enumerate(zip(axes[0], picks, mags)):
        x = result.skin_positions[k]
        tc = ax.tripcolor(Triangulation(100 * x[:, a], 100 * x[:, b], tri), m, shading="gouraud",
                          vmin=0.0, vmax=vmax, cmap="viridis")
        if result.sphere_centres is not None:
            c = 100 * result.sphere_centres[k]
            ax.add_patch(plt.Circle((c[a], c[b]), 100 * result.sphere_radius_m, fill=False, ls="--", color="r"))
        ax.set_aspect("equal")
        ax.set_title(f"frame {k + 1}  ({result.frames[k]['max_penetration_mm']:.3f} mm pen.)", fontsize=8)
        ax.set_xlabel(f"{'xyz'[a]} (cm)", fontsize=8)
        if col == 0:
            ax.set_ylabel(f"{'xyz'[b]} (cm)", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.colorbar(tc, ax=list(axes[0]), label="|displacement| (cm)", shrink=0.8)
    if deep is not None:
        origin, e1, e2 = _section_plane(result, tri, deep)
        r_cm = 100 * result.sphere_radius_m
        reference = 100 * _section(rest, tri, origin, e1, e2)
        for col, (ax, k) in enumerate(zip(axes[1], picks)):
            ax.add_collection(LineCollection(reference, colors="0.7", linewidths=1.0))
            ax.add_collection(LineCollection(100 * _section(result.skin_positions[k], tri, origin, e1, e2),
                                             colors="k", linewidths=1.4))
            c = 100 * (result.sphere_centres[k] - origin)
            ax.add_patch(plt.Circle((c @ e1, c @ e2), r_cm, fill=False, color="r"))
            ax.set_xlim(-2.2 * r_cm, 2.2 * r_cm)
            ax.set_ylim(-2.0 * r_cm, 1.6 * r_cm)
            ax.set_aspect("equal")
            ax.set_title(f"section, frame {k + 1}", fontsize=8)
            ax.set_xlabel("along the cut (cm)", fontsize=8)
            if col == 0:
                ax.set_ylabel("towards the sphere (cm)", fontsize=8)
            ax.tick_params(labelsize=7)
        fig.text(0.5, 0.005, f"bottom: vertical cut through the sphere at its deepest press (frame {deep + 1}); "
                             "black: skin at the frame, grey: skin at frame 1, red: sphere",
                 ha="center", fontsize=8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png", bbox_inches="tight", pad_inches=0.15)
    plt.close(fig)


#: the contact sheet's default number of evenly spaced frames (besides the deepest contact)
SHEET_FRAMES = 8
#: the teeth's colour on the contact sheet (linear RGB)
TEETH_RGB = (0.93, 0.91, 0.84)


def default_sheet_frames(result: PlaybackResult, count: int = SHEET_FRAMES) -> np.ndarray:
    """The contact sheet's default frames: ``count`` evenly spaced and the frame of deepest contact.

    Deepest contact: with a sphere, ``deepest_contact_frame``; with skin contact, the frame of
    the largest lip or teeth penetration (when one is > 0); else none.

    Parameters
    ----------
    result : PlaybackResult
        The played frames.
    count : int
        Evenly spaced frames (first and last included).

    Returns
    -------
    numpy.ndarray
        0-based frame numbers, increasing, distinct.
    """
    F = len(result.skin_positions)
    picks = list(np.linspace(0, F - 1, min(int(count), F)).round().astype(int))
    deep = deepest_contact_frame(result)
    if deep is None and result.frames and "lip_penetration_mm" in result.frames[0]:
        depth = [max(r.get("lip_penetration_mm", 0.0), r.get("teeth_penetration_mm", 0.0)) for r in result.frames]
        deep = int(np.argmax(depth)) if max(depth) > 0 else None
    if deep is not None:
        picks.append(deep)
    return np.unique(np.asarray(picks, dtype=np.int64))


def sheet_indices(frames, num_frames: int) -> np.ndarray:
    """The 0-based indices of contact sheet ``frames`` (numbered from 1), checked.

    Parameters
    ----------
    frames : sequence of int
        Frame numbers, 1 .. ``num_frames``.
    num_frames : int
        The frames played.

    Returns
    -------
    numpy.ndarray
        ``frames`` - 1.

    Raises
    ------
    InputError
        No frame, or one that is not an integer in 1 .. ``num_frames``.
    """
    from ..errors import InputError

    values = list(np.asarray(frames, dtype=object).reshape(-1))
    bad = [f for f in values if not (isinstance(f, (int, np.integer)) and 1 <= f <= num_frames)]
    if bad or not values:
        raise InputError("contact sheet frames", f"{bad or 'none given'}: give frames 1..{num_frames}")
    return np.asarray(values, dtype=np.int64) - 1


def _teeth_at(result: PlaybackResult, k: int) -> list:
    """The teeth surfaces (positions m, triangles, rgb) at frame ``k`` (0-based): the jaw's posed."""
    out = []
    for _, vertices, triangles, moves in result.teeth or []:
        x = np.asarray(vertices, dtype=np.float64)
        if moves and result.jaw_poses is not None:
            R, t = result.jaw_poses[k]
            x = x @ np.asarray(R).T + np.asarray(t)
        out.append((x, np.asarray(triangles), TEETH_RGB))
    return out


def write_sheet(path: Path, result: PlaybackResult, triangles: np.ndarray, frames=None) -> None:
    """contact_sheet.png: chosen frames as shaded faces (``shaded_render.write_contact_sheet``).

    Parameters
    ----------
    path : pathlib.Path
        The PNG (written atomically).
    result : PlaybackResult
        The played frames (the skin shown is ``skin_positions``: the detailed one with detail on).
    triangles : numpy.ndarray
        The skin's triangles, shape (t, 3).
    frames : sequence of int, optional
        The frames to show, numbered from 1 (default: ``default_sheet_frames``).

    Raises
    ------
    InputError
        A frame that was not played.
    """
    from ..shaded_render import write_contact_sheet

    picks = default_sheet_frames(result) if frames is None else sheet_indices(frames, len(result.skin_positions))
    shown = [(f"frame {k + 1}, t = {result.frames[k]['time_s']:.3f} s", result.skin_positions[k]) for k in picks]
    write_contact_sheet(path, triangles, shown, columns=min(4, len(shown)),
                        extra=[_teeth_at(result, k) for k in picks])


def export_playback(out_dir: str | Path, model: FleshModel, result: PlaybackResult, triangles: np.ndarray, *,
                    usd: bool = True, sheet_frames=None) -> dict:
    """Write every export of a playback into ``out_dir`` (collective).

    The ranks write the XDMF files together, rank 0 the others (OBJ frames, USD, the strip,
    playback.json).

    Parameters
    ----------
    out_dir : str or pathlib.Path
        The output folder.
    model : FleshModel
        The flesh model played.
    result : PlaybackResult
        The played frames.
    triangles : numpy.ndarray
        The skin's triangles, shape (t, 3).
    usd : bool
        Whether to write playback.usda.
    sheet_frames : sequence of int, optional
        The contact sheet's frames, from 1 (default: 8 evenly spaced and the deepest contact).

    Returns
    -------
    dict
        The playback.json dict.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    write_xdmf(out, model, result)
    summary = result.summary()
    if model.comm.rank != 0:
        return summary
    write_objs(out / "frames", result, triangles)
    if usd:
        write_usd(out / "playback.usda", result, triangles)
    write_strip(out / "playback_strip.png", result, triangles)
    write_sheet(out / "contact_sheet.png", result, triangles, sheet_frames)
    summary["export_seconds"] = time.perf_counter() - t0
    write_json(out / "playback.json", summary)
    return summary
