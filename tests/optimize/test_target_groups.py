"""Targets fitted in groups of ranks (fenics_face.optimize.target_groups) against one rank.

CI runs this file under ``mpirun -n 2`` (two groups of one rank, each fitting one target)
and serially (one group: the same code path as the ungrouped fit). The scene: the
command-line tests' shell cap with two targets and the shipped ("sound") formulation, whose
joint LM over both targets' sites and the shared materials is the exchange under test.
The groups run the same LM on the same gathered numbers, so they agree with the one-rank
fit to round-off amplified by the fit; 1e-6 relative is issue 22's bar.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from fenics_face.errors import InputError, SolverError
from fenics_face.io.report import summary_dict, table1
from fenics_face.optimize.target_groups import TargetGroups, estimated_costs, same_pose_targets, shares
from fenics_face.pipeline import optimize_face, setup_face
from fenics_face.scene.analytic_scene import analytic_target, shell_patch
from fenics_face.scene.scene_file import load_scene

COMM = MPI.COMM_WORLD
SCENE = """name = "pair"
[skin]
file = "pair.npz"
[targets]
Bump = "bump"
Dent = "dent"
[flesh]
thickness_m = 0.01
mesh_size_m = 0.01
[nodes]
optimized_distance_m = 0.01
skin_tolerance_m = 0.005
[optimization]
outer_iterations = 2
force_iterations = 2
material_iterations = 2
max_control_nodes = 12
"""


def _rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = COMM.bcast(str(tmp_path_factory.mktemp("pair")) if COMM.rank == 0 else None)
    if COMM.rank == 0:
        v, t = shell_patch(n=6)
        bump = analytic_target(v)
        dent = v - 0.6 * (bump - v) + np.array([0.0005, 0.0, 0.0]) * ((bump - v) != 0).any(axis=1)[:, None]
        np.savez(Path(folder) / "pair.npz", vertices=v, triangles=t, bump=bump, dent=dent)
        (Path(folder) / "scene.toml").write_text(SCENE)
    COMM.Barrier()
    return load_scene(Path(folder) / "scene.toml")


def test_split_gives_each_group_a_contiguous_share():
    groups = TargetGroups.split(COMM, ["a", "b", "c", "d", "e"])
    shares = groups.gather(groups.mine)
    assert [name for share in shares for name in share] == ["a", "b", "c", "d", "e"]
    assert groups.count == min(COMM.size, 5) and len(shares) == groups.count
    assert max(map(len, shares)) - min(map(len, shares)) <= 1


def test_shares_balance_the_estimated_costs():
    """The costliest first, each to the cheapest share so far: the two jaw openings of a
    scene listed side by side go to different groups; each share keeps scene order."""
    names = ["neutral", "jawOpen", "jawOpen_mouthClose", "jawLeft", "funnel", "roll"]
    costs = {"neutral": 1.6, "jawOpen": 8.6, "jawOpen_mouthClose": 6.5, "jawLeft": 2.5, "funnel": 2.4, "roll": 4.7}
    first, second = shares(names, 2, costs)
    assert first == ("jawOpen", "jawLeft", "funnel") and second == ("neutral", "jawOpen_mouthClose", "roll")
    totals = [sum(costs[n] for n in share) for share in (first, second)]
    assert abs(totals[0] - totals[1]) <= min(costs.values())
    # without estimates, or with equal ones and as many targets as groups, scene order
    assert shares(names, 2) == [tuple(names[:3]), tuple(names[3:])]
    assert shares(names[:2], 2, {"neutral": 1.0, "jawOpen": 1.0}) == [("neutral",), ("jawOpen",)]
    assert [len(s) for s in shares(names, 3, dict.fromkeys(names, 1.0))] == [2, 2, 2]


def test_targets_of_one_jaw_pose_share_a_group_when_it_fits_a_fair_share():
    """A jaw shape and its corrective (one jaw-only solve, the costliest of a jaw opening)
    go to one group, placed as one, when their summed estimate is at most the total over
    the groups; a larger bunch, or one that would leave a group empty, is placed target by
    target as before."""
    names = ["neutral", "jawOpen", "jawOpen_mouthClose", "jawLeft", "funnel", "roll", "brow_L", "brow_R"]
    costs = {"neutral": 1.6, "jawOpen": 8.6, "jawOpen_mouthClose": 6.5, "jawLeft": 2.5, "funnel": 2.4,
             "roll": 4.7, "brow_L": 2.0, "brow_R": 2.0}
    jaw = [("jawOpen", "jawOpen_mouthClose")]
    # 15.1 of 30.3 over 2 groups: together, the other targets in the other group
    assert shares(names, 2, costs, jaw) == [("jawOpen", "jawOpen_mouthClose"),
                                            ("neutral", "jawLeft", "funnel", "roll", "brow_L", "brow_R")]
    apart = shares(names, 2, costs)         # without the bunch the two openings go apart
    assert [("jawOpen" in share, "jawOpen_mouthClose" in share) for share in apart] == [(True, False), (False, True)]
    # past a fair share (26.3 / 2 = 13.15 < 15.1): target by target, as without the bunch
    assert shares(names[:6], 2, costs, jaw) == shares(names[:6], 2, costs)
    # a bunch that fits but would leave a group with nothing
    assert shares(["a", "b", "c"], 3, {"a": 1.0, "b": 1.0, "c": 10.0}, [("a", "b")]) == [("c",), ("a",), ("b",)]


def test_same_pose_targets_are_the_shipped_scenes_jaw_bunches():
    """The lips scene's targets at the closed jaw (the teeth as the neutral's) and its two jaw
    openings (jawOpen with and without mouthClose) share poses; jawLeft has its own; the
    Table 1 patch has no jaw."""
    meshes = Path(__file__).resolve().parents[2] / "meshes"
    assert same_pose_targets(load_scene(meshes / "ict_lips.toml")) == [
        ("neutral", "mouthFunnel", "mouthRollLower", "mouthLowerDown", "mouthUpperUp"),
        ("jawOpen", "jawOpen_mouthClose")]
    assert same_pose_targets(load_scene(meshes / "ict_mouth.toml")) == []


def test_estimated_costs_are_the_squared_largest_skin_move():
    rest = np.zeros((3, 3))
    moved = {"a": np.array([[0.0, 0.0, 0.01], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
             "b": np.array([[0.0, 0.03, 0.04], [0.01, 0.0, 0.0], [0.0, 0.0, 0.0]])}
    assert estimated_costs(rest, moved) == pytest.approx({"a": 1e-4, "b": 2.5e-3}, rel=1e-15)


def test_too_many_groups_is_an_input_error():
    with pytest.raises(InputError, match="--target-groups"):
        TargetGroups.split(COMM, ["a"], count=COMM.size + 1)


class _World:
    """A stand-in for a communicator of ``size`` ranks (what split reads before it splits)."""
    rank = 0

    def __init__(self, size):
        self.size = size


def test_groups_divide_the_ranks():
    """Unequal groups would leave a rank without counterparts: refused when asked for, and
    the default takes the largest divisor of the ranks up to the targets."""
    with pytest.raises(InputError, match="do not divide the 3 ranks"):
        TargetGroups.split(_World(3), ["a", "b"], count=2)
    assert TargetGroups.split(_World(3), ["a", "b"]).count == 1
    assert TargetGroups.split(_World(1), ["a", "b"]).count == 1


def test_an_unexpected_error_in_one_group_is_raised_in_every_group():
    """A group's bug or PETSc error (not a SolverError) reaches the others as a SolverError
    naming it, so no group waits in the next exchange; the group itself sees its own."""
    groups = TargetGroups.split(COMM, ["a", "b"])

    def fails_in_the_first_group():
        if groups.index == 0:
            raise ValueError("a bad shape")
        return 1.0

    with pytest.raises(ValueError, match="a bad shape") if groups.index == 0 else \
            pytest.raises(SolverError, match=r"\(target group 0\) ValueError: a bad shape"):
        groups.collective(fails_in_the_first_group)
    assert groups.sum(1.0) == groups.count       # the groups still exchange in step


def test_grouped_fit_equals_the_one_rank_fit(scene):
    """Under mpirun the costlier Dent is the first group's: the stacked problem is then in
    group order (Dent, Bump), not the one-rank fit's scene order."""
    quiet = lambda *args, **kwargs: None       # noqa: E731
    reference = optimize_face(setup_face(scene, log=quiet, comm=MPI.COMM_SELF), log=quiet)
    groups = TargetGroups.split(COMM, list(scene.targets), costs={"Bump": 1.0, "Dent": 2.0})
    assert groups.count == 1 or groups.gather(groups.mine)[0] == ("Dent",)
    grouped = optimize_face(setup_face(scene, log=quiet, groups=groups), log=quiet)
    assert list(grouped.targets) == ["Bump", "Dent"]
    for name, ref in reference.targets.items():
        got = grouped.targets[name]
        np.testing.assert_array_equal(got.control_nodes, ref.control_nodes)
        assert ref.mean_error_cm > 0
        assert _rel(got.errors_cm, ref.errors_cm) <= 1e-6, name
        assert _rel(got.skin_positions, ref.skin_positions) <= 1e-6, name
    assert _rel(grouped.material.mu, reference.material.mu) <= 1e-6
    assert _rel(grouped.material.lam, reference.material.lam) <= 1e-6
    stages = {row["stage"] for row in grouped.progress}
    assert {row["target"] for row in grouped.progress} == {"Bump", "Dent"} and "control_search" in stages
    # the report says how the targets were split and how long each rank waited
    summary = summary_dict(dict(surface_vertices=1, nodes=1, tets=1, optimized_tets=1, size_cm=1.0), grouped)
    if groups.is_grouped:
        assert grouped.target_groups == (("Dent",), ("Bump",))
        assert len(grouped.waited_seconds) == COMM.size and min(grouped.waited_seconds) >= 0.0
        assert summary["target_groups"]["targets"] == [["Dent"], ["Bump"]]
        assert "target groups: Dent; Bump; waiting for each other:" in table1(summary)
    else:
        assert "target_groups" not in summary


