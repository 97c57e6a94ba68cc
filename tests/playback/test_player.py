"""Playback with dynamics: weights, quasi-static reproduction, energy, sphere contact, exports."""
from __future__ import annotations

import json

import numpy as np
import pytest

import fenics_face.playback.dynamics as dynamics
from box_meshes import make_box_mesh
from fenics_face.errors import InputError
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.optimize.optimizer import Optimizer
from fenics_face.playback.dynamics import DynamicsSettings, FleshDynamics, Sphere, StepPotential
from fenics_face.playback.player import load_weights_csv, play, weight_matrix
from fenics_face.solvers.quasi_static import QuasiStaticSolver
from slab_scene import EXTENT, POISSON, YOUNGS_PA, make_problem, make_slab_scene
from small_fit import small_fit

FPS = 24.0
TOP = EXTENT[1][2]
CX, CY = 0.03, 0.03


@pytest.fixture(scope="module")
def setup():
    scene = make_slab_scene()
    problem, candidates = make_problem(scene, formulation=small_fit(force_threshold_n=0.01, outer_iterations=1))
    opt = Optimizer(problem, candidates, log=lambda s: None).run()
    model = FleshModel(scene.points, scene.tets, opt.material)
    sampler = build_sampling_operator(model, scene.skin)
    return scene, opt, model, sampler


def _play(setup, weights, **kw):
    scene, opt, model, sampler = setup
    return play(model, sampler, scene.triangles, opt, weights, fixed_nodes=scene.fixed, fps=FPS, **kw)


def test_zero_weight_gives_the_rest_shape(setup):
    for mode in ("quasi_static", "dynamic"):
        res = _play(setup, {"T": [0.0, 0.0, 0.0]}, mode=mode)
        # no load, no gravity: rest is the exact solution, Newton stops at iteration 0
        assert np.abs(res.displacements).max() < 1e-12, mode


def test_full_weight_reproduces_the_optimized_shape(setup):
    scene, opt, model, sampler = setup
    res = _play(setup, {"T": [1.0]}, mode="quasi_static")
    u_opt = opt.targets["T"].u
    # both are Newton solutions of the same equilibrium at rtol 1e-10 on ~1 mm motion;
    # 1e-9 m (1e-6 of the motion) allows the round-off of two different iterate paths
    assert np.abs(u_opt).max() > 3e-4
    assert np.abs(res.displacements[0] - u_opt).max() < 1e-9
    assert np.abs(res.skin_positions[0] - opt.targets["T"].skin_positions).max() < 1e-9


def _released_box(scheme, alpha=0.0, beta=0.0):
    points, tets = make_box_mesh()
    fixed = np.flatnonzero(points[:, 2] < 1e-9)
    model = FleshModel(points, tets, Material.uniform(len(tets), YOUNGS_PA, POISSON))
    top = np.flatnonzero(points[:, 2] > 0.01 - 1e-9)
    f = np.zeros((len(points), 3))
    f[top, 0] = 0.02                       # a sideways shear of the block, then released
    u0 = QuasiStaticSolver(model, fixed).solve(model.to_dofs(f)).u
    dyn = FleshDynamics(model, DynamicsSettings(scheme=scheme, rayleigh_alpha_per_s=alpha,
                                                 rayleigh_beta_s=beta))
    dyn.u = u0
    energies = [dyn.total_energy()]
    for _ in range(200):
        dyn.step(2e-3, np.zeros(model.num_dofs), fixed)
        energies.append(dyn.total_energy())
    return np.array(energies), np.abs(u0).max()


def test_undamped_midpoint_keeps_the_energy():
    E, amplitude = _released_box("midpoint")
    assert amplitude > 1e-3                 # a real (mm-scale, nonlinear) deformation
    # symplectic midpoint: exact for the linearized system; the nonlinear remainder at
    # ~1e-1 strain stays at the 1e-3 level, 2 % leaves margin over 200 steps (~10 periods)
    assert np.all(np.abs(E / E[0] - 1.0) < 0.02)


