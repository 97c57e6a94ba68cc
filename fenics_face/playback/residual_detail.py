"""The sculpt's fine detail carried on top of the physics: residuals in the flesh's local frames.

The fit reaches each sculpt to its tets' resolution; what is left (the residual, sculpt minus
fitted skin, at the skin's edge scale) cannot be carried by one flesh for every target.
Production keeps it on top of the simulation; here each target's residual is stored in the
local frame of the flesh around each skin vertex and carried by that frame as the face
moves:

    d_i,k = R_k(u_i)^T (y_i,k - x_k(u_i))        (stored once per target i, skin vertex k)
    x_k^detail(u, w) = x_k(u) + R_k(u) sum_i w_i d_i,k

with R_k(u) the rotation of the polar decomposition F = R S of the deformation gradient of
the tet holding vertex k (from the tet's four corner nodes: P1's F, the corner part of P2's).
At the fitted state of target i with weight 1 (and the others 0) the detailed skin is the
sculpt, to round-off; under a rigid rotation Q of the whole face every R_k becomes Q R_k, so
the detail turns with the face; with the face deformed, each residual follows the rotation
of its own piece of flesh, not its stretch. Lengths in m.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


def polar_rotations(F: np.ndarray) -> np.ndarray:
    """The rotation R of F = R S (S symmetric positive semi-definite), for a stack of 3x3 F.

    For det F < 0 (an inverted tet) the proper rotation nearest to F is returned (the
    singular vector of the smallest singular value is flipped), so R is always a rotation.

    Parameters
    ----------
    F : numpy.ndarray
        (k, 3, 3).

    Returns
    -------
    numpy.ndarray
        (k, 3, 3) rotations (R^T R = I, det R = +1).
    """
    U, _, Vt = np.linalg.svd(F)
    flip = np.linalg.det(U @ Vt) < 0
    U[flip, :, 2] *= -1.0
    return U @ Vt


@dataclass
class ResidualDetail:
    """Per-target residuals in the flesh's local frames, and their transport (module docstring).

    Parameters
    ----------
    corner_nodes : numpy.ndarray
        (n_skin, 4) flesh node ids of the corners of the tet holding each skin vertex.
    rest_inverse : numpy.ndarray
        (n_skin, 3, 3) inverse of that tet's rest edge matrix [X1-X0, X2-X0, X3-X0].
    local : dict
        Target name -> (n_skin, 3) residual in the local frames (m).
    """

    corner_nodes: np.ndarray
    rest_inverse: np.ndarray
    local: dict

    @classmethod
    def from_fit(cls, points: np.ndarray, tets: np.ndarray, skin_tets: np.ndarray, fitted: dict) -> "ResidualDetail":
        """The detail of fitted targets.

        Parameters
        ----------
        points : numpy.ndarray
            Flesh nodes at rest (N, 3), m.
        tets : numpy.ndarray
            Tets (T, 4 or 10): their first four entries are the corners.
        skin_tets : numpy.ndarray
            The tet holding each skin vertex (n_skin,) (``SamplingOperator.tets``).
        fitted : dict
            Target name -> (nodal displacement (N, 3) m, fitted skin (n_skin, 3) m, sculpt (n_skin, 3) m).

        Returns
        -------
        ResidualDetail

        Raises
        ------
        InputError
            When an array's shape does not match the mesh or the skin.
        """
        points = np.asarray(points, dtype=np.float64)
        corners = np.asarray(tets)[np.asarray(skin_tets)][:, :4]
        X = points[corners]
        Dm = np.stack([X[:, 1] - X[:, 0], X[:, 2] - X[:, 0], X[:, 3] - X[:, 0]], axis=2)
        detail = cls(corners, np.linalg.inv(Dm), {})
        for name, (u, simulated, sculpt) in fitted.items():
            u, simulated, sculpt = (np.asarray(a, dtype=np.float64) for a in (u, simulated, sculpt))
            if u.shape != points.shape or simulated.shape != (len(corners), 3) or sculpt.shape != simulated.shape:
                raise InputError(f"residual detail of {name!r}",
                                 f"needs a nodal displacement {points.shape} and skins ({len(corners)}, 3), got "
                                 f"{u.shape}, {simulated.shape}, {sculpt.shape}")
            R = detail.rotations(u)
            detail.local[name] = np.einsum("kji,kj->ki", R, sculpt - simulated)
        return detail

    def rotations(self, nodal_displacement: np.ndarray) -> np.ndarray:
        """R_k(u) of every skin vertex's tet (n_skin, 3, 3) for a nodal displacement (N, 3) m."""
        u = np.asarray(nodal_displacement, dtype=np.float64)[self.corner_nodes]
        du = np.stack([u[:, 1] - u[:, 0], u[:, 2] - u[:, 0], u[:, 3] - u[:, 0]], axis=2)
        F = np.eye(3) + du @ self.rest_inverse
        return polar_rotations(F)

    def offsets(self, nodal_displacement: np.ndarray, weights: dict) -> np.ndarray:
        """The detail to add to the simulated skin (n_skin, 3), m: R_k(u) sum_i w_i d_i,k.

        Parameters
        ----------
        nodal_displacement : numpy.ndarray
            The flesh's displacement (N, 3), m.
        weights : dict
            Target name -> weight; targets not named weigh 0.

        Raises
        ------
        InputError
            A weight for a target that has no stored detail.
        """
        unknown = sorted(set(weights) - set(self.local))
        if unknown:
            raise InputError("residual detail", f"no stored detail for {', '.join(map(repr, unknown))} "
                                                f"(have {', '.join(map(repr, sorted(self.local)))})")
        blended = np.zeros((len(self.corner_nodes), 3))
        for name, w in weights.items():
            if w:
                blended = blended + float(w) * self.local[name]
        if not np.any(blended):
            return blended
        return np.einsum("kij,kj->ki", self.rotations(nodal_displacement), blended)
