"""Scaling benchmark: the Smile optimization at several mesh sizes, error against run time.

    python -m fenics_face.bench.scale [--out DIR] [--mesh-sizes-m H ...] [--outer-iterations K]
    fenics-face bench scale [...]

The ICT mouth scene restricted to one target (default Smile: its moving skin then alone
decides the optimized tets) is meshed at each size (default 12, 7.5, 5.4, 4 and 3 mm:
about 3,500, 6,600, 12,900, 24,400 and 48,900 tets) with the skin tolerance scaled for
coarse meshes, max(scene skin tolerance, 0.5 x size), because coarse tets follow the
curved skin less closely. Each size then runs the full pipeline (``setup_face``, then ``optimize_face``
with the formulation of the scene's [optimization] table through ``formulation_from_scene``;
``--outer-iterations`` overrides only that one). For each size it prints and writes
(``DIR/scale.csv``) the tet count, control nodes, final max/mean vertex error (cm),
wall time of the set-up (meshing, FE model, skin location) and of the optimization (s),
forward solves and the process' peak resident memory so far, and plots mean error
against total wall time with each point labelled by its tet count (``DIR/scale.png``).

The sizes run one after the other in this process, so the first set-up also loads the
compiled forms (FFCx cache), and the peak memory is the largest so far, not per size.
"""
from __future__ import annotations

import argparse
import csv
import gc
import io
import math
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
DEFAULT_SCENE = REPO / "meshes" / "ict_mouth.toml"
DEFAULT_SIZES_M = (0.012, 0.0075, 0.0054, 0.004, 0.003)   # ~3.5k ... ~49k tets (ICT, Smile)
CSV_COLUMNS = ("mesh_size_m", "skin_tolerance_m", "nodes", "tets", "optimized_tets", "control_nodes",
               "max_error_cm", "mean_error_cm", "min_J", "inverted_tets", "tets_below_J_0_3", "max_stretch",
               "laplacian_error_ratio", "setup_seconds", "optimize_seconds", "total_seconds",
               "forward_solves", "newton_iterations", "peak_rss_mb", "status")


@dataclass
class ScaleRow:
    mesh_size_m: float
    skin_tolerance_m: float
    nodes: int = 0
    tets: int = 0
    optimized_tets: int = 0
    control_nodes: int = 0
    max_error_cm: float = math.nan
    mean_error_cm: float = math.nan
    min_J: float = math.nan                 # the health of the fitted state (fenics_face.io.health)
    inverted_tets: int = 0
    tets_below_J_0_3: int = 0
    max_stretch: float = math.nan
    laplacian_error_ratio: float = math.nan
    setup_seconds: float = math.nan
    optimize_seconds: float = math.nan
    forward_solves: int = 0
    newton_iterations: int = 0
    peak_rss_mb: float = math.nan
    status: str = ""

    @property
    def total_seconds(self) -> float:
        return self.setup_seconds + self.optimize_seconds


def skin_tolerance_for(scene, mesh_size_m: float) -> float:
    """The scene's skin tolerance, or half the mesh size if larger (coarse meshes)."""
    return max(float(scene.skin_tolerance), 0.5 * float(mesh_size_m))


def single_target_scene(scene, target: str | None):
    """``scene`` with only ``target`` (None: unchanged; ``scene_file.with_targets``)."""
    from ..scene.scene_file import with_targets

    return scene if target is None else with_targets(scene, [target], "--target")


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # kB on Linux


