"""A fitted jaw pose with contact active: the lower teeth (obstacle 1 of a SurfaceContact) move
with the pose and press on the skin, so d u / d pose has the contact term
-K_ff^-1 B^T H_skin,teeth dY/dz besides -K_ff^-1 K_fc dp_c/dz (FaceProblem.jaw_response).

Scene: test_jaw_fit's box with its mandible (side face x = 0); a 1 cm square "lower teeth"
sheet 0.6 mm above the skin grid, dhat = 1 mm (so its pairs with the skin are active),
kappa = 600 Pa (contact forces of the order of the control loads), a far "upper teeth"
triangle (obstacle 0, inactive). The pose is small (0.1 mm at the sheet) so the sheet never
reaches the skin. The solves use the solver's ``contact=`` (the real one once it takes it;
until then a test stand-in that adds E_c, B^T g and B^T H B to the quasi-static problem).
"""
from __future__ import annotations

import inspect
from types import SimpleNamespace

import numpy as np
import scipy.sparse
from petsc4py import PETSc

from box_face_problem import NORMAL_WEIGHT_M, TOP_Z, solver_floor
from box_meshes import grid_surface
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.fem.surface_contact import Obstacle, SurfaceContact
from fenics_face.optimize.formulation import PAPER
from fenics_face.optimize.forward_maps import FaceProblem
from fenics_face.optimize.jaw_pose import rotation_matrix
from fenics_face.optimize.observations import SkinObservation
from fenics_face.solvers import quasi_static
from fenics_face.solvers.quasi_static import QuasiStaticSolver
from taylor import assert_taylor_order_two

POSE = SimpleNamespace(rotation=rotation_matrix([0.002, -0.004, 0.001]), translation=np.array([5e-5, -2e-5, 1e-4]))


class _ContactEquilibrium(quasi_static.Equilibrium):
    """The quasi-static problem plus a contact energy (test stand-in)."""

    def __init__(self, solver, forces, contact):
        super().__init__(solver, forces)
        self.contact = contact

    def potential(self, u):
        return super().potential(u) + self.contact.energy(u)

    def gradient(self, u):
        g = super().gradient(u)
        extra = self.contact.gradient(u)
        extra[self.constraints.dofs] = 0.0
        return quasi_static.Gradient(g.g + extra, g.scale)

    def tangent(self, u):
        self.model.set_displacement(u)
        K = (self.model.tangent_scipy() + self.contact.hessian(u)).tocsr()
        keep = np.ones(K.shape[0])
        keep[self.constraints.dofs] = 0.0
        K = (scipy.sparse.diags(keep) @ K @ scipy.sparse.diags(keep) + scipy.sparse.diags(1.0 - keep)).tocsr()
        K.sort_indices()
        return PETSc.Mat().createAIJ(size=K.shape, csr=(K.indptr, K.indices, K.data))


class _ContactSolver(QuasiStaticSolver):
    """QuasiStaticSolver(model, nodes, contact=...) for a solver that does not take one yet."""

    def __init__(self, model, nodes, clamped_nodes=None, contact=None):
        super().__init__(model, nodes, clamped_nodes)
        self.contact = contact

    def solve(self, forces=None, *, u0=None, prescribed=None, rtol=1e-10, atol=0.0, max_iterations=50,
              stall_window=None, any_equilibrium=False):
        n = self.model.num_dofs
        f = np.zeros(n) if forces is None else np.array(forces, dtype=float)
        f[self.constrained_dofs] = 0.0
        u = self.constraints.start(np.zeros(n) if u0 is None else u0, np.zeros(n) if prescribed is None else prescribed)
        result = self._newton_for(any_equilibrium).run(_ContactEquilibrium(self, f, self.contact), u, rtol=rtol,
                                                       atol=atol, max_iterations=max_iterations,
                                                       stall_window=stall_window)
        return result.raise_on_failure()


