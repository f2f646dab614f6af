"""Domain exceptions of the core. Each refines the builtin it specialises."""

from __future__ import annotations

__all__ = ['ParameterError', 'NonFiniteInputError', 'ShapeError', 'UnreachableError',
           'ScenarioError', 'ReferenceError_', 'ImplausibleInputError']


class ParameterError(ValueError):
    """A parameter has the wrong value, length or type. The message names the field."""


class ShapeError(ValueError):
    """An array has the wrong shape. The message names the array, the shape seen and expected."""


class NonFiniteInputError(ValueError):
    """A NaN or inf reached the core. The message names the input."""


class ImplausibleInputError(ValueError):
    """A finite input is far outside anything physical (it would overflow the law)."""


class UnreachableError(ValueError):
    """Inverse kinematics was asked for a point the arm cannot reach."""


class ScenarioError(ValueError):
    """A scenario file is missing, malformed, or holds an invalid value."""


class ReferenceError_(ValueError):
    """A reference trajectory is malformed or leaves the constraint set."""
