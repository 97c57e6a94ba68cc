"""How many threads OpenBLAS may use while fenics-face fits or plays a face.

The fit's linear algebra is sparse factorizations and their back-substitutions, whose
dense blocks are small: a second BLAS thread costs more in synchronization than it gains
(the shipped demo ran 1.4x longer with two threads than with one; docs/results.md,
2026-12-19). So the optimizer and playback run with one BLAS thread, unless the user chose
a number (``OPENBLAS_NUM_THREADS`` or ``OMP_NUM_THREADS`` in the environment), which is
kept. The count is set through OpenBLAS's own ``openblas_set_num_threads`` in the process's
one OpenBLAS (numpy's, PETSc's and the solvers' BLAS, as Debian links them); with another
BLAS nothing is changed.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
from contextlib import contextmanager

_ENVIRONMENT = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
_UNSET = object()
_library = _UNSET


def openblas():
    """The loaded OpenBLAS (ctypes), or None when this process has none."""
    global _library
    if _library is _UNSET:
        _library = None
        import numpy  # noqa: F401  (loads the BLAS numpy and PETSc share)
        for name in ("libopenblas.so.0", ctypes.util.find_library("openblas")):
            if not name:
                continue
            try:
                lib = ctypes.CDLL(name, mode=ctypes.RTLD_GLOBAL)
                lib.openblas_get_num_threads.restype = ctypes.c_int
                lib.openblas_set_num_threads.argtypes = [ctypes.c_int]
            except (OSError, AttributeError):
                continue
            _library = lib
            break
    return _library


def chosen_by_user() -> bool:
    """Whether the environment sets the BLAS thread count."""
    return any(os.environ.get(name, "").strip() for name in _ENVIRONMENT)


@contextmanager
def single_threaded_blas():
    """One OpenBLAS thread inside the block (module docstring), restored after it; also a
    decorator (``@single_threaded_blas()``)."""
    lib = None if chosen_by_user() else openblas()
    if lib is None:
        yield
        return
    before = int(lib.openblas_get_num_threads())
    lib.openblas_set_num_threads(1)
    try:
        yield
    finally:
        lib.openblas_set_num_threads(before)
