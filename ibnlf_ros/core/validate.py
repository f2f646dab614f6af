"""Small eager validators shared by the parameter dataclasses: errors name the field."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .errors import NonFiniteInputError, ParameterError, ShapeError

__all__ = ['axis_vector', 'positive_vector', 'finite_array']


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


def finite_array(name: str, value, shape: Sequence[int]) -> np.ndarray:
    """Check an input array's trailing shape and finiteness; used on the hot path."""
    arr = np.asarray(value, dtype=float)
    if arr.shape[-len(shape):] != tuple(shape):
        raise ShapeError(f'{name} must have shape (..., {", ".join(map(str, shape))}), '
                         f'got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise NonFiniteInputError(f'{name} must be finite, got {arr.tolist()}')
    return arr
