"""What the optimizer compares with the sculpt: the paper's stacked vector y.

    obs(u) = [ skin positions (3 n_vertices, m) ;
               w_n * skin face normals (3 n_triangles) ;
               w_L * L skin positions (3 n_interior, m) ]

with w_n = ``normal_weight_m`` (m per unit of normal change: a normal error of 0.1 rad
weighs as much as a position error of 0.1 w_n) and w_L = ``laplacian_weight``
(dimensionless) on the skin's uniform graph Laplacian (``surface_laplacian``): it asks the
simulated skin to bend where the sculpt bends, and nowhere else. A block with weight 0 is
neither stored nor computed (a scene that does not ask for it pays nothing for it).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse

from ..fem.skin_sampling import SamplingOperator
from .normals import face_normals, normals_jacobian
from .stacked_rows import StackedRows
from .surface_laplacian import uniform_laplacian


class SkinObservation:
    """Observation operator of the embedded skin, with its exact Jacobian in u.

    The observation stacks the skin positions, their face normals times ``normal_weight_m``
    (when it is positive) and their uniform Laplacian times ``laplacian_weight`` (when it is
    positive); ``size`` is its length.

    Parameters
    ----------
    sampler : SamplingOperator
        B of the skin vertices.
    triangles : numpy.ndarray
        The skin's triangles, shape (T, 3).
    normal_weight_m : float
        The weight of the face normals (m), >= 0.
    laplacian_weight : float
        The weight of the positions' Laplacian, >= 0.

    Raises
    ------
    ValueError
        A negative weight.
    """

    def __init__(self, sampler: SamplingOperator, triangles: np.ndarray, normal_weight_m: float,
                 laplacian_weight: float = 0.0):
        if not (normal_weight_m >= 0.0):
            raise ValueError(f"normal_weight_m must be >= 0, got {normal_weight_m}")
        if not (laplacian_weight >= 0.0):
            raise ValueError(f"laplacian_weight must be >= 0, got {laplacian_weight}")
        self.sampler = sampler
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.normal_weight = float(normal_weight_m)
        self.laplacian_weight = float(laplacian_weight)
        self.uses_normals = self.normal_weight > 0.0
        self.num_vertices = len(sampler.rest_positions)
        self._laplacian = None
        if self.laplacian_weight > 0.0:
            L = uniform_laplacian(self.triangles, self.num_vertices)
            self._laplacian = self.laplacian_weight * scipy.sparse.kron(L, scipy.sparse.identity(3), format="csr")
        self.size = (3 * self.num_vertices + (3 * len(self.triangles) if self.uses_normals else 0)
                     + (0 if self._laplacian is None else self._laplacian.shape[0]))

    def of_positions(self, positions: np.ndarray) -> np.ndarray:
        """The stacked observation of given skin positions (a target's y, for instance).

        Parameters
        ----------
        positions : numpy.ndarray
            Skin vertex positions (m), shape (n, 3).

        Returns
        -------
        numpy.ndarray
            Shape (size,).
        """
        parts = [positions.reshape(-1)]
        if self.uses_normals:
            parts.append(self.normal_weight * face_normals(positions, self.triangles).reshape(-1))
        if self._laplacian is not None:
            parts.append(self._laplacian @ positions.reshape(-1))
        return np.concatenate(parts)

    def __call__(self, u_dofs: np.ndarray) -> np.ndarray:
        """The observation of a displacement.

        Parameters
        ----------
        u_dofs : numpy.ndarray
            A displacement dof array (m).

        Returns
        -------
        numpy.ndarray
            ``of_positions(sampler.positions(u_dofs))``.
        """
        return self.of_positions(self.sampler.positions(u_dofs))

    def jacobian(self, u_dofs: np.ndarray) -> scipy.sparse.csr_matrix:
        """d obs / d u = [B ; w_n dN/dx B ; w_L L B].

        Parameters
        ----------
        u_dofs : numpy.ndarray
            The displacement dof array (m) it is taken at.

        Returns
        -------
        scipy.sparse.csr_matrix
            Shape (size, num_dofs).
        """
        B = self.sampler.matrix
        blocks = [B]
        if self.uses_normals:
            x = self.sampler.positions(u_dofs)
            blocks.append(self.normal_weight * (normals_jacobian(x, self.triangles) @ B))
        if self._laplacian is not None:
            blocks.append(self._laplacian @ B)
        return B if len(blocks) == 1 else scipy.sparse.vstack(blocks).tocsr()

    def jacobian_rows(self, u_dofs: np.ndarray, scale: float = 1.0) -> StackedRows:
        """``scale * jacobian(u_dofs)`` kept as its factors [I; w_n dN/dx; w_L L] and B, for repeated products.

        Parameters
        ----------
        u_dofs : numpy.ndarray
            The displacement dof array (m) it is taken at.
        scale : float
            A factor on every row.

        Returns
        -------
        StackedRows
            The factored rows.
        """
        left = [None]
        if self.uses_normals:
            left.append(self.normal_weight * normals_jacobian(self.sampler.positions(u_dofs), self.triangles))
        if self._laplacian is not None:
            left.append(self._laplacian)
        return StackedRows(self.sampler.matrix, left, scale)


def vertex_errors_cm(positions: np.ndarray, target_positions: np.ndarray) -> np.ndarray:
    """Distance (cm) between simulated and target skin vertices.

    Parameters
    ----------
    positions, target_positions : numpy.ndarray
        Vertex positions (m), shape (n, 3) each.

    Returns
    -------
    numpy.ndarray
        Shape (n,), cm.
    """
    return 100.0 * np.linalg.norm(positions - target_positions, axis=1)
