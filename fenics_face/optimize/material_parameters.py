"""The unknowns of the material fit: two parameters per optimized tet, and the map to mu, lambda.

``"lame_log"`` (the paper's free Lame parameters): p = (log mu/mu_0, log lambda/lambda_0),
each kept within +-log(bound) by clipping the optimizer's steps. Nothing stops lambda
from growing until nu -> 0.5, where P1 tets lock and the fit uses locking as a stiffness.

``"soft_tissue"``: p = (q, s) with

    mu = mu_0 * bound^tanh(q),         nu = nu_min + (nu_max - nu_min) * sigmoid(s),
    lambda = 2 mu nu / (1 - 2 nu),

a smooth map onto mu within a factor ``bound`` of its start and nu inside
[nu_min, nu_max] (soft tissue, away from the locking limit for P1): no state the
optimizer can reach leaves that range, and no clipping is needed.

Both give mu, lambda and their derivatives in p, which the material Jacobian chains
with dR/dmu, dR/dlambda (``forward_maps``). The smoothness term ||L p||^2 acts on p.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..errors import InputError
from ..fem import portable_math as pm
from ..fem.model import Material

KINDS = ("lame_log", "soft_tissue")


def _sigmoid(s):
    return 0.5 * (1.0 + pm.tanh(0.5 * s))


class MaterialParameters:
    """p <-> per-tet (mu, lambda) on the optimized tets of an initial material (module docstring).

    Parameters
    ----------
    initial : Material
        The start material (Pa); tets outside ``optimized`` keep it.
    optimized : numpy.ndarray
        The input tets whose material is fitted.
    kind : str
        ``"lame_log"`` or ``"soft_tissue"`` (module docstring).
    bound : float
        mu stays within this factor (> 1) of its start.
    nu_range : tuple of float
        (nu_min, nu_max) for ``"soft_tissue"``, inside (-1, 0.5).

    Raises
    ------
    InputError
        An unknown kind, a bound <= 1, a bad Poisson range, or (soft_tissue) an initial
        Poisson ratio outside it.
    """

    def __init__(self, initial: Material, optimized: np.ndarray, *, kind: str = "lame_log",
                 bound: float = 50.0, nu_range: tuple[float, float] = (0.3, 0.49)):
        if kind not in KINDS:
            raise InputError("material_parameterization", f"{kind!r} is not known (known: {', '.join(KINDS)})")
        if not (math.isfinite(bound) and bound > 1.0):
            raise InputError("material_bound", f"must be > 1, got {bound!r}")
        lo, hi = (float(v) for v in nu_range)
        if not (-1.0 < lo < hi < 0.5):
            raise InputError("poisson_range", f"need -1 < nu_min < nu_max < 0.5, got [{lo}, {hi}]")
        self.initial, self.optimized, self.kind = initial, np.asarray(optimized, dtype=np.int64), kind
        self.log_bound, self.nu_min, self.nu_max = math.log(bound), lo, hi
        if kind == "soft_tissue":
            nu0 = self._poisson(initial.mu[self.optimized], initial.lam[self.optimized])
            if np.any(nu0 <= lo) or np.any(nu0 >= hi):
                raise InputError("poisson_range", f"the initial Poisson ratio ({nu0.min():.3f} .. {nu0.max():.3f}) "
                                                  f"lies outside [{lo}, {hi}]")

    @staticmethod
    def _poisson(mu, lam):
        return lam / (2.0 * (lam + mu))

    @property
    def size(self) -> int:
        """The number of parameters: two per optimized tet."""
        return 2 * len(self.optimized)

    def of_material(self, material: Material) -> np.ndarray:
        """The parameters of a material (the inverse map).

        soft_tissue values at their bounds are pulled inside by 1e-12 relative.

        Parameters
        ----------
        material : Material
            Per-tet Lamé parameters (Pa).

        Returns
        -------
        numpy.ndarray
            p, shape (size,).
        """
        ot, m0 = self.optimized, self.initial
        mu, lam = material.mu[ot], material.lam[ot]
        if self.kind == "lame_log":
            return np.concatenate([pm.log(mu / m0.mu[ot]), pm.log(lam / m0.lam[ot])])
        t = np.clip(pm.log(mu / m0.mu[ot]) / self.log_bound, -1.0 + 1e-12, 1.0 - 1e-12)
        f = np.clip((self._poisson(mu, lam) - self.nu_min) / (self.nu_max - self.nu_min), 1e-12, 1.0 - 1e-12)
        return np.concatenate([pm.arctanh(t), pm.log(f / (1.0 - f))])

    def split(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The two halves of p.

        Parameters
        ----------
        p : numpy.ndarray
            The parameters, shape (size,): the first half per optimized tet, then the second.

        Returns
        -------
        a, b : numpy.ndarray
            float64, one value per optimized tet each.
        """
        k = len(self.optimized)
        return np.asarray(p[:k], dtype=np.float64), np.asarray(p[k:], dtype=np.float64)

    def material(self, p: np.ndarray) -> Material:
        """The full per-tet material for parameters p (tets outside ``optimized`` keep theirs).

        Parameters
        ----------
        p : numpy.ndarray
            The parameters, shape (size,): the first half per optimized tet, then the second.

        Returns
        -------
        Material
            Per input tet (Pa).
        """
        ot, m0 = self.optimized, self.initial
        a, b = self.split(p)
        mu, lam = m0.mu.copy(), m0.lam.copy()
        if self.kind == "lame_log":
            mu[ot] *= pm.exp(a)
            lam[ot] *= pm.exp(b)
        else:
            mu[ot] *= pm.exp(self.log_bound * pm.tanh(a))
            nu = self.nu_min + (self.nu_max - self.nu_min) * _sigmoid(b)
            lam[ot] = 2.0 * mu[ot] * nu / (1.0 - 2.0 * nu)
        return Material(mu, lam)

    def derivatives(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The derivatives of mu and lambda in p = (a, b), per optimized tet.

        Parameters
        ----------
        p : numpy.ndarray
            The parameters, shape (size,): the first half per optimized tet, then the second.

        Returns
        -------
        dmu_da, dlam_da, dmu_db, dlam_db : numpy.ndarray
            Pa per unit of the parameter, one value per optimized tet each.
        """
        a, b = self.split(p)
        m = self.material(p)
        mu, lam = m.mu[self.optimized], m.lam[self.optimized]
        if self.kind == "lame_log":
            return mu, np.zeros_like(mu), np.zeros_like(mu), lam
        dlog = self.log_bound / pm.cosh(a) ** 2           # d log mu / da
        sig = _sigmoid(b)
        nu = self.nu_min + (self.nu_max - self.nu_min) * sig
        dnu = (self.nu_max - self.nu_min) * sig * (1.0 - sig)
        # lambda = 2 mu g(nu), g = nu / (1 - 2 nu), g' = 1 / (1 - 2 nu)^2
        return mu * dlog, lam * dlog, np.zeros_like(mu), 2.0 * mu * dnu / (1.0 - 2.0 * nu) ** 2

    def step_filter(self, step_limit: float | None) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """The LM step filter of these parameters.

        Parameters
        ----------
        step_limit : float or None
            A step whose largest entry exceeds this is scaled down to it; None: no limit.

        Returns
        -------
        callable
            ``step_filter(x, step) -> step``: the limited step; for lame_log it also clips the
            point x + step to +-log(bound).
        """
        bound = self.log_bound

        def step_filter(x, step):
            if step_limit is not None:
                largest = float(np.max(np.abs(step)))
                if largest > step_limit:
                    step = step * (step_limit / largest)
            if self.kind == "lame_log":
                step = np.clip(x + step, -bound, bound) - x
            return step

        return step_filter
