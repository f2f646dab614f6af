"""Small eager validators shared by the parameter dataclasses: errors name the field."""

from __future__ import annotations

import numpy as np

from .errors import ParameterError

__all__ = ['axis_vector', 'positive_vector']


def axis_vector(name: str, value, length: int = 3) -> np.ndarray:
    """Return ``value`` as a finite float vector of ``length``; scalars are broadcast."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f'{name} must be numbers, got {value!r}') from exc
    if arr.ndim == 0:
        arr = np.full(length, float(arr))
    if arr.shape != (length,):
        raise ParameterError(f'{name} must have length {length}, got length {arr.size}: {value!r}')
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f'{name} must be finite, got {arr.tolist()}')
    arr.setflags(write=False)
    return arr


def positive_vector(name: str, value, length: int = 3, allow_zero: bool = False) -> np.ndarray:
    arr = axis_vector(name, value, length)
    bad = arr < 0.0 if allow_zero else arr <= 0.0
    if np.any(bad):
        expected = '>= 0' if allow_zero else '> 0'
        raise ParameterError(f'{name} must be {expected} on every axis, got {arr.tolist()}')
    return arr

