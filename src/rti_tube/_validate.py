"""Early, named checks of user input (shapes, finiteness, signs)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ._typing import ArrayLike, FloatArray
from .errors import ModelError, SettingsError


def as_vector(value: ArrayLike, name: str, size: int | None = None, *, error: type[ValueError] = ModelError) -> FloatArray:
    """Return `value` as a finite float64 vector, checking its length.

    Raises the given error class (a `ValueError`) naming `name` otherwise.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise error(f"`{name}` must be a numeric array, got {value!r}.") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise error(f"`{name}` must be a vector, got shape {arr.shape}.")
    if size is not None and arr.shape[0] != size:
        raise error(f"`{name}` must have length {size}, got {arr.shape[0]}.")
    if not np.all(np.isfinite(arr)):
        raise error(f"`{name}` must be finite, got {arr}.")
    return np.ascontiguousarray(arr)


def as_matrix(value: ArrayLike, name: str, shape: tuple[int, int] | None = None, *, error: type[ValueError] = ModelError) -> FloatArray:
    """Return `value` as a finite float64 matrix of the given shape."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise error(f"`{name}` must be a numeric array, got {value!r}.") from exc
    if arr.ndim != 2:
        raise error(f"`{name}` must be a matrix, got shape {arr.shape}.")
    if shape is not None and arr.shape != shape:
        raise error(f"`{name}` must have shape {shape}, got {arr.shape}.")
    if not np.all(np.isfinite(arr)):
        raise error(f"`{name}` must be finite.")
    return np.ascontiguousarray(arr)


def finite_scalar(value: object, name: str, *, error: type[ValueError] = SettingsError) -> float:
    """Return `value` as a finite float."""
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise error(f"`{name}` must be a real number, got {value!r}.") from exc
    if not math.isfinite(x):
        raise error(f"`{name}` must be finite, got {x}.")
    return x


def positive(value: object, name: str, *, unit: str = "", error: type[ValueError] = SettingsError) -> float:
    """Return `value` as a finite float > 0."""
    x = finite_scalar(value, name, error=error)
    if x <= 0.0:
        u = f" [{unit}]" if unit else ""
        raise error(f"`{name}` must be > 0{u}, got {x}.")
    return x


def nonnegative(value: object, name: str, *, unit: str = "", error: type[ValueError] = SettingsError) -> float:
    """Return `value` as a finite float >= 0."""
    x = finite_scalar(value, name, error=error)
    if x < 0.0:
        u = f" [{unit}]" if unit else ""
        raise error(f"`{name}` must be >= 0{u}, got {x}.")
    return x


def in_closed_interval(value: object, name: str, lo: float, hi: float, *, error: type[ValueError] = SettingsError) -> float:
    """Return `value` as a float in [lo, hi]."""
    x = finite_scalar(value, name, error=error)
    if not lo <= x <= hi:
        raise error(f"`{name}` must lie in [{lo}, {hi}], got {x}.")
    return x


def one_of(value: str, name: str, choices: Sequence[str], *, error: type[ValueError] = SettingsError) -> str:
    """Check that `value` is one of `choices`."""
    if value not in choices:
        raise error(f"`{name}` must be one of {tuple(choices)}, got {value!r}.")
    return value