def test_backward_euler_energy_never_increases_and_damping_decays():
    E, _ = _released_box("backward_euler")
    assert np.all(np.diff(E) <= 1e-10 * E[0])      # monotone up to round-off
    assert E[-1] < 0.5 * E[0]
    # Rayleigh damping on the (otherwise energy-keeping) midpoint scheme. beta K is needed:
    # midpoint barely damps modes with w h >> 1 through alpha M alone (alpha only: 3.6 %
    # left). With beta = 2e-4 s the box's first mode (w ~ 700 rad/s) decays at
    # alpha + beta w^2 ~ 130 /s, i.e. e^-50 over 0.4 s; 1e-6 is a loose bar (measured 5e-15).
    Ed, _ = _released_box("midpoint", alpha=30.0, beta=2e-4)
    assert Ed[-1] < 1e-6 * Ed[0]
    assert np.all(np.diff(Ed) <= 1e-10 * Ed[0])


def _pressing_sphere(cx=CX, cy=CY):
    r = 0.01
    z_up, z_down = TOP + r + 0.004, TOP + r - 0.004      # 4 mm nominal indentation
    return Sphere(r, [(1, (cx, cy, z_up)), (4, (cx, cy, z_down)), (6, (cx, cy, z_down)), (9, (cx, cy, z_up))])


@pytest.mark.parametrize("where,smile", [((CX, CY), 0.0), ((0.012, 0.048), 1.0)])
def test_sphere_penetration_stays_below_half_a_millimetre(setup, where, smile):
    # Pressing on the centre with the target off, and off the control nodes with it on
    # (onto the control nodes: test_sphere_on_control_nodes_releases_them).
    before = dynamics.CONTACT_BUILDS
    res = _play(setup, {"T": [(1, 0.0), (3, smile)]}, mode="dynamic", sphere=_pressing_sphere(*where),
                num_frames=9)
    assert dynamics.CONTACT_BUILDS == before + 1 and res.contact_built
    skin_motion = np.linalg.norm(res.skin_positions - res.rest_skin, axis=2).max()
    assert skin_motion > 2.5e-3                         # the sphere really pushed the skin in
    assert res.max_penetration_mm < 0.5                 # the bar, at the defaults
    assert res.max_substep_penetration_mm < 0.5
    assert np.all(np.isfinite(res.displacements))


def test_no_contact_force_when_the_sphere_is_away(setup):
    scene, opt, model, sampler = setup
    far = Sphere(0.01, [(1, (CX, CY, TOP + 0.02))])
    with_s = FleshDynamics(model, sampler=sampler, skin_triangles=scene.triangles, sphere=far)
    without = FleshDynamics(model)
    u = opt.targets["T"].u
    constrained = np.unique(np.concatenate([scene.fixed, opt.targets["T"].control_nodes]))
    g1 = StepPotential(with_s, with_s.constraints(constrained), [], np.zeros(model.num_dofs)).gradient(u).g
    g0 = StepPotential(without, without.constraints(constrained), [], np.zeros(model.num_dofs)).gradient(u).g
    assert np.abs(g1).max() > 0.0
    assert np.array_equal(g1, g0)                         # <.>_+ is exactly zero: identical
    assert with_s.contact.energy(u) == 0.0
    near = Sphere(0.01, [(1, (CX, CY, TOP + 0.0095))])    # 0.5 mm into the skin: must push
    assert FleshDynamics(model, sampler=sampler, skin_triangles=scene.triangles,
                         sphere=near).contact.gradient(u).any()


def test_fast_sphere_stays_finite(setup):
    r, z = 0.01, TOP + 0.01 - 0.003
    # from 2 mm above the skin to 3 mm into it while crossing 2 cm sideways, in one frame
    # (at y = 5.2 cm, clear of the control nodes)
    fast = Sphere(r, [(1, (0.02, 0.052, z + 0.005)), (2, (0.04, 0.052, z))])
    res = _play(setup, {"T": [1.0, 1.0, 1.0]}, mode="dynamic", sphere=fast)
    assert np.all(np.isfinite(res.displacements))
    assert res.frames[1]["substeps"] > 1                  # the frame was subdivided automatically
    assert res.max_penetration_mm < 0.5
    assert np.abs(res.displacements).max() < 0.015        # no explosion: less than the slab thickness


def test_no_contact_is_built_without_a_sphere(setup):
    before = dynamics.CONTACT_BUILDS
    res = _play(setup, {"T": [0.0, 0.5]}, mode="dynamic")
    assert dynamics.CONTACT_BUILDS == before and not res.contact_built
    assert res.penalty_stiffness_n_m3 is None