def test_balanced_targets_weigh_alike_in_groups_and_on_one_rank(scene):
    """``balance_targets``: each target's weight is relative to the broadest target of the
    whole fit, not of its group (the two groups' lone targets would each get weight 1)."""
    quiet = lambda *args, **kwargs: None       # noqa: E731
    balanced = scene.formulation.replace(balance_targets=True)
    serial = setup_face(scene, balanced, log=quiet, comm=MPI.COMM_SELF)
    weights = {name: t.weight for name, t in serial.problem.targets.items()}
    assert weights["Bump"] == 1.0 and weights["Dent"] > 1.2      # Dent moves the skin 0.6 as far
    groups = TargetGroups.split(COMM, list(scene.targets), costs={"Bump": 1.0, "Dent": 2.0})
    setup = setup_face(scene, balanced, log=quiet, groups=groups)
    reference = optimize_face(serial, log=quiet)
    grouped = optimize_face(setup, log=quiet)
    for name, t in setup.problem.targets.items():
        assert t.weight == pytest.approx(weights[name], rel=1e-12), name
    for name, ref in reference.targets.items():
        assert _rel(grouped.targets[name].errors_cm, ref.errors_cm) <= 1e-6, name
    assert _rel(grouped.material.mu, reference.material.mu) <= 1e-6


