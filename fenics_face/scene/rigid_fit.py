"""The rigid least-squares fit of moved points to rest points (a jaw pose from the lower teeth).

``fit_rigid(rest, moved)`` finds the rotation R and translation t (no scale) minimising
sum_i |R X_i + t - x_i|^2 (Kabsch 1976; Umeyama 1991 without the scale): with centroids
X_c, x_c and the cross-covariance S = sum_i (x_i - x_c)(X_i - X_c)^T = U Sigma V^T,

    R = U diag(1, 1, det(U V^T)) V^T,    t = x_c - R X_c,

the diagonal sign making R a rotation (det +1) rather than a reflection. The residual is the
distance |R X_i + t - x_i| of each point (m): its largest value and its root mean square say
how rigidly the points moved. With ``tolerance_m`` the fit raises an InputError naming the
source when the largest residual exceeds it (a target whose teeth do not move rigidly).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["RigidFit", "fit_rigid"]


@dataclass(frozen=True)
class RigidFit:
    """A rigid motion x = R X + t and how well it fits the points."""

    rotation: np.ndarray        # (3, 3), det +1
    translation: np.ndarray     # (3,), m
    max_residual_m: float       # largest |R X_i + t - x_i|, m
    rms_residual_m: float       # root mean square of the same, m

    @property
    def angle_deg(self) -> float:
        """The rotation's angle about its axis (degrees, 0..180)."""
        R = self.rotation
        sin = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        return float(np.degrees(np.arctan2(sin, 0.5 * (np.trace(R) - 1.0))))   # accurate near 0 and 180

    def apply(self, points: np.ndarray) -> np.ndarray:
        """R X + t for points X (n, 3), m."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation


def _checked_pair(rest: np.ndarray, moved: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray]:
    """The two point sets as (n, 3) float64, or InputError naming ``source``."""
    X = np.asarray(rest, dtype=np.float64)
    x = np.asarray(moved, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or X.shape != x.shape:
        raise InputError(source, f"rest and moved points must both be (n, 3), got {X.shape} and {x.shape}")
    if len(X) < 3:
        raise InputError(source, f"a rigid fit needs at least 3 points, got {len(X)}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(x))):
        raise InputError(source, "points contain NaN or infinite coordinates")
    centred = X - X.mean(axis=0)
    if np.linalg.matrix_rank(centred, tol=1e-12 * max(np.abs(centred).max(), 1e-300)) < 2:
        raise InputError(source, "the rest points are collinear: the rotation is not determined")
    return X, x


def fit_rigid(rest: np.ndarray, moved: np.ndarray, *, tolerance_m: float | None = None,
              source: str = "rigid fit") -> RigidFit:
    """The rotation and translation (no scale) that best map ``rest`` onto ``moved``.

    Parameters
    ----------
    rest, moved : (n, 3) arrays
        The same points at rest and moved (m), n >= 3, rest not collinear.
    tolerance_m : float, optional
        Largest residual (m) accepted; None accepts any.
    source : str
        Names the points in errors (e.g. ``"jawOpen.obj: lower teeth"``).

    Returns
    -------
    RigidFit
        R, t and the residual's largest and RMS value (m).

    Raises
    ------
    InputError
        When the arrays cannot be used, or the largest residual exceeds ``tolerance_m``.
    """
    X, x = _checked_pair(rest, moved, source)
    Xc, xc = X.mean(axis=0), x.mean(axis=0)
    S = (x - xc).T @ (X - Xc)
    U, _, Vt = np.linalg.svd(S)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    t = xc - R @ Xc
    r = np.linalg.norm(X @ R.T + t - x, axis=1)
    fit = RigidFit(R, t, float(r.max()), float(np.sqrt(np.mean(r ** 2))))
    if tolerance_m is not None and fit.max_residual_m > tolerance_m:
        raise InputError(source, f"does not move rigidly: a rigid fit leaves {1e3 * fit.max_residual_m:.3g} mm "
                                 f"(RMS {1e3 * fit.rms_residual_m:.3g} mm), more than the "
                                 f"{1e3 * tolerance_m:.3g} mm tolerance")
    return fit
