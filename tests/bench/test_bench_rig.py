"""The rig benchmark's parts: the command it runs, and its comparison of two summaries.

The runs themselves (minutes each) are the benchmark's, not the tests' (docs/results.md).
"""
from __future__ import annotations

import math

import pytest

from fenics_face.bench import rig as bench_rig


def test_the_command_fits_the_first_targets_on_the_ranks(tmp_path):
    one = bench_rig.optimize_command(tmp_path / "s.toml", ["a", "b"], tmp_path / "out", 1, "mpirun -x")
    assert one[1:3] == ["-c", "import sys; from fenics_face.cli import main; sys.exit(main())"]
    assert one[3:] == ["optimize", str(tmp_path / "s.toml"), "--out", str(tmp_path / "out"), "--targets", "a", "b"]
    two = bench_rig.optimize_command(tmp_path / "s.toml", ["a"], tmp_path / "out", 2, "mpirun -x")
    assert two[:4] == ["mpirun", "-x", "-n", "2"] and two[4:] == one[:-1]
    short = bench_rig.optimize_command(tmp_path / "s.toml", ["a"], tmp_path / "out", 1, "mpirun", 3)
    assert short[-4:] == ["--outer-iterations", "3", "--targets", "a"]
    quick = bench_rig.optimize_command(tmp_path / "s.toml", ["a"], tmp_path / "out", 1, "mpirun", quick=True)
    assert quick[3:] == ["optimize", str(tmp_path / "s.toml"), "--out", str(tmp_path / "out"), "--quick",
                         "--targets", "a"]


def test_the_summaries_compare_by_their_figures_without_timings():
    a = {"wall_seconds": 10.0, "peak_memory_mb": {"total": 300.0}, "status": "done",
         "targets": [{"name": "x", "max_error_cm": 0.2, "jaw_pose": {"rotation": [[1.0, 0.0], [0.0, 1.0]]}}],
         "mu_pa": [1.0e3, 2.0e5]}
    b = {**a, "wall_seconds": 5.0, "peak_memory_mb": {"total": 600.0}}
    assert bench_rig.largest_relative_difference(a, b) == (0.0, "")
    c = {**a, "mu_pa": [1.0e3, 2.0e5 * (1 + 1e-6)]}
    diff, where = bench_rig.largest_relative_difference(a, c)
    assert diff == pytest.approx(1e-6 / (1 + 1e-6), rel=1e-9) and where == "mu_pa.1"     # over the larger
    d = {**a, "targets": [*a["targets"], {"name": "y", "max_error_cm": 0.1}]}
    assert bench_rig.largest_relative_difference(a, d)[0] == math.inf


def test_bad_options_exit_with_a_message(capsys):
    with pytest.raises(SystemExit) as exc:
        bench_rig.main(["--counts", "0"])
    assert exc.value.code == 2 and "must be >= 1" in capsys.readouterr().err
