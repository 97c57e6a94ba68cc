"""Settings values checked against their kind (the scene file's and the formulation's).

One rule for every setting read from a file or given in code: a string is a string, a
bool is ``true``/``false``, an integer is not a float (nor a bool), a number (an integer is
accepted) becomes a finite float; lists of strings and tables of name = integer as named.
"""
from __future__ import annotations

import math

from .errors import InputError

KINDS = ("str", "bool", "int", "float", "str_list", "int_table")


def is_number(value) -> bool:
    """Whether ``value`` is a finite int or float (a bool is not a number here)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def typed(source: str, value, kind: str):
    """``value`` checked against ``kind`` and converted (float: a finite float; str_list:
    a tuple; int_table: a dict of name -> int).

    Parameters
    ----------
    source : str
        Names the setting in the error, e.g. ``scene.toml: [flesh] thickness_m``.
    value
        The value as read (TOML) or given.
    kind : str
        One of ``KINDS``.

    Returns
    -------
    The checked value.

    Raises
    ------
    InputError
        When the value is not of that kind (or a number is not finite).
    """
    if kind == "str":
        if not isinstance(value, str):
            raise InputError(source, f"must be a string, got {type(value).__name__} {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise InputError(source, f"must be true or false, got {type(value).__name__} {value!r}")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(source, f"must be an integer, got {type(value).__name__} {value!r}")
        return value
    if kind == "str_list":
        if not isinstance(value, (list, tuple)) or not all(isinstance(x, str) for x in value):
            raise InputError(source, f"must be a list of strings, got {value!r}")
        return tuple(value)
    if kind == "int_table":   # a TOML table of name = integer
        if not isinstance(value, dict):
            raise InputError(source, f"must be a table of name = integer, got {type(value).__name__} {value!r}")
        return {k: typed(f"{source}.{k}", v, "int") for k, v in value.items()}
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(source, f"must be a number, got {type(value).__name__} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise InputError(source, f"must be finite, got {value!r}")
        return value
    raise AssertionError(kind)
