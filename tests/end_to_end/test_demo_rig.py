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


def test_the_whole_face_rig_holds_every_ict_shape():
    """``--scene meshes/ict_face_rig.toml``: the whole face's 26 shapes and the neutral, each
    with a jaw pose; --quick keeps the same three targets."""
    rig = load_demo("rig")
    path = rig.REPO / "meshes" / "ict_face_rig.toml"
    scene, _ = rig.read_rig(False, path)
    assert len(scene.targets) == 27 and scene.playback.base == "neutral"
    assert {"jawOpen", "jawOpen_mouthClose", "browInnerUp_L", "noseSneer_R", "cheekSquint_L"} <= set(scene.targets)
    assert set(scene.jaw_poses) == set(scene.targets)
    quick, _ = rig.read_rig(True, path)
    assert tuple(quick.targets) == rig.QUICK_TARGETS
