"""Parameter schema of the controller node ``ibnlf_controller`` and its mapping to the core.

``python -m ibnlf_ros.params --yaml`` prints the defaults file (config/controller.yaml);
``--markdown`` prints the README table. A test keeps both in sync with this schema.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping

from .core.controller import ControllerParams
from .core.rbf import LAYOUTS, RBFParams
from .core.schema import ParamSpec, merge, to_markdown, to_yaml

__all__ = ['CONTROLLER_SCHEMA', 'CONTROLLER_NODE', 'REFERENCE_SCHEMA', 'REFERENCE_NODE',
           'controller_params_from', 'FAULT_ACTIONS']

CONTROLLER_NODE = 'ibnlf_controller'
FAULT_ACTIONS = ('zero_effort', 'hold_last')
_P = ParamSpec


def _axes(name, default, desc, unit='', strict=True, **kw):
    return _P(name, 'double_array', list(default), desc, unit, length=3, min=0.0,
              min_exclusive=strict, **kw)


CONTROLLER_SCHEMA = (
    _axes('kc', [0.25, 1.3, 1.3], 'Constraint half-widths per task axis: |x_i| < kc_i', 'm'),
    _axes('kz', [5.0, 5.0, 5.0], 'Gain kappa_z of the virtual control (13), per axis', '1/s'),
    _axes('kw', [100.0, 10.0, 10.0], 'Diagonal of K_omega in (20), per axis', 'N s/m'),
    _axes('gamma', [100.0, 100.0, 100.0], 'NN adaptation gain Gamma_i of (22)'),
    _axes('sigma', [1.0, 1.0, 1.0], 'NN weight leakage sigma_i of (22)', strict=False),
    _axes('sigma_p', [0.1, 0.1, 0.1], 'Leakage sigma_p,i of the robust gain (23)', strict=False),
    _axes('delta', [0.1, 0.1, 0.1], 'Width delta_i of tanh(omega/delta) in (20)', 'm/s'),
    _axes('effort_limit', [100.0, 100.0, 100.0],
          'Per-joint saturation of the published effort, in the joints order', 'N m, N m, N'),
    _axes('p_hat_initial', [0.1, 0.1, 0.1], 'Initial robust gains p_hat(0), used at reset',
          strict=False),
    _P('weight_initial', 'double', 0.0, 'Initial value of every NN weight, used at reset'),
    _P('max_adaptation_dt', 'double', 0.01,
       'A longer gap between states is capped to this in the adaptation step', 's', min=0.0,
       min_exclusive=True),
    _P('nn.nodes', 'int', 512, 'Number of RBF nodes l', read_only=True, min=1),
    _P('nn.centers', 'string', 'literal', 'RBF centre layout', read_only=True, choices=LAYOUTS),
    _P('nn.width', 'double', 25.0, 'RBF width eta^2', read_only=True, min=0.0,
       min_exclusive=True),
    _P('nn.input_scale', 'double_array', [1.0] * 12,
       'Per-input divisor weights of Z = [x, dx, alpha, dalpha]; 0 ignores an input',
       read_only=True, length=12, min=0.0),
    _P('nn.range_low', 'double_array', [-1.0] * 12,
       'Lower corner of the centre box (grid, halton, random)', read_only=True, length=12),
    _P('nn.range_high', 'double_array', [1.0] * 12,
       'Upper corner of the centre box (grid, halton, random)', read_only=True, length=12),
    _P('nn.grid_inputs', 'int_array', [0, 1, 2], 'Inputs spanned by the grid layout (0..11)',
       read_only=True, min=0, max=11),
    _P('nn.seed', 'int', 0, 'Seed of the random and halton layouts', read_only=True, min=0),
    _P('joints', 'string_array', ['joint1', 'joint2', 'joint3'],
       'Joint names (q1, q2, q3), matched by name in /joint_states; the order of the command',
       read_only=True, length=3),
    _P('robot', 'string', 'rrp', 'Kinematic model', read_only=True, choices=('rrp',)),
    _P('state_timeout', 'double', 0.1, 'No JointState for this long is a fault (stale state)',
       's', min=0.0, min_exclusive=True),
    _P('state_decimation', 'int', 1, 'Publish the state topics every N-th sample', min=1),
    _P('fault_action', 'string', 'zero_effort',
       'On a fault: zero effort, or hold the last valid command; adaptation is frozen either way',
       choices=FAULT_ACTIONS),
    _P('diagnostics_period', 'double', 1.0, 'Period of /diagnostics', 's', min=0.0,
       min_exclusive=True, read_only=True),
)


def controller_params_from(values: Mapping[str, object]) -> ControllerParams:
    """Build ControllerParams from a (partial) parameter dict; raises ParameterError/ValueError."""
    v = merge(CONTROLLER_SCHEMA, values, CONTROLLER_NODE)
    nn = RBFParams(nodes=v['nn.nodes'], centers=v['nn.centers'], width=float(v['nn.width']),
                   input_scale=v['nn.input_scale'], range_low=v['nn.range_low'],
                   range_high=v['nn.range_high'], grid_inputs=tuple(v['nn.grid_inputs']),
                   seed=v['nn.seed'])
    return ControllerParams(
        kc=v['kc'], kz=v['kz'], kw=v['kw'], gamma=v['gamma'], sigma=v['sigma'],
        sigma_p=v['sigma_p'], delta=v['delta'], effort_limit=v['effort_limit'],
        p_hat_initial=v['p_hat_initial'], weight_initial=float(v['weight_initial']),
        max_adaptation_dt=float(v['max_adaptation_dt']), nn=nn)


REFERENCE_NODE = 'reference'
REFERENCE_SCHEMA = (
    _P('type', 'string', 'sinusoid', 'Trajectory kind', read_only=True,
       choices=('sinusoid', 'waypoints')),
    _P('offset', 'double_array', [0.2, 0.0, 0.0], 'sinusoid: centre', 'm', length=3,
       read_only=True),
    _P('sin_amplitude', 'double_array', [0.0, 0.0, 1.0], 'sinusoid: amplitude of sin(omega t)',
       'm', length=3, read_only=True),
    _P('cos_amplitude', 'double_array', [0.0, -1.0, 0.0], 'sinusoid: amplitude of cos(omega t)',
       'm', length=3, read_only=True),
    _P('omega', 'double_array', [3.141592653589793] * 3, 'sinusoid: angular frequency', 'rad/s',
       length=3, read_only=True),
    _P('waypoint_times', 'double_array', [0.0], 'waypoints: arrival times', 's', read_only=True),
    _P('waypoints', 'double_array', [0.2, 0.64, 0.84],
       'waypoints: positions, 3 numbers per time (rest-to-rest quintic between them)', 'm',
       read_only=True),
    _P('point_spacing', 'double', 0.01, 'Spacing of the points sent', 's', min=0.0,
       min_exclusive=True, read_only=True),
    _P('segment_duration', 'double', 2.0, 'Length of each message of a trajectory longer than '
       '30 s or endless',
       's', min=0.0, min_exclusive=True, read_only=True),
    _P('lookahead', 'double', 1.0, 'A segment is sent this long before the previous one ends',
       's', min=0.0, read_only=True),
    _P('duration', 'double', 0.0,
       'Length of the trajectory (the scenario duration); 0 means endless', 's', min=0.0,
       read_only=True),
)


def schemas() -> dict:
    """Every node's schema, by node name (the plant's lives in sim_plant)."""
    from sim_plant.params import PLANT_NODE, PLANT_SCHEMA
    return {CONTROLLER_NODE: CONTROLLER_SCHEMA, PLANT_NODE: PLANT_SCHEMA,
            REFERENCE_NODE: REFERENCE_SCHEMA}


def main(argv=None) -> int:
    """``python -m ibnlf_ros.params [--markdown] [NODE]``: defaults YAML or README table."""
    argv = sys.argv[1:] if argv is None else argv
    names = [a for a in argv if not a.startswith('--')] or [CONTROLLER_NODE]
    for name in names:
        schema = schemas()[name]
        sys.stdout.write(to_markdown(schema) if '--markdown' in argv else to_yaml(schema, name))
    return 0


if __name__ == '__main__':
    sys.exit(main())
