"""Mesh outputs of a scene: mesh.json (counts + quality + histogram), mesh.xdmf/.h5, mesh.png,
flesh.npz (the mesh in the stored format a scene's [flesh] meshes lists); Table-1 style counts.

All files are written atomically (temporary name in the same folder, then
``os.replace``), so a failure never leaves a half-written output behind.
``run_mesh(scene, out_dir, ...)`` is what ``fenics-face mesh SCENE.toml --out DIR`` runs
(its options are parsed in ``fenics_face.cli``).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from ..atomic_files import atomic_path
from ..errors import InputError
from ..presets import mesh_overrides
from ..scene.flesh_mesh import write_xdmf
from ..scene.shipped_mesh import save_flesh_mesh

__all__ = ["write_mesh_outputs", "format_counts_table", "mandible_line", "run_mesh"]


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _draw_mandible(ax, pts_cm: np.ndarray, classes: dict, i: int, j: int) -> None:
    """The mandible nodes ([jaw]) over a view of mesh.png, if the scene has them."""
    if "mandible" in classes:
        m = classes["mandible"]
        ax.scatter(pts_cm[m, i], pts_cm[m, j], s=3, c="tab:purple", label=f"mandible ({m.sum()})", zorder=3)


def mandible_line(counts: dict) -> str | None:
    """The `mesh` command's line on the mandible ([jaw]), None without one."""
    if "mandible_nodes" not in counts:
        return None
    return f"mandible: {counts['mandible_nodes']} nodes (the skull side's other nodes are the fixed cranium)"


def _plot_png(path: Path, scene, scene_mesh) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mesh = scene_mesh.mesh
    cls = scene_mesh.node_classes
    sv = scene.skin_vertices * 100.0
    pts = mesh.points * 100.0
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.6), gridspec_kw={"width_ratios": [1, 1, 0.8]})
    for ax, (i, j, name_i, name_j) in zip(axes[:2], [(0, 1, "x", "y"), (2, 1, "z", "y")]):
        ax.triplot(sv[:, i], sv[:, j], scene.skin_triangles, color="0.75", lw=0.25, zorder=1)
        f, c, fr = cls["fixed"], cls["control_candidates"], cls["free"]
        ax.scatter(pts[c, i], pts[c, j], s=3, c="tab:orange", label=f"control candidates ({c.sum()})", zorder=2)
        ax.scatter(pts[f, i], pts[f, j], s=3, c="tab:blue", label=f"fixed (skull layer, {f.sum()})", zorder=3)
        if fr.any():
            ax.scatter(pts[fr, i], pts[fr, j], s=3, c="tab:green", label=f"free ({fr.sum()})", zorder=2)
        _draw_mandible(ax, pts, cls, i, j)
        ax.set_xlabel(f"{name_i} (cm)")
        ax.set_ylabel(f"{name_j} (cm)")
        ax.set_aspect("equal")
        ax.grid(True, lw=0.3)
    from ..scene.tet_quality import MIN_DIHEDRAL_DEG, MIN_RADIUS_RATIO, tet_measures

    _, dmin, _, rr = tet_measures(mesh.points, mesh.tets)
    ax = axes[2]
    ax.hist(dmin, bins=np.arange(0, 72, 2.5), color="tab:blue", alpha=0.8)
    ax.axvline(MIN_DIHEDRAL_DEG, color="k", lw=0.8, ls="--")
    ax.set_xlabel("smallest dihedral angle of a tet (deg)")
    ax.set_ylabel("tets")
    ax.set_title(f"tet quality: min dihedral {dmin.min():.1f} deg (bar {MIN_DIHEDRAL_DEG:g}), "
                 f"min radius ratio {rr.min():.2f} (bar {MIN_RADIUS_RATIO:g})", fontsize=8)
    inset = ax.inset_axes([0.58, 0.55, 0.4, 0.4])
    inset.hist(rr, bins=np.linspace(0, 1, 21), color="tab:orange", alpha=0.8)
    inset.axvline(MIN_RADIUS_RATIO, color="k", lw=0.8, ls="--")
    inset.set_xlabel("radius ratio", fontsize=7)
    inset.tick_params(labelsize=6)
    axes[0].set_title("front view (skin patch in grey)")
    axes[1].set_title("side view")
    axes[0].legend(loc="lower left", fontsize=8, markerscale=3)
    k = scene_mesh.counts
    fig.suptitle(f"{scene.name}: {k['surface_vertices']} skin vertices, {k['nodes']} nodes, {k['tets']} tets, "
                 f"{k['optimized_tets']} optimized tets, {k['size_cm']:.1f} cm")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    _atomic_write_bytes(path, buf.getvalue())


