"""Control loads (fenics_face.optimize.control_loads): point forces and kernel body forces.

A kernel load of 1 N integrates to 1 N (the columns of its operator sum to 1 per
component, away from the clamp), is zero beyond its radius, converges as the mesh is
refined where a point force's response does not, and the same total force that crushes
the tets next to a point force leaves every tet plausible when spread over a kernel. The
force map with kernel loads passes the order-2 Taylor test.
"""
from __future__ import annotations

import numpy as np
import pytest

from box_face_problem import solver_floor
from box_meshes import make_box_mesh
from fenics_face.errors import InputError
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.tet_geometry import volume_ratios
from fenics_face.optimize.control_loads import ControlLoads
from fenics_face.solvers.quasi_static import QuasiStaticSolver
from taylor import assert_taylor_order_two

EXTENT = ((0.0, 0.0, 0.0), (0.04, 0.04, 0.015))     # m: a slab of flesh, clamped at z = 0


def slab(cells, degree=1):
    points, tets = make_box_mesh(EXTENT, cells)
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4), degree=degree)
    clamped = np.flatnonzero(points[:, 2] < 1e-9)
    return model, QuasiStaticSolver(model, clamped)


def centre_top(model):
    """The node at the centre of the top face (the control site)."""
    target = np.array([0.02, 0.02, 0.015])
    return int(np.argmin(np.linalg.norm(model.points - target, axis=1)))


@pytest.mark.parametrize("degree", [1, 2])
def test_a_kernel_load_integrates_to_its_force_and_stays_in_its_radius(degree):
    model, solver = slab((8, 8, 3), degree)
    site = centre_top(model)
    loads = ControlLoads(model, solver.constrained_dofs, 0.008)
    P = loads.operator([site]).toarray()
    np.testing.assert_allclose(P.reshape(-1, 3, 3).sum(axis=0), np.eye(3), rtol=1e-12, atol=1e-14)
    # nonzero only on nodes within the radius plus the consistent mass's one-element reach
    nodal = np.abs(P).reshape(-1, 3, 3).sum(axis=(1, 2))[model.node_to_block]
    dist = np.linalg.norm(model.points - model.points[site], axis=1)
    h = 0.04 / 8 * np.sqrt(3)
    assert np.all(nodal[dist > 0.008 + h] == 0.0) and np.count_nonzero(nodal) > 20
    # a point load is the unit columns of the site's dofs
    point = ControlLoads(model, solver.constrained_dofs, 0.0).operator([site]).toarray()
    np.testing.assert_array_equal(point[model.node_dofs([site])], np.eye(3))
    assert np.count_nonzero(point) == 3


@pytest.mark.parametrize("degree", [1, 2])
def test_a_kernel_as_wide_as_the_tets_still_integrates_to_its_force(degree):
    """On tets larger than the radius (P2's vertex functions integrate to -V/20: a
    kernel interpolated in P2 there could integrate to nothing), 1 N is still 1 N."""
    model, _ = slab((2, 2, 1), degree)       # 2 cm tets, a 1 cm kernel
    site = centre_top(model)
    nothing_held = np.zeros(0, dtype=np.int64)   # (the clamp would take the share of its rows)
    P = ControlLoads(model, nothing_held, 0.01).operator([site]).toarray()
    np.testing.assert_allclose(P.reshape(-1, 3, 3).sum(axis=0), np.eye(3), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("radius", [-1e-3, float("nan"), float("inf")])
def test_bad_radius_is_refused(radius):
    model, solver = slab((2, 2, 1))
    with pytest.raises(InputError, match="control_radius_m"):
        ControlLoads(model, solver.constrained_dofs, radius)


def test_the_load_that_crushes_next_to_a_point_force_does_not_as_a_kernel():
    """10 N pressing into the top centre: as a point force it crushes the tets at the node
    (J < 0.3, the mesh-dependent singularity of a 3-D point load); over a 1 cm kernel the
    same total keeps every tet above J = 0.6."""
    model, solver = slab((8, 8, 3))
    site = centre_top(model)
    force = np.array([[0.0, 0.0, -10.0]])
    smallest = {}
    for radius in (0.0, 0.01):
        f = ControlLoads(model, solver.constrained_dofs, radius).loads([site], force)
        u = solver.solve(f).u
        smallest[radius] = float(volume_ratios(model.points, model.tets, model.to_nodal(u)).min())
    assert smallest[0.0] < 0.3 < 0.6 < smallest[0.01], smallest


def test_kernel_response_converges_under_refinement_where_a_point_force_does_not():
    """Peak displacement under 0.3 N on meshes of h = 5 mm and h/2. A point force's grows
    like 1/h (its continuum displacement is infinite at the node): it nearly doubles. The
    kernel's converges to that of the continuum body force; P1 tets approach it from below
    (too stiff, error O(h)), so it rises, by far less."""
    peaks = {0.0: [], 0.01: []}
    for cells in ((8, 8, 3), (16, 16, 6)):
        model, solver = slab(cells)
        site = centre_top(model)
        for radius in peaks:
            f = ControlLoads(model, solver.constrained_dofs, radius).loads([site], np.array([[0.0, 0.0, -0.3]]))
            peaks[radius].append(float(np.abs(solver.solve(f).u).max()))
    kernel_growth = peaks[0.01][1] / peaks[0.01][0] - 1.0
    point_growth = peaks[0.0][1] / peaks[0.0][0] - 1.0
    assert 0.0 < kernel_growth < 0.3 and point_growth > 0.8, peaks


def test_force_map_with_kernel_loads_taylor_order_two(scene):   # noqa: F811
    problem, top = scene
    problem.loads = ControlLoads(problem.model, problem.solver.constrained_dofs, 0.006)
    target = problem.targets["raise"]
    nodes = top[[6, 12, 18]]
    residual, jacobian, forces_of = problem.force_map(target, nodes)
    rng = np.random.default_rng(12)
    z0 = 0.2 * (np.tile([0.0, 0.0, 1.0], len(nodes)) + 0.3 * rng.standard_normal(3 * len(nodes)))
    r0 = residual(z0)
    J = jacobian(z0)
    # the load is spread: many more nonzero dofs than the 3 per site of point forces
    assert np.count_nonzero(target.forces) > 6 * len(nodes)
    floor = solver_floor(problem, target.result, target.forces)
    v = np.abs(z0).mean() * rng.standard_normal(z0.size)
    assert_taylor_order_two(residual, z0, r0, v, J @ v, floor)
