"""What the optimizer compares with the sculpt: the paper's stacked vector y.

    obs(u) = [ skin positions (3 n_vertices, m) ; w * skin face normals (3 n_triangles) ]

with w = ``normal_weight_m`` (m per unit of normal change), so that a normal error of
0.1 rad weighs as much as a position error of 0.1 w. With w = 0 the normals are neither
stored nor computed (a scene that does not ask for them pays nothing for them).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse

from .normals import face_normals, normals_jacobian
from .skin import SamplingOperator


class SkinObservation:
    """Observation operator of the embedded skin, with its exact Jacobian in u."""

    def __init__(self, sampler: SamplingOperator, triangles: np.ndarray, normal_weight_m: float):
        if not (normal_weight_m >= 0.0):
            raise ValueError(f"normal_weight_m must be >= 0, got {normal_weight_m}")
        self.sampler = sampler
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.normal_weight = float(normal_weight_m)
        self.uses_normals = self.normal_weight > 0.0
        self.num_vertices = len(sampler.rest_positions)
        self.size = 3 * self.num_vertices + (3 * len(self.triangles) if self.uses_normals else 0)

    def of_positions(self, positions: np.ndarray) -> np.ndarray:
        """The stacked vector for given skin positions (n, 3), m: a target's y, for instance."""
        parts = [positions.reshape(-1)]
        if self.uses_normals:
            parts.append(self.normal_weight * face_normals(positions, self.triangles).reshape(-1))
        return np.concatenate(parts)

    def __call__(self, u_dofs: np.ndarray) -> np.ndarray:
        return self.of_positions(self.sampler.positions(u_dofs))

    def jacobian(self, u_dofs: np.ndarray) -> scipy.sparse.csr_matrix:
        """d obs / d u: sparse (size, n_dofs) = [B ; w dN/dx B]."""
        B = self.sampler.matrix
        if not self.uses_normals:
            return B
        x = self.sampler.positions(u_dofs)
        dN = normals_jacobian(x, self.triangles)
        return scipy.sparse.vstack([B, self.normal_weight * (dN @ B)]).tocsr()


def vertex_errors_cm(positions: np.ndarray, target_positions: np.ndarray) -> np.ndarray:
    """Distance (cm) between simulated and target skin vertices."""
    return 100.0 * np.linalg.norm(positions - target_positions, axis=1)
