# Defaults of node ibnlf_controller, generated from its schema. Do not edit by hand:
# regenerate: python -m ibnlf_ros.params ibnlf_controller > config/ibnlf_controller.yaml
ibnlf_controller:
  ros__parameters:
    # Constraint half-widths per task axis: |x_i| < kc_i [m]
    kc: [0.25, 1.3, 1.3]
    # Gain kappa_z of the virtual control (13), per axis [1/s]
    kz: [5.0, 5.0, 5.0]
    # Diagonal of K_omega in (20), per axis [N s/m]
    kw: [100.0, 10.0, 10.0]
    # NN adaptation gain Gamma_i of (22)
    gamma: [100.0, 100.0, 100.0]
    # NN weight leakage sigma_i of (22)
    sigma: [1.0, 1.0, 1.0]
    # Leakage sigma_p,i of the robust gain (23)
    sigma_p: [0.1, 0.1, 0.1]
    # Width delta_i of tanh(omega/delta) in (20) [m/s]
    delta: [0.1, 0.1, 0.1]
    # Per-joint saturation of the published effort, one per joint in the joints order; empty: the URDF's <limit effort> (robot urdf), 100 per joint (rrp) [N m or N]
    effort_limit: []
    # Centre c of the constraint box in base_frame: |x_i - c_i| < kc_i [m] (read-only)
    box_center: [0.0, 0.0, 0.0]
    # Redundant arms (more than 3 joints): stiffness of the posture term tau_0 = K (posture - q) - D dq, applied in the null space of J [N m/rad]
    nullspace_stiffness: 0.0
    # Redundant arms: joint damping D of the posture term in the null space of J [N m s/rad]
    nullspace_damping: 0.0
    # Redundant arms: the joint posture the null-space term pulls towards, one per joint; empty: the middle of the joint limits (URDF), else 0 [rad or m]
    posture: []
    # Initial robust gains p_hat(0), used at reset
    p_hat_initial: [0.1, 0.1, 0.1]
    # Initial value of every NN weight, used at reset
    weight_initial: 0.0
    # Bound on the task-space mass (arm + payload) the safety brake plans with (5.5 bounds the RRP arm with a 1 kg payload outside its keep-out cylinder: 5.07): braking from v stops within v^2 / (2 a), a = 0.2 min effort_limit / safety_mass [kg]
    safety_mass: 5.5
    # A longer gap between states is capped to this in the adaptation step [s]
    max_adaptation_dt: 0.01
    # When the adaptation (22)-(23) of W_hat and p_hat stops (the freeze form of anti-windup): limits, while the effort limits shorten tracking or the box is violated (the paper's law wherever no limit binds); brakes, also while any safety brake acts (the box brake or wall, the keep-out wall, the spin brake), so W_hat does not wind up against them (general: docs/safety.md). Law iblf only: the other laws have no brakes
    adaptation_freeze: 'limits'
    # No adaptation (22)-(23) either while the tracking error ||z|| = ||x - x_d|| is at least this: what a large transient (a start far from the reference, a load the limits cannot hold) would teach W_hat is not the arm (general: docs/safety.md). 0: adapt at any error. Law iblf only [m]
    adaptation_max_error: 0.0
    nn:
      # Number of RBF nodes l (read-only)
      nodes: 512
      # RBF centre layout (read-only)
      centers: 'literal'
      # RBF width eta^2 (read-only)
      width: 25.0
      # Per-input weights w of Z = [x, dx, alpha, dalpha], multiplying each input in s_j = exp(-||w o (Z - mu_j)||^2 / eta^2): 0 ignores an input, larger values make the RBF narrower along it (read-only)
      input_scale: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      # Lower corner of the centre box (grid, halton, random) (read-only)
      range_low: [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0]
      # Upper corner of the centre box (grid, halton, random) (read-only)
      range_high: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      # Inputs spanned by the grid layout (0..11) (read-only)
      grid_inputs: [0, 1, 2]
      # Seed of the random and halton layouts (read-only)
      seed: 0
      # What S(Z) is: rbf, the paper's Gaussian RBF network (the nn.nodes .. nn.seed above); structured, a lattice over the position times the factors [1, dalpha, dx alpha^T, dx, tanh(dq / eps_f)] that the task-space dynamics are linear in (docs/derivations.md; the nn.lattice .. nn.friction_width below); regressor, regressor_axes, regressor_shared: the RRP arm's rigid-body regressor, whose ideal weights are constants of the arm (the nn.velocity_scale .. nn.factor_limit below; regressor_shared, general's, also compiled, the other two numpy only) (read-only)
      basis: 'rbf'
      # structured: lattice nodes per position axis (x1, x2, x3) (read-only)
      lattice: [3, 9, 9]
      # structured: lower corner of the lattice, in box coordinates x - box_center [m] (read-only)
      lattice_low: [-1.0, -1.0, -1.0]
      # structured: upper corner of the lattice [m] (read-only)
      lattice_high: [1.0, 1.0, 1.0]
      # structured: standard deviation of the lattice Gaussians, in lattice spacings (read-only)
      lattice_width: 1.0
      # structured: v_s, dx / v_s and dx alpha^T / v_s^2 are the velocity factors [m/s] (read-only)
      velocity_scale: 1.0
      # structured: a_s, dalpha / a_s is the inertia factor [m/s^2] (read-only)
      acceleration_scale: 10.0
      # structured: eps_f of the Coulomb factors tanh(dq_j / eps_f), one per joint [rad/s or m/s] (read-only)
      friction_width: 0.02
      # structured: clip every factor to +-limit, so S stays bounded in large transients; 0: no clip (read-only)
      factor_limit: 0.0
    # Joint names, matched by name in /joint_states; the order of q and of the command. rrp: three names for (q1, q2, q3); urdf: the URDF joints the controller drives (every other joint is locked at its neutral position), or empty for the chain from base_frame to tip_frame (read-only)
    joints: ['joint1', 'joint2', 'joint3']
    # Kinematic model: rrp, the paper's arm; urdf, any serial arm from robot_description (Pinocchio) (read-only)
    robot: 'rrp'
    # robot urdf: the URDF XML, as ros2_control takes it; empty: robot_description_file, else the latched /robot_description topic (read-only)
    robot_description: ''
    # robot urdf: a URDF file, a path or package://NAME/PATH (this package, example-robot-data, or share/NAME on AMENT_PREFIX_PATH) (read-only)
    robot_description_file: ''
    # robot urdf: the frame x is measured in (a URDF link) (read-only)
    base_frame: ''
    # robot urdf: the frame whose origin is x (a URDF link) (read-only)
    tip_frame: ''
    # ~/target: the largest speed of the move to a target point [m/s]
    max_velocity: 0.1
    # ~/target: the largest acceleration of the move [m/s^2]
    max_acceleration: 0.5
    # ~/target: a target closer than this to a face of the box (or outside it) is refused [m]
    target_margin: 0.01
    # Learned weights to start from (a .npz written by ~/save_weights or simulate --weights-out), read at configure: a file saved for another basis, law, joint names or kinematic model is refused and the node stays unconfigured; empty: W_hat(0) = weight_initial. ~/save_weights writes here (empty: $ROS_HOME/ibnlf_ros/<node>.weights.npz) (read-only)
    weights_file: ''
    # Control law: the paper's iBLF, the log-type barrier of Tee, Ge and Tay (blf) or no barrier (nn), all with the same NN and gains; for comparisons (see the study command) (read-only)
    law: 'iblf'
    # No JointState for this long (steady clock, whatever use_sim_time says) is a fault (stale state) [s]
    state_timeout: 0.5
    # Publish the state topics every N-th sample
    state_decimation: 1
    # Also publish the state as the eight older geometry_msgs/Vector3Stamped topics (~/task_position, ...), beside ~/controller_state; for tools written for them. Off: one message per sample (read-only)
    state_vector_topics: false
    # On a fault: zero effort, or hold the last valid command; adaptation is frozen either way
    fault_action: 'zero_effort'
    # Publish the command and state topics with KEEP_ALL history, so a stalled subscriber (a recorder) loses nothing; for simulations. False: KEEP_LAST 100, which never blocks the control loop (a real arm) (read-only)
    lossless_outputs: false
    # Where the 1 kHz path (JointState -> step -> effort) runs: auto (compiled where supported, else python, with an INFO line saying why), compiled (a C thread on rcl running the C engine's step, outside the interpreter; robot rrp and law iblf with box_center 0 only: configure fails otherwise), or python (rclpy and numpy, the reference) (read-only)
    hot_path: 'auto'
    # SCHED_FIFO priority (1-99) of the compiled 1 kHz thread and the middleware's threads (docs/performance.md); the interpreter's threads stay SCHED_OTHER. 0: off. Needs root, CAP_SYS_NICE or an rtprio limit; refused with a WARN otherwise. Not applied on the python path (read-only)
    realtime_priority: 0
    # Configure and activate at start-up (lifecycle); false: wait in the unconfigured state for `ros2 lifecycle set` (read-only)
    autostart: true
    # Period of /diagnostics [s] (read-only)
    diagnostics_period: 1.0
