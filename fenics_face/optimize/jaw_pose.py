"""The jaw in the fit: a rigid pose of the mandible nodes (and the lower teeth) per target.

A pose is a rotation vector r (rad; R = exp([r]_x), Rodrigues) and a translation t (m); a
rest point X goes to R X + t (the scene's JawPose). The mandible nodes are constrained
nodes of the solver, prescribed at the displacement

    d(X) = R X + t - X,

and the lower teeth obstacle of a contact is placed at (R, t). A solve that ramps its load
(``FaceProblem._solve_by_load_steps``) poses the jaw at fraction s as (s r, s t).

Derivatives (a fitted pose, ``FaceProblem.force_map``): with J_l the left Jacobian of
SO(3), exp(r + dr) = exp(J_l(r) dr) exp(r) to first order, so

    d(R X)/dr = -[R X]_x J_l(r),     d(R X + t)/dt = I.

The optimizer sees z = [r / angle_scale, t / length_scale], angle_scale = length_scale / L
with L the RMS distance of the mandible's rest nodes from the origin: a unit of either
moves the mandible by about length_scale.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["skew", "rotation_matrix", "rotation_vector", "left_jacobian", "JawState", "MandibleMotion",
           "SAME_JAW_POSE_M"]

#: Two jaw poses that move no mandible node farther apart than this (m) are the same pose to a
#: sculpt's round-off (ICT's poses of one jaw shape differ by less than 1e-7 m): the jaw start
#: of the second is solved from the first's equilibrium (``Optimizer._jaw_start``), and the
#: target groups keep such targets together (``target_groups.same_pose_targets``).
SAME_JAW_POSE_M = 1e-5


def skew(v: np.ndarray) -> np.ndarray:
    """[v]_x (3, 3): [v]_x w = v x w."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_matrix(r: np.ndarray) -> np.ndarray:
    """exp([r]_x) (3, 3) of a rotation vector r (rad), Rodrigues' formula."""
    r = np.asarray(r, dtype=np.float64)
    theta = float(np.linalg.norm(r))
    K = skew(r)
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(theta) / theta * K + (1.0 - np.cos(theta)) / theta ** 2 * K @ K


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """The rotation vector r (rad, |r| <= pi) with exp([r]_x) = R, for a rotation matrix R."""
    R = np.asarray(R, dtype=np.float64)
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s, c = float(np.linalg.norm(w)), 0.5 * (np.trace(R) - 1.0)
    theta = float(np.arctan2(s, c))
    if s < 1e-12:
        if c > 0:
            return w                    # near the identity: r = w to second order
        # near pi: the axis from R + I (symmetric part)
        M = 0.5 * (R + np.eye(3))
        axis = M[:, int(np.argmax(np.diag(M)))]
        return np.pi * axis / np.linalg.norm(axis)
    return theta / s * w


def left_jacobian(r: np.ndarray) -> np.ndarray:
    """J_l(r) (3, 3) of SO(3): exp(r + dr) = exp(J_l(r) dr) exp(r) to first order."""
    r = np.asarray(r, dtype=np.float64)
    theta = float(np.linalg.norm(r))
    K = skew(r)
    if theta < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return (np.eye(3) + (1.0 - np.cos(theta)) / theta ** 2 * K
            + (theta - np.sin(theta)) / theta ** 3 * K @ K)


