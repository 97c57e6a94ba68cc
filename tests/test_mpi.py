"""The MPI-distributed forward model (fenics_face.parallel) against the serial code.

``mpirun -n 2 python -m fenics_face.parallel --selftest`` solves a 3600-tet box problem
(heterogeneous material, shuffled node and tet order, 5 Newton steps) on a mesh
partitioned over two ranks, samples 300 skin points (inside, on the surface, at mesh
nodes, just outside) and applies the material sensitivities; rank 0 then solves the same
problem with FleshModel / QuasiStaticSolver / build_sampling_operator on COMM_SELF and
prints the largest relative differences. Both sides are direct solves of the same forms
and converge quadratically, so they agree to round-off; 1e-9 leaves room for the
conditioning of the tangent without hiding a numbering error (which gives O(1)).
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TOLERANCE = 1e-9
#: Every quantity the selftest compares (one "compare <name> ... OK" line each).
COMPARED = ("displacement", "skin displacement", "skin via B", "dR/dmu . d", "dR/dlam . d",
            "dR/dmu^T . w", "dR/dlam^T . w", "du/dmu . d", "energy")


def _mpirun_command(nprocs: int) -> list[str]:
    mpirun = shutil.which("mpirun") or ("/usr/bin/mpirun" if os.path.exists("/usr/bin/mpirun") else None)
    if mpirun is None:
        pytest.skip("mpirun not found (Debian: openmpi-bin, pulled in by python3-dolfinx-real)")
    version = subprocess.run([mpirun, "--version"], capture_output=True, text=True, timeout=30)
    cmd = [mpirun, "-n", str(nprocs)]
    if "Open MPI" in version.stdout + version.stderr:
        cmd.append("--oversubscribe")          # CI machines may have fewer slots than ranks
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            cmd.append("--allow-run-as-root")  # containers run as root
    return cmd


def test_selftest_two_ranks_matches_serial():
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               # Docker's restricted ptrace makes Open MPI's shared-memory single copy fail noisily
               OMPI_MCA_btl_vader_single_copy_mechanism="none")
    env.pop("PETSC_OPTIONS", None)
    cmd = _mpirun_command(2) + [sys.executable, "-m", "fenics_face.parallel", "--selftest",
                                "--tol", str(TOLERANCE)]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    out = proc.stdout
    report = f"command: {' '.join(cmd)}\nstdout:\n{out}\nstderr:\n{proc.stderr[-3000:]}"
    assert proc.returncode == 0, report
    assert "2 rank(s)" in out, report
    assert "SELFTEST PASSED" in out, report

    # the mesh really was split: both ranks own cells and skin points
    part = re.search(r"per rank: (\S+), (\S+)", out)
    assert part, report
    for rank_part in part.groups():
        nodes, tets, skin = (int(v) for v in rank_part.split("/"))
        assert nodes > 0 and tets > 0 and skin > 0, report

    for name in COMPARED:
        m = re.search(rf"compare {re.escape(name)}\s+max rel\. difference (\S+)\s+OK", out)
        assert m, f"no OK comparison for {name!r}\n{report}"
        assert float(m.group(1)) <= TOLERANCE, report

    iters = [int(v) for v in re.findall(r"Newton (\d+) iterations", out)]
    assert len(iters) == 2 and iters[0] == iters[1] and iters[0] >= 3, report  # nonlinear, same path


def test_distributed_model_in_process_single_rank():
    """The same classes on this process's COMM_WORLD (one rank): numbering round trips and
    collective input errors (no mpirun needed)."""
    from mpi4py import MPI

    from fenics_face import parallel
    from fenics_face.errors import InputError

    if MPI.COMM_WORLD.size != 1:
        pytest.skip("checks the single-rank path; pytest itself is running under mpirun here")
    prob = parallel.selftest_problem(cells=(3, 3, 2), num_skin=30)
    model = parallel.DistributedFleshModel(prob["points"], prob["tets"], prob["mu"], prob["lam"])
    nodal = np.arange(3 * len(prob["points"]), dtype=float).reshape(-1, 3)
    assert np.array_equal(model.gather_nodal(model.scatter_nodal(nodal)), nodal)
    solver = parallel.DistributedQuasiStaticSolver(model, prob["fixed"])
    res = solver.solve(prob["forces"])
    assert np.all(res.displacement[prob["fixed"]] == 0.0)
    assert res.iterations >= 2
    solver.destroy()
    one_call = parallel.solve_distributed(prob["points"], prob["tets"], prob["mu"], prob["lam"],
                                          prob["fixed"], prob["forces"], skin_points=prob["skin"],
                                          sensitivity_direction=prob["direction"])
    assert np.allclose(one_call.displacement, res.displacement, rtol=0, atol=1e-15)
    assert one_call.skin_positions.shape == prob["skin"].shape
    assert one_call.dR_dmu_direction.shape == prob["points"].shape
    with pytest.raises(InputError, match="outside the tet mesh"):
        parallel.DistributedSkinSampler(model, np.array([[1.0, 1.0, 1.0]]))
    with pytest.raises(InputError, match="one value per tet"):
        model.set_material(prob["mu"][:3], prob["lam"])
