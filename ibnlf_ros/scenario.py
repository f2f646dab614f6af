"""The one scenario loader, used by the offline simulator and by every node of the demo.

A scenario file is a ROS 2 parameters file holding the sections of all nodes of a run:

    /**:               {ros__parameters: {scenario: NAME, duration: SECONDS}}
    ibnlf_controller:  {ros__parameters: {...controller gains...}}
    plant:             {ros__parameters: {...model, initial state, dt...}}
    reference:         {ros__parameters: {...trajectory...}}

so the same file can be passed unchanged as ``--ros-args --params-file`` to each node.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import yaml

from .core.controller import ControllerParams
from .core.errors import ScenarioError
from .core.reference import check_inside, make_reference
from .params import yamlfile
from .params.controller import (
    CONTROLLER_NODE,
    CONTROLLER_SCHEMA,
    controller_params_from,
    kinematics_from,
)
from .params.reference import REFERENCE_SCHEMA
from .params.spec import merge

__all__ = ['Scenario', 'load_scenario', 'resolve_scenario', 'scenario_dir', 'flatten']

PRESETS = ('paper', 'tuned')


def scenario_dir() -> Path:
    """config/scenarios of the source tree, or of the installed share directory."""
    here = Path(__file__).resolve().parent
    src = here.parent / 'config' / 'scenarios'
    if src.is_dir():
        return src
    # installed: <prefix>/lib/python3.X/site-packages/ibnlf_ros -> <prefix>/share/ibnlf_ros
    for parent in here.parents:
        cand = parent / 'share' / 'ibnlf_ros' / 'config' / 'scenarios'
        if cand.is_dir():
            return cand
    raise ScenarioError(f'cannot find config/scenarios next to {here} or in any share/ibnlf_ros')


def resolve_scenario(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix in ('.yaml', '.yml') or os.sep in name_or_path:
        if not p.is_file():
            raise ScenarioError(f'scenario file {name_or_path!r} does not exist')
        return p
    cand = scenario_dir() / f'{name_or_path}.yaml'
    if not cand.is_file():
        known = sorted(f.stem for f in scenario_dir().glob('*.yaml'))
        raise ScenarioError(f'unknown scenario {name_or_path!r}: expected one of {known} '
                            'or a path to a .yaml file')
    return cand


def flatten(tree: Mapping, prefix: str = '') -> dict:
    """{'nn': {'nodes': 5}} -> {'nn.nodes': 5}, as ROS flattens nested parameters."""
    out = {}
    for k, v in tree.items():
        key = f'{prefix}{k}'
        if isinstance(v, Mapping):
            out.update(flatten(v, key + '.'))
        else:
            out[key] = v
    return out


def _section(doc: Mapping, node: str, path: Path) -> dict:
    sec = doc.get(node, {}) or {}
    if not isinstance(sec, Mapping) or not isinstance(sec.get('ros__parameters', {}), Mapping):
        raise ScenarioError(f'{path}: section {node!r} must be a mapping with ros__parameters')
    return flatten(sec.get('ros__parameters', {}) or {})


@dataclass(frozen=True)
class Scenario:
    name: str
    path: Path
    duration: float
    controller: dict           # flat parameters of ibnlf_controller, defaults filled in
    plant: dict                # flat parameters of plant (validated by sim_plant)
    reference: dict            # flat parameters of reference, defaults filled in

    @functools.cached_property
    def kinematics(self):
        """The controller's kinematic model (``robot``; a URDF is read once)."""
        return kinematics_from(self.controller)

    @property
    def controller_params(self) -> ControllerParams:
        return controller_params_from(self.controller, self.kinematics)

    def make_reference(self):
        return make_reference(self.reference)

    def with_duration(self, duration: float) -> Scenario:
        if not (duration > 0.0):
            raise ScenarioError(f'duration must be > 0 s, got {duration!r}')
        return Scenario(self.name, self.path, float(duration), self.controller, self.plant,
                        self.reference)


def load_scenario(name_or_path: str, duration: float | None = None) -> Scenario:
    path = resolve_scenario(name_or_path)
    try:
        doc = yamlfile.load(path.read_text())
    except yaml.YAMLError as exc:
        raise ScenarioError(f'{path}: not valid YAML: {exc}') from exc
    if not isinstance(doc, Mapping):
        raise ScenarioError(f'{path}: expected a mapping of node sections, got '
                            f'{type(doc).__name__}')
    common = _section(doc, '/**', path)
    name = str(common.get('scenario', path.stem))
    dur = common.get('duration', None) if duration is None else duration
    if not isinstance(dur, (int, float)) or isinstance(dur, bool) or not dur > 0:
        raise ScenarioError(f'{path}: duration must be a number > 0 [s], got {dur!r}')
    try:
        ctrl = merge(CONTROLLER_SCHEMA, _section(doc, CONTROLLER_NODE, path), CONTROLLER_NODE)
        ref = merge(REFERENCE_SCHEMA, _section(doc, 'reference', path), 'reference')
        sc = Scenario(name, path, float(dur), ctrl, _section(doc, 'plant', path), ref)
        params = sc.controller_params
        check_inside(sc.make_reference(), params.kc, 0.0, sc.duration, params.box_center)
    except ValueError as exc:
        raise ScenarioError(f'{path}: {exc}') from exc
    return sc