def run_scale(scene, sizes_m, *, target: str | None = "Smile", outer_iterations: int | None = None,
              overrides: dict | None = None, log=print) -> list[ScaleRow]:
    """Set up and optimize ``scene`` (restricted to ``target``) at each mesh size; one row each.

    ``outer_iterations`` (None: the scene's) and ``overrides`` (more flat keys of the
    formulation) are passed to ``formulation_from_scene``. A size whose set-up or optimization
    fails with a user-facing error gets a row with that error as its status.
    """
    from ..errors import FenicsFaceError
    from ..io.health import target_health
    from ..pipeline import formulation_from_scene, optimize_face, setup_face

    scene = single_target_scene(scene, target)
    extra = dict(overrides or {})
    if outer_iterations is not None:
        extra["outer_iterations"] = int(outer_iterations)
    formulation = formulation_from_scene(scene, **extra)
    name = target if target is not None else next(iter(scene.targets))
    rows = []
    for h in sizes_m:
        row = ScaleRow(float(h), skin_tolerance_for(scene, h))
        log(f"mesh size {h * 1e3:.2f} mm (skin tolerance {row.skin_tolerance_m * 1e3:.2f} mm):")
        setup = result = None
        try:
            t0 = time.perf_counter()
            setup = setup_face(scene, formulation, mesh_size=row.mesh_size_m, skin_tolerance=row.skin_tolerance_m,
                               log=lambda s: log("  " + s))
            row.setup_seconds = time.perf_counter() - t0
            counts = setup.scene_mesh.counts
            row.nodes, row.tets, row.optimized_tets = counts["nodes"], counts["tets"], counts["optimized_tets"]
            t0 = time.perf_counter()
            result = optimize_face(setup, log=lambda s: None)
            row.optimize_seconds = time.perf_counter() - t0
            outcome = result.targets[name]
            row.control_nodes = int(len(outcome.control_nodes))
            row.max_error_cm, row.mean_error_cm = outcome.max_error_cm, outcome.mean_error_cm
            model = setup.model
            h_ = target_health(model.points, model.tets, np.asarray(outcome.u).reshape(-1, 3)[model.node_to_block],
                               outcome.forces, scene.skin_vertices, scene.targets[name], outcome.skin_positions,
                               scene.skin_triangles)
            for key in ("min_J", "inverted_tets", "tets_below_J_0_3", "max_stretch", "laplacian_error_ratio"):
                setattr(row, key, h_[key])
            row.forward_solves = int(setup.problem.forward_solves)
            row.newton_iterations = int(setup.problem.newton_iterations)
            row.status = result.status
        except FenicsFaceError as exc:
            row.status = f"error: {exc}"
        row.peak_rss_mb = _peak_rss_mb()
        log(f"  {row.tets} tets, {row.control_nodes} control nodes, error max/mean "
            f"{row.max_error_cm:.3f}/{row.mean_error_cm:.4f} cm, min J {row.min_J:.3f} ({row.inverted_tets} "
            f"inverted, {row.tets_below_J_0_3} below 0.3), largest stretch {row.max_stretch:.2f}, "
            f"Laplacian error ratio {row.laplacian_error_ratio:.3f}, set-up {row.setup_seconds:.1f} s, "
            f"optimization {row.optimize_seconds:.1f} s, peak RSS {row.peak_rss_mb:.0f} MB ({row.status})")
        rows.append(row)
        del setup, result
        gc.collect()
    return rows


# ----------------------------------------------------------------------------- outputs


def _csv_value(value):
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return value


def to_csv(rows: list[ScaleRow]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([_csv_value(getattr(r, c)) for c in CSV_COLUMNS])
    return buf.getvalue()


def to_text(rows: list[ScaleRow]) -> str:
    head = ["size (mm)", "skin tol (mm)", "nodes", "tets", "#OT", "#CN", "max err (cm)", "mean err (cm)",
            "min J", "inverted", "J<0.3", "stretch", "lap ratio", "set-up (s)", "optimize (s)", "total (s)",
            "fwd solves", "peak RSS (MB)", "status"]

    def f(v, spec):
        return "-" if isinstance(v, float) and math.isnan(v) else format(v, spec)

    table = [[f(r.mesh_size_m * 1e3, ".2f"), f(r.skin_tolerance_m * 1e3, ".2f"), str(r.nodes), str(r.tets),
              str(r.optimized_tets), str(r.control_nodes), f(r.max_error_cm, ".3f"), f(r.mean_error_cm, ".4f"),
              f(r.min_J, ".3f"), str(r.inverted_tets), str(r.tets_below_J_0_3), f(r.max_stretch, ".2f"),
              f(r.laplacian_error_ratio, ".3f"), f(r.setup_seconds, ".1f"), f(r.optimize_seconds, ".1f"),
              f(r.total_seconds, ".1f"),
              str(r.forward_solves), f(r.peak_rss_mb, ".0f"), r.status] for r in rows]
    widths = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths))]
    lines += ["  ".join(v.ljust(w) for v, w in zip(t, widths)) for t in table]
    return "\n".join(lines)


