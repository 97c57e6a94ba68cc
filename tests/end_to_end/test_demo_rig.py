"""``demos/rig.py``: the rig it reads. The fit and the playback take minutes on the lips
flesh (measured by ``fenics-face bench rig`` and recorded in docs/results.md), so this test
checks the scene the demo builds, not its run."""
from __future__ import annotations

from demo_scripts import load_demo


def test_the_quick_rig_keeps_the_base_and_shortens_the_fit():
    rig = load_demo("rig")
    scene, formulation = rig.read_rig(quick=False)
    assert len(scene.targets) == 15 and scene.playback.base == "neutral" and scene.jaw is not None
    assert set(scene.jaw_poses) == set(scene.targets)
    quick, short = rig.read_rig(quick=True)
    assert tuple(quick.targets) == rig.QUICK_TARGETS and quick.playback.base == "neutral"
    assert short.fit.outer_iterations < formulation.fit.outer_iterations
    assert rig.PERFORMANCE.is_file()
