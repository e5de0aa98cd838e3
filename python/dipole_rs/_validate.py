"""Argument checks at the Python edge: done once, before any work, with messages that say
what was expected and what was given.

Every check raises `TypeError` for a value of the wrong kind (a string where a number is
expected, complex or bool data, ...) and `ValueError` for a value of the right kind that is
out of range (wrong shape, NaN/inf, a negative count, ...). Nothing else escapes: numpy's
`OverflowError` on huge Python ints, for instance, becomes a `ValueError` with the name of the
argument.
"""

from __future__ import annotations

import numbers

import numpy as np

#: Largest count accepted by `positive_int` (the Rust core takes 64-bit sizes).
MAX_INT = 2**63 - 1

_KIND_NAMES = {
    "b": "bool",
    "c": "complex",
    "U": "str",
    "S": "bytes",
    "M": "datetime",
    "m": "timedelta",
    "V": "structured/void",
    "O": "Python objects",
}


def _is_real_scalar(value):
    """A real number that is not a bool (bools are integers to Python, not coordinates)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _numeric_array(value, name, shape_text):
    """``value`` as a numpy array of real numbers (any real dtype), or TypeError/ValueError."""
    if value is None:
        raise TypeError(f"{name} must be an array of numbers {shape_text}, got None")
    if isinstance(value, (str, bytes)):
        raise TypeError(f"{name} must be an array of numbers {shape_text}, got {type(value).__name__} {value!r:.40}")
    try:
        array = np.asarray(value)
    except Exception as exc:  # ragged lists, ints too large for any dtype, broken __array__
        raise ValueError(f"{name} must be an array of numbers {shape_text}: {exc}") from None
    if array.dtype == object:
        # np.asarray(...).astype(float) would quietly parse strings ("1.5") and bools; only
        # real numbers are accepted, element by element (object arrays are slow anyway).
        flat = array.ravel()
        ok = np.fromiter((_is_real_scalar(v) for v in flat), dtype=bool, count=flat.size)
        if not ok.all():
            first = int(np.argmin(ok))
            bad = flat[first]
            raise TypeError(
                f"{name} must hold real numbers, got {type(bad).__name__} {bad!r:.40} at flat index {first}"
            )
        try:
            array = array.astype(np.float64)
        except (OverflowError, ValueError, TypeError) as exc:  # e.g. 10**400
            raise ValueError(f"{name} holds a number too large for float64: {exc}") from None
    kind = array.dtype.kind
    if kind not in "fiu":
        raise TypeError(
            f"{name} must be a real numeric array (float or int), got dtype {array.dtype}"
            f" ({_KIND_NAMES.get(kind, kind)})"
        )
    return array


def _check_finite(array, name, what):
    bad = ~np.isfinite(array)
    if bad.ndim > 1:
        bad = bad.any(axis=tuple(range(1, bad.ndim)))
    if bad.any():
        raise ValueError(
            f"{name}: {int(bad.sum())} {what} have non-finite values (NaN or inf); "
            f"the first is index {int(np.argmax(bad))}"
        )


def as_rows(value, name, *, width=3):
    """``value`` as a C-contiguous ``(n, width)`` float64 array of finite numbers.

    Any real numeric dtype (float16/32/64, signed or unsigned ints), nested lists/tuples,
    non-contiguous views and read-only arrays are accepted (a copy is made when needed; the
    input is never modified). Complex, bool, object-of-non-numbers, str and other dtypes raise
    `TypeError`; a wrong shape or NaN/inf values raise `ValueError` (the message gives the
    number of bad rows and the first one's index).
    """
    array = _numeric_array(value, name, f"of shape (n, {width})")
    if array.shape == (0,):  # `[]`: no rows at all
        array = array.reshape(0, width)
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{name} must have shape (n, {width}), got shape {array.shape}")
    with np.errstate(over="ignore"):  # float128 or huge ints -> inf is reported just below
        array = np.ascontiguousarray(array, dtype=np.float64)
    _check_finite(array, name, "row(s)")
    return array


def as_vector(value, name, length):
    """``value`` as a contiguous ``(length,)`` float64 array of finite numbers."""
    array = _numeric_array(value, name, f"of shape ({length},)")
    if array.shape != (length,):
        raise ValueError(f"{name} must have shape ({length},), got shape {array.shape}")
    with np.errstate(over="ignore"):
        array = np.ascontiguousarray(array, dtype=np.float64)
    _check_finite(array, name, "value(s)")
    return array


def unit_rows(normals, n, name="normals"):
    """``normals`` as (n, 3) float64 unit rows: `n` rows (those of the points), none of zero
    length."""
    normals = as_rows(normals, name)
    if len(normals) != n:
        raise ValueError(f"{name} has {len(normals)} rows but points has {n}")
    length = np.linalg.norm(normals, axis=1)
    zero = ~(length > 0)
    if n and zero.any():
        raise ValueError(f"{name}: {int(zero.sum())} row(s) have zero length; the first is index {int(np.argmax(zero))}")
    return normals / length[:, None] if n else normals


def scaled_rows(vectors):
    """(m, 3) float rows each divided by its largest absolute component, so that their norms
    do not overflow (rows near the float limits), with those largest components and whether
    each row is usable (finite and not zero; the others are left as they are)."""
    largest = np.max(np.abs(vectors), axis=1)
    usable = np.isfinite(largest) & (largest > 0)
    return vectors / np.where(usable, largest, 1.0)[:, None], largest, usable


def positive_int(value, name, *, minimum=1, maximum=MAX_INT):
    """``value`` as an int in ``[minimum, maximum]`` (bools and floats are refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r:.40}")
    value = int(value)
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    if value > maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {value}")
    return value


def non_negative_float(value, name, *, below=None):
    """``value`` as a finite float ``>= 0`` (and ``< below`` when given)."""
    if not _is_real_scalar(value):
        raise TypeError(f"{name} must be a number, got {type(value).__name__} {value!r:.40}")
    try:
        value = float(value)
    except OverflowError:  # an int like 10**400
        raise ValueError(f"{name} must be a finite number >= 0, got an int too large for a float") from None
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value}")
    if below is not None and not value < below:
        raise ValueError(f"{name} must be < {below}, got {value}")
    return value


def unit_interval(value, name):
    """``value`` as a float in ``[0, 1]``."""
    value = non_negative_float(value, name)
    if value > 1:
        raise ValueError(f"{name} must be in [0, 1], got {value}")
    return value


def choice(value, name, options):
    """``value`` if it is one of ``options`` (TypeError for a non-string, ValueError for an
    unknown string)."""
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a string, one of {', '.join(map(repr, options))}; got {value!r:.40}")
    if value not in options:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, options))}; got {value!r}")
    return value