def write_plot(path: Path, rows: list[ScaleRow], title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic_files import atomic_path

    ok = sorted((r for r in rows if math.isfinite(r.mean_error_cm) and math.isfinite(r.total_seconds)),
                key=lambda r: r.tets)
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    if ok:
        secs = [r.total_seconds for r in ok]
        ax.plot(secs, [r.mean_error_cm for r in ok], "o-", color="tab:blue", label="mean vertex error")
        for r in ok:
            ax.annotate(f"{r.tets:,} tets", (r.total_seconds, r.mean_error_cm), textcoords="offset points",
                        xytext=(6, 6), fontsize=8)
        if max(secs) > 5 * min(secs):      # log only over a wide range (else unreadable ticks)
            ax.set_xscale("log")
    else:
        ax.text(0.5, 0.5, "no size finished", transform=ax.transAxes, ha="center")
    ax.set_xlabel("wall time: set-up + optimization (s)")
    ax.set_ylabel("mean vertex error (cm)")
    ax.set_title(title or "error against run time by mesh size", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def write_outputs(out: Path, rows: list[ScaleRow], title: str = "") -> tuple[Path, Path]:
    from ..atomic_files import write_text

    out = Path(out)
    csv_path, png_path = out / "scale.csv", out / "scale.png"
    write_text(csv_path, to_csv(rows))
    write_plot(png_path, rows, title)
    return csv_path, png_path


# ----------------------------------------------------------------------------- CLI


def _sizes(values: list[str]) -> list[float]:
    sizes = []
    for v in values:
        for part in v.split(","):
            if part.strip():
                sizes.append(float(part))
    return sizes


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog or "fenics-face bench scale",
        description="The one-target (default Smile) optimization of the ICT mouth scene at several mesh "
                    "sizes: tets, control nodes, final max/mean error (cm), set-up and optimization wall "
                    "time (s). Writes DIR/scale.csv and DIR/scale.png.")
    p.add_argument("--out", default="results/bench_scale", help="output folder (default results/bench_scale)")
    p.add_argument("--mesh-sizes-m", nargs="+", default=None, metavar="H",
                   help="flesh mesh sizes in m, space- or comma-separated (default "
                        + " ".join(f"{h:g}" for h in DEFAULT_SIZES_M) + ": about 3,500 to 49,000 tets; the "
                        "finest takes by far the longest)")
    p.add_argument("--outer-iterations", type=int, default=None,
                   help="outer iterations (default: the scene's [optimization] value)")
    p.add_argument("--scene", default=str(DEFAULT_SCENE), help="scene TOML (default meshes/ict_mouth.toml)")
    p.add_argument("--target", default="Smile", help="the one target optimized (default Smile)")
    return p


def main(argv=None, prog: str | None = None) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    try:
        sizes = _sizes(args.mesh_sizes_m) if args.mesh_sizes_m else list(DEFAULT_SIZES_M)
    except ValueError:
        parser.error("--mesh-sizes-m takes lengths in m, e.g. 0.01 0.0075")
    if not sizes or not all(h > 0 and math.isfinite(h) for h in sizes):
        parser.error("--mesh-sizes-m must be positive lengths in m")
    if args.outer_iterations is not None and args.outer_iterations < 0:
        parser.error("--outer-iterations must be >= 0")

    from ..errors import FenicsFaceError
    from ..scene.scene_file import load_scene

    t0 = time.perf_counter()
    try:
        scene = load_scene(args.scene)
        rows = run_scale(scene, sizes, target=args.target, outer_iterations=args.outer_iterations)
    except FenicsFaceError as exc:
        print(f"bench scale: error: {exc}", file=sys.stderr)
        return 2
    title = f"{scene.name}, target {args.target}: mean error against run time"
    csv_path, png_path = write_outputs(Path(args.out), rows, title)
    print()
    print(to_text(rows))
    print("(errors: per skin vertex, distance to the target, cm; set-up = meshing + FE model + skin "
          "location; peak RSS is the process' largest so far)")
    print(f"wrote {csv_path} and {png_path}; total {time.perf_counter() - t0:.1f} s")
    return 0 if all(not r.status.startswith("error") for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main(prog="python -m fenics_face.bench.scale"))
