"""``python demos/flesh_block.py``: the first demo runs and prints the block's displacement in mm."""
from __future__ import annotations

import re
import runpy

from demo_scripts import REPO


def test_flesh_block_prints_the_displacement_in_mm(capsys):
    namespace = runpy.run_path(str(REPO / "demos" / "flesh_block.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert re.search(r"Newton: \d+ iterations", out), out
    u = namespace["u"]
    largest = float(re.search(r"largest: ([0-9.]+) mm", out).group(1))
    assert abs(largest - 1e3 * (u ** 2).sum(axis=1).max() ** 0.5) < 1e-3        # printed in mm
    assert 0.1 < largest < 2.0                                                  # 0.2 N on 60 kPa flesh
    assert namespace["result"].converged
