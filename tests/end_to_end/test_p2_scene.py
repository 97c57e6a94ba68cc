"""P2 displacement end to end (``[flesh] degree = 2``): the skin's P2 sampling operator,
Taylor tests of the P2 force and material maps, a small P2 optimization through the scene
path with its result and playback, the degree check of results, and the locking that P2
removes at nu = 0.49 on the scene path.

The Taylor tests mirror tests/optimize/test_forward_maps.py (same box, skin grid, forces, eps range
and margins) with a degree-2 FleshModel; see that module's docstring for why the eps range and
the solver floor are what they are.
"""
from __future__ import annotations

import numpy as np
import pytest

from box_face_problem import (
    NORMAL_WEIGHT_M,
    TOP_Z,
    held_floor,
    load_targets,
    pushed_start,
    smooth_log_material,
    solver_floor,
)
from box_meshes import grid_surface, make_box_mesh
from fenics_face.errors import InputError
from fenics_face.fem import compat
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.optimize.checkpoint import fingerprint
from fenics_face.optimize.formulation import PAPER, SOUND
from fenics_face.optimize.forward_maps import FaceProblem
from fenics_face.optimize.observations import SkinObservation
from fenics_face.solvers.quasi_static import QuasiStaticSolver
from shell_scenes import make_scene, user_error
from taylor import assert_adjoint, assert_taylor_order_two


def _degree_edit(degree: int, poisson: float | None = None):
    # 9 mm tets (281 nodes): at the CLI scene's 10 mm the P2 fit inverts tets (min J -2.3) and
    # playback from rest cannot reach that state; p2_run checks that the fit does not
    edits = [("mesh_size_m = 0.01\n", f"mesh_size_m = 0.009\ndegree = {degree}\n")]
    if poisson is not None:
        edits.append(("[objective]", f"[material]\npoisson_ratio = {poisson}\n[objective]"))
    return edits


# =============================================================================== skin sampling


def test_p2_sampling_is_exact_for_quadratic_fields():
    """B u at embedded points equals a quadratic field whose P2 interpolant is u (a wrong
    edge order or a P1 weight would miss by O(h^2 |f''|)); the basis sums to one."""
    points, tets = make_box_mesh()
    model = FleshModel(points, tets, Material.uniform(len(tets), 6e4, 0.4), degree=2)
    skin = np.random.default_rng(0).uniform([0.0, 0.0, 0.0], [0.02, 0.02, 0.01], size=(60, 3))
    sampler = build_sampling_operator(model, skin)
    assert sampler.matrix.shape == (3 * len(skin), model.num_dofs)

    def field(x):
        return np.stack([x[:, 0] ** 2 + x[:, 1] * x[:, 2], x[:, 1] ** 2 - 3 * x[:, 0] * x[:, 2],
                         x[:, 2] ** 2 + x[:, 0]], axis=1)

    u = field(compat.block_coordinates(model.V)).reshape(-1)
    error = np.abs(sampler.positions(u) - skin - field(skin)).max()
    assert error < 1e-15 * 1e3 * np.abs(field(skin)).max()
    # the vertex values alone (a P1 sampling) are off by much more than round-off
    p1 = build_sampling_operator(FleshModel(points, tets, model.material), skin)
    assert np.abs(p1.positions(field(points).reshape(-1)) - skin - field(skin)).max() > 1e6 * error
    # the ten basis values of each vertex's tet (B's x rows) sum to one, to the round-off of
    # adding ten values of magnitude <= 1 (P2 basis functions lie in [-1/8, 1])
    np.testing.assert_allclose(np.asarray(sampler.matrix[0::3].sum(axis=1)).ravel(), 1.0, rtol=0,
                               atol=10 * np.finfo(float).eps)
    assert np.all(np.diff(sampler.matrix[0::3].indptr) == 10)


# =============================================================================== Taylor tests


