# Scenario "panda": the Franka Emika Panda (7 joints) from its URDF, the controller's task
# space the position of the hand's TCP in the robot's base frame panda_link0 (z up).
# The URDF is the one of the PyPI package example-robot-data; its fingers are locked (not in
# `joints`). Controller and plant read the same file; the controller knows only the
# kinematics (Pinocchio FK and J), the plant integrates the full rigid-body dynamics (ABA).
# One file drives `simulate panda` and every node of `demo --scenario panda`.
/**:
  ros__parameters:
    scenario: 'panda'
    duration: 20.0                      # [s] five laps of the circle
ibnlf_controller:
  ros__parameters:
    robot: 'urdf'
    robot_description_file: 'package://example-robot-data/robots/panda_description/urdf/panda.urdf'
    base_frame: 'panda_link0'
    tip_frame: 'panda_hand_tcp'
    joints: ['panda_joint1', 'panda_joint2', 'panda_joint3', 'panda_joint4', 'panda_joint5',
             'panda_joint6', 'panda_joint7']
    # the box: a work area in front of the robot, centred on the start of the TCP
    box_center: [0.484, 0.08, 0.4126]   # c [m] in panda_link0
    kc: [0.1, 0.18, 0.2]                # |x_i - c_i| < kc_i [m]
    kz: [5.0, 5.0, 5.0]
    kw: [100.0, 100.0, 100.0]
    gamma: [100.0, 100.0, 100.0]
    sigma: [1.0e-5, 1.0e-5, 1.0e-5]
    sigma_p: [0.1, 0.1, 0.1]
    delta: [0.1, 0.1, 0.1]
    p_hat_initial: [0.1, 0.1, 0.1]
    weight_initial: 0.0
    # effort_limit: not set, so the URDF's: 87 N m (joints 1-4), 12 N m (5-7)
    safety_mass: 13.0                   # [kg] bounds the largest task-space mass over the box: 12.8 with 1 kg (sampled)
    nullspace_stiffness: 50.0           # [N m/rad] towards the posture, in the null space
    nullspace_damping: 5.0              # [N m s/rad]
    posture: [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
    nn:
      nodes: 225                        # a 15 x 15 grid over the plane of the circle
      centers: 'grid'
      grid_inputs: [1, 2]               # over x2 - c2, x3 - c3
      range_low: [-0.2, -0.2, -0.2, -0.2, -0.2, -0.2, -0.2, -0.2, -0.2, -0.2, -0.2, -0.2]
      range_high: [0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2]
      width: 0.003                      # eta^2 [m^2]: about 1.9 grid spacings of 0.029 m
      input_scale: [0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
plant:
  ros__parameters:
    model: 'urdf'
    robot_description_file: 'package://example-robot-data/robots/panda_description/urdf/panda.urdf'
    base_frame: 'panda_link0'           # of ~/end_effector
    tip_frame: 'panda_hand_tcp'         # the payload's place
    joints: ['panda_joint1', 'panda_joint2', 'panda_joint3', 'panda_joint4', 'panda_joint5',
             'panda_joint6', 'panda_joint7']     # the fingers are locked
    gravity: 9.81
    friction_scale: 1.0                 # the URDF's <dynamics damping friction>
    initial_space: 'joint'
    initial_position: [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]   # q(0) [rad]
    initial_velocity: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    dt: 0.001
    substeps: 4
    # effort_limit: not set, so the URDF's
reference:
  ros__parameters:
    type: 'sinusoid'                    # a circle of radius 0.12 m in the y-z plane
    offset: [0.484, 0.12, 0.4126]       # x_d2 = 0.12 - 0.12 cos(w t): 0.02 m from the +y face
    sin_amplitude: [0.0, 0.0, 0.12]
    cos_amplitude: [0.0, -0.12, 0.0]
    omega: [1.5707963267948966, 1.5707963267948966, 1.5707963267948966]  # pi/2 [rad/s]
