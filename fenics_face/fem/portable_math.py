"""Elementwise exp, log, tanh, ... with the same last bit on every CPU.

NumPy chooses its kernels for exp, log, tanh, cosh, arctanh, cbrt and power when it is
imported, by what the CPU offers: vectorized AVX-512 ones where the CPU has AVX-512, the
C library's functions elsewhere. The two round differently in the last bit (a quarter to
a third of random arguments), and a fit takes thousands of steps through such values, so
that bit grew into a 0.2 % difference in the fitted errors between two x86-64 CPUs
(docs/results.md).
These functions call the C library's function (through Python's ``math``) on each element
instead, as NumPy does on a CPU without AVX-512: the same values on every machine with the
same C library, at about 60 ns per element.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike


def elementwise(fn: Callable[[float], float], x: ArrayLike) -> np.ndarray:
    """``fn`` applied to each element of ``x``.

    Parameters
    ----------
    fn : callable
        A function of one Python float returning a float.
    x : array_like
        The arguments.

    Returns
    -------
    numpy.ndarray
        float64, of the shape of ``x``.
    """
    x = np.asarray(x, dtype=np.float64)
    return np.fromiter(map(fn, x.ravel().tolist()), dtype=np.float64, count=x.size).reshape(x.shape)


def _overflow_to_inf(fn):
    def guarded(v):
        try:
            return fn(v)
        except OverflowError:
            return math.inf
    return guarded


def _log_of(v):
    if v > 0.0:
        return math.log(v)
    return -math.inf if v == 0.0 else math.nan


def _atanh_of(v):
    if -1.0 < v < 1.0:
        return math.atanh(v)
    return math.copysign(math.inf, v) if abs(v) == 1.0 else math.nan


_EXP = _overflow_to_inf(math.exp)
_COSH = _overflow_to_inf(math.cosh)


def exp(x: ArrayLike) -> np.ndarray:
    """e**x per element (inf on overflow, as numpy.exp).

    Parameters
    ----------
    x : array_like
        The arguments.

    Returns
    -------
    numpy.ndarray
        float64, of the shape of ``x``.
    """
    return elementwise(_EXP, x)


def log(x: ArrayLike) -> np.ndarray:
    """The natural logarithm per element (-inf at 0, nan below, as numpy.log).

    Parameters
    ----------
    x : array_like
        The arguments.

    Returns
    -------
    numpy.ndarray
        float64, of the shape of ``x``.
    """
    return elementwise(_log_of, x)


def tanh(x: ArrayLike) -> np.ndarray:
    """tanh per element.

    Parameters
    ----------
    x : array_like
        The arguments.

    Returns
    -------
    numpy.ndarray
        float64, of the shape of ``x``.
    """
    return elementwise(math.tanh, x)


def cosh(x: ArrayLike) -> np.ndarray:
    """cosh per element (inf on overflow, as numpy.cosh).

    Parameters
    ----------
    x : array_like
        The arguments.

    Returns
    -------
    numpy.ndarray
        float64, of the shape of ``x``.
    """
    return elementwise(_COSH, x)


def arctanh(x: ArrayLike) -> np.ndarray:
    """artanh per element (+-inf at +-1, nan beyond, as numpy.arctanh).

    Parameters
    ----------
    x : array_like
        The arguments.

    Returns
    -------
    numpy.ndarray
        float64, of the shape of ``x``.
    """
    return elementwise(_atanh_of, x)


def cbrt(x: ArrayLike) -> np.ndarray:
    """The real cube root per element.

    Parameters
    ----------
    x : array_like
        The arguments.

    Returns
    -------
    numpy.ndarray
        float64, of the shape of ``x``.
    """
    return elementwise(math.cbrt, x)
