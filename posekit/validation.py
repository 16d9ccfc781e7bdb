"""Checks at posekit's boundary: coerce user input to float64 arrays or say what is wrong.

Each checker returns the coerced array (pytransform3d's ``check_matrix`` style) and raises
:class:`~posekit.errors.InvalidInputError` with a message of the form
``Expected nose to have shape (..., 3), got (4, 2).``; for a batch it names the first
offending index.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from posekit.errors import InvalidInputError

__all__ = [
    "as_float_array",
    "check_finite",
    "check_int",
    "check_number",
    "check_positive",
    "check_trailing_shape",
    "first_index",
    "where_text",
]

FloatArray = npt.NDArray[np.float64]


def first_index(mask: npt.NDArray[np.bool_]) -> tuple[int, ...]:
    """Return the index of the first true element of ``mask``."""
    flat = int(np.flatnonzero(mask)[0])
    return tuple(int(i) for i in np.unravel_index(flat, mask.shape))


def where_text(mask: npt.NDArray[np.bool_]) -> str:
    """Return `` at index i`` for the first true element of a batch mask, or ``""`` for a scalar."""
    if mask.ndim == 0:
        return ""
    index = first_index(mask)
    shown: object = index[0] if len(index) == 1 else index
    return f" at index {shown}"


def as_float_array(value: Any, name: str) -> FloatArray:
    """Convert ``value`` to a float64 array, or raise naming ``name``."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"Expected {name} to be an array of numbers, got {type(value).__name__}."
        ) from exc
    return array


def check_trailing_shape(array: FloatArray, name: str, trailing: tuple[int, ...]) -> FloatArray:
    """Check that ``array`` has shape ``(..., *trailing)``."""
    n = len(trailing)
    if array.ndim < n or array.shape[array.ndim - n :] != trailing:
        wanted = ", ".join(["..."] + [str(t) for t in trailing])
        raise InvalidInputError(f"Expected {name} to have shape ({wanted}), got {array.shape}.")
    return array


def check_finite(array: FloatArray, name: str, trailing_ndim: int) -> FloatArray:
    """Check that every element is finite; name the first batch index that is not."""
    finite = np.isfinite(array)
    if not finite.all():
        axes = tuple(range(array.ndim - trailing_ndim, array.ndim))
        bad = ~finite.all(axis=axes) if axes else ~finite
        raise InvalidInputError(
            f"Expected {name} to be finite, got NaN or inf{where_text(np.asarray(bad))}."
        )
    return array


def check_positive(value: float, name: str) -> float:
    """Check that a scalar is finite and strictly positive."""
    try:
        number = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"Expected {name} to be a number, got {value!r}.") from exc
    if not np.isfinite(number) or number <= 0.0:
        raise InvalidInputError(f"Expected {name} to be a finite number > 0, got {value!r}.")
    return number


def check_number(value: Any, name: str, low: float = -math.inf) -> float:
    """Check that a scalar is a finite number >= ``low`` (by default any finite number)."""
    try:
        number = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"Expected {name} to be a number, got {value!r}.") from exc
    if not (math.isfinite(number) and number >= low):
        bound = "" if low == -math.inf else f" >= {low:g}"
        raise InvalidInputError(f"Expected {name} to be a finite number{bound}, got {value!r}.")
    return number


def check_int(value: Any, name: str, low: int, high: int | None = None) -> int:
    """Check that a scalar is an integer (not a bool) in ``low..high``."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if not ok or value < low or (high is not None and value > high):
        wanted = f">= {low}" if high is None else f"in {low}..{high}"
        raise InvalidInputError(f"Expected {name} to be an integer {wanted}, got {value!r}.")
    return int(value)


#: Largest deviation from orthonormality (max-abs of ``R^T R - I``) and from ``det R = 1``
#: that a rotation matrix may have (``Orientation.from_matrix``, ``Transform``).
MATRIX_TOLERANCE = 1e-6


def check_rotation(matrix: FloatArray, name: str) -> FloatArray:
    """Check that ``matrix`` (``(..., 3, 3)``) holds finite rotation matrices."""
    check_trailing_shape(matrix, name, (3, 3))
    check_finite(matrix, name, 2)
    gram = np.matmul(np.swapaxes(matrix, -1, -2), matrix)
    off = np.abs(gram - np.eye(3)).max(axis=(-2, -1))
    bad = off > MATRIX_TOLERANCE
    if bad.any():
        raise InvalidInputError(
            f"Expected {name} to be orthonormal within {MATRIX_TOLERANCE:g}, got "
            f"max |R^T R - I| = {off[bad].flat[0]:.3g}{where_text(np.asarray(bad))}."
        )
    det = np.linalg.det(matrix)
    bad = np.abs(det - 1.0) > MATRIX_TOLERANCE
    if bad.any():
        raise InvalidInputError(
            f"Expected {name} to have determinant 1 (a rotation, not a reflection), got "
            f"{det[bad].flat[0]:.6g}{where_text(np.asarray(bad))}."
        )
    return matrix
