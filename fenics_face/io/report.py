"""Reports of an optimization run: the paper's Table 1 row, error maps, error against time.

All files are written atomically (``fenics_face.atomic_files``); numbers carry their unit in the name
or the label (errors in cm as in the paper, times in s).
"""
from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..atomic_files import atomic_path, write_json, write_text

if TYPE_CHECKING:
    from ..optimize.optimizer import OptimizationResult

PROGRESS_COLUMNS = ("wall_seconds", "stage", "target", "max_error_cm", "mean_error_cm", "objective")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def summary_dict(counts: dict, result: OptimizationResult, health: dict | None = None) -> dict:
    """The Table 1 row of a fit, as summary.json holds it.

    Parameters
    ----------
    counts : dict
        surface_vertices, nodes, tets, optimized_tets and size_cm of the mesh.
    result : OptimizationResult
        The fit (its targets, wall_seconds, status and each rank's peak memory, MB).
    health : dict, optional
        A health report (``fenics_face.io.health.health_report``): its figures join each
        target (min_J, inverted_tets, tets_below_J_0_3, largest_control_force_n,
        laplacian_error_ratio, ...) and the top level (mu_pa, lambda_pa, nu, mu_over_start as
        [min, max], and health_problems: the implausible figures, empty when healthy).
        A target with a jaw pose (``TargetOutcome.jaw``) gets ``jaw_pose`` (``JawState.summary``).

    Returns
    -------
    dict
    """
    summary = {
        "mesh": {k: counts[k] for k in ("surface_vertices", "nodes", "tets", "optimized_tets", "size_cm")},
        "targets": [{"name": o.name, "control_nodes": int(len(o.control_nodes)),
                     "max_error_cm": round(o.max_error_cm, 6), "mean_error_cm": round(o.mean_error_cm, 6)}
                    for o in result.targets.values()],
        "wall_seconds": round(result.wall_seconds, 3),
        "status": result.status,
    }
    if result.peak_memory_mb:
        summary["peak_memory_mb"] = {"per_rank": list(result.peak_memory_mb),
                                     "total": round(sum(result.peak_memory_mb), 1)}
    if result.target_groups:
        summary["target_groups"] = {"targets": [list(share) for share in result.target_groups],
                                    "waited_seconds_per_rank": list(result.waited_seconds)}
    for entry, o in zip(summary["targets"], result.targets.values()):
        if getattr(o, "jaw", None) is not None:      # a scene with a jaw
            entry["jaw_pose"] = o.jaw.summary()
    if health is not None:
        from .health import problems

        for entry in summary["targets"]:
            entry.update(health["targets"][entry["name"]])
        summary.update(health["material"])
        summary["health_problems"] = problems(health)
    return summary


def table1(summary: dict) -> str:
    """The paper's Table 1 layout: one line per target, then the wall time.

    Parameters
    ----------
    summary : dict
        ``summary_dict``'s dict.

    Returns
    -------
    str
    """
    m = summary["mesh"]
    head = (f"{'#Verts':>7} {'#Nodes':>7} {'#Tetras':>8} {'#OT':>6} {'Size(cm)':>9}  {'Target':<8} {'#CN':>5}  "
            "Error max/mean (cm)")
    lines = [head]
    for i, t in enumerate(summary["targets"]):
        left = (f"{m['surface_vertices']:>7} {m['nodes']:>7} {m['tets']:>8} {m['optimized_tets']:>6} "
                f"{m['size_cm']:>9.1f}") if i == 0 else " " * 41
        lines.append(f"{left}  {t['name']:<8} {t['control_nodes']:>5}  "
                     f"{t['max_error_cm']:.2f}/{t['mean_error_cm']:.3f}")
    lines.append(f"wall time: {summary['wall_seconds']:.1f} s")
    if "peak_memory_mb" in summary:
        per_rank = ", ".join(f"{mb:.0f}" for mb in summary["peak_memory_mb"]["per_rank"])
        lines.append(f"peak memory: {summary['peak_memory_mb']['total']:.0f} MB ({per_rank} MB per rank)")
    if "target_groups" in summary:
        shares = "; ".join(", ".join(share) for share in summary["target_groups"]["targets"])
        waits = ", ".join(f"{s:.0f}" for s in summary["target_groups"]["waited_seconds_per_rank"])
        lines.append(f"target groups: {shares}; waiting for each other: {waits} s per rank")
    return "\n".join(lines)