@pytest.fixture
def p2_problem(box_mesh):
    """The box of tests/optimize/test_forward_maps.py with a P2 model; skin 0.1 mm below the top."""
    points, tets = (np.array(a) for a in box_mesh)
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4), degree=2)
    bottom = np.flatnonzero(points[:, 2] < 1e-9)
    solver = QuasiStaticSolver(model, bottom)
    skin, tris = grid_surface(5, 5, TOP_Z - 1e-4)
    obs = SkinObservation(build_sampling_operator(model, skin), tris, NORMAL_WEIGHT_M)
    bump = 1e-3 * np.sin(np.pi * skin[:, 0] / 0.02) * np.sin(np.pi * skin[:, 1] / 0.02)
    targets = {"raise": skin + np.column_stack([0 * bump, 0 * bump, bump]),
               "shear": skin + np.array([5e-4, -2e-4, -3e-4])}
    centroids = points[tets].mean(axis=1)
    problem = FaceProblem(model, solver, obs, targets, optimized_tets=centroids[:, 2] > 0.003, formulation=PAPER)
    top = np.flatnonzero(points[:, 2] > TOP_Z - 1e-9)
    top = top[np.lexsort(points[top, :2].T)]
    # the clamp holds the bottom vertices and the edge nodes between them
    held_edges = len(solver.constraints.blocks) - len(bottom)
    assert len(solver.constrained_dofs) > 3 * len(bottom) and held_edges > len(bottom)
    return problem, top


def test_p2_force_map_taylor_order_two(p2_problem):
    problem, top = p2_problem
    target = problem.targets["raise"]
    nodes = top[[2, 6, 12, 18, 22]]
    residual, jacobian, forces_of = problem.force_map(target, nodes)
    rng = np.random.default_rng(10)
    z0 = 0.12 * (np.tile([0.0, 0.0, 1.0], len(nodes)) + 0.3 * rng.standard_normal(3 * len(nodes)))
    r0 = residual(z0)
    J = jacobian(z0)
    assert J.shape == (problem.obs.size, 3 * len(nodes))
    assert np.abs(J[3 * problem.obs.num_vertices:]).max() > 0          # normals block used
    # the forces act on the control vertices' dofs only (no edge node is loaded)
    f = target.forces
    assert np.count_nonzero(f) == 3 * len(nodes)
    np.testing.assert_array_equal(f[problem.model.node_dofs(nodes)], problem.force_scale * z0)
    edge_blocks = np.flatnonzero(problem.model.block_to_node < 0)
    assert len(edge_blocks) and np.abs(target.u[edge_blocks * 3]).max() > 0   # edge nodes do move

    floor = solver_floor(problem, target.result, target.forces)
    v = np.abs(z0).mean() * rng.standard_normal(z0.size)
    assert_taylor_order_two(residual, z0, r0, v, J @ v, floor)


def test_p2_displacement_map_taylor_order_two(p2_problem):
    """Displacement control on P2: the control vertices are held, their edge nodes free."""
    problem, top = p2_problem
    target = problem.targets["raise"]
    nodes = top[[2, 6, 12, 18, 22]]
    dofs = problem.control_dofs(nodes)
    rng = np.random.default_rng(11)
    f, _, z0 = pushed_start(problem, nodes, rng)
    target.control_nodes, target.held = nodes, True
    residual, jacobian, _ = problem.displacement_map(target, nodes, 0.3)
    r0 = residual(z0)
    J = jacobian(z0)
    assert J.shape == (problem.obs.size + len(dofs), len(dofs))
    # held where the forces put them: the reactions are those forces
    np.testing.assert_allclose(target.forces, f, rtol=0, atol=1e-8 * np.abs(f).max())
    v = np.abs(z0).mean() * rng.standard_normal(z0.size)
    assert_taylor_order_two(residual, z0, r0, v, J @ v, held_floor(problem, nodes, target.result))


def test_p2_material_map_taylor_order_two_and_adjoint(p2_problem):
    problem, top = p2_problem
    load_targets(problem, top)
    targets = list(problem.targets.values())
    residual, jacobian = problem.material_map()
    p0 = smooth_log_material(problem)
    k = len(problem.optimized_tets)
    r0 = residual(p0)
    J = jacobian(p0)
    m = problem.obs.size * len(targets)
    assert J.shape == (m, 2 * k)
    # dR/dp is per tet (DG0) over the P2 dofs
    dmu, dlam = problem.model.material_sensitivities()
    assert dmu.shape == dlam.shape == (problem.model.num_dofs, problem.model.num_tets)

    q, Jq = assert_adjoint(J, seed=21)

    floor = max(solver_floor(problem, t.result, t.forces) for t in targets)
    assert_taylor_order_two(residual, p0, r0, q, Jq, floor)


