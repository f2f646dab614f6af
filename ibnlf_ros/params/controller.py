"""Parameter schema of the controller node ``ibnlf_controller`` and its mapping to the core."""

from __future__ import annotations

from collections.abc import Mapping

from ..core.controller import ADAPTATION_FREEZE, ControllerParams
from ..core.errors import ParameterError
from ..core.kinematics import make_kinematics
from ..core.rbf import BASES, LAYOUTS, RBFParams
from ..core.supervisor import FAULT_ACTIONS
from ..core.weights import identity_of
from .spec import ParamSpec, merge

__all__ = ['CONTROLLER_SCHEMA', 'CONTROLLER_NODE', 'controller_params_from', 'kinematics_from',
           'FAULT_ACTIONS', 'DEFAULT_EFFORT_LIMIT', 'joint_names_from', 'weights_identity']

DEFAULT_EFFORT_LIMIT = 100.0    # per joint, for the rrp model when effort_limit is empty

CONTROLLER_NODE = 'ibnlf_controller'
_P = ParamSpec


# Upper bounds: far beyond any real arm, and low enough that no product in the law can
# overflow for inputs within the core's plausibility limit (1e6): kc <= 100 m keeps kc^2 and
# the barrier term kc^2 z / (kc^2 - x^2) finite up to the last double before the barrier;
# gains <= 1e9 keep K_omega omega, kappa_z z and the efforts below ~1e30. Below these a value
# is judged by the law's own checks (e.g. Gamma sigma max_adaptation_dt < 2).
GAIN_MAX = 1e9


def _axes(name, default, desc, unit='', strict=True, min=0.0, max=GAIN_MAX, **kw):
    return _P(name, 'double_array', list(default), desc, unit, length=3, min=min,
              min_exclusive=strict, max=max, **kw)


