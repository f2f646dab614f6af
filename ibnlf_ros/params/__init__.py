"""Every node's parameters in one place: one schema per node, and what derives from it.

- ``spec``: ``ParamSpec`` and the pure machinery (validation, defaults YAML, the tables of
  docs/parameters.md);
- ``controller``, ``reference``, ``plant``: the schema of each node;
- ``ros``: declaring a schema on an rclpy node, with descriptors and whole-set validation.

``python -m ibnlf_ros.params [--markdown] [NODE]`` prints a node's defaults file (or its
table of docs/parameters.md); a test keeps config/ and docs/ in sync with the schemas.
"""

from __future__ import annotations

import sys

from .controller import CONTROLLER_NODE, CONTROLLER_SCHEMA
from .plant import PLANT_NODE, PLANT_SCHEMA
from .reference import REFERENCE_NODE, REFERENCE_SCHEMA
from .spec import to_markdown, to_yaml

__all__ = ['schemas', 'main']


def schemas() -> dict:
    """Every node's schema, by node name."""
    return {CONTROLLER_NODE: CONTROLLER_SCHEMA, PLANT_NODE: PLANT_SCHEMA,
            REFERENCE_NODE: REFERENCE_SCHEMA}


def main(argv=None) -> int:
    """``python -m ibnlf_ros.params [--markdown] [NODE]``: defaults YAML or the table of
    docs/parameters.md."""
    argv = sys.argv[1:] if argv is None else argv
    names = [a for a in argv if not a.startswith('--')] or [CONTROLLER_NODE]
    bad = [n for n in names if n not in schemas()]
    if bad:
        print(f'params: unknown node {bad[0]!r}: expected one of {list(schemas())}',
              file=sys.stderr)
        return 2
    for name in names:
        schema = schemas()[name]
        sys.stdout.write(to_markdown(schema) if '--markdown' in argv else to_yaml(schema, name))
    return 0
