r"""Writing a playback to disk: XDMF time series, OBJ per frame, USD, a PNG strip, JSON.

All files are written atomically (a reader never sees a half-written file):

  playback.xdmf/.h5      the displacement (m) of the flesh at each frame time (s), ParaView
  frames/frame_0001.obj  the deformed skin per frame (m), 1-based frame numbers
  playback.usda          the skin as a UsdGeomMesh with time-sampled points, in CENTIMETRES
                         (metersPerUnit = 0.01, the USD/DCC convention), timeCodesPerSecond
                         = framesPerSecond = fps, time code = frame number; a UsdGeomSphere
                         with time-sampled translate for the collider
  playback_strip.png     a few frames, skin coloured by displacement magnitude (cm), with the
                         sphere's outline (matplotlib, Agg)
  playback.json          {"frames": [...], "max_penetration_mm", "wall_seconds", ...}
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import compat
from .atomic_io import atomic_directory_files, atomic_path, write_json
from .obj_io import write_obj


def write_xdmf(folder: Path, model, result) -> None:
    import dolfinx.fem

    u = dolfinx.fem.Function(model.V)
    u.name = "displacement_m"
    times = [r["time_s"] for r in result.frames]
    with atomic_directory_files(folder) as tmp:
        compat.write_xdmf_time_series(tmp / "playback.xdmf", model.mesh, u, result.displacements, times)


def write_objs(folder: Path, result, triangles) -> None:
    for k, x in enumerate(result.skin_positions):
        write_obj(folder / f"frame_{k + 1:04d}.obj", x, triangles)


def write_usd(path: Path, result, triangles) -> None:
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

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
        mesh = UsdGeom.Mesh.Define(stage, "/Face/Skin")
        tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(tri)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(tri.ravel().tolist()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        pts = mesh.CreatePointsAttr()
        for k, x in enumerate(result.skin_positions):
            pts.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(100.0 * x, dtype=np.float32)), Usd.TimeCode(k + 1))
        if result.sphere_centres is not None:
            sph = UsdGeom.Sphere.Define(stage, "/Face/Collider")
            sph.CreateRadiusAttr(100.0 * result.sphere_radius_m)
            op = sph.AddTranslateOp()
            for k, c in enumerate(result.sphere_centres):
                op.Set(Gf.Vec3d(*(100.0 * c)), Usd.TimeCode(k + 1))
        stage.GetRootLayer().Save()


def write_strip(path: Path, result, triangles, num_panels: int = 5) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.tri import Triangulation

    rest = result.rest_skin
    F = len(result.skin_positions)
    picks = np.unique(np.linspace(0, F - 1, min(num_panels, F)).round().astype(int))
    extent = np.ptp(rest, axis=0)
    depth = int(np.argmin(extent))              # view along the thinnest axis of the skin
    a, b = [i for i in range(3) if i != depth]
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    mags = [100.0 * np.linalg.norm(result.skin_positions[k] - rest, axis=1) for k in picks]
    vmax = max(float(max(m.max() for m in mags)), 1e-6)
    fig, axes = plt.subplots(1, len(picks), figsize=(3.2 * len(picks), 3.4), squeeze=False)
    for ax, k, m in zip(axes[0], picks, mags):
        x = result.skin_positions[k]
        tc = ax.tripcolor(Triangulation(100 * x[:, a], 100 * x[:, b], tri), m, shading="gouraud",
                          vmin=0.0, vmax=vmax, cmap="viridis")
        if result.sphere_centres is not None:
            c = 100 * result.sphere_centres[k]
            ax.add_patch(plt.Circle((c[a], c[b]), 100 * result.sphere_radius_m, fill=False, ls="--", color="r"))
        ax.set_aspect("equal")
        ax.set_title(f"frame {k + 1}  ({result.frames[k]['max_penetration_mm']:.3f} mm pen.)", fontsize=8)
        ax.set_xlabel(f"{'xyz'[a]} (cm)")
        ax.set_ylabel(f"{'xyz'[b]} (cm)")
    fig.colorbar(tc, ax=list(axes[0]), label="|displacement| (cm)", shrink=0.8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def export_playback(out_dir, model, result, triangles, *, usd: bool = True) -> dict:
    """Write every export of ``result`` into ``out_dir``; returns the written playback.json dict."""
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_xdmf(out, model, result)
    write_objs(out / "frames", result, triangles)
    if usd:
        write_usd(out / "playback.usda", result, triangles)
    write_strip(out / "playback_strip.png", result, triangles)
    summary = result.summary()
    summary["export_seconds"] = time.perf_counter() - t0
    write_json(out / "playback.json", summary)
    return summary
