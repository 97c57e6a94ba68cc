"""How many threads OpenBLAS and OpenMP may use while fenics-face fits or plays a face.

The fit's linear algebra is sparse factorizations and their back-substitutions, whose
dense blocks are small: a second BLAS thread costs more in synchronization than it gains
(the shipped demo ran 1.4x longer with two threads than with one; docs/results.md,
2026-12-19). So the optimizer and playback run with one BLAS thread, unless the user chose
a number (``OPENBLAS_NUM_THREADS`` or ``OMP_NUM_THREADS`` in the environment), which is
kept. The count is set through OpenBLAS's own ``openblas_set_num_threads`` in the process's
one OpenBLAS (numpy's, PETSc's and the solvers' BLAS, as Debian links them); with another
BLAS nothing is changed.

CHOLMOD's supernodal factorization asks OpenMP for a team of 4 threads in its assembly
loops (a constant of its build), whatever the cores or ``OMP_NUM_THREADS`` say. On 2 cores
those threads mostly wait for each other: a refactorization of the forward benchmark's
tangent took 128 ms so, 41 ms with OpenMP's dynamic adjustment, which gives a team no more
threads than there are idle cores (``openmp_dynamic_teams``, set when a CHOLMOD
factorization is made, unless ``OMP_DYNAMIC`` or ``OMP_THREAD_LIMIT`` is set). Those loops
write disjoint entries, so the factor does not depend on the team's size.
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


_OPENMP_ENVIRONMENT = ("OMP_DYNAMIC", "OMP_THREAD_LIMIT")
_openmp = _UNSET


def openmp():
    """The process's GNU OpenMP runtime (ctypes; loaded with CHOLMOD), or None."""
    global _openmp
    if _openmp is _UNSET:
        _openmp = None
        for name in ("libgomp.so.1", ctypes.util.find_library("gomp")):
            if not name:
                continue
            try:
                lib = ctypes.CDLL(name, mode=ctypes.RTLD_GLOBAL)
                lib.omp_get_dynamic.restype = ctypes.c_int
                lib.omp_set_dynamic.argtypes = [ctypes.c_int]
            except (OSError, AttributeError):
                continue
            _openmp = lib
            break
    return _openmp


def openmp_dynamic_teams() -> bool:
    """OpenMP's dynamic adjustment of team sizes on (``omp_set_dynamic(1)``, for the
    calling thread, as OpenMP keeps it), unless the environment sets ``OMP_DYNAMIC`` or
    ``OMP_THREAD_LIMIT`` (module docstring). True when it is on."""
    lib = openmp()
    if lib is None:
        return False
    if not any(os.environ.get(name, "").strip() for name in _OPENMP_ENVIRONMENT):
        lib.omp_set_dynamic(1)
    return bool(lib.omp_get_dynamic())
