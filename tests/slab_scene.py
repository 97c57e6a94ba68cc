"""A small synthetic face-like scene for optimizer tests: a flesh slab with a skin grid.

The slab (metres) is clamped at its bottom (the "skull"); the skin is a triangulated grid
0.1 mm below the top face, so it is embedded in the tets, not conforming to them. Targets
are made by simulating a known heterogeneous material with known sparse forces on
top-face nodes, so an optimizer that works must be able to reproduce them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from box_meshes import make_box_mesh
from fenics_face.fem.model import FleshModel, Material
from fenics_face.fem.skin_sampling import build_sampling_operator
from fenics_face.optimize.forward_maps import FaceProblem
from fenics_face.optimize.observations import SkinObservation
from fenics_face.solvers.quasi_static import QuasiStaticSolver
from small_fit import small_fit

EXTENT = ((0.0, 0.0, 0.0), (0.06, 0.06, 0.015))
CELLS = (10, 10, 3)
YOUNGS_PA, POISSON = 6.0e4, 0.4


@dataclass
class SlabScene:
    points: np.ndarray
    tets: np.ndarray
    skin: np.ndarray
    triangles: np.ndarray
    fixed: np.ndarray
    true_nodes: np.ndarray
    true_forces: np.ndarray       # (k, 3) N
    true_material: Material
    target: np.ndarray            # (n, 3) m


def skin_grid(n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    (x0, y0, _), (x1, y1, z1) = EXTENT
    gx, gy = np.meshgrid(np.linspace(x0 + 1e-3, x1 - 1e-3, n), np.linspace(y0 + 1e-3, y1 - 1e-3, n))
    skin = np.column_stack([gx.ravel(), gy.ravel(), np.full(n * n, z1 - 1e-4)])
    tri = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            tri += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    return skin, np.array(tri, dtype=np.int64)


def make_slab_scene(seed: int = 0, num_forces: int = 5, force_n: float = 0.25) -> SlabScene:
    points, tets = make_box_mesh(EXTENT, CELLS)
    skin, tri = skin_grid()
    fixed = np.flatnonzero(points[:, 2] < 1e-9)
    rng = np.random.default_rng(seed)
    base = Material.uniform(len(tets), YOUNGS_PA, POISSON)
    centroid = points[tets].mean(axis=1)
    blob = np.exp(-np.sum((centroid - [0.03, 0.03, 0.01]) ** 2, axis=1) / 0.012**2)
    truth = Material(base.mu * (1.0 + 1.5 * blob), base.lam * (1.0 + 0.5 * blob))
    top = np.flatnonzero((points[:, 2] > EXTENT[1][2] - 1e-9)
                         & (np.abs(points[:, 0] - 0.03) < 0.018) & (np.abs(points[:, 1] - 0.03) < 0.018))
    nodes = np.sort(rng.choice(top, num_forces, replace=False))
    forces = force_n * rng.normal(size=(num_forces, 3))
    model = FleshModel(points, tets, truth)
    f = np.zeros((len(points), 3))
    f[nodes] = forces
    u = QuasiStaticSolver(model, fixed).solve(model.to_dofs(f)).u
    target = build_sampling_operator(model, skin).positions(u)
    return SlabScene(points, tets, skin, tri, fixed, nodes, forces, truth, target)


def make_problem(scene: SlabScene, normal_weight_m: float = 0.002, *,
                 formulation=None) -> tuple[FaceProblem, np.ndarray]:
    """The FaceProblem starting from the flesh default, in ``formulation`` (default: the
    small scenes' one, small_fit), and the control-candidate mask."""
    model = FleshModel(scene.points, scene.tets, Material.uniform(len(scene.tets), YOUNGS_PA, POISSON))
    solver = QuasiStaticSolver(model, scene.fixed)
    obs = SkinObservation(build_sampling_operator(model, scene.skin), scene.triangles, normal_weight_m)
    problem = FaceProblem(model, solver, obs, {"T": scene.target},
                          optimized_tets=np.ones(len(scene.tets), dtype=bool),
                          formulation=small_fit() if formulation is None else formulation)
    candidates = np.ones(len(scene.points), dtype=bool)
    candidates[scene.fixed] = False
    return problem, candidates
