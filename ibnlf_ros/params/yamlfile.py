"""YAML as ROS 2 reads a parameters file: numbers in scientific notation are numbers.

rcl's parser (rcl_yaml_param_parser ``get_value``) takes an unquoted scalar as an integer
when ``strtol`` reads all of it, else as a double when ``strtod`` does, so ``sigma: [1e-4,
1e-4, 1e-4]`` is three doubles to ``ros2 run ... --params-file``. PyYAML's safe loader
follows YAML 1.1, whose floats need a decimal point and a signed exponent: there ``1e-4``,
``5E3`` and ``1.5e5`` are strings, and a scenario that works on the nodes would be refused
by ``simulate`` and ``study`` ("expected a number, got '1e-4'"). ``load`` is the safe loader
with those forms read as floats too; quoted scalars stay strings, as in rcl. Pure Python.
"""

from __future__ import annotations

import re

import yaml

__all__ = ['Loader', 'load']


class Loader(yaml.SafeLoader):
    """yaml.SafeLoader, plus the floats rcl reads that YAML 1.1 does not: an exponent
    without a sign or a number without a decimal point before it (1e-4, 5E3, 1.5e5, .5e3)."""


Loader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'''^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$'''),
    list('-+0123456789.'))


def load(text: str):
    """yaml.safe_load(text), with rcl's reading of scientific notation (module docstring)."""
    return yaml.load(text, Loader=Loader)          # noqa: S506 - a SafeLoader subclass