class Interrupt(KeyboardInterrupt):
    pass


def test_grouped_resume_after_a_kill_reaches_the_uninterrupted_result(scene, tmp_path_factory):
    """Every group stops at its first outer iteration's report (before that iteration's
    checkpoint), then all resume from their own checkpoints: the same result as a run that
    was never stopped, and no control search is redone."""
    folder = Path(COMM.bcast(str(tmp_path_factory.mktemp("resume")) if COMM.rank == 0 else None))
    quiet = lambda *args, **kwargs: None       # noqa: E731
    groups = TargetGroups.of_scene(COMM, scene)
    setup = setup_face(scene, log=quiet, groups=groups)
    whole = optimize_face(setup, log=quiet)

    def stop_at_first_outer(line, *args, **kwargs):
        if "outer iteration 1/" in line:
            raise Interrupt

    with pytest.raises(Interrupt):
        optimize_face(setup, log=stop_at_first_outer, checkpoint=folder / "checkpoint.npz")
    lines = []
    resumed = optimize_face(setup, log=lambda line="", *a, **k: lines.append(line),
                            checkpoint=folder / "checkpoint.npz", resume=True)
    assert any("resuming from" in line for line in lines)
    assert not any("control search" in line for line in lines)
    for name, ref in whole.targets.items():
        np.testing.assert_array_equal(resumed.targets[name].control_nodes, ref.control_nodes)
        assert _rel(resumed.targets[name].errors_cm, ref.errors_cm) <= 1e-9, name
    assert _rel(resumed.material.mu, whole.material.mu) <= 1e-9