CONTROLLER_SCHEMA = (
    _axes('kc', [0.25, 1.3, 1.3], 'Constraint half-widths per task axis: |x_i| < kc_i', 'm',
          strict=False, min=1e-3, max=100.0),
    _axes('kz', [5.0, 5.0, 5.0], 'Gain kappa_z of the virtual control (13), per axis', '1/s'),
    _axes('kw', [100.0, 10.0, 10.0], 'Diagonal of K_omega in (20), per axis', 'N s/m'),
    _axes('gamma', [100.0, 100.0, 100.0], 'NN adaptation gain Gamma_i of (22)'),
    _axes('sigma', [1.0, 1.0, 1.0], 'NN weight leakage sigma_i of (22)', strict=False,
          max=1e6),
    _axes('sigma_p', [0.1, 0.1, 0.1], 'Leakage sigma_p,i of the robust gain (23)', strict=False,
          max=1e6),
    _axes('delta', [0.1, 0.1, 0.1], 'Width delta_i of tanh(omega/delta) in (20)', 'm/s',
          max=1e6),
    _P('effort_limit', 'double_array', [],
       'Per-joint saturation of the published effort, one per joint in the joints order; '
       'empty: the URDF\'s <limit effort> (robot urdf), 100 per joint (rrp)',
       'N m or N', min=0.0, min_exclusive=True, max=GAIN_MAX),
    _axes('box_center', [0.0, 0.0, 0.0], 'Centre c of the constraint box in base_frame: '
          '|x_i - c_i| < kc_i', 'm', strict=False, min=-100.0, max=100.0, read_only=True),
    _P('nullspace_stiffness', 'double', 0.0, 'Redundant arms (more than 3 joints): stiffness '
       'of the posture term tau_0 = K (posture - q) - D dq, applied in the null space of J',
       'N m/rad', min=0.0, max=GAIN_MAX),
    _P('nullspace_damping', 'double', 0.0, 'Redundant arms: joint damping D of the posture '
       'term in the null space of J', 'N m s/rad', min=0.0, max=GAIN_MAX),
    _P('posture', 'double_array', [], 'Redundant arms: the joint posture the null-space term '
       'pulls towards, one per joint; empty: the middle of the joint limits (URDF), else 0',
       'rad or m', min=-1e6, max=1e6),
    _axes('p_hat_initial', [0.1, 0.1, 0.1], 'Initial robust gains p_hat(0), used at reset',
          strict=False),
    _P('weight_initial', 'double', 0.0, 'Initial value of every NN weight, used at reset',
       min=-1e6, max=1e6),
    _P('safety_mass', 'double', 5.5, 'Bound on the task-space mass (arm + payload) the '
       'safety brake plans with (5.5 bounds the RRP arm with a 1 kg payload outside its '
       'keep-out cylinder: 5.07): braking from v stops within v^2 / (2 a), a = 0.2 min '
       'effort_limit / safety_mass', 'kg', min=0.0, min_exclusive=True, max=1e6),
    _P('max_adaptation_dt', 'double', 0.01,
       'A longer gap between states is capped to this in the adaptation step', 's', min=0.0,
       min_exclusive=True, max=1.0),
    _P('adaptation_freeze', 'string', 'limits', 'When the adaptation (22)-(23) of W_hat and '
       'p_hat stops (the freeze form of anti-windup): limits, while the effort limits shorten '
       'tracking or the box is violated (the paper\'s law wherever no limit binds); brakes, '
       'also while any safety brake acts (the box brake or wall, the keep-out wall, the spin '
       'brake), so W_hat does not wind up against them (general: docs/safety.md). Law iblf '
       'only: the other laws have no brakes', choices=ADAPTATION_FREEZE),
    _P('adaptation_max_error', 'double', 0.0, 'No adaptation (22)-(23) either while the '
       'tracking error ||z|| = ||x - x_d|| is at least this: what a large transient (a start '
       'far from the reference, a load the limits cannot hold) would teach W_hat is not the '
       'arm (general: docs/safety.md). 0: adapt at any error. Law iblf only', 'm', min=0.0,
       max=1e6),
    _P('nn.nodes', 'int', 512, 'Number of RBF nodes l', read_only=True, min=1, max=100000),
    _P('nn.centers', 'string', 'literal', 'RBF centre layout', read_only=True, choices=LAYOUTS),
    _P('nn.width', 'double', 25.0, 'RBF width eta^2', read_only=True, min=1e-9, max=1e12),
    _P('nn.input_scale', 'double_array', [1.0] * 12,
       'Per-input weights w of Z = [x, dx, alpha, dalpha], multiplying each input in '
       's_j = exp(-||w o (Z - mu_j)||^2 / eta^2): 0 ignores an input, larger values make the '
       'RBF narrower along it',
       read_only=True, length=12, min=0.0, max=1e6),
    _P('nn.range_low', 'double_array', [-1.0] * 12,
       'Lower corner of the centre box (grid, halton, random)', read_only=True, length=12,
       min=-1e6, max=1e6),
    _P('nn.range_high', 'double_array', [1.0] * 12,
       'Upper corner of the centre box (grid, halton, random)', read_only=True, length=12,
       min=-1e6, max=1e6),
    _P('nn.grid_inputs', 'int_array', [0, 1, 2], 'Inputs spanned by the grid layout (0..11)',
       read_only=True, min=0, max=11),
    _P('nn.seed', 'int', 0, 'Seed of the random and halton layouts', read_only=True, min=0),
    _P('nn.basis', 'string', 'rbf', 'What S(Z) is: rbf, the paper\'s Gaussian RBF network '
       '(the nn.nodes .. nn.seed above); structured, a lattice over the position times the '
       'factors [1, dalpha, dx alpha^T, dx, tanh(dq / eps_f)] that the task-space dynamics '
       'are linear in (docs/derivations.md; the nn.lattice .. nn.friction_width below); '
       'regressor, regressor_axes, regressor_shared: the RRP arm\'s rigid-body regressor, whose '
       'ideal weights are constants of the arm (the nn.velocity_scale .. nn.factor_limit '
       'below; regressor_shared, general\'s, also compiled, the other two numpy only)',
       read_only=True, choices=BASES),
    _P('nn.lattice', 'int_array', [3, 9, 9], 'structured: lattice nodes per position axis '
       '(x1, x2, x3)', read_only=True, length=3, min=1, max=1000),
    _P('nn.lattice_low', 'double_array', [-1.0] * 3, 'structured: lower corner of the lattice, '
       'in box coordinates x - box_center', 'm', read_only=True, length=3, min=-1e6, max=1e6),
    _P('nn.lattice_high', 'double_array', [1.0] * 3, 'structured: upper corner of the lattice',
       'm', read_only=True, length=3, min=-1e6, max=1e6),
    _P('nn.lattice_width', 'double', 1.0, 'structured: standard deviation of the lattice '
       'Gaussians, in lattice spacings', read_only=True, min=0.0, min_exclusive=True,
       max=1e3),
    _P('nn.velocity_scale', 'double', 1.0, 'structured: v_s, dx / v_s and dx alpha^T / v_s^2 '
       'are the velocity factors', 'm/s', read_only=True, min=0.0, min_exclusive=True,
       max=1e6),
    _P('nn.acceleration_scale', 'double', 10.0, 'structured: a_s, dalpha / a_s is the inertia '
       'factor', 'm/s^2', read_only=True, min=0.0, min_exclusive=True, max=1e6),
    _P('nn.friction_width', 'double', 0.02, 'structured: eps_f of the Coulomb factors '
       'tanh(dq_j / eps_f), one per joint', 'rad/s or m/s', read_only=True, min=0.0,
       min_exclusive=True, max=1e6),
    _P('nn.factor_limit', 'double', 0.0, 'structured: clip every factor to +-limit, so S stays '
       'bounded in large transients; 0: no clip', read_only=True, min=0.0, max=1e6),
    _P('joints', 'string_array', ['joint1', 'joint2', 'joint3'],
       'Joint names, matched by name in /joint_states; the order of q and of the command. '
       'rrp: three names for (q1, q2, q3); urdf: the URDF joints the controller drives (every '
       'other joint is locked at its neutral position), or empty for the chain from '
       'base_frame to tip_frame',
       read_only=True, distinct=True, non_empty=True),
    _P('robot', 'string', 'rrp', 'Kinematic model: rrp, the paper\'s arm; urdf, any serial '
       'arm from robot_description (Pinocchio)', read_only=True, choices=('rrp', 'urdf')),
    _P('robot_description', 'string', '', 'robot urdf: the URDF XML, as ros2_control takes '
       'it; empty: robot_description_file, else the latched /robot_description topic',
       read_only=True),
    _P('robot_description_file', 'string', '', 'robot urdf: a URDF file, a path or '
       'package://NAME/PATH (this package, example-robot-data, or share/NAME on '
       'AMENT_PREFIX_PATH)', read_only=True),
    _P('base_frame', 'string', '', 'robot urdf: the frame x is measured in (a URDF link)',
       read_only=True),
    _P('tip_frame', 'string', '', 'robot urdf: the frame whose origin is x (a URDF link)',
       read_only=True),
    _P('max_velocity', 'double', 0.1, '~/target: the largest speed of the move to a target '
       'point', 'm/s', min=0.0, min_exclusive=True, max=1e3),
    _P('max_acceleration', 'double', 0.5, '~/target: the largest acceleration of the move',
       'm/s^2', min=0.0, min_exclusive=True, max=1e4),
    _P('target_margin', 'double', 0.01, '~/target: a target closer than this to a face of the '
       'box (or outside it) is refused', 'm', min=0.0, max=100.0),
    _P('weights_file', 'string', '', 'Learned weights to start from (a .npz written by '
       '~/save_weights or simulate --weights-out), read at configure: a file saved for another '
       'basis, law, joint names or kinematic model is refused and the node stays '
       'unconfigured; empty: W_hat(0) = weight_initial. ~/save_weights writes here (empty: '
       '$ROS_HOME/ibnlf_ros/<node>.weights.npz)', read_only=True),
    _P('law', 'string', 'iblf', 'Control law: the paper\'s iBLF, the log-type barrier of Tee, '
       'Ge and Tay (blf) or no barrier (nn), all with the same NN and gains; for comparisons '
       '(see the study command)', read_only=True, choices=('iblf', 'blf', 'nn')),
    _P('state_timeout', 'double', 0.5, 'No JointState for this long (steady clock, whatever '
       'use_sim_time says) is a fault (stale state)',
       's', min=0.0, min_exclusive=True, max=3600.0),
    _P('state_decimation', 'int', 1, 'Publish the state topics every N-th sample', min=1,
       max=1000000),
    _P('state_vector_topics', 'bool', False, 'Also publish the state as the eight older '
       'geometry_msgs/Vector3Stamped topics (~/task_position, ...), beside ~/controller_state; '
       'for tools written for them. Off: one message per sample', read_only=True),
    _P('fault_action', 'string', 'zero_effort',
       'On a fault: zero effort, or hold the last valid command; adaptation is frozen either way',
       choices=FAULT_ACTIONS),
    _P('lossless_outputs', 'bool', False, 'Publish the command and state topics with KEEP_ALL '
       'history, so a stalled subscriber (a recorder) loses nothing; for simulations. False: '
       'KEEP_LAST 100, which never blocks the control loop (a real arm)', read_only=True),
    _P('hot_path', 'string', 'auto', 'Where the 1 kHz path (JointState -> step -> effort) '
       'runs: auto (compiled where supported, else python, with an INFO line saying why), '
       'compiled (a C thread on rcl running the C engine\'s step, outside the interpreter; '
       'robot rrp and law iblf with box_center 0 only: configure fails otherwise), or python '
       '(rclpy and numpy, the reference)',
       read_only=True, choices=('python', 'compiled', 'auto')),
    _P('realtime_priority', 'int', 0, 'SCHED_FIFO priority (1-99) of the compiled 1 kHz '
       'thread and the middleware\'s threads (docs/performance.md); the interpreter\'s threads '
       'stay SCHED_OTHER. 0: off. Needs root, CAP_SYS_NICE or an rtprio limit; refused with '
       'a WARN otherwise. Not applied on the python path', min=0, max=99,
       read_only=True),
    _P('autostart', 'bool', True, 'Configure and activate at start-up (lifecycle); false: '
       'wait in the unconfigured state for `ros2 lifecycle set`', read_only=True),
    _P('diagnostics_period', 'double', 1.0, 'Period of /diagnostics', 's', min=0.0,
       min_exclusive=True, read_only=True, max=3600.0),
)


