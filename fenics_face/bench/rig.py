"""Rig benchmark: the fit's wall time and peak memory against the number of targets and ranks.

    fenics-face bench rig [--scene meshes/ict_rig.toml] [--counts 2 8 15] [--ranks 2]
                          [--serial-count N] [--outer-iterations N] [--quick] [--out DIR] [--mpirun CMD]

For each count c, the scene's first c targets (scene order; ``optimize --targets``) are fitted
by ``mpirun -n RANKS fenics-face optimize`` in a fresh process (one target group per rank), and
the figures are read back from its ``summary.json``: the fit's wall time (s, the slowest
group's), the peak resident memory of every rank (MB) and their sum, the largest max / mean
error over the targets (cm) and the health problems. With ``--serial-count N`` the first N
targets are fitted once more on one rank: the ratio of the two wall times is the speed-up of
the target groups, and the largest relative difference between the two summaries' figures
(errors, health, materials, jaw poses) says whether the ranks changed the answer.

The runs are sequential, each a new process (its FFCx cache warm after the first), on the
machine as it is: quote the ratios, not the seconds alone. Each run's folder is kept under
``--out``; the table is printed and written to ``DIR/rig_bench.csv``.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEFAULT_SCENE = REPO / "meshes" / "ict_rig.toml"
DEFAULT_COUNTS = (2, 8, 15)
CSV_COLUMNS = ("targets", "ranks", "wall_seconds", "process_seconds", "peak_memory_mb", "peak_memory_mb_per_rank",
               "max_error_cm", "mean_error_cm", "health_problems", "status")
#: summary.json keys that are timings or memory, not results (left out of the rank comparison)
NOT_RESULTS = ("wall_seconds", "peak_memory_mb", "status")


@dataclass
class RigRow:
    targets: int
    ranks: int
    wall_seconds: float = math.nan           # the fit (summary.json), s
    process_seconds: float = math.nan        # the whole command: start-up, mesh, fit, outputs, s
    peak_memory_mb: float = math.nan         # the ranks' peaks summed, MB
    peak_memory_mb_per_rank: str = ""
    max_error_cm: float = math.nan           # the worst target's
    mean_error_cm: float = math.nan          # the worst target's
    health_problems: int = 0
    status: str = ""


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog or "fenics-face bench rig", description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default=str(DEFAULT_SCENE), help="scene TOML (default: meshes/ict_rig.toml)")
    p.add_argument("--counts", type=int, nargs="+", default=list(DEFAULT_COUNTS), metavar="C",
                   help="numbers of targets, the scene's first C each (default: 2 8 15)")
    p.add_argument("--ranks", type=int, default=2, help="MPI ranks of each run (default 2)")
    p.add_argument("--serial-count", type=int, default=None, metavar="N",
                   help="also fit the first N targets on one rank: speed-up and rank comparison")
    p.add_argument("--out", default="bench_rig", help="output folder (one folder per run, rig_bench.csv)")
    p.add_argument("--outer-iterations", type=int, default=None, metavar="N",
                   help="outer iterations of each fit instead of the scene's (the cost per iteration scales)")
    p.add_argument("--quick", action="store_true",
                   help="each fit as `optimize --quick` (its outer, force and material iterations)")
    p.add_argument("--mpirun", default="mpirun --oversubscribe --allow-run-as-root",
                   help="the MPI launcher and its options (default: Open MPI's, as setup.sh runs the tests)")
    return p


def optimize_command(scene: Path, names: list[str], out: Path, ranks: int, mpirun: str,
                     outer_iterations: int | None = None, quick: bool = False) -> list[str]:
    """The command that fits ``names`` of ``scene`` into ``out`` on ``ranks`` ranks."""
    cmd = [sys.executable, "-c", "import sys; from fenics_face.cli import main; sys.exit(main())",
           "optimize", str(scene), "--out", str(out)]
    if quick:
        cmd += ["--quick"]
    if outer_iterations is not None:
        cmd += ["--outer-iterations", str(outer_iterations)]
    cmd += ["--targets", *names]
    return cmd if ranks == 1 else [*shlex.split(mpirun), "-n", str(ranks), *cmd]


def run_one(scene: Path, names: list[str], out: Path, ranks: int, mpirun: str,
            outer_iterations: int | None = None, quick: bool = False) -> tuple[RigRow, dict | None]:
    """Fit ``names`` on ``ranks`` ranks in a new process; the row and the summary (None: it failed)."""
    row = RigRow(targets=len(names), ranks=ranks)
    env = dict(os.environ, OPENBLAS_NUM_THREADS=os.environ.get("OPENBLAS_NUM_THREADS", "1"),
               OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    t0 = time.perf_counter()
    log = out.with_suffix(".log")
    with open(log, "w", encoding="utf-8") as fh:
        done = subprocess.run(optimize_command(scene, names, out, ranks, mpirun, outer_iterations, quick), stdout=fh,
                              stderr=subprocess.STDOUT, env=env, cwd=REPO, check=False)
    row.process_seconds = time.perf_counter() - t0
    summary_path = out / "summary.json"
    if done.returncode != 0 or not summary_path.is_file():
        row.status = f"failed (exit {done.returncode}; {log})"
        return row, None
    summary = json.loads(summary_path.read_text(encoding="utf-8"))
    row.wall_seconds = float(summary["wall_seconds"])
    memory = summary.get("peak_memory_mb", {})
    row.peak_memory_mb = float(memory.get("total", math.nan))
    row.peak_memory_mb_per_rank = " ".join(f"{mb:.0f}" for mb in memory.get("per_rank", []))
    row.max_error_cm = max(t["max_error_cm"] for t in summary["targets"])
    row.mean_error_cm = max(t["mean_error_cm"] for t in summary["targets"])
    row.health_problems = len(summary.get("health_problems", []))
    row.status = summary.get("status", "")
    return row, summary


def figures(value, prefix: str = "") -> dict[str, float]:
    """The numbers of a summary, by their path (timings and memory left out)."""
    out = {}
    if isinstance(value, dict):
        for key, item in value.items():
            if key not in NOT_RESULTS:
                out.update(figures(item, f"{prefix}{key}."))
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            out.update(figures(item, f"{prefix}{i}."))
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        out[prefix.rstrip(".")] = float(value)
    return out


def largest_relative_difference(a: dict, b: dict) -> tuple[float, str]:
    """The largest |x - y| / max(|x|, |y|) over the figures of two summaries, and where."""
    fa, fb = figures(a), figures(b)
    if fa.keys() != fb.keys():
        return math.inf, f"different figures: {sorted(fa.keys() ^ fb.keys())[:5]}"
    worst, where = 0.0, ""
    for key, x in fa.items():
        y = fb[key]
        scale = max(abs(x), abs(y))
        d = 0.0 if scale == 0.0 else abs(x - y) / scale
        if d > worst:
            worst, where = d, key
    return worst, where


def write_csv(path: Path, rows: list[RigRow]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow(asdict(r))


def format_row(r: RigRow) -> str:
    return (f"{r.targets:>7} {r.ranks:>5} {r.wall_seconds:>9.1f} {r.process_seconds:>9.1f} {r.peak_memory_mb:>9.0f} "
            f"{r.peak_memory_mb_per_rank:>12} {r.max_error_cm:>8.3f} {r.mean_error_cm:>8.3f} {r.health_problems:>7}  "
            f"{r.status}")


def main(argv=None, prog: str | None = None) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    if args.ranks < 1 or any(c < 1 for c in args.counts) or (args.serial_count is not None and args.serial_count < 1):
        parser.error("--ranks, --counts and --serial-count must be >= 1")

    from ..errors import FenicsFaceError
    from ..scene.scene_file import load_scene

    scene_path = Path(args.scene).resolve()
    try:
        names = list(load_scene(scene_path).targets)
    except FenicsFaceError as exc:
        print(f"bench rig: error: {exc}", file=sys.stderr)
        return 2
    too_many = [c for c in [*args.counts, args.serial_count or 0] if c > len(names)]
    if too_many:
        parser.error(f"{scene_path} has {len(names)} targets, fewer than {max(too_many)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"{'targets':>7} {'ranks':>5} {'fit (s)':>9} {'run (s)':>9} {'peak MB':>9} {'MB per rank':>12} "
          f"{'max cm':>8} {'mean cm':>8} {'health':>7}  status")
    rows, summaries = [], {}
    plan = [(c, args.ranks) for c in args.counts]
    if args.serial_count is not None:
        plan.append((args.serial_count, 1))
    for count, ranks in plan:
        row, summary = run_one(scene_path, names[:count], out / f"t{count}_n{ranks}", ranks, args.mpirun,
                               args.outer_iterations, args.quick)
        rows.append(row)
        summaries[(count, ranks)] = summary
        print(format_row(row), flush=True)
    write_csv(out / "rig_bench.csv", rows)
    if args.serial_count is not None:
        n = args.serial_count
        one, many = summaries.get((n, 1)), summaries.get((n, args.ranks))
        if one is None or many is None:
            print(f"{n} targets: no comparison (a run failed; it needs --counts to include {n})")
        else:
            t1 = next(r for r in rows if (r.targets, r.ranks) == (n, 1)).wall_seconds
            tk = next(r for r in rows if (r.targets, r.ranks) == (n, args.ranks)).wall_seconds
            diff, where = largest_relative_difference(one, many)
            print(f"{n} targets: 1 rank {t1:.1f} s, {args.ranks} ranks {tk:.1f} s: speed-up {t1 / tk:.2f}x; "
                  f"largest relative difference of the summaries {diff:.2e}" + (f" ({where})" if where else ""))
    print(f"written: {out / 'rig_bench.csv'}")
    return 0 if all(not r.status.startswith("failed") for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
