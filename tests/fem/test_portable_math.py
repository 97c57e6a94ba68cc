"""fenics_face.fem.portable_math: the C library's values, element by element, whatever
kernels NumPy chose for this CPU.

Each function gives exactly ``math``'s value for every element (so the same bits on every
machine with the same C library), numpy's values where math would raise, and the shape of
its argument. And the material map and the kernel weights give the same bits with NumPy's
AVX-512 kernels switched off (NPY_DISABLE_CPU_FEATURES) as with them, where NumPy's own
exp, tanh and power differ in the last bit for a third of the arguments.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fenics_face.fem import portable_math as pm

CASES = [  # (function, math's, arguments inside math's domain)
    (pm.exp, math.exp, lambda x: 5.0 * x),
    (pm.log, math.log, lambda x: np.exp(3.0 * x)),
    (pm.tanh, math.tanh, lambda x: 4.0 * x),
    (pm.cosh, math.cosh, lambda x: 4.0 * x),
    (pm.arctanh, math.atanh, lambda x: np.tanh(x)),
    (pm.cbrt, math.cbrt, lambda x: 7.0 * x),
]


@pytest.mark.parametrize("fn, reference, domain", CASES, ids=[c[1].__name__ for c in CASES])
def test_each_element_is_the_c_library_value(fn, reference, domain):
    x = domain(np.random.default_rng(3).standard_normal((40, 25)))
    y = fn(x)
    assert y.shape == x.shape and y.dtype == np.float64
    expected = np.array([reference(v) for v in x.ravel().tolist()]).reshape(x.shape)
    np.testing.assert_array_equal(y, expected)
    np.testing.assert_allclose(y, getattr(np, fn.__name__)(x), rtol=4 * np.finfo(float).eps, atol=0)
    assert fn(np.float64(0.5)).shape == ()


def test_outside_math_domain_as_numpy():
    with np.errstate(all="ignore"):
        for fn, x in ((pm.exp, [1000.0, -1000.0]), (pm.cosh, [1000.0, -1000.0]), (pm.log, [0.0, -1.0]),
                      (pm.arctanh, [1.0, -1.0, 2.0])):
            np.testing.assert_array_equal(fn(x), getattr(np, fn.__name__)(np.array(x)))
    np.testing.assert_array_equal(pm.elementwise(lambda v: (1.0 - v) ** 4, [0.25, 2.0]), [0.75 ** 4, 1.0])


_PROBE = r"""
import json, sys
import numpy as np
from fenics_face.fem.model import Material
from fenics_face.optimize.material_parameters import MaterialParameters
from fenics_face.forms.control import wendland_c2
from fenics_face.fem import portable_math as pm

rng = np.random.default_rng(11)
p = 3.0 * rng.standard_normal(2 * 500)
out = {}
for kind in ("soft_tissue", "lame_log"):
    mp = MaterialParameters(Material(np.full(600, 21e3), np.full(600, 86e3)), np.arange(500), kind=kind, bound=10.0)
    m = mp.material(p)
    out[kind] = [m.mu.tobytes().hex(), m.lam.tobytes().hex()] + [d.tobytes().hex() for d in mp.derivatives(p)]
    out[kind + " inverse"] = mp.of_material(m).tobytes().hex()
out["wendland"] = pm.elementwise(wendland_c2, rng.uniform(0, 1, 2000)).tobytes().hex()
json.dump(out, sys.stdout)
"""


def _probe(env_extra):
    # a process of its own, also when this test runs under mpirun (no MPI variables passed on)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OMPI_", "PMIX_", "PMI_", "HYDRA_"))}
    env.update(env_extra)
    root = Path(__file__).resolve().parents[2]
    run = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, cwd=root,
                         check=True)
    return json.loads(run.stdout)


def test_material_map_and_kernel_do_not_depend_on_numpy_cpu_kernels():
    from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    avx512 = [f for f in __cpu_dispatch__ if f.startswith("AVX512") and __cpu_features__.get(f)]
    with_them = _probe({})
    without = _probe({"NPY_DISABLE_CPU_FEATURES": " ".join(avx512)} if avx512 else {})
    assert with_them == without