def test_checkpoint_fingerprint_names_the_degree(box_mesh):
    points, tets = (np.array(a) for a in box_mesh)
    material = Material.uniform(len(tets), 6e4, 0.4)
    targets = {"T": np.zeros((3, 3))}
    p1 = fingerprint(FleshModel(points, tets, material), targets, SOUND)
    p2 = fingerprint(FleshModel(points, tets, material, degree=2), targets, SOUND)
    assert p1 != p2
    assert p1 == fingerprint(FleshModel(points, tets, material), targets, SOUND)
    assert p1 != fingerprint(FleshModel(points, tets, material), targets, PAPER)
    assert p1 != fingerprint(FleshModel(points, tets, material), targets, SOUND.replace(gamma_f=2e-3))


# =============================================================================== the scene path


@pytest.fixture(scope="module")
def p2_run(tmp_path_factory):
    """A degree-2 shell scene optimized through the pipeline (setup_face ... write_outputs)."""
    from fenics_face.pipeline import optimize_face, setup_face, write_outputs
    from fenics_face.scene.scene_file import load_scene

    base = tmp_path_factory.mktemp("p2run")
    scene = load_scene(make_scene(base / "scene", edits=_degree_edit(2)))
    setup = setup_face(scene, log=lambda *a: None)
    out = base / "result"
    result = optimize_face(setup, log=lambda *a: None, checkpoint=out / "checkpoint.npz")
    write_outputs(out, setup, result)
    # playback reproduces the optimized state only where that equilibrium is not crushed
    from fenics_face.fem.tet_geometry import volume_ratios

    u = setup.model.to_nodal(result.targets["Bump"].u)[:len(setup.model.points)]
    assert volume_ratios(setup.model.points, setup.model.tets, u).min() > 0.2
    return scene, setup, result, out


def test_p2_checkpoint_resumes_the_finished_run(p2_run):
    """The checkpoint holds the P2 equilibrium (all P2 dofs); resuming the finished run
    runs no LM step and gives the same state."""
    from fenics_face.pipeline import optimize_face

    scene, setup, result, out = p2_run
    lines = []
    again = optimize_face(setup, log=lines.append, checkpoint=out / "checkpoint.npz", resume=True)
    assert any("resuming" in line for line in lines)
    assert not any(line.startswith(("  forces", "  materials")) for line in lines)
    np.testing.assert_array_equal(again.targets["Bump"].u, result.targets["Bump"].u)
    np.testing.assert_array_equal(again.material.mu, result.material.mu)


def test_p2_scene_optimization_lowers_the_cost_and_records_the_degree(p2_run):
    from fenics_face.io.result_files import load_result

    scene, setup, result, out = p2_run
    assert scene.degree == 2 and setup.model.degree == 2
    fixed = np.flatnonzero(setup.scene_mesh.node_classes["fixed"])
    # the skull layer's Dirichlet set holds the edge nodes between fixed vertices as well
    is_fixed = np.zeros(setup.model.num_nodes, dtype=bool)
    is_fixed[fixed] = True
    edges = np.unique(np.sort(setup.model.tets[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2),
                              axis=1), axis=0)
    between = edges[is_fixed[edges].all(axis=1)]
    assert len(between) > 0
    midpoints = 0.5 * setup.model.points[between].sum(axis=1)
    xb = compat.block_coordinates(setup.model.V)
    edge_blocks = np.flatnonzero(setup.model.block_to_node < 0)
    held = edge_blocks[~setup.solver.free_mask[3 * edge_blocks]]
    # the held edge nodes are exactly those at the midpoints of the edges between fixed vertices
    from scipy.spatial import cKDTree

    distance, index = cKDTree(xb[held]).query(midpoints)
    assert distance.max() < 1e-12 and len(np.unique(index)) == len(held) == len(between)
    o = result.targets["Bump"]
    assert len(o.u) == setup.model.num_dofs
    assert np.all(o.u[setup.solver.constrained_dofs] == 0.0)
    # the cost goes down: the last accepted objective is below the first, the skin closer
    rows = result.progress
    first = next(r for r in rows if r["stage"].startswith("forces"))
    initial = next(r for r in rows if r["stage"] == "initial")
    assert rows[-1]["objective"] < first["objective"]
    assert o.mean_error_cm < 0.5 * initial["mean_error_cm"], (o.mean_error_cm, initial["mean_error_cm"])
    data = load_result(out / "result.npz", setup.model.points, setup.model.tets, degree=2)
    assert int(data["degree"]) == 2
    assert "displacement_P2_Bump_m" in (out / "result.xdmf").read_text()
    with pytest.raises(InputError, match="optimized with P2"):
        load_result(out / "result.npz", degree=1)