def kinematics_from(values: Mapping[str, object], robot_description: str | None = None):
    """The kinematic model a (partial) parameter dict names (``robot_description`` overrides
    the parameter, e.g. from the /robot_description topic)."""
    v = merge(CONTROLLER_SCHEMA, values, CONTROLLER_NODE)
    if v['robot'] == 'rrp':
        if len(v['joints']) != 3:
            raise ParameterError(f'joints: expected 3 names for the rrp model (q1, q2, q3), '
                                 f'got {v["joints"]!r}')
        return make_kinematics('rrp')
    return make_kinematics('urdf', robot_description or v['robot_description'],
                           v['robot_description_file'], v['base_frame'], v['tip_frame'],
                           v['joints'] or None)


def controller_params_from(values: Mapping[str, object], kinematics=None) -> ControllerParams:
    """Build ControllerParams from a (partial) parameter dict; raises ParameterError/ValueError.

    The per-joint arrays are sized by the model (``kinematics``, else the one the values
    name): an empty effort_limit takes the model's limits (the URDF's) or 100 per joint.
    """
    v = merge(CONTROLLER_SCHEMA, values, CONTROLLER_NODE)
    kin = kinematics if kinematics is not None else kinematics_from(v)
    limit = v['effort_limit']
    if not limit:
        if kin.effort_limit is not None:
            limit = list(kin.effort_limit)
        elif v['robot'] == 'rrp':
            limit = [DEFAULT_EFFORT_LIMIT] * kin.n
        else:
            raise ParameterError(f'effort_limit: the URDF gives no effort limit > 0 for every '
                                 f'joint of {list(kin.joint_names)}; set one per joint')
    if len(limit) != kin.n:
        raise ParameterError(f'effort_limit has {len(limit)} entries, expected one per joint '
                             f'of the model: {kin.n} ({", ".join(kin.joint_names)})')
    posture = v['posture'] or None
    if posture is not None and len(posture) != kin.n:
        raise ParameterError(f'posture has {len(posture)} entries, expected one per joint of '
                             f'the model: {kin.n} ({", ".join(kin.joint_names)})')
    nn = RBFParams(nodes=v['nn.nodes'], centers=v['nn.centers'], width=float(v['nn.width']),
                   input_scale=v['nn.input_scale'], range_low=v['nn.range_low'],
                   range_high=v['nn.range_high'], grid_inputs=tuple(v['nn.grid_inputs']),
                   seed=v['nn.seed'], basis=v['nn.basis'], lattice=tuple(v['nn.lattice']),
                   lattice_low=v['nn.lattice_low'], lattice_high=v['nn.lattice_high'],
                   lattice_width=float(v['nn.lattice_width']),
                   velocity_scale=float(v['nn.velocity_scale']),
                   acceleration_scale=float(v['nn.acceleration_scale']),
                   friction_width=float(v['nn.friction_width']),
                   factor_limit=float(v['nn.factor_limit']))
    return ControllerParams(
        kc=v['kc'], kz=v['kz'], kw=v['kw'], gamma=v['gamma'], sigma=v['sigma'],
        sigma_p=v['sigma_p'], delta=v['delta'], effort_limit=limit,
        box_center=v['box_center'], nullspace_stiffness=float(v['nullspace_stiffness']),
        nullspace_damping=float(v['nullspace_damping']), posture=posture,
        p_hat_initial=v['p_hat_initial'], weight_initial=float(v['weight_initial']),
        max_adaptation_dt=float(v['max_adaptation_dt']), safety_mass=float(v['safety_mass']),
        adaptation_freeze=v['adaptation_freeze'],
        adaptation_max_error=float(v['adaptation_max_error']), nn=nn)


def joint_names_from(values: Mapping[str, object], kinematics) -> list:
    """The joints of q and of the command, in order: rrp names its three (``joints``); a URDF
    model its chain (``kinematics.joint_names``)."""
    v = merge(CONTROLLER_SCHEMA, values, CONTROLLER_NODE)
    return list(v['joints']) if v['robot'] == 'rrp' else list(kinematics.joint_names)


def weights_identity(values: Mapping[str, object], kinematics, law: str | None = None,
                     params: ControllerParams | None = None) -> dict:
    """What the weights of this parameter set belong to (``ibnlf_ros.core.weights``): the
    basis, the law (``law``, else the ``law`` parameter), the joint names, the model."""
    v = merge(CONTROLLER_SCHEMA, values, CONTROLLER_NODE)
    p = params if params is not None else controller_params_from(v, kinematics)
    return identity_of(p, kinematics, law or v['law'], joint_names_from(v, kinematics))
