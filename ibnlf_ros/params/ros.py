"""ROS side of the parameter schemas: declarations with descriptors, and whole-set validation.

- rclpy enforces ranges only on scalar parameters, and read_only on every parameter; array
  lengths, element bounds, choices and distinct names are checked here (docs/ros-install.md).
- Integers are accepted wherever doubles are expected (``kz: [4, 4, 4]`` in a parameters file,
  ``ros2 param set /ibnlf_controller kz "[4, 4, 4]"``, ``state_timeout: 1``) and stored as
  doubles: rclpy itself refuses an INTEGER_ARRAY for a DOUBLE_ARRAY parameter. At start-up
  ``declare_schema`` converts the override; later sets go through a pre-set callback.
- A bad start-up value raises ``ParameterError``, one line naming the parameter, the value seen
  and what was expected; the node's ``main`` turns it into exit status 2.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import yaml
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..core.errors import ParameterError
from . import yamlfile
from .spec import ParamSpec, coerce, validate

__all__ = ['declare_schema', 'read_schema', 'python_value', 'install_validator',
           'check_params_files']

_TYPES = {
    'bool': ParameterType.PARAMETER_BOOL, 'int': ParameterType.PARAMETER_INTEGER,
    'double': ParameterType.PARAMETER_DOUBLE, 'string': ParameterType.PARAMETER_STRING,
    'int_array': ParameterType.PARAMETER_INTEGER_ARRAY,
    'double_array': ParameterType.PARAMETER_DOUBLE_ARRAY,
    'string_array': ParameterType.PARAMETER_STRING_ARRAY,
}
_BIG = 1.7e308


def _descriptor(spec: ParamSpec) -> ParameterDescriptor:
    unit = f' [{spec.unit}]' if spec.unit else ''
    d = ParameterDescriptor(name=spec.name, type=_TYPES[spec.type],
                            description=spec.description + unit, read_only=spec.read_only,
                            additional_constraints='; '.join(spec.constraints()))
    # scalar ranges are enforced by rclpy itself (inclusive bounds)
    if spec.type == 'double' and (spec.min is not None or spec.max is not None) \
            and not spec.min_exclusive:
        d.floating_point_range = [FloatingPointRange(
            from_value=float(spec.min if spec.min is not None else -_BIG),
            to_value=float(spec.max if spec.max is not None else _BIG), step=0.0)]
    if spec.type == 'int' and (spec.min is not None or spec.max is not None):
        d.integer_range = [IntegerRange(
            from_value=int(spec.min if spec.min is not None else -2 ** 63),
            to_value=int(spec.max if spec.max is not None else 2 ** 63 - 1), step=1)]
    return d


def python_value(value):
    """A parameter value as plain Python (arrays as lists)."""
    if isinstance(value, (str, bytes, bool, int, float)) or value is None:
        return value
    try:
        return [v.item() if hasattr(v, 'item') else v for v in value]
    except TypeError:
        return value


def _one_line(text: str) -> str:
    return ' '.join(str(text).split())


def _start_value(node: Node, spec: ParamSpec):
    """The start-up value of ``spec`` whatever its type: declared for a moment with dynamic
    typing (public API; rclpy keeps the overrides private), read, and undeclared again."""
    node.declare_parameter(spec.name, spec.default, ParameterDescriptor(dynamic_typing=True))
    try:
        value = python_value(node.get_parameter(spec.name).value)
    finally:
        node.undeclare_parameter(spec.name)
    # an empty list in a parameters file comes without a type (NOT_SET): the empty array
    return list(spec.default) if value is None and spec.is_array else value


_ARRAY_TYPES = {'int_array': Parameter.Type.INTEGER_ARRAY,
                'double_array': Parameter.Type.DOUBLE_ARRAY,
                'string_array': Parameter.Type.STRING_ARRAY}


def _declare_empty_array(node: Node, spec: ParamSpec, desc: ParameterDescriptor) -> None:
    """A live array parameter whose default is empty: declared with its type (rclpy would
    type a bare [] as a byte array and refuse every later set of numbers), then set to []
    unless an override gave it a value."""
    kind = _ARRAY_TYPES[spec.type]
    p = node.declare_parameter(spec.name, kind, desc)
    if p.value is None:
        node.set_parameters([Parameter(spec.name, kind, [])])


def _declare_one(node: Node, spec: ParamSpec) -> str | None:
    """Declare ``spec``; None, or the reason its start-up value was refused (the default is
    declared then, so that the node stays consistent until the caller gives up)."""
    desc = _descriptor(spec)
    try:
        if spec.is_array and not spec.default and not spec.read_only:
            _declare_empty_array(node, spec, desc)
        else:
            node.declare_parameter(spec.name, spec.default, desc)
        return None
    except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
        refused = _one_line(exc)
    value = _start_value(node, spec)
    coerced = spec.coerce(value)
    reason = spec.check(coerced)
    if reason is None and coerced is not value:
        try:                                  # an integer where a double is expected: fine
            node.declare_parameter(spec.name, coerced, desc, ignore_override=True)
            return None
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            refused = _one_line(exc)
    if reason is None:
        reason = f'{spec.name}: got {value!r}, refused by rclpy: {refused}'
    node.declare_parameter(spec.name, spec.default, desc, ignore_override=True)
    return reason


def _coerce_sets(schema: Sequence[ParamSpec]):
    """Pre-set callback: an integer (array) set on a double (array) parameter becomes doubles.

    rclpy concatenates what every pre-set callback returns, so a node must have only this one.
    """
    doubles = {s.name: s for s in schema if s.base == 'double'}
    ints = (Parameter.Type.INTEGER, Parameter.Type.INTEGER_ARRAY)

    def to_doubles(params: list[Parameter]) -> list[Parameter]:
        out = []
        for p in params:
            spec = doubles.get(p.name)
            if spec is not None and p.type_ in ints:
                kind = Parameter.Type.DOUBLE_ARRAY if spec.is_array else Parameter.Type.DOUBLE
                value = spec.coerce(python_value(p.value))
                if kind.check(value):
                    p = Parameter(p.name, kind, value)
            out.append(p)
        return out

    return to_doubles


def declare_schema(node: Node, schema: Sequence[ParamSpec]) -> None:
    """Declare every parameter of ``schema`` with its descriptor and start-up value (an
    override from a parameters file or ``-p``, else the default).

    Integers are accepted where doubles are expected, now and in every later set: this installs
    the node's pre-set parameters callback (a node must not add another one; rclpy
    concatenates their results). Raises ``ParameterError`` when a start-up value is invalid
    (wrong type, wrong length, out of range, not one of the choices, repeated names): one line
    with every reason, each naming the parameter, the value seen and what was expected.
    """
    reasons = [r for r in (_declare_one(node, s) for s in schema) if r is not None]
    # what rclpy does not check (array lengths and bounds, choices, names); a value refused
    # above holds its default by now, so each reason appears once
    reasons += validate(schema, read_schema(node, schema))
    if reasons:
        raise ParameterError('; '.join(_one_line(r) for r in reasons))
    node.add_pre_set_parameters_callback(_coerce_sets(schema))


def read_schema(node: Node, schema: Sequence[ParamSpec]) -> dict:
    """Current values by name, as plain Python; doubles are floats (never integers)."""
    return {s.name: s.coerce(python_value(node.get_parameter(s.name).value)) for s in schema}


def install_validator(node: Node, schema: Sequence[ParamSpec],
                      extra: Callable[[dict], list[str]] | None = None):
    """Validate every set as a whole; ``extra(new_values)`` adds state-dependent reasons.

    Returns the callback handle. The callback never changes anything: the node applies the
    accepted values from a post-set callback, at its next sample. Its own cost is O(number of
    parameters); ``extra`` must be as cheap (use cached reference bounds: ``PointTrajectory.
    peak``), as rclpy runs it in the thread that serves the set.
    """
    names = {s.name for s in schema}

    def on_set(params: list[Parameter]) -> SetParametersResult:
        mine = {p.name: python_value(p.value) for p in params if p.name in names}
        reasons = validate(schema, mine)
        if not reasons and extra is not None:
            current = read_schema(node, schema)
            current.update(coerce(schema, mine))
            reasons = extra(current)
        if reasons:
            return SetParametersResult(successful=False, reason='; '.join(reasons))
        return SetParametersResult(successful=True)

    return node.add_on_set_parameters_callback(on_set)


def _mixed(tree, prefix=''):
    """(dotted name, list) of every list in a parameters tree that mixes integers and floats."""
    if isinstance(tree, Mapping):
        for k, v in tree.items():
            yield from _mixed(v, f'{prefix}{k}.' if isinstance(v, Mapping) else f'{prefix}{k}')
    elif isinstance(tree, list):
        kinds = {type(v) for v in tree}
        if int in kinds and float in kinds:
            yield prefix, tree


def check_params_files(args: Sequence[str] | None) -> None:
    """Raise ParameterError naming the field when a ``--params-file`` of ``args`` holds a list
    that mixes integers and decimals (``kz: [4, 4.5, 4]``): rcl refuses such a file inside
    ``rclpy.init`` with a bare line number. Call it with the same ``args`` before
    ``rclpy.init(args=args)`` (None: ``sys.argv``, as rclpy does); pure (YAML only). A file that
    cannot be read is left to rcl, which says so.
    """
    args = list(sys.argv if args is None else args)
    files = [args[i + 1] for i, a in enumerate(args[:-1]) if a == '--params-file']
    reasons = []
    for f in files:
        try:
            doc = yamlfile.load(Path(f).read_text())
        except (OSError, yaml.YAMLError):
            continue
        if not isinstance(doc, Mapping):
            continue
        for node, sec in doc.items():
            params = sec.get('ros__parameters', {}) if isinstance(sec, Mapping) else {}
            for name, value in _mixed(params):
                reasons.append(f'{name}: {value!r} in {f} (node {node}) mixes integers and '
                               f'decimals, which rcl cannot read; expected every number with a '
                               f'decimal point, e.g. {[float(v) for v in value]!r}')
    if reasons:
        raise ParameterError('; '.join(reasons))
