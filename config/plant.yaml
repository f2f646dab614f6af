# Defaults of node plant, generated from its schema. Do not edit by hand:
# regenerate: python -m ibnlf_ros.params plant > config/plant.yaml
plant:
  ros__parameters:
    # Robot model: rrp, the hand-written RRP arm (the next parameters); urdf, any serial arm from robot_description, by Pinocchio (ABA) (read-only)
    model: 'rrp'
    # model urdf: the URDF XML; empty: robot_description_file (read-only)
    robot_description: ''
    # model urdf: a URDF file, a path or package://NAME/PATH (read-only)
    robot_description_file: ''
    # model urdf: the frame whose origin carries the payload (and is ~/end_effector) (read-only)
    tip_frame: ''
    # model urdf: the frame ~/end_effector is given in (read-only)
    base_frame: ''
    # Link masses m1, m2, m3 [kg] (read-only)
    masses: [1.0, 0.85, 1.0]
    # Length l1 [m] (read-only)
    l1: 0.3
    # Length l2 (inertia only) [m] (read-only)
    l2: 0.4
    # Gravity: along -x1 (rrp), along -z of the URDF's root frame (urdf) [m/s^2] (read-only)
    gravity: 9.8
    # Viscous friction f_v (rrp; a URDF gives it per joint as <dynamics damping>) (read-only)
    friction_viscous: 2.0
    # Coulomb friction f_c (rrp; a URDF gives it per joint as <dynamics friction>) (read-only)
    friction_coulomb: 1.5
    # Smoothing eps_c of tanh(qd/eps_c) [rad/s] (read-only)
    friction_epsilon: 0.01
    # Payload added to m3 (rrp), a point mass at tip_frame (urdf) [kg] (read-only)
    payload: 0.0
    # Factor on m1, m2, m3 (rrp), on every link's mass and inertia (urdf) (read-only)
    mass_scale: 1.0
    # Factor on f_v and f_c (read-only)
    friction_scale: 1.0
    # Additive joint torque disturbance, one per joint; empty: none [N m or N] (read-only)
    disturbance: []
    # Sim time the disturbance begins [s] (read-only)
    disturbance_start: 0.0
    # Sim time of a payload step; negative: none [s] (read-only)
    payload_step_time: -1.0
    # Payload added at payload_step_time [kg] (read-only)
    payload_step_mass: 0.0
    # Std of Gaussian noise on the measured q (read-only)
    noise_position_std: 0.0
    # Std of Gaussian noise on the measured qd (read-only)
    noise_velocity_std: 0.0
    # Seed of the measurement noise (read-only)
    noise_seed: 0
    # Sample period (controller rate) [s] (read-only)
    dt: 0.001
    # RK4 substeps per sample (read-only)
    substeps: 4
    # Initial state given in task space (via IK; rrp only) or joint space (read-only)
    initial_space: 'task'
    # Initial x (task, 3) or q (joint, one per joint) (read-only)
    initial_position: [0.21, 0.64, 0.84]
    # Initial dx (task, 3) or qd (joint, one per joint) (read-only)
    initial_velocity: [0.0, 0.0, 0.0]
    # lockstep: wait for the answer to each state; realtime: wall-clock timer with the latest command held (read-only)
    mode: 'lockstep'
    # lockstep: wall time to wait for a command before reporting a missing controller [s] (read-only)
    command_timeout: 5.0
    # Actuator effort limits, one per joint (commands are clipped); empty: the URDF's <limit effort> (urdf), 1000 per joint (rrp) [N m or N] (read-only)
    effort_limit: []
    # Joint names of the JointState, in order: (q1, q2, q3) for rrp; the URDF joints driven for urdf (the others are locked at their neutral position) (read-only)
    joints: ['joint1', 'joint2', 'joint3']
    # Stop after this much sim time; 0 runs forever [s] (read-only)
    duration: 0.0
    # Fault injection: every N-th state is not published (the arm moves on with the command held); 0: off (read-only)
    inject_drop_state_every: 0
    # Fault injection: every N-th command is lost (the previous one stays held); 0: off (read-only)
    inject_drop_command_every: 0
    # Fault injection (lockstep): wall time to hold back every state before publishing it [s] (read-only)
    inject_state_delay: 0.0
    # Matched subscribers of /joint_states to wait for before the first state; all but one (the controller) must also be matched on /clock and ~/end_effector (a recorder) (read-only)
    wait_for_subscribers: 1
    # Where the 1 kHz loop (commands in; integrate; /joint_states, /clock and ~/end_effector out) runs: auto (compiled where supported, else python, with an INFO line saying why), compiled (a C thread on the node's rcl handle, the C engine's RK4 arm, outside the interpreter; model rrp without measurement noise only: the node refuses to start otherwise), or python (rclpy, the reference) (read-only)
    hot_path: 'auto'
    # SCHED_FIFO priority (1-99) of the compiled 1 kHz thread and the middleware's threads (docs/performance.md); the interpreter's threads stay SCHED_OTHER. 0: off. Needs root, CAP_SYS_NICE or an rtprio limit; refused with a WARN otherwise. Not applied on the python path (read-only)
    realtime_priority: 0
    # Wall time to wait after the subscribers appeared (lets a recorder match every topic) [s] (read-only)
    start_delay: 0.0
