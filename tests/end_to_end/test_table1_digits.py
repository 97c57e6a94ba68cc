"""The README's Table 1 row is a contract: ``python demos/smile.py`` on the stored mesh of
the shipped scene must print these digits, and the README must show them.

The digits are exact (to the 6 decimals summary.json keeps) when OpenBLAS runs its Haswell
kernels, as setup.sh asks on x86-64 CPUs with AVX2: the fit avoids NumPy's CPU-dispatched
kernels, so the BLAS kernels are what decide the last bits. Other BLAS kernels round
differently; they are held to the 0.5 % the contract allows a measured solver change.
"""
from __future__ import annotations

import json
import os
import re

import pytest

from demo_scripts import REPO, load_demo

#: summary.json of ``python demos/smile.py`` (cm; control nodes; health)
TABLE1 = {
    "Smile": {"control_nodes": 130, "max_error_cm": 0.131704, "mean_error_cm": 0.048832, "min_J": 0.477},
    "Frown": {"control_nodes": 53, "max_error_cm": 0.092057, "mean_error_cm": 0.026916, "min_J": 0.698},
}
MESH = {"surface_vertices": 3369, "nodes": 3426, "tets": 13452, "optimized_tets": 6473, "size_cm": 12.68}

PINNED_KERNELS = os.environ.get("OPENBLAS_CORETYPE", "").lower() == "haswell"
REL = 0.0 if PINNED_KERNELS else 5e-3


@pytest.fixture(scope="module")
def table1_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("table1")
    assert load_demo("smile").main(["--out", str(out)]) == 0
    return json.loads((out / "summary.json").read_text())


def test_the_demo_prints_the_readme_digits(table1_run):
    assert table1_run["mesh"] == MESH
    assert table1_run["status"] in ("no_progress", "max_outer_iterations")
    for row in table1_run["targets"]:
        want = TABLE1[row["name"]]
        assert row["control_nodes"] == want["control_nodes"]
        for key in ("max_error_cm", "mean_error_cm"):
            assert row[key] == pytest.approx(want[key], rel=REL, abs=0.0), (row["name"], key)
        assert round(row["min_J"], 3) == pytest.approx(want["min_J"], rel=REL, abs=0.0)


def test_the_fitted_states_are_healthy(table1_run):
    assert table1_run["health_problems"] == []
    for row in table1_run["targets"]:
        assert row["inverted_tets"] == 0 and row["tets_below_J_0_3"] == 0 and row["tets_above_stretch_3"] == 0
        assert row["unstable_modes_sites_held"] == 0
    assert 0.1 <= min(table1_run["mu_over_start"]) and max(table1_run["mu_over_start"]) <= 10.0
    assert 0.3 - 1e-12 <= min(table1_run["nu"]) and max(table1_run["nu"]) <= 0.49 + 1e-12


def test_the_readme_shows_these_digits():
    """The README's fenics-face rows show the pinned digits rounded to 3 decimals."""
    readme = (REPO / "README.md").read_text()
    for name, want in TABLE1.items():
        line = next(ln for ln in readme.splitlines() if ln.startswith(f"| fenics-face, {name} |"))
        shown = re.search(r"\*\*([0-9.]+) / ([0-9.]+) cm\*\*", line)
        assert shown, line
        assert (float(shown[1]), float(shown[2])) == (round(want["max_error_cm"], 3), round(want["mean_error_cm"], 3))
        assert f"| {want['control_nodes']} |" in line
