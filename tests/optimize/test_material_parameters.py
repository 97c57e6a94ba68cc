"""The material unknowns (fenics_face.optimize.material_parameters) and the material map over them.

soft_tissue: every p, however large, gives mu within the bound of its start and nu inside
its range (the map cannot leave soft tissue); p -> material -> p is the identity; the
derivatives pass a Taylor test; and the material map (dR/dmu, dR/dlambda chained with
them, through K^-1) passes the order-2 Taylor test and the adjoint test.
"""
from __future__ import annotations

import numpy as np
import pytest

from box_face_problem import smooth_log_material
from fenics_face.errors import InputError
from fenics_face.fem.model import Material
from fenics_face.optimize.material_parameters import MaterialParameters
from taylor import TAYLOR_EPS, assert_adjoint, assert_taylor_order_two

MU0, LAM0 = 60e3 / 2.8, 60e3 * 0.4 / (1.4 * 0.2)        # E = 60 kPa, nu = 0.4
OT = np.arange(0, 40, 2)


def params(**kw):
    return MaterialParameters(Material(np.full(40, MU0), np.full(40, LAM0)), OT, **kw)


def test_soft_tissue_never_leaves_its_range():
    mp = params(kind="soft_tissue", bound=10.0, nu_range=(0.3, 0.49))
    rng = np.random.default_rng(1)
    for scale in (0.1, 3.0, 50.0):
        m = mp.material(scale * rng.standard_normal(mp.size))
        nu = m.lam / (2 * (m.lam + m.mu))
        # (tanh saturates to 1 in floating point for |q| > 19: the bound itself, not beyond)
        assert np.all(m.mu[OT] / MU0 <= 10.0 * (1 + 1e-14)) and np.all(m.mu[OT] / MU0 >= 0.1 * (1 - 1e-14))
        assert np.all(nu[OT] >= 0.3) and np.all(nu[OT] <= 0.49)
        keep = np.setdiff1d(np.arange(40), OT)
        np.testing.assert_array_equal(m.mu[keep], MU0)    # tets outside the set keep their material


@pytest.mark.parametrize("kind", ["lame_log", "soft_tissue"])
def test_round_trip_and_start(kind):
    mp = params(kind=kind)
    p0 = mp.of_material(mp.initial)
    m0 = mp.material(p0)
    np.testing.assert_allclose(m0.mu, MU0, rtol=1e-13)
    np.testing.assert_allclose(m0.lam, LAM0, rtol=1e-13)
    p = p0 + 0.7 * np.random.default_rng(2).standard_normal(mp.size)
    np.testing.assert_allclose(mp.of_material(mp.material(p)), p, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("kind", ["lame_log", "soft_tissue"])
def test_derivatives_taylor_order_two(kind):
    mp = params(kind=kind)
    rng = np.random.default_rng(3)
    p0 = mp.of_material(mp.initial) + 0.5 * rng.standard_normal(mp.size)
    v = 0.3 * rng.standard_normal(mp.size)
    dmu_da, dlam_da, dmu_db, dlam_db = mp.derivatives(p0)
    k = len(OT)
    d_mu = dmu_da * v[:k] + dmu_db * v[k:]
    d_lam = dlam_da * v[:k] + dlam_db * v[k:]
    m0 = mp.material(p0)
    rem = []
    for eps in TAYLOR_EPS:
        m = mp.material(p0 + eps * v)
        rem.append(np.linalg.norm(np.concatenate([m.mu[OT] - m0.mu[OT] - eps * d_mu,
                                                  m.lam[OT] - m0.lam[OT] - eps * d_lam])))
    rem = np.array(rem)
    orders = np.log(rem[:-1] / rem[1:]) / np.log(2.0)
    assert orders.min() >= 1.9, (rem, orders)


@pytest.mark.parametrize("kw", [dict(kind="soft"), dict(bound=1.0), dict(nu_range=(0.3, 0.5)),
                                dict(nu_range=(0.45, 0.42)), dict(kind="soft_tissue", nu_range=(0.41, 0.49))])
def test_bad_settings_are_refused(kw):
    with pytest.raises(InputError):
        params(**kw)


def test_material_map_with_soft_tissue_taylor_order_two_and_adjoint(loaded_scene):  # noqa: F811
    problem, _ = loaded_scene
    problem.materials = MaterialParameters(problem.initial_material, problem.optimized_tets,
                                           kind="soft_tissue", bound=10.0, nu_range=(0.3, 0.49))
    residual, jacobian = problem.material_map()
    # smooth O(0.2) changes of both parameters, as in the log-Lame test
    p0 = problem.materials.of_material(problem.initial_material) + smooth_log_material(problem)
    r0 = residual(p0)
    J = jacobian(p0)
    q, Jq = assert_adjoint(J, 31)
    assert np.abs(Jq).max() > 0
    v = 0.2 * np.random.default_rng(32).standard_normal(len(p0))
    # (the Newton floor here is ~1e-11 of |r|, far below the eps range's smallest remainder)
    assert_taylor_order_two(residual, p0, r0, v, J.matvec(v), 1e-13 * np.linalg.norm(r0))
