"""How many threads OpenBLAS and OpenMP may use while fenics-face fits or plays a face.

The fit's linear algebra is sparse factorizations and their back-substitutions, whose
dense blocks are small: a second BLAS thread costs more in synchronization than it gains
(the shipped demo runs longer with two threads than with one; the timings are in
docs/results.md). So the optimizer and playback run with one BLAS thread, unless the user
chose a number (``OPENBLAS_NUM_THREADS`` or ``OMP_NUM_THREADS`` in the environment), which is
kept. The count is set through OpenBLAS's own ``openblas_set_num_threads`` in the process's
one OpenBLAS (numpy's, PETSc's and the solvers' BLAS, as Debian links them); with another
BLAS nothing is changed.

CHOLMOD's supernodal factorization asks OpenMP for a team of 4 threads in its assembly
loops (a constant of its build), whatever the cores or ``OMP_NUM_THREADS`` say. On 2 cores
those threads mostly wait for each other (a refactorization of the forward benchmark's
tangent takes about three times as long as it does with fewer threads; the timings are in
docs/results.md). OpenMP's dynamic adjustment gives a team no more threads than there are
idle cores; ``openmp_dynamic_teams`` turns it on when a CHOLMOD factorization is made,
unless ``OMP_DYNAMIC`` or ``OMP_THREAD_LIMIT`` is set. Those loops write disjoint entries,
so the factor does not depend on the team's size.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
from collections.abc import Iterator
from contextlib import contextmanager

_ENVIRONMENT = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
_OPENMP_ENVIRONMENT = ("OMP_DYNAMIC", "OMP_THREAD_LIMIT")
_libraries: dict = {}


def _shared_library(soname: str, short: str, getter: str, setter: str):
    """The loaded shared library ``soname`` (or what find_library(``short``) names) through
    ctypes, with ``getter`` returning an int and ``setter`` taking one; None when this
    process cannot load one that has both. Looked up once."""
    if short not in _libraries:
        _libraries[short] = None
        for name in (soname, ctypes.util.find_library(short)):
            if not name:
                continue
            try:
                lib = ctypes.CDLL(name, mode=ctypes.RTLD_GLOBAL)
                getattr(lib, getter).restype = ctypes.c_int
                getattr(lib, setter).argtypes = [ctypes.c_int]
            except (OSError, AttributeError):
                continue
            _libraries[short] = lib
            break
    return _libraries[short]


def openblas() -> ctypes.CDLL | None:
    """The process's OpenBLAS.

    Returns
    -------
    ctypes.CDLL or None
        The loaded library; None when this process has none.
    """
    import numpy  # noqa: F401  (loads the BLAS numpy and PETSc share)
    return _shared_library("libopenblas.so.0", "openblas", "openblas_get_num_threads", "openblas_set_num_threads")


def openmp() -> ctypes.CDLL | None:
    """The process's GNU OpenMP runtime (loaded with CHOLMOD).

    Returns
    -------
    ctypes.CDLL or None
        The loaded library; None when this process has none.
    """
    return _shared_library("libgomp.so.1", "gomp", "omp_get_dynamic", "omp_set_dynamic")


def chosen_by_user() -> bool:
    """Whether the environment sets the BLAS thread count.

    Returns
    -------
    bool
        True when ``OPENBLAS_NUM_THREADS`` or ``OMP_NUM_THREADS`` is set (and not empty).
    """
    return any(os.environ.get(name, "").strip() for name in _ENVIRONMENT)


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """One OpenBLAS thread inside the block (module docstring), restored after it.

    Also a decorator (``@single_threaded_blas()``). Nothing changes when the user chose a
    thread count or the process has no OpenBLAS.

    Yields
    ------
    None
    """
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


def openmp_dynamic_teams() -> bool:
    """Turn on OpenMP's dynamic adjustment of team sizes (``omp_set_dynamic(1)``).

    For the calling thread, as OpenMP keeps it; unless the environment sets ``OMP_DYNAMIC``
    or ``OMP_THREAD_LIMIT`` (module docstring).

    Returns
    -------
    bool
        True when it is on.
    """
    lib = openmp()
    if lib is None:
        return False
    if not any(os.environ.get(name, "").strip() for name in _OPENMP_ENVIRONMENT):
        lib.omp_set_dynamic(1)
    return bool(lib.omp_get_dynamic())
