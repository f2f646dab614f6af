"""The package's rooms: every room says what it holds, and no private name crosses a room.

A room is a directory of ``ibnlf_ros`` or ``sim_plant``; ``ibnlf_ros/offline`` and
``ibnlf_ros/offline/engine`` are two rooms. A name with a leading underscore may be imported
only from a module of the same room."""

import ast
from pathlib import Path

from repo import ROOT

PACKAGES = ('ibnlf_ros', 'sim_plant')


def _modules():
    for pkg in PACKAGES:
        yield from sorted((ROOT / pkg).rglob('*.py'))


def _module_file(name: str) -> Path | None:
    base = ROOT.joinpath(*name.split('.'))
    for cand in (base.with_suffix('.py'), base / '__init__.py'):
        if cand.is_file():
            return cand
    return None


def _resolve(f: Path, node: ast.ImportFrom) -> str | None:
    if node.level == 0:
        return node.module
    parts = list(f.relative_to(ROOT).with_suffix('').parts)
    if f.name == '__init__.py':
        parts = parts[:-1]
    base = parts[:len(parts) - node.level]
    return '.'.join(base + ([node.module] if node.module else []))


def test_no_private_name_crosses_a_room():
    crossings = []
    for f in _modules():
        for node in ast.walk(ast.parse(f.read_text())):
            if not isinstance(node, ast.ImportFrom):
                continue
            mod = _resolve(f, node)
            if not mod or mod.split('.')[0] not in PACKAGES:
                continue
            private = [a.name for a in node.names
                       if a.name.startswith('_') and not a.name.startswith('__')]
            private += [mod] if any(p.startswith('_') and not p.startswith('__')
                                    for p in mod.split('.')) else []
            target = _module_file(mod)
            if private and (target is None or target.parent != f.parent):
                crossings.append(f'{f.relative_to(ROOT)} imports {private} from {mod}')
    assert not crossings, crossings


def test_every_room_says_what_it_holds():
    rooms = {f.parent for f in _modules()}
    assert len(rooms) >= 9
    for room in sorted(rooms):
        init = room / '__init__.py'
        assert init.is_file(), f'{room.relative_to(ROOT)} has no __init__.py'
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and len(doc) > 20, f'{init.relative_to(ROOT)} has no docstring'
        # every module the docstring names exists in the room
        for word in doc.replace(',', ' ').replace('(', ' ').replace(')', ' ').split():
            name = word.strip('`.:;')
            if name.endswith('.py'):
                assert (room / name).is_file(), f'{init.relative_to(ROOT)} names {name}'