def test_a_run_stopped_during_the_control_search_redoes_no_searched_target(scene, tmp_path):
    """A checkpoint after each target's search (one rank; under mpirun each rank alone): a run
    stopped after Bump's search resumes with Dent's and ends where an unstopped run ends."""
    folder = tmp_path / f"rank{COMM.rank}"
    quiet = lambda *args, **kwargs: None       # noqa: E731
    setup = setup_face(scene, log=quiet, comm=MPI.COMM_SELF)
    whole = optimize_face(setup, log=quiet)

    def stop_after_bump(line, *args, **kwargs):
        if line.startswith("  Bump:") and "control nodes" in line:
            raise Interrupt

    with pytest.raises(Interrupt):
        optimize_face(setup, log=stop_after_bump, checkpoint=folder / "checkpoint.npz")
    lines = []
    resumed = optimize_face(setup, log=lambda line="", *a, **k: lines.append(line),
                            checkpoint=folder / "checkpoint.npz", resume=True)
    assert any("the control search of 1 of 2 target(s) done" in line for line in lines)
    assert not any("control search Bump" in line for line in lines)
    assert any("control search Dent" in line for line in lines)
    for name, ref in whole.targets.items():
        np.testing.assert_array_equal(resumed.targets[name].control_nodes, ref.control_nodes)
        assert _rel(resumed.targets[name].errors_cm, ref.errors_cm) <= 1e-9, name


@pytest.fixture(scope="module")
def trio(tmp_path_factory):
    """The pair scene with a third, smaller bump: three targets on two groups, so that one
    group holds two and the split can be wrong."""
    folder = COMM.bcast(str(tmp_path_factory.mktemp("trio")) if COMM.rank == 0 else None)
    if COMM.rank == 0:
        v, t = shell_patch(n=6)
        bump = analytic_target(v)
        dent = v - 0.6 * (bump - v) + np.array([0.0005, 0.0, 0.0]) * ((bump - v) != 0).any(axis=1)[:, None]
        np.savez(Path(folder) / "pair.npz", vertices=v, triangles=t, bump=bump, dent=dent, small=v + 0.3 * (bump - v))
        (Path(folder) / "scene.toml").write_text(SCENE.replace('Dent = "dent"\n', 'Dent = "dent"\nSmall = "small"\n'))
    COMM.Barrier()
    return load_scene(Path(folder) / "scene.toml")


def _collect(lines: list):
    """A log that keeps its lines in ``lines``."""
    return lambda line="", *args, **kwargs: lines.append(line)


#: first splits by estimate that put each target alone in the first group
ALONE_FIRST = ({"Bump": 3.0, "Dent": 2.0, "Small": 1.0}, {"Bump": 2.0, "Dent": 3.0, "Small": 1.0},
               {"Bump": 1.0, "Dent": 2.0, "Small": 3.0})