def write_mesh_outputs(scene, scene_mesh, out_dir) -> dict:
    """Write ``mesh.json``, ``mesh.xdmf`` (+ ``mesh.h5``) and ``mesh.png`` into ``out_dir``; return the counts."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(out, f"cannot create the output folder: {exc}") from None
    if not out.is_dir():
        raise InputError(out, "the output path exists and is not a folder")
    mesh = scene_mesh.mesh
    counts = dict(scene_mesh.counts)
    q = json.loads(json.dumps(mesh.quality, default=lambda x: x.item() if hasattr(x, "item") else str(x)))
    cls = scene_mesh.node_classes
    info = {
        "scene": scene.name,
        "source": str(scene.source),
        "counts": counts,
        "units": {"size_cm": "cm", "min_volume_m3": "m^3", "dihedral": "deg",
                  "thickness_m": "m", "mesh_size_m": "m", "max_skin_outside_mm": "mm"},
        "quality": q,
        "node_classes": {k: int(np.count_nonzero(v)) for k, v in cls.items()},
        "moving_skin_vertices": int(np.count_nonzero(scene_mesh.moving)),
        "max_skin_outside_mm": float(np.max(scene_mesh.skin_outside_m) * 1000.0),
        "thickness_m": scene.thickness if scene.skull is None else None,
        "skull": str(scene.skull) if scene.skull is not None else None,
        "mesh_size_m": scene.mesh_size,
        "mesher": mesh.settings,
        "stored_mesh": str(scene_mesh.stored) if scene_mesh.stored is not None else None,
        "mesh_time_s": round(float(scene_mesh.mesh_time_s), 3),
    }
    data = (json.dumps(info, indent=2) + "\n").encode()
    # all three outputs are prepared before the first is renamed into place where possible
    write_xdmf(out / "mesh.xdmf", mesh, cls, scene_mesh.optimized)
    _plot_png(out / "mesh.png", scene, scene_mesh)
    save_flesh_mesh(out / "flesh.npz", mesh, scene.skin_vertices, scene.skin_triangles, scene.skull_surface)
    _atomic_write_bytes(out / "mesh.json", data)
    return counts


def format_counts_table(counts: dict) -> str:
    """The counts as in the paper's Table 1: ``#Verts #Nodes #Tetras #OT Size(cm)``, then, when the
    counts hold them, the lips' separation and thickness (``fenics_face.scene.lip_check``) and the
    mandible's node count."""
    head = f"{'#Verts':>8} {'#Nodes':>8} {'#Tetras':>8} {'#OT':>8} {'Size(cm)':>9}"
    row = (f"{counts['surface_vertices']:>8d} {counts['nodes']:>8d} {counts['tets']:>8d} "
           f"{counts['optimized_tets']:>8d} {counts['size_cm']:>9.1f}")
    lines = [head, row]
    if "lip_facing_pairs" in counts:
        counted = counts['lip_facing_pairs'] - counts['lip_corner_pairs']
        lines.append(f"lips: {counts['lip_bridging_pairs']} of {counted} "
                     f"facing skin vertex pairs bridged by a tet (0: the upper and lower lip share no tet; "
                     f"{counts['lip_corner_pairs']} pairs at the mouth corners not counted); lip thickness "
                     f"{counts['lip_thickness_tets_min']} tets at least, "
                     f"median {counts['lip_thickness_tets_median']:g}, {counts['lip_lines_below_two_tets']} below two "
                     f"(along the inward normals of {counts['lip_vertices']} lip skin vertices)")
    if mandible_line(counts):
        lines.append(mandible_line(counts))
    return "\n".join(lines)


def _compare_with_stored(scene, sm) -> str | None:
    """A line saying how the new mesh compares with the stored one for the same settings, if any."""
    from ..scene.scene_file import flesh_mesh_of

    if not scene.meshes:
        return None
    try:
        stored, path = flesh_mesh_of(scene)
    except InputError as exc:
        return f"stored mesh: {exc}"
    if path is None:
        return f"no stored mesh for mesh size {scene.mesh_size * 1000:.2f} mm in [flesh] meshes"
    same = (stored.points.shape == sm.mesh.points.shape and stored.tets.shape == sm.mesh.tets.shape
            and np.array_equal(stored.tets, sm.mesh.tets) and np.allclose(stored.points, sm.mesh.points, atol=1e-12))
    return (f"stored mesh {path}: {len(stored.points)} nodes, {len(stored.tets)} tets; this run "
            + ("made the same mesh" if same else
               f"made {len(sm.mesh.points)} nodes, {len(sm.mesh.tets)} tets (gmsh's result depends on the "
               f"machine; the scene uses the stored one)"))


def run_mesh(scene, out_dir, *, mesh_size_m: float | None = None, skin_tolerance_m: float | None = None,
             log=print) -> int:
    """Build the flesh mesh of a scene anew, write its outputs into ``out_dir``, log the table.

    Parameters
    ----------
    scene : path
        The scene TOML file.
    out_dir : path
        The output folder (mesh.json, mesh.xdmf/.h5, mesh.png, flesh.npz).
    mesh_size_m, skin_tolerance_m : float, optional
        Instead of the scene's [flesh] mesh_size_m and [nodes] skin_tolerance_m (m).
    log : callable
        Where the lines go.

    Returns
    -------
    int
        0.

    Raises
    ------
    InputError
        A scene that cannot be read or meshed (the command line prints it).
    """
    from ..scene.scene_file import build_scene_mesh, load_scene

    scene = load_scene(scene)
    overrides = mesh_overrides(scene, mesh_size_m=mesh_size_m, skin_tolerance_m=skin_tolerance_m)
    if overrides:
        scene = dataclasses.replace(scene, **overrides)
    sm = build_scene_mesh(scene, remesh=True)
    counts = write_mesh_outputs(scene, sm, out_dir)
    log(format_counts_table(counts))
    q = sm.mesh.quality
    log(f"min dihedral {q['min_dihedral_deg']:.1f} deg, min radius ratio {q['min_radius_ratio']:.3f} "
        f"({'meets' if q.get('meets_quality_bars') else 'BELOW'} the bars 5 deg / 0.1), "
        f"skin vertices at most {np.max(sm.skin_outside_m) * 1000:.2f} mm outside the tets, "
        f"meshed in {sm.mesh_time_s:.1f} s")
    line = _compare_with_stored(scene, sm)
    if line:
        log(line)
    log(f"wrote {Path(out_dir) / 'mesh.json'}, mesh.xdmf (+ mesh.h5), mesh.png, flesh.npz")
    return 0
