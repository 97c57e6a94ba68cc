"""Resumable runs: interrupt the optimizer after an outer iteration, resume, compare."""
from __future__ import annotations

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.optimize.optimizer import Optimizer
from slab_scene import make_problem, make_slab_scene
from small_fit import small_fit

SETTINGS = dict(force_threshold_n=0.01, outer_iterations=3, min_relative_progress=0.0,
                force_iterations=3, material_iterations=2)


@pytest.fixture(scope="module")
def scene():
    return make_slab_scene()


def run(scene, **kw):
    problem, candidates = make_problem(scene, formulation=small_fit(**SETTINGS))
    return Optimizer(problem, candidates, log=kw.pop("log", lambda s: None), **kw).run()


class Interrupt(KeyboardInterrupt):
    pass


def interrupt_after(outer: int):
    def log(line):
        if line.startswith(f"outer iteration {outer}/"):
            raise Interrupt
    return log


@pytest.fixture(scope="module")
def uninterrupted(scene):
    return run(scene)


@pytest.mark.parametrize("outer", [1, 2])
def test_resume_reaches_the_uninterrupted_result(scene, uninterrupted, tmp_path, outer):
    cp = tmp_path / "checkpoint.npz"
    with pytest.raises(Interrupt):
        # the checkpoint of iteration `outer` is written right after its log line: the
        # interrupt there loses that iteration, and the resumed run redoes it
        run(scene, checkpoint=cp, log=interrupt_after(outer))
    assert cp.exists()
    resumed_lines = []
    resumed = run(scene, checkpoint=cp, resume=True, log=resumed_lines.append)
    assert any(line.startswith("resuming from") for line in resumed_lines)
    # the resumed run starts at the interrupted iteration, not from scratch
    assert not any("control search" in line for line in resumed_lines)
    a, b = uninterrupted.targets["T"], resumed.targets["T"]
    np.testing.assert_array_equal(a.control_nodes, b.control_nodes)
    # the same operations on the same state: equal to round-off (serial MUMPS is deterministic)
    np.testing.assert_allclose(b.forces, a.forces, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(resumed.material.mu, uninterrupted.material.mu, rtol=1e-12)
    np.testing.assert_allclose(b.errors_cm, a.errors_cm, rtol=1e-9, atol=1e-15)
    # the progress log continues the old one: wall time never goes back
    times = [r["wall_seconds"] for r in resumed.progress]
    assert times == sorted(times)
    assert len(resumed.progress) == len(uninterrupted.progress)


def test_resume_of_a_finished_run_only_rebuilds_the_result(scene, uninterrupted, tmp_path):
    cp = tmp_path / "checkpoint.npz"
    run(scene, checkpoint=cp)
    lines = []
    again = run(scene, checkpoint=cp, resume=True, log=lines.append)
    assert not any(line.startswith(("  forces", "  materials")) for line in lines)
    np.testing.assert_allclose(again.targets["T"].forces, uninterrupted.targets["T"].forces, rtol=1e-12, atol=1e-15)


def test_checkpoint_of_other_settings_is_refused(scene, tmp_path):
    cp = tmp_path / "checkpoint.npz"
    with pytest.raises(Interrupt):
        run(scene, checkpoint=cp, log=interrupt_after(1))
    problem, candidates = make_problem(scene, formulation=small_fit(**{**SETTINGS, "gamma_f": 1e-3}))
    with pytest.raises(InputError, match="another mesh, other targets or another formulation"):
        Optimizer(problem, candidates, log=lambda s: None, checkpoint=cp, resume=True).run()


def test_corrupt_checkpoint_is_a_clear_error(scene, tmp_path):
    cp = tmp_path / "checkpoint.npz"
    cp.write_bytes(b"not a checkpoint")
    problem, candidates = make_problem(scene, formulation=small_fit(**SETTINGS))
    with pytest.raises(InputError, match="checkpoint.npz.*cannot be read"):
        Optimizer(problem, candidates, log=lambda s: None, checkpoint=cp, resume=True).run()


@pytest.mark.parametrize("shift_m,accepted", [(3e-16, True), (1e-6, False)])
def test_checkpoint_mesh_is_compared_within_round_off(scene, tmp_path, shift_m, accepted):
    """The same mesh built again can differ in the last bits of its node coordinates
    (seen: 2.8e-16 m): that is still the run's mesh; a micrometre is another mesh."""
    import dataclasses

    cp = tmp_path / "checkpoint.npz"
    with pytest.raises(Interrupt):
        run(scene, checkpoint=cp, log=interrupt_after(1))
    moved = dataclasses.replace(scene, points=scene.points + shift_m * np.sign(scene.points - scene.points.mean(0)))
    assert not np.array_equal(moved.points, scene.points)
    if accepted:
        lines = []
        run(moved, checkpoint=cp, resume=True, log=lines.append)
        assert any(line.startswith("resuming from") for line in lines)
    else:
        with pytest.raises(InputError, match="another mesh"):
            run(moved, checkpoint=cp, resume=True)


def outer_lines(lines):
    return [line.split()[2] for line in lines if line.startswith("outer iteration ")]


@pytest.mark.parametrize("patience", [1, 2])
def test_patience_outer_iterations_in_a_row_gain_too_little_before_the_fit_stops(scene, patience):
    """With every outer iteration but the first (it has no cost before it) counted slow (a
    relative gain below 0.99 is too little), the fit stops after ``patience`` of them, not
    at the first."""
    problem, candidates = make_problem(scene, formulation=small_fit(**dict(
        SETTINGS, outer_iterations=4, min_relative_progress=0.99, patience=patience)))
    lines = []
    result = Optimizer(problem, candidates, log=lines.append).run()
    assert outer_lines(lines) == [f"{k}/4:" for k in range(1, patience + 2)]
    assert result.status == "no_progress"


def test_a_resumed_run_keeps_its_count_of_slow_outer_iterations(scene, tmp_path):
    """Interrupted at its third slow outer iteration (the fourth; patience 3), a resumed run
    redoes that one and stops there, as the uninterrupted run does (not after the fifth):
    the checkpoint holds the count."""
    formulation = small_fit(**dict(SETTINGS, outer_iterations=5, min_relative_progress=0.99, patience=3))
    cp = tmp_path / "checkpoint.npz"
    problem, candidates = make_problem(scene, formulation=formulation)
    with pytest.raises(Interrupt):
        Optimizer(problem, candidates, log=interrupt_after(4), checkpoint=cp).run()
    lines = []
    problem, candidates = make_problem(scene, formulation=formulation)
    result = Optimizer(problem, candidates, log=lines.append, checkpoint=cp, resume=True).run()
    assert outer_lines(lines) == ["4/5:"]
    assert result.status == "no_progress"
