"""Validation of the numbers a frame definition carries, written once for the whole project.

Each check raises :class:`~rfm_server.frames.errors.InvalidDefinitionError` naming the quantity
(``what``) and the offending value; nothing is clamped or rounded.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rfm_server.frames import errors

__all__ = ["float_array", "vec3", "finite", "integer", "is_single_bit", "single_bit_levels"]


def float_array(value: Any, what: str, expected: str = "numbers") -> np.ndarray:
    """``value`` as a float64 array (any shape); refuses what numpy cannot read as numbers
    (strings, ragged lists, None) naming ``what`` and the ``expected`` form."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise errors.InvalidDefinitionError(f"{what} must be {expected}, got {value!r:.200}", field=what) from None


def vec3(value: Any, what: str) -> np.ndarray:
    """``value`` as a finite float64 array of shape (3,)."""
    arr = float_array(value, what, "3 numbers")
    if arr.shape != (3,):
        raise errors.InvalidDefinitionError(f"{what} must have 3 components, got shape {arr.shape}", field=what)
    if not np.all(np.isfinite(arr)):
        raise errors.InvalidDefinitionError(f"{what} has non-finite components: {arr.tolist()}", field=what)
    return arr


def finite(value: Any, what: str) -> float:
    """``value`` as a finite Python float."""
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        raise errors.InvalidDefinitionError(f"{what} must be a number, got {value!r}", field=what) from None
    if not math.isfinite(x):
        raise errors.InvalidDefinitionError(f"{what} must be finite, got {x!r}", field=what)
    return x


def integer(value: Any, what: str, minimum: int) -> int:
    """``value`` as a Python int of at least ``minimum``; refuses a fraction, not a rounding."""
    try:
        ok = int(value) == value and value >= minimum
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise errors.InvalidDefinitionError(f"{what} must be an integer >= {minimum}, got {value!r}", field=what)
    return int(value)


def is_single_bit(x: Any) -> np.ndarray:
    """True where ``x`` is +- a power of two (a single bit in the mantissa); exact (``frexp``)."""
    m, _ = np.frexp(np.abs(np.asarray(x, dtype=np.float64)))
    return m == 0.5


def single_bit_levels(value: Any, what: str) -> np.ndarray | None:
    """Critical levels (shape (3,)): positive single-bit powers of two, or None if not given."""
    if value is None:
        return None
    arr = vec3(value, what)
    if not np.all((arr > 0) & is_single_bit(arr)):
        raise errors.InvalidDefinitionError(f"{what} must be positive single-bit powers of two, got {arr.tolist()}",
                                     field=what)
    return arr