@pytest.mark.parametrize("track,problem", [([0.0, 1.2], "outside"), ([0.0, -0.1], "outside"),
                                           ([0.0, float("nan")], "NaN"), ([(1, 0.0), (3, 2.0)], "outside")])
def test_bad_weights_are_rejected_with_the_track_name(track, problem):
    with pytest.raises(InputError, match=problem) as exc:
        weight_matrix({"Smile": track}, ["Smile", "Frown"])
    assert "Smile" in str(exc.value)


def test_wrong_track_length_and_unknown_target():
    with pytest.raises(InputError, match="Frown.*wrong length"):
        weight_matrix({"Smile": [0, 1, 1], "Frown": [0, 1]}, ["Smile", "Frown"], num_frames=3)
    with pytest.raises(InputError, match="unknown target"):
        weight_matrix({"Smirk": [0, 1]}, ["Smile", "Frown"])


def test_weights_csv(tmp_path):
    good = tmp_path / "w.csv"
    good.write_text("frame,Smile,Frown\n1,0,0\n5,1,0.5\n")
    n, W = weight_matrix(load_weights_csv(good), ["Smile", "Frown"], 5)
    assert np.allclose(W[:, 0], [0, 0.25, 0.5, 0.75, 1]) and np.allclose(W[-1], [1, 0.5])
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,Smile\n1,0\n2,1.5\n")
    with pytest.raises(InputError, match="bad.csv.*Smile.*outside"):
        load_weights_csv(bad)
    nan = tmp_path / "nan.csv"
    nan.write_text("frame,Smile\n1,nan\n")
    with pytest.raises(InputError, match="nan.csv.*NaN"):
        load_weights_csv(nan)
    short = tmp_path / "short.csv"
    short.write_text("frame,Smile,Frown\n1,0\n")
    with pytest.raises(InputError, match="short.csv.*columns"):
        load_weights_csv(short)


