"""How fenics-face compiles its forms: DOLFINx's JIT with the flags below added."""
from __future__ import annotations

import dolfinx.fem
import ufl

from . import compat

#: Added to DOLFINx's C flags for the form kernels. FFCx writes a derivative such as that
#: of d**k once per component of grad u, as separate pow() calls; with errno semantics
#: GCC must keep every call, without them it computes each once. The values are
#: bit-identical (the same libm functions, called fewer times); the guarded residual
#: kernel runs ~2x faster.
KERNEL_EXTRA_CFLAGS = ("-fno-math-errno",)


def compile_form(expr: ufl.Form) -> dolfinx.fem.FormMetaClass:
    """A UFL form JIT-compiled with KERNEL_EXTRA_CFLAGS (cached by FFCx in ~/.cache/fenics).

    Parameters
    ----------
    expr : ufl.Form
        The form.

    Returns
    -------
    dolfinx.fem.FormMetaClass
        The compiled form.
    """
    return compat.compile_form(expr, KERNEL_EXTRA_CFLAGS)