def test_p2_playback_reproduces_the_optimized_shape(p2_run):
    """Quasi-static playback at weight 1 prescribes the control vertices only (edge nodes
    next to them are free), so it lands on the optimized equilibrium; so does the static
    first frame of dynamic playback."""
    from fenics_face.playback.player import play

    scene, setup, result, _ = p2_run
    fixed = np.flatnonzero(setup.scene_mesh.node_classes["fixed"])
    sampler = setup.observation.sampler
    res = play(setup.model, sampler, scene.skin_triangles, result, {"Bump": [1.0]},
               fixed_nodes=fixed, mode="quasi_static")
    o = result.targets["Bump"]
    # measured 8e-14 relative; holding the edges next to control nodes too (at the mean of
    # their ends) would be 37 % off
    assert np.abs(o.u).max() > 1e-4
    assert np.abs(res.displacements[0] - o.u).max() < 1e-9 * np.abs(o.u).max()
    assert np.abs(res.skin_positions[0] - o.skin_positions).max() < 1e-9 * np.abs(o.u).max()
    # dynamic: frame 1 is a static step from rest to weight 1 (it takes ~33 Newton steps, with
    # the edge nodes lifted along with the driven vertices), frame 2 a dynamic step
    dyn = play(setup.model, sampler, scene.skin_triangles, result, {"Bump": [1.0, 0.5]},
               fixed_nodes=fixed, mode="dynamic")
    assert np.abs(dyn.displacements[0] - o.u).max() < 1e-9 * np.abs(o.u).max()
    assert np.all(np.isfinite(dyn.displacements[1]))
    assert np.abs(dyn.displacements[1]).max() < 0.9 * np.abs(o.u).max()


def test_playing_a_p2_result_on_a_p1_scene_is_refused(p2_run, tmp_path, capsys):
    from fenics_face.playback.play_scene import prepare_playback
    from fenics_face.scene.scene_file import load_scene

    _, _, _, out = p2_run
    p1_scene = load_scene(make_scene(tmp_path / "p1"))
    with pytest.raises(InputError) as ei:
        prepare_playback(p1_scene, out)
    text = str(ei.value)
    assert "P2" in text and "[flesh] degree" in text and "result.npz" in text
    # on the command line: one line on stderr, exit status 2, the output folder untouched
    user_error(capsys, ["play", p1_scene.source, "--result", out, "--out", tmp_path / "play"],
               tmp_path / "play", "optimized with P2", "[flesh] degree = 2")


def test_p2_scene_locks_less_than_p1_at_nu_049(tmp_path):
    """The same inward load near the pole of the shell scene (1 cm of flesh, 1.2 cm tets),
    solved through setup_face. Raising nu from 0.3 to 0.49 at fixed E lowers mu by 13 %,
    so the true response grows; P1 instead gets stiffer (locking), P2 follows.
    Measured: mean skin displacement ratio nu 0.49 / 0.3 of 0.83 (P1) and 1.21 (P2);
    at nu = 0.49 P1 moves the skin 41 % less than P2."""
    from fenics_face.pipeline import setup_face
    from fenics_face.scene.scene_file import load_scene

    moved = {}
    for nu in (0.3, 0.49):
        for degree in (1, 2):
            scene = load_scene(make_scene(tmp_path / f"s{degree}_{nu}", edits=_degree_edit(degree, nu)))
            setup = setup_face(scene, log=lambda *a: None)
            assert setup.model.degree == degree
            points = setup.model.points
            r = np.linalg.norm(points, axis=1)
            candidates = np.flatnonzero(setup.control_candidates)
            outer = candidates[r[candidates] > 0.08 - 1e-3]
            loaded = outer[np.linalg.norm(points[outer] - [0.0, 0.0, 0.08], axis=1) < 0.025]
            f = np.zeros(setup.model.num_dofs)
            f[setup.model.node_dofs(loaded)] = (-0.5 / len(loaded) * points[loaded] / r[loaded, None]).reshape(-1)
            u = setup.solver.solve(f).u
            x = setup.observation.sampler.positions(u) - scene.skin_vertices
            moved[nu, degree] = float(np.linalg.norm(x, axis=1).mean())
    assert moved[0.49, 1] < moved[0.3, 1]                  # P1 stiffens as nu -> 0.5
    assert moved[0.49, 2] > 1.1 * moved[0.3, 2]            # P2 softens like the lower mu
    assert moved[0.49, 1] < 0.7 * moved[0.49, 2]
