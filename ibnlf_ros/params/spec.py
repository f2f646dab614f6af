"""One schema per node: each parameter's type, default, description, bounds, read_only.

Everything else derives from it: the ROS declarations (``ibnlf_ros.params.ros``), the
validation of a whole set (``validate``), the defaults YAML (``to_yaml``) and the table of
docs/parameters.md (``to_markdown``). Pure Python, no ROS.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

__all__ = ['ParamSpec', 'validate', 'merge', 'coerce', 'defaults', 'to_yaml', 'to_markdown',
           'TYPES']

TYPES = ('bool', 'int', 'double', 'string', 'int_array', 'double_array', 'string_array')


@dataclass(frozen=True)
class ParamSpec:
    name: str
    type: str
    default: object
    description: str
    unit: str = ''
    read_only: bool = False
    length: int | None = None          # arrays: exact length
    min: float | None = None           # numbers and number arrays: element bounds
    max: float | None = None
    min_exclusive: bool = False        # True: values must be > min
    choices: tuple | None = None
    distinct: bool = False             # arrays: no value twice
    non_empty: bool = False            # strings and string arrays: no empty string

    def __post_init__(self) -> None:
        if self.type not in TYPES:
            raise ValueError(f'{self.name}: type must be one of {TYPES}, got {self.type!r}')
        err = self.check(self.default)
        if err:
            raise ValueError(f'default of {err}')

    @property
    def is_array(self) -> bool:
        return self.type.endswith('_array')

    @property
    def base(self) -> str:
        """The element type: 'double' for both 'double' and 'double_array'."""
        return self.type.removesuffix('_array')

    def coerce(self, value):
        """``value`` with integers as floats where doubles are expected (YAML, the command
        line and people write 4 for 4.0); anything else unchanged, for ``check`` to judge."""
        if self.base != 'double':
            return value
        if self.is_array:
            if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
                return value
            return [_float_of_int(v) for v in value]
        return _float_of_int(value)

    def check(self, value) -> str | None:
        """Return None when ``value`` is valid, else a reason naming the parameter, the
        value seen and what was expected."""
        n = self.name
        base = self.base
        items = value if self.is_array else [value]
        if self.is_array:
            if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
                return f'{n}: expected an array of {base}, got {value!r}'
            if self.length is not None and len(value) != self.length:
                return (f'{n}: expected length {self.length}, got length {len(value)}: '
                        f'{list(value)!r}')
        for v in items:
            if base == 'bool' and not isinstance(v, bool):
                return f'{n}: expected a bool, got {v!r}'
            if base == 'int' and (isinstance(v, bool) or not isinstance(v, int)):
                return f'{n}: expected an integer, got {v!r}'
            if base == 'double':
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    return f'{n}: expected a number, got {v!r}'
                if not _finite(v):
                    seen = list(items) if self.is_array else v
                    return f'{n}: expected finite numbers, got {seen}'
            if base == 'string' and not isinstance(v, str):
                return f'{n}: expected a string, got {v!r}'
            if base == 'string' and self.non_empty and v == '':
                what = 'names' if self.is_array else 'a name'
                return f'{n}: expected non-empty {what}, got {value!r}'
            if base in ('int', 'double'):
                low = self.min
                if low is not None and (v < low or (self.min_exclusive and v == low)):
                    op = '>' if self.min_exclusive else '>='
                    return f'{n}: expected every value {op} {self.min:g}, got {value!r}'
                if self.max is not None and v > self.max:
                    return f'{n}: expected every value <= {self.max:g}, got {value!r}'
            if self.choices is not None and v not in self.choices:
                return f'{n}: expected one of {list(self.choices)}, got {v!r}'
        if self.is_array and self.distinct and len(set(value)) != len(value):
            twice = sorted({v for v in value if list(value).count(v) > 1})
            return f'{n}: expected distinct values, got {list(value)!r} ({twice} repeated)'
        return None

    def constraints(self) -> list[str]:
        """The constraints in words, for descriptors and docs."""
        out = []
        if self.length is not None:
            out.append(f'length {self.length}')
        if self.min is not None:
            out.append(('> ' if self.min_exclusive else '>= ') + f'{self.min:g}')
        if self.max is not None:
            out.append(f'<= {self.max:g}')
        if self.choices:
            out.append('one of ' + ', '.join(map(str, self.choices)))
        if self.distinct:
            out.append('distinct')
        if self.non_empty:
            out.append('non-empty')
        return out


def _float_of_int(v):
    if isinstance(v, int) and not isinstance(v, bool):
        try:
            return float(v)
        except OverflowError:           # beyond any double: ``check`` refuses it as non-finite
            return v
    return v


def _finite(v) -> bool:
    try:
        return math.isfinite(v)
    except OverflowError:               # an integer beyond the range of a double
        return False


def coerce(schema: Sequence[ParamSpec], values: Mapping[str, object]) -> dict[str, object]:
    """``values`` with integers as floats wherever the schema expects doubles."""
    idx = _index(schema)
    return {k: (idx[k].coerce(v) if k in idx else v) for k, v in values.items()}


def _index(schema: Sequence[ParamSpec]) -> dict[str, ParamSpec]:
    return {s.name: s for s in schema}


def defaults(schema: Sequence[ParamSpec]) -> dict[str, object]:
    return {s.name: (list(s.default) if s.is_array else s.default) for s in schema}


def validate(schema: Sequence[ParamSpec], values: Mapping[str, object],
             allow_read_only: bool = True) -> list[str]:
    """Reasons why ``values`` (a partial set) is invalid; empty when it is valid.

    Integers are accepted where doubles are expected, as ROS YAML often writes 5 for 5.0.
    """
    idx = _index(schema)
    errors = []
    for name, value in values.items():
        spec = idx.get(name)
        if spec is None:
            errors.append(f'{name}: unknown parameter')
            continue
        if spec.read_only and not allow_read_only:
            errors.append(f'{name}: read-only, it cannot change while the node runs')
            continue
        err = spec.check(value)
        if err:
            errors.append(err)
    return errors


def merge(schema: Sequence[ParamSpec], values: Mapping[str, object],
          section: str = '') -> dict[str, object]:
    """Defaults overlaid with ``values``; raises ValueError listing every bad entry."""
    errors = validate(schema, values)
    if errors:
        where = f' in {section}' if section else ''
        raise ValueError(f'invalid parameters{where}: ' + '; '.join(errors))
    out = defaults(schema)
    out.update(coerce(schema, values))
    return out


def _yaml_value(v) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        r = repr(v)
        return r if ('.' in r or 'e' in r or 'n' in r) else r + '.0'
    if isinstance(v, str):
        return f"'{v}'"
    if isinstance(v, (list, tuple)):
        return '[' + ', '.join(_yaml_value(x) for x in v) + ']'
    return str(v)


def to_yaml(schema: Sequence[ParamSpec], node_name: str) -> str:
    """A ROS parameters file with every default, keyed by node name, comments from the schema."""
    lines = [f'# Defaults of node {node_name}, generated from its schema. Do not edit by hand:',
             f'# regenerate: python -m ibnlf_ros.params {node_name} > config/{node_name}.yaml',
             f'{node_name}:', '  ros__parameters:']
    tree: dict = {}
    for s in schema:
        parts = s.name.split('.')
        node = tree
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = s

    def emit(node, indent):
        for key, val in node.items():
            pad = '  ' * indent
            if isinstance(val, dict):
                lines.append(f'{pad}{key}:')
                emit(val, indent + 1)
            else:
                unit = f' [{val.unit}]' if val.unit else ''
                ro = ' (read-only)' if val.read_only else ''
                lines.append(f'{pad}# {val.description}{unit}{ro}')
                lines.append(f'{pad}{key}: {_yaml_value(val.default)}')
    emit(tree, 2)
    return '\n'.join(lines) + '\n'


def to_markdown(schema: Sequence[ParamSpec]) -> str:
    rows = ['| parameter | type | default | unit | live | description |',
            '|---|---|---|---|---|---|']
    for s in schema:
        d = _yaml_value(s.default)
        desc = s.description.replace('|', '\\|')          # a bare | would split the cell
        bounds = ''
        if s.min is not None or s.max is not None:
            lim = ([f'{">" if s.min_exclusive else ">="} {s.min:g}'] if s.min is not None
                   else []) + ([f'<= {s.max:g}'] if s.max is not None else [])
            bounds = ' Values ' + ' and '.join(lim) + '.'
        if s.choices:
            bounds += ' One of ' + ', '.join(f'`{c}`' for c in s.choices) + '.'
        if s.distinct or s.non_empty:
            bounds += ' ' + ', '.join((['Distinct'] if s.distinct else [])
                                      + (['non-empty'] if s.non_empty else [])).capitalize() \
                + (' names.' if s.base == 'string' else '.')
        rows.append(f'| `{s.name}` | {s.type}{f"[{s.length}]" if s.length else ""} | `{d}` | '
                    f'{s.unit} | {"no" if s.read_only else "yes"} | {desc}.{bounds} |')
    return '\n'.join(rows) + '\n'