def test_exports(setup, tmp_path):
    scene, opt, model, sampler = setup
    res = _play(setup, {"T": [0.0, 0.5, 1.0]}, mode="quasi_static", out_dir=tmp_path,
                sphere=Sphere(0.01, [(1, (CX, CY, TOP + 0.012)), (3, (CX, CY, TOP + 0.009))]))
    summary = json.loads((tmp_path / "playback.json").read_text())
    assert {"frames", "max_penetration_mm", "wall_seconds"} <= set(summary)
    assert len(summary["frames"]) == 3
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == [f"frame_000{i}.obj" for i in (1, 2, 3)]
    for name in ("playback.xdmf", "playback.h5", "playback.usda", "playback_strip.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    from pxr import Usd, UsdGeom
    stage = Usd.Stage.Open(str(tmp_path / "playback.usda"))
    pts = UsdGeom.Mesh(stage.GetPrimAtPath("/Face/Skin")).GetPointsAttr()
    assert pts.GetTimeSamples() == [1.0, 2.0, 3.0] and stage.GetTimeCodesPerSecond() == FPS
    assert np.allclose(np.array(pts.Get(3)), 100 * res.skin_positions[2], atol=1e-4)   # cm, float32
    assert not list(tmp_path.glob(".*"))                 # no temporary files left behind


def test_sphere_on_control_nodes_releases_them(setup):
    # Pressing 4 mm right onto control nodes with the target on. Kinematic control nodes
    # cannot yield, so the skin in their tets is pierced (measured 3.7 mm here); released
    # under the sphere (held by their reaction force) they yield, and once the sphere has
    # gone they blend back onto their path: the face ends exactly as without the sphere.
    scene, opt, model, sampler = setup
    node = opt.targets["T"].control_nodes[np.argmin(np.linalg.norm(
        scene.points[opt.targets["T"].control_nodes, :2] - [0.012, 0.018], axis=1))]
    cx, cy = scene.points[node, :2]
    weights = {"T": [(1, 0.0), (3, 1.0)]}
    pinned = _play(setup, weights, mode="dynamic", sphere=_pressing_sphere(cx, cy), num_frames=9,
                   release_control_in_contact=False)
    assert pinned.max_penetration_mm > 1.0                            # the defect the release fixes
    res = _play(setup, weights, mode="dynamic", sphere=_pressing_sphere(cx, cy), num_frames=15)
    assert res.max_penetration_mm < 0.5 and res.max_substep_penetration_mm < 0.5
    assert max(f["released_control_nodes"] for f in res.frames) > 0
    assert res.frames[-1]["released_control_nodes"] == 0
    free = _play(setup, weights, mode="dynamic", num_frames=15)
    assert np.linalg.norm(res.skin_positions[4] - free.skin_positions[4], axis=1).max() > 2.5e-3   # dented
    # back on the path: 1e-7 m, far below the mm-scale motion (measured 3e-11 m)
    assert np.abs(res.displacements[-1] - free.displacements[-1]).max() < 1e-7


def test_inexact_newton_steps_as_plain_newton_does(setup):
    """One backward-Euler step into a sphere pressing 2 mm into the slab, from rest: the
    inexact Newton (CG preconditioned by the kept factorization) reaches plain Newton's
    step solution with fewer factorizations. Both stop at |g| <= rtol * scale; since the
    step tangent T >= M / h^2 (the flesh tangent near rest is positive semidefinite, the
    contact Hessian nearly so), the two differ by at most 2 rtol scale h^2 / lambda_min(M)
    each (x2 for the nonlinearity)."""
    import scipy.sparse.linalg

    scene, opt, model, sampler = setup
    sphere = Sphere(0.01, [(1, (CX, CY, TOP + 0.01 - 0.002))])
    h = 1.0 / (4 * FPS)
    runs = {}
    for inexact in (True, False):
        dyn = FleshDynamics(model, sampler=sampler, skin_triangles=scene.triangles, sphere=sphere, fps=FPS)
        dyn.inexact_directions = inexact
        info = dyn.step(h, np.zeros(model.num_dofs), np.unique(scene.fixed))
        runs[inexact] = (dyn.u.copy(), dyn.factorizations, dyn.cg_iterations, info.iterations, dyn)
    (u_in, f_in, cg_in, _, dyn), (u_pl, f_pl, cg_pl, it_pl, _) = runs[True], runs[False]
    assert it_pl >= 3 and f_pl == it_pl and cg_pl == 0
    assert cg_in > 0 and f_in < f_pl
    assert np.abs(u_pl).max() > 1e-3                        # the sphere pushed the skin in
    model.set_displacement(u_pl)
    scale = np.linalg.norm(model.internal_force())
    lam_min_M = scipy.sparse.linalg.eigsh(dyn.M.tocsc(), k=1, sigma=0.0, return_eigenvectors=False)[0]
    bound = 2.0 * 2.0 * dyn.s.newton_rtol * scale * h * h / lam_min_M
    assert np.linalg.norm(u_in - u_pl) <= bound
    assert bound < 1e-4 * np.abs(u_pl).max()                # not vacuous: ~0.1 um on ~2 mm


def test_a_base_target_plays_where_the_weights_are_zero(setup):
    scene, opt, model, sampler = setup
    res = _play(setup, {}, mode="quasi_static", num_frames=2, base="T")
    # every frame is the base at weight 1: the fitted state, to the Newton tolerance above
    assert np.abs(res.displacements - opt.targets["T"].u).max() < 1e-9
    with pytest.raises(InputError, match="base takes no track"):
        _play(setup, {"T": [0.5]}, mode="quasi_static", base="T")
    with pytest.raises(InputError, match="names no target"):
        _play(setup, {"T": [0.5]}, mode="quasi_static", base="Nope")


def test_weights_relative_to_a_base():
    from fenics_face.playback.player import relative_to_base

    W = np.array([[0.0, 0.0, 0.0], [0.0, 0.25, 0.5], [0.0, 1.0, 0.0], [0.0, 1.0, 0.75]])
    got = relative_to_base(W, ["neutral", "a", "b"], "neutral")
    # neutral + sum w_i (target_i - neutral): the base's weight is 1 - the others' sum
    np.testing.assert_array_equal(got[:, 0], [1.0, 0.25, 0.0, -0.75])
    np.testing.assert_array_equal(got[:, 1:], W[:, 1:])
    assert W[0, 0] == 0.0                     # a copy
