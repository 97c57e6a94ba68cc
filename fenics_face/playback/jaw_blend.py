r"""The jaw pose of a playback frame: the targets' jaw poses blended with the frame's weights.

Each target i has a jaw pose (R_i, t_i): the mandible's rest points X go to R_i X + t_i (m).
At weights w the frame's pose is blended linearly in the rotation vector and the translation,

    r = sum_i w_i log(R_i),    t = sum_i w_i t_i,    R = exp(r)

with log / exp the rotation vector <-> rotation matrix maps (axis times angle, Rodrigues).
Why this blend:

* Phace (Ichim et al. 2017) blends the jaw's parameters linearly with the blendshape
  weights; the rotation vector and the translation are such parameters, so a rig that
  blends jaw parameters and this playback agree.
* exp of any rotation vector is a rotation: the blend is exactly rigid (R^T R = I, det R = 1
  to round-off) at every weight, which a linear blend of the matrices R_i is not (it shears
  and shrinks the mandible between two rotations).
* it is linear in the weights: a target at weight w moves the jaw by (w r_i, w t_i), the
  same ramp the fit uses for its load steps (pose at fraction s = (s r_i, s t_i)), and the
  result does not depend on the order of the targets;
* at weight 1 of one target and 0 of the others it is that target's pose exactly (up to
  the round-off of log then exp), and at all weights 0 it is the identity (the rest jaw).

The rotation vector of a pose is taken in (-pi, pi]: ICT's jaw rotates by well under that,
so blending never crosses the branch cut. Units: translations in m, angles in rad.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError

__all__ = ["JawBlend", "rotation_vector", "rotation_matrix", "rigid_displacement", "pose_record"]

#: How far (Frobenius) R^T R may be from I for a pose's R to count as a rotation.
ROTATION_TOLERANCE = 1e-8


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """log(R): the rotation vector (axis times angle, rad) of a rotation matrix.

    Parameters
    ----------
    rotation : numpy.ndarray
        Shape (3, 3), a rotation.

    Returns
    -------
    numpy.ndarray
        Shape (3,), rad; its norm is the angle in [0, pi].
    """
    return Rotation.from_matrix(np.asarray(rotation, dtype=float)).as_rotvec()


def rotation_matrix(vector: np.ndarray) -> np.ndarray:
    """exp(r): the rotation matrix of a rotation vector (rad).

    Parameters
    ----------
    vector : numpy.ndarray
        Shape (3,), axis times angle (rad).

    Returns
    -------
    numpy.ndarray
        Shape (3, 3), orthogonal with determinant 1 (to round-off).
    """
    return Rotation.from_rotvec(np.asarray(vector, dtype=float)).as_matrix()


def rigid_displacement(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The displacement R X + t - X (m) of rest points X under a pose.

    Parameters
    ----------
    points : numpy.ndarray
        Shape (k, 3), rest points X (m).
    rotation, translation : numpy.ndarray
        The pose: (3, 3) and (3,) m.

    Returns
    -------
    numpy.ndarray
        Shape (k, 3), m.
    """
    X = np.asarray(points, dtype=float)
    return X @ np.asarray(rotation, dtype=float).T + np.asarray(translation, dtype=float) - X


def pose_record(rotation: np.ndarray, translation: np.ndarray) -> dict:
    """A pose as JSON numbers: rotation_deg, axis (unit, [0, 0, 0] for none), translation_m.

    Parameters
    ----------
    rotation, translation : numpy.ndarray
        The pose: (3, 3) and (3,) m.

    Returns
    -------
    dict
    """
    r = rotation_vector(rotation)
    angle = float(np.linalg.norm(r))
    axis = (r / angle).tolist() if angle > 0 else [0.0, 0.0, 0.0]
    return {"rotation_deg": float(np.degrees(angle)), "axis": axis,
            "translation_m": np.asarray(translation, dtype=float).tolist()}


def _pose_arrays(pose, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a JawPose-like object (``rotation``, ``translation``) or a pair, checked."""
    R, t = (pose.rotation, pose.translation) if hasattr(pose, "rotation") else pose
    R, t = np.asarray(R, dtype=float), np.asarray(t, dtype=float)
    if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise InputError(where, f"a jaw pose is a rotation (3, 3) and a translation (3,) m, got {R.shape}, {t.shape}")
    if np.linalg.norm(R.T @ R - np.eye(3)) > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise InputError(where, "the jaw pose's rotation is not a rotation matrix (R^T R != I or det R <= 0)")
    return R, t


class JawBlend:
    """The targets' jaw poses in blendable form, and the pose at any weights (module docstring).

    Parameters
    ----------
    target_names : sequence of str
        The targets in the order of the weight vectors.
    poses : mapping
        target -> its jaw pose: an object with ``rotation`` (3, 3) and ``translation`` (3,) m
        (``JawPose``) or a pair (R, t). A target without a pose leaves the jaw at rest.
    source : str
        What an error names.

    Raises
    ------
    InputError
        A pose that is not a rotation and a translation, or one for an unknown target.
    """

    def __init__(self, target_names: Sequence[str], poses: Mapping, source: str = "jaw poses"):
        self.names = [str(n) for n in target_names]
        unknown = sorted(set(map(str, poses)) - set(self.names))
        if unknown:
            raise InputError(source, f"poses for unknown targets {unknown}; the targets are {self.names}")
        self.vectors = np.zeros((len(self.names), 3))        # r_i (rad)
        self.translations = np.zeros((len(self.names), 3))   # t_i (m)
        for i, name in enumerate(self.names):
            if name in poses:
                R, t = _pose_arrays(poses[name], f"{source}: target {name!r}")
                self.vectors[i], self.translations[i] = rotation_vector(R), t

    @property
    def moves(self) -> bool:
        """Whether any target moves the jaw."""
        return bool(np.any(self.vectors) or np.any(self.translations))

    def pose(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The blended pose at target weights ``w``: (R = exp(sum w_i r_i), t = sum w_i t_i).

        Parameters
        ----------
        weights : numpy.ndarray
            Shape (num targets,), one weight per target.

        Returns
        -------
        tuple of numpy.ndarray
            R (3, 3) and t (3,) m.
        """
        w = np.asarray(weights, dtype=float)
        return rotation_matrix(w @ self.vectors), w @ self.translations