def test_groups_rebalanced_by_solver_work_equal_the_one_rank_fit(trio):
    """Whichever target the first split puts alone, the groups move the targets by the
    first outer iteration's solver work to the same shares (a count, so the same on every
    run), the moved targets carry on from their state, and the result is the one-rank fit's;
    with ``rebalance=False`` the first split stays."""
    quiet = lambda *args, **kwargs: None       # noqa: E731
    reference = optimize_face(setup_face(trio, log=quiet, comm=MPI.COMM_SELF), log=quiet)
    finals, moves = set(), 0
    for costs in ALONE_FIRST if COMM.size > 1 else ALONE_FIRST[:1]:      # (one rank: one group, no split)
        groups = TargetGroups.split(COMM, list(trio.targets), costs=costs)
        first = tuple(groups.gather(groups.mine))
        lines = []
        grouped = optimize_face(setup_face(trio, log=quiet, groups=groups), log=_collect(lines))
        for name, ref in reference.targets.items():
            np.testing.assert_array_equal(grouped.targets[name].control_nodes, ref.control_nodes)
            assert _rel(grouped.targets[name].errors_cm, ref.errors_cm) <= 1e-6, (costs, name)
            assert _rel(grouped.targets[name].skin_positions, ref.skin_positions) <= 1e-6, (costs, name)
        assert _rel(grouped.material.mu, reference.material.mu) <= 1e-6, costs
        if groups.is_grouped:
            finals.add(grouped.target_groups)
            moved = any("target groups rebalanced before outer iteration 2" in line for line in lines)
            assert moved == (grouped.target_groups != first), (costs, first, grouped.target_groups)
            moves += moved
    if COMM.size > 1:
        assert len(finals) == 1 and moves >= 2, (finals, moves)
        fixed = TargetGroups.split(COMM, list(trio.targets), costs=ALONE_FIRST[2], rebalance=False)
        first = tuple(fixed.gather(fixed.mine))
        kept = optimize_face(setup_face(trio, log=quiet, groups=fixed), log=quiet)
        assert kept.target_groups == first != finals.pop()
        for name, ref in reference.targets.items():
            assert _rel(kept.targets[name].errors_cm, ref.errors_cm) <= 1e-6, name


def test_a_rebalanced_run_resumes_with_its_checkpoints_shares(trio, tmp_path_factory):
    """Stopped after the targets changed groups, a run resumes in the shares its checkpoints
    hold (not the first split's), with the last outer iteration's work for the next
    rebalance: the uninterrupted run's result; resuming the finished run gives it again."""
    folder = Path(COMM.bcast(str(tmp_path_factory.mktemp("rebalanced")) if COMM.rank == 0 else None))
    quiet = lambda *args, **kwargs: None       # noqa: E731
    three = trio.formulation.replace(outer_iterations=3)

    def setup():
        return setup_face(trio, three, log=quiet, groups=TargetGroups.split(COMM, list(trio.targets),
                                                                            costs=ALONE_FIRST[2]))

    whole = optimize_face(setup(), log=quiet)

    def stop_at_third_outer(line, *args, **kwargs):
        if "outer iteration 3/" in line:
            raise Interrupt

    with pytest.raises(Interrupt):
        optimize_face(setup(), log=stop_at_third_outer, checkpoint=folder / "checkpoint.npz")
    for _ in range(2):       # the stopped run, then the finished one
        lines = []
        resumed = optimize_face(setup(), log=_collect(lines), checkpoint=folder / "checkpoint.npz", resume=True)
        assert any("resuming from" in line for line in lines)
        assert resumed.target_groups == whole.target_groups
        for name, ref in whole.targets.items():
            np.testing.assert_array_equal(resumed.targets[name].control_nodes, ref.control_nodes)
            assert _rel(resumed.targets[name].errors_cm, ref.errors_cm) <= 1e-9, name
        assert _rel(resumed.material.mu, whole.material.mu) <= 1e-9