def write_progress(out: Path, rows: list[dict]) -> None:
    """error_vs_time.csv (one row per accepted LM iterate) and error_vs_time.png.

    Parameters
    ----------
    out : pathlib.Path
        The output folder.
    rows : list of dict
        One per accepted iterate, with the keys PROGRESS_COLUMNS.
    """
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=PROGRESS_COLUMNS)
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]) for k in PROGRESS_COLUMNS})
    write_text(out / "error_vs_time.csv", buf.getvalue())

    plt = _pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for name in dict.fromkeys(r["target"] for r in rows):
        rr = [r for r in rows if r["target"] == name]
        t = [r["wall_seconds"] for r in rr]
        ax[0].plot(t, [r["max_error_cm"] for r in rr], ".-", label=name)
        ax[1].plot(t, [r["mean_error_cm"] for r in rr], ".-", label=name)
    for a, what in zip(ax, ("max", "mean")):
        a.set_xlabel("wall time (s)")
        a.set_ylabel(f"{what} vertex error (cm)")
        a.set_yscale("log")
        a.grid(True, which="both", alpha=0.3)
        a.legend()
    fig.suptitle("Error against run time")
    fig.tight_layout()
    with atomic_path(out / "error_vs_time.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def write_error_map(path: Path, name: str, rest: np.ndarray, triangles: np.ndarray,
                    target: np.ndarray, simulated: np.ndarray, errors_cm: np.ndarray) -> None:
    """Figure 1 style: target, simulated, error map, and surface-detail error, as one PNG.

    The target and the simulated skin are coloured by displacement (cm), the error map in
    cm, and the surface-detail error |L x_sim - L y| (mm; ``surface_laplacian``) on interior
    vertices.

    Parameters
    ----------
    path : pathlib.Path
        The PNG written (atomically).
    name : str
        The target's name.
    rest, target, simulated : numpy.ndarray
        Skin vertices at rest, sculpted and simulated (m), shape (n, 3) each.
    triangles : numpy.ndarray
        The skin's triangles.
    errors_cm : numpy.ndarray
        The error per vertex (cm), shape (n,).
    """
    plt = _pyplot()
    import matplotlib.tri as mtri

    from ..optimize.surface_laplacian import interior_vertices, laplacian_error_ratio, uniform_laplacian

    fig, axes = plt.subplots(1, 4, figsize=(20, 5))
    disp_t = 100 * np.linalg.norm(target - rest, axis=1)
    disp_s = 100 * np.linalg.norm(simulated - rest, axis=1)
    vmax = float(max(disp_t.max(), disp_s.max(), 1e-12))
    detail = np.zeros(len(rest))
    detail[interior_vertices(triangles, len(rest))] = 1e3 * np.linalg.norm(
        uniform_laplacian(triangles, len(rest)) @ (simulated - target), axis=1)
    ratio = laplacian_error_ratio(rest, target, simulated, triangles)
    panels = [(target, disp_t, f"{name}: sculpted target", "displacement (cm)", "viridis", vmax),
              (simulated, disp_s, f"{name}: simulated", "displacement (cm)", "viridis", vmax),
              (simulated, errors_cm, f"error: max {errors_cm.max():.3f} cm, mean {errors_cm.mean():.4f} cm",
               "error (cm)", "inferno", float(max(errors_cm.max(), 1e-12))),
              (simulated, detail, f"surface detail error |L x - L y| (ratio {ratio:.2f})", "(mm)", "magma",
               float(max(np.quantile(detail, 0.99), 1e-12)))]
    for ax, (pos, values, title, label, cmap, top) in zip(axes, panels):
        tri = mtri.Triangulation(100 * pos[:, 0], 100 * pos[:, 1], triangles)
        pc = ax.tripcolor(tri, values, shading="gouraud", cmap=cmap, vmin=0.0, vmax=top)
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.set_xlabel("x (cm)")
        ax.set_ylabel("y (cm)")
        fig.colorbar(pc, ax=ax, shrink=0.8, label=label)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def write_summary(out: Path, summary: dict) -> None:
    """summary.json in ``out`` (written atomically).

    Parameters
    ----------
    out : pathlib.Path
        The output folder.
    summary : dict
        ``summary_dict``'s dict.
    """
    write_json(out / "summary.json", summary)
