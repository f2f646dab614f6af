"""Parameter schema of the simulated plant node ``plant`` (mapped to the model by
``sim_plant.config.PlantConfig``)."""

from __future__ import annotations

from .spec import ParamSpec

__all__ = ['PLANT_SCHEMA', 'PLANT_NODE', 'MODES']

_P = ParamSpec


def _v3(name, default, desc, unit='', **kw):
    return _P(name, 'double_array', list(default), desc, unit, length=3, **kw)


PLANT_NODE = 'plant'
MODES = ('lockstep', 'realtime')


PLANT_SCHEMA = (
    _P('model', 'string', 'rrp', 'Robot model: rrp, the hand-written RRP arm (the next '
       'parameters); urdf, any serial arm from robot_description, by Pinocchio (ABA)',
       read_only=True, choices=('rrp', 'urdf')),
    _P('robot_description', 'string', '', 'model urdf: the URDF XML; empty: '
       'robot_description_file', read_only=True),
    _P('robot_description_file', 'string', '', 'model urdf: a URDF file, a path or '
       'package://NAME/PATH', read_only=True),
    _P('tip_frame', 'string', '', 'model urdf: the frame whose origin carries the payload '
       '(and is ~/end_effector)', read_only=True),
    _P('base_frame', 'string', '', 'model urdf: the frame ~/end_effector is given in',
       read_only=True),
    _v3('masses', [1.0, 0.85, 1.0], 'Link masses m1, m2, m3', 'kg', min=0.0, min_exclusive=True,
        read_only=True),
    _P('l1', 'double', 0.3, 'Length l1', 'm', min=0.0, min_exclusive=True, read_only=True),
    _P('l2', 'double', 0.4, 'Length l2 (inertia only)', 'm', min=0.0, min_exclusive=True,
       read_only=True),
    _P('gravity', 'double', 9.8, 'Gravity: along -x1 (rrp), along -z of the URDF\'s root '
       'frame (urdf)', 'm/s^2', min=0.0, read_only=True),
    _P('friction_viscous', 'double', 2.0, 'Viscous friction f_v (rrp; a URDF gives it per '
       'joint as <dynamics damping>)', min=0.0, read_only=True),
    _P('friction_coulomb', 'double', 1.5, 'Coulomb friction f_c (rrp; a URDF gives it per '
       'joint as <dynamics friction>)', min=0.0, read_only=True),
    _P('friction_epsilon', 'double', 0.01, 'Smoothing eps_c of tanh(qd/eps_c)', 'rad/s',
       min=0.0, min_exclusive=True, read_only=True),
    _P('payload', 'double', 0.0, 'Payload added to m3 (rrp), a point mass at tip_frame (urdf)',
       'kg', min=0.0, read_only=True),
    _P('mass_scale', 'double', 1.0, 'Factor on m1, m2, m3 (rrp), on every link\'s mass and '
       'inertia (urdf)', min=0.0, min_exclusive=True, read_only=True),
    _P('friction_scale', 'double', 1.0, 'Factor on f_v and f_c', min=0.0, read_only=True),
    _P('disturbance', 'double_array', [], 'Additive joint torque disturbance, one per joint; '
       'empty: none', 'N m or N', read_only=True),
    _P('disturbance_start', 'double', 0.0, 'Sim time the disturbance begins', 's', min=0.0,
       read_only=True),
    _P('payload_step_time', 'double', -1.0, 'Sim time of a payload step; negative: none', 's',
       read_only=True),
    _P('payload_step_mass', 'double', 0.0, 'Payload added at payload_step_time', 'kg',
       min=0.0, read_only=True),
    _P('noise_position_std', 'double', 0.0, 'Std of Gaussian noise on the measured q', min=0.0,
       read_only=True),
    _P('noise_velocity_std', 'double', 0.0, 'Std of Gaussian noise on the measured qd', min=0.0,
       read_only=True),
    _P('noise_seed', 'int', 0, 'Seed of the measurement noise', min=0, read_only=True),
    _P('dt', 'double', 0.001, 'Sample period (controller rate)', 's', min=0.0,
       min_exclusive=True, read_only=True),
    _P('substeps', 'int', 4, 'RK4 substeps per sample', min=1, read_only=True),
    _P('initial_space', 'string', 'task', 'Initial state given in task space (via IK; rrp '
       'only) or joint space', read_only=True, choices=('task', 'joint')),
    _P('initial_position', 'double_array', [0.21, 0.64, 0.84], 'Initial x (task, 3) or q '
       '(joint, one per joint)', read_only=True),
    _P('initial_velocity', 'double_array', [0.0, 0.0, 0.0], 'Initial dx (task, 3) or qd '
       '(joint, one per joint)', read_only=True),
    _P('mode', 'string', 'lockstep', 'lockstep: wait for the answer to each state; realtime: '
       'wall-clock timer with the latest command held', read_only=True, choices=MODES),
    _P('command_timeout', 'double', 5.0, 'lockstep: wall time to wait for a command before '
       'reporting a missing controller', 's', min=0.0, min_exclusive=True, read_only=True),
    _P('effort_limit', 'double_array', [], 'Actuator effort limits, one per joint (commands '
       'are clipped); empty: the URDF\'s <limit effort> (urdf), 1000 per joint (rrp)',
       'N m or N', min=0.0, min_exclusive=True, read_only=True),
    _P('joints', 'string_array', ['joint1', 'joint2', 'joint3'], 'Joint names of the '
       'JointState, in order: (q1, q2, q3) for rrp; the URDF joints driven for urdf (the '
       'others are locked at their neutral position)', read_only=True, distinct=True,
       non_empty=True),
    _P('duration', 'double', 0.0, 'Stop after this much sim time; 0 runs forever', 's',
       min=0.0, read_only=True),
    _P('inject_drop_state_every', 'int', 0, 'Fault injection: every N-th state is not '
       'published (the arm moves on with the command held); 0: off', min=0, read_only=True),
    _P('inject_drop_command_every', 'int', 0, 'Fault injection: every N-th command is lost (the '
       'previous one stays held); 0: off', min=0, read_only=True),
    _P('inject_state_delay', 'double', 0.0, 'Fault injection (lockstep): wall time to hold back '
       'every state before publishing it', 's', min=0.0, read_only=True),
    _P('wait_for_subscribers', 'int', 1, 'Matched subscribers of /joint_states to wait for '
       'before the first state; all but one (the controller) must also be matched on /clock '
       'and ~/end_effector (a recorder)', min=0, read_only=True),
    _P('hot_path', 'string', 'auto', 'Where the 1 kHz loop (commands in; integrate; '
       '/joint_states, /clock and ~/end_effector out) runs: auto (compiled where supported, '
       'else python, with an INFO line saying why), compiled (a C thread on the node\'s rcl '
       'handle, the C engine\'s RK4 arm, outside the interpreter; model rrp without '
       'measurement noise only: the node refuses to start otherwise), or python (rclpy, the '
       'reference)', read_only=True,
       choices=('python', 'compiled', 'auto')),
    _P('realtime_priority', 'int', 0, 'SCHED_FIFO priority (1-99) of the compiled 1 kHz '
       'thread and the middleware\'s threads (docs/performance.md); the interpreter\'s threads '
       'stay SCHED_OTHER. 0: off. Needs root, CAP_SYS_NICE or an rtprio limit; refused with '
       'a WARN otherwise. Not applied on the python path', min=0, max=99,
       read_only=True),
    _P('start_delay', 'double', 0.0, 'Wall time to wait after the subscribers appeared (lets a '
       'recorder match every topic)', 's', min=0.0, read_only=True),
)
