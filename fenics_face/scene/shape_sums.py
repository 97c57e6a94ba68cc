"""A target's positions from its [targets] value: one array, or a sum of source shapes.

A scene's ``[targets]`` value is either the name of one array (the target's positions are
that array) or a list of source-shape names ``[S_1, ..., S_k]``; the target is then

    neutral + sum_i (S_i - neutral)

with ``neutral`` the file's array of that name (ICT FaceKit combines its shapes so:
``jawOpen + mouthClose`` is the jaw open with the lips held together). The same rule gives
a target's sculpted lower teeth from the teeth arrays (``prefix = "lower_teeth_"``: keys
``lower_teeth_neutral``, ``lower_teeth_S``).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["NEUTRAL", "shape_names", "shape_sum"]

#: The array every source shape is relative to.
NEUTRAL = "neutral"


def shape_names(value, where: str) -> str | tuple[str, ...]:
    """A [targets] value checked: a string, or a non-empty list of distinct shape names.

    Parameters
    ----------
    value
        The value as read from the TOML file.
    where : str
        Names the setting in errors (file, section and key).

    Returns
    -------
    str or tuple of str
        The array's name, or the source shapes' names in order.

    Raises
    ------
    InputError
        Neither a string nor a non-empty list of distinct non-empty strings.
    """
    if isinstance(value, str):
        return value
    if not isinstance(value, list) or not value or not all(isinstance(s, str) and s for s in value):
        raise InputError(where, f"must be a string (an array name) or a non-empty list of source-shape names, "
                                f"got {value!r}")
    repeated = sorted({s for s in value if value.count(s) > 1})
    if repeated:
        raise InputError(where, f"names source shape {repeated[0]!r} more than once")
    return tuple(value)


def _array(arrays: dict, key: str, file, where: str, shape=None) -> np.ndarray:
    if key not in arrays:
        raise InputError(where, f"{file} has no array {key!r} (it has {', '.join(sorted(arrays))})")
    a = np.asarray(arrays[key])
    if a.ndim != 2 or a.shape[1] != 3 or not np.issubdtype(a.dtype, np.number):
        raise InputError(where, f"array {key!r} of {file} must be a numeric (n, 3) array, got {a.shape} {a.dtype}")
    if shape is not None and a.shape != shape:
        raise InputError(where, f"array {key!r} of {file} has shape {a.shape}, {NEUTRAL!r} has {shape}")
    return a.astype(np.float64)


def shape_sum(arrays: dict, names: str | tuple[str, ...], *, file, where: str, prefix: str = "") -> np.ndarray:
    """The positions a [targets] value names, in the arrays' units.

    Parameters
    ----------
    arrays : dict
        The file's arrays by name.
    names : str or tuple of str
        ``shape_names``' result: one array's name, or source shapes to sum.
    file : path or str
        The file the arrays came from (for messages).
    where : str
        Names the setting in errors (file, section and key).
    prefix : str
        Prepended to every array name (``"lower_teeth_"`` for the lower teeth).

    Returns
    -------
    array
        The named array as stored (the caller checks it), or ``neutral + sum_i (S_i - neutral)``
        (float64).

    Raises
    ------
    InputError
        A missing or misshapen array; a list without a ``neutral`` array in the file.
    """
    if isinstance(names, str):
        if prefix + names not in arrays:
            raise InputError(where, f"{file} has no array {prefix + names!r} (it has {', '.join(sorted(arrays))})")
        return arrays[prefix + names]
    if prefix + NEUTRAL not in arrays:
        raise InputError(where, f"a list of source shapes is relative to the neutral, and {file} has no array "
                                f"{prefix + NEUTRAL!r} (target = neutral + sum(S - neutral))")
    neutral = _array(arrays, prefix + NEUTRAL, file, where)
    out = neutral.copy()
    for name in names:
        out += _array(arrays, prefix + name, file, where, neutral.shape) - neutral
    return out