def contact_solver(model, nodes, contact):
    if "contact" in inspect.signature(QuasiStaticSolver).parameters:
        return QuasiStaticSolver(model, nodes, contact=contact)
    return _ContactSolver(model, nodes, contact=contact)


def test_fitted_jaw_pose_with_contact_taylor_order_two(box_mesh):
    points, tets = (np.array(a) for a in box_mesh)
    model = FleshModel(points, tets, Material.uniform(len(tets), 6.0e4, 0.4))
    bottom = np.flatnonzero(points[:, 2] < 1e-9)
    mandible = np.flatnonzero((points[:, 0] < 1e-9) & (points[:, 2] > 1e-9))
    skin, tris = grid_surface(5, 5, TOP_Z - 1e-4)
    sampler = build_sampling_operator(model, skin)
    z = TOP_Z - 1e-4 + 6e-4
    sheet = np.array([[0.005, 0.005, z], [0.015, 0.005, z], [0.015, 0.015, z], [0.005, 0.015, z]])
    far = np.array([[0.1, 0.1, 0.1], [0.11, 0.1, 0.1], [0.1, 0.11, 0.1]])
    contact = SurfaceContact(skin, tris, sampler.global_matrix, dhat_m=1e-3, kappa_pa=600.0,
                             obstacles=[Obstacle(far, np.array([[0, 1, 2]]), "upper teeth"),
                                        Obstacle(sheet, np.array([[0, 1, 2], [0, 2, 3]]), "lower teeth")])
    solver = contact_solver(model, np.concatenate([bottom, mandible]), contact)
    obs = SkinObservation(sampler, tris, NORMAL_WEIGHT_M)
    centroids = points[tets].mean(axis=1)
    problem = FaceProblem(model, solver, obs, {"up": skin + np.array([0.0, 0.0, 3e-4])},
                          optimized_tets=centroids[:, 2] > 0.003, formulation=PAPER, mandible_nodes=mandible,
                          jaw_poses={"up": POSE}, fit_jaw_pose=True)
    assert problem.contact is contact
    target = problem.targets["up"]
    top = np.flatnonzero(points[:, 2] > TOP_Z - 1e-9)
    nodes = top[np.lexsort(points[top, :2].T)][[6, 12, 18]]
    residual, jacobian, _ = problem.force_map(target, nodes)
    rng = np.random.default_rng(5)
    z0 = np.r_[0.05 * np.tile([0.0, 0.0, 1.0], len(nodes)), problem.jaw_unknowns(target)]
    r0 = residual(z0)
    J = jacobian(z0)
    # the lower teeth are at the target's pose, and press on the skin
    np.testing.assert_allclose(contact.obstacles[1].rotation, POSE.rotation, rtol=0, atol=1e-15)
    assert contact.num_active(target.u) > 0
    assert 1e-4 < contact.minimum_distance(target.u) < 1e-3
    assert np.linalg.norm(contact.gradient(target.u)) > 1e-3 * problem.force_scale
    floor = solver_floor(problem, target.result, target.forces - contact.gradient(target.u))
    v = np.zeros_like(z0)
    # (a pose step of 0.1 length scales: larger ones change the active pairs within the eps range,
    # where the C^2 barrier gives orders 1.87-1.94 at the largest eps)
    v[-6:] = 0.1 * rng.standard_normal(6)
    assert_taylor_order_two(residual, z0, r0, v, J @ v, floor)
    # without the contact term the pose columns are first-order wrong (the test can fail)
    saved = problem.contact.vertex_hessian
    problem.contact.vertex_hessian = lambda u, projection="none": 0.0 * saved(u, projection)
    try:
        J_without = jacobian(z0)
    finally:
        problem.contact.vertex_hessian = saved
    assert np.linalg.norm((J_without - J) @ v) > 1e-3 * np.linalg.norm(J @ v)
    assert scipy.sparse.issparse(contact.hessian(target.u))
