"""Early, named checks of user input (shapes, finiteness, signs)."""

from __future__ import annotations

import math
import numbers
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
    if not np.isfinite(arr).all():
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
    if not np.isfinite(arr).all():
        raise error(f"`{name}` must be finite.")
    return np.ascontiguousarray(arr)


def is_real(value: object) -> bool:
    """Whether `value` is a real number: an int or float (numpy's too, or a 0-d real array), not a bool or a string."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, numbers.Real):
        return True
    return isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf"


def finite_scalar(value: object, name: str, *, error: type[ValueError] = SettingsError) -> float:
    """Return `value` as a finite float (a bool, a string or ``None`` is refused)."""
    if not is_real(value):
        raise error(f"`{name}` must be a real number, got {value!r}.")
    x = float(value)  # type: ignore[arg-type]
    if not math.isfinite(x):
        raise error(f"`{name}` must be finite, got {x}.")
    return x


def real(value: object, name: str, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
         hi_open: bool = False, unit: str = "", error: type[ValueError] = SettingsError) -> float:
    """Return `value` as a finite float in the interval ``lo <= x <= hi`` (``<`` where open; ``None``: unbounded)."""
    x = finite_scalar(value, name, error=error)
    u = f" [{unit}]" if unit else ""
    if lo is not None and (x <= lo if lo_open else x < lo):
        raise error(f"`{name}` must be {'>' if lo_open else '>='} {lo:g}{u}, got {x}.")
    if hi is not None and (x >= hi if hi_open else x > hi):
        raise error(f"`{name}` must be {'<' if hi_open else '<='} {hi:g}{u}, got {x}.")
    return x


def optional_real(value: object, name: str, **bounds: object) -> float | None:
    """``None``, or :func:`real` with the same bounds."""
    return None if value is None else real(value, name, **bounds)  # type: ignore[arg-type]


def integer(value: object, name: str, *, lo: int | None = None, hi: int | None = None,
            error: type[ValueError] = SettingsError) -> int:
    """Return `value` as an int in ``[lo, hi]``; a bool, a float (even ``2.0``), NaN or inf is refused."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Integral, np.integer)):
        raise error(f"`{name}` must be an integer, got {value!r}.")
    k = int(value)
    if lo is not None and k < lo:
        raise error(f"`{name}` must be an integer >= {lo}, got {k}.")
    if hi is not None and k > hi:
        raise error(f"`{name}` must be an integer <= {hi}, got {k}.")
    return k


def optional_integer(value: object, name: str, **bounds: object) -> int | None:
    """``None``, or :func:`integer` with the same bounds."""
    return None if value is None else integer(value, name, **bounds)  # type: ignore[arg-type]


def boolean(value: object, name: str, *, error: type[ValueError] = SettingsError) -> bool:
    """Return `value` as a bool; only ``True``/``False`` (numpy's too) are accepted, not ``0``, ``1`` or ``0.5``."""
    if not isinstance(value, (bool, np.bool_)):
        raise error(f"`{name}` must be True or False, got {value!r}.")
    return bool(value)


def text(value: object, name: str, *, empty: bool = True, error: type[ValueError] = SettingsError) -> str:
    """Check that `value` is a string (non-empty unless `empty`)."""
    if not isinstance(value, str) or (not empty and not value):
        raise error(f"`{name}` must be a {'' if empty else 'non-empty '}string, got {value!r}.")
    return value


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
    """Check that `value` is one of `choices` (strings)."""
    if not isinstance(value, str) or value not in choices:
        raise error(f"`{name}` must be one of {tuple(choices)}, got {value!r}.")
    return value