@dataclass
class JawState:
    """A target's jaw pose in the fit: rotation vector (rad), translation (m), whether it is
    an unknown of the force fit, and the rigid fit's residual of the sculpt's teeth (m)."""

    rotation_vector: np.ndarray
    translation: np.ndarray
    fitted: bool = False
    teeth_residual_m: float | None = None

    @classmethod
    def of_pose(cls, pose, fitted: bool = False) -> "JawState":
        """From a scene JawPose (``rotation`` (3, 3), ``translation`` (3,) m, ``teeth_residual_m``),
        or the identity for None."""
        if pose is None:
            return cls(np.zeros(3), np.zeros(3), fitted)
        return cls(rotation_vector(pose.rotation), np.array(pose.translation, dtype=np.float64), fitted,
                   getattr(pose, "teeth_residual_m", None))

    @property
    def rotation(self) -> np.ndarray:
        return rotation_matrix(self.rotation_vector)

    def summary(self) -> dict:
        """summary.json's ``jaw_pose``: rotation_deg (about ``axis``, a unit vector), translation_m
        (x = R X + t), teeth_residual_cm (the rigid fit's largest residual; None for a fitted pose)."""
        angle = float(np.linalg.norm(self.rotation_vector))
        axis = self.rotation_vector / angle if angle > 0 else np.array([1.0, 0.0, 0.0])
        residual = None if self.teeth_residual_m is None else 100.0 * float(self.teeth_residual_m)
        return {"rotation_deg": float(np.degrees(angle)), "axis": [float(a) for a in axis],
                "translation_m": [float(a) for a in self.translation], "teeth_residual_cm": residual}


class MandibleMotion:
    """The mandible nodes of a model and the displacements a jaw pose prescribes on them.

    Parameters
    ----------
    model : FleshModel
        The model (its ``points`` are the rest nodes X, m).
    nodes : array
        The mandible's node ids (constrained nodes of the solver).
    length_scale : float
        The optimizer's length unit (m): sets ``scales`` of the pose unknowns.

    Raises
    ------
    InputError
        When no node is given or a node id is outside the mesh.
    """

    def __init__(self, model, nodes: np.ndarray, length_scale: float):
        nodes = np.unique(np.asarray(nodes, dtype=np.int64).reshape(-1))
        if len(nodes) == 0 or nodes[0] < 0 or nodes[-1] >= model.num_nodes:
            raise InputError("mandible nodes", f"need at least one node id in [0, {model.num_nodes - 1}]")
        self.model, self.nodes = model, nodes
        self.rest = np.asarray(model.points, dtype=np.float64)[nodes]
        radius = float(np.sqrt(np.mean(np.sum(self.rest ** 2, axis=1))))
        # z = pose / scales: a unit of each moves the mandible by about length_scale
        angle_scale = length_scale / max(radius, length_scale)
        self.scales = np.r_[np.full(3, angle_scale), np.full(3, float(length_scale))]

    def _dofs(self, nodal_on_mandible: np.ndarray) -> np.ndarray:
        """A dof array of vectors on the mandible nodes (zero elsewhere; P2: P1 interpolant)."""
        nodal = np.zeros((self.model.num_nodes, 3))
        nodal[self.nodes] = nodal_on_mandible
        return self.model.to_dofs(nodal, interpolate=True)

    def prescribed(self, jaw: JawState, fraction: float = 1.0) -> np.ndarray:
        """Dof array (m): R X + t - X on the mandible at the pose (fraction r, fraction t)."""
        R = rotation_matrix(fraction * jaw.rotation_vector)
        return self._dofs(self.rest @ R.T + fraction * jaw.translation - self.rest)

    def largest_move(self, a: JawState, b: JawState) -> float:
        """The largest distance (m) between a mandible node at pose ``a`` and at pose ``b``."""
        moved_a = self.rest @ a.rotation.T + a.translation
        moved_b = self.rest @ b.rotation.T + b.translation
        return float(np.linalg.norm(moved_a - moved_b, axis=1).max())

    def derivative(self, jaw: JawState) -> np.ndarray:
        """(num_dofs, 6): d prescribed / d z, z = [r; t] / scales (per unit of the unknowns)."""
        return np.column_stack([self._dofs(c) for c in rigid_derivative(self.rest, jaw)]) * self.scales


def rigid_derivative(points: np.ndarray, jaw: JawState) -> list[np.ndarray]:
    """The six (n, 3) derivatives of R X + t at ``points`` X (m) with respect to r_0..2, t_0..2."""
    RX = np.asarray(points, dtype=np.float64) @ jaw.rotation.T
    J = left_jacobian(jaw.rotation_vector)
    columns = []
    for k in range(3):
        w = J[:, k]                           # d(R X)/dr_k = (J_l e_k) x R X
        columns.append(np.cross(w, RX))
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        columns.append(np.tile(e, (len(RX), 1)))
    return columns
