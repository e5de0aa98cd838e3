"""Argument checks at the Python edge: done once, before any work, with messages that say
what was expected and what was given."""

from __future__ import annotations

import numbers

import numpy as np


def as_rows(value, name, *, width=3):
    """``value`` as a C-contiguous ``(n, width)`` float64 array.

    Any real numeric dtype (float16/32/64, signed or unsigned ints) and nested sequences are
    accepted; complex, bool, object and string data raise `TypeError`, a wrong shape raises
    `ValueError`.
    """
    if value is None:
        raise TypeError(f"{name} must be an (n, {width}) array of numbers, got None")
    try:
        array = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise ValueError(f"{name} must be an (n, {width}) array of numbers: {exc}") from None
    if array.dtype == object:
        try:
            array = array.astype(np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"{name} must hold numbers, got an array of Python objects") from None
    kind = array.dtype.kind
    if kind not in "fiu":
        described = {"b": "bool", "c": "complex", "U": "str", "S": "bytes", "M": "datetime", "m": "timedelta"}
        raise TypeError(
            f"{name} must be a real numeric array (float or int), got dtype {array.dtype}"
            f" ({described.get(kind, kind)})"
        )
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{name} must have shape (n, {width}), got shape {array.shape}")
    return np.ascontiguousarray(array, dtype=np.float64)


def as_vector(value, name, length):
    """``value`` as a contiguous ``(length,)`` float64 array of finite numbers."""
    array = np.asarray(value)
    if array.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a real numeric array, got dtype {array.dtype}")
    if array.shape != (length,):
        raise ValueError(f"{name} must have shape ({length},), got shape {array.shape}")
    array = np.ascontiguousarray(array, dtype=np.float64)
    bad = ~np.isfinite(array)
    if bad.any():
        raise ValueError(f"{name} has {int(bad.sum())} non-finite value(s); the first is index {int(np.argmax(bad))}")
    return array


def positive_int(value, name, *, minimum=1):
    """``value`` as an int ``>= minimum`` (bools and floats are refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def non_negative_float(value, name):
    """``value`` as a finite float ``>= 0``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value}")
    return value


def choice(value, name, options):
    """``value`` if it is one of ``options``."""
    if not isinstance(value, str) or value not in options:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, options))}; got {value!r}")
    return value
