# Scenario "general": the paper's task (35)-(36) with a network whose weights are the arm's
# (issue 18). The NN is the RRP arm's rigid-body regressor with one parameter vector for the
# three axes (nn.basis regressor_shared, docs/derivations.md (R1)-(R3)): task-space forces that
# are linear in the tip mass, gravity, the joint inertias and the joints' viscous and Coulomb
# friction, so what one reference teaches holds on another (a warm start halves the start of
# every other reference of the suite). Gamma, sigma, a_s, the factor clip and v_s were chosen
# on the seed-1 warm-start pairs of ibnlf_ros/offline/references.py (v_s also on the seed-1
# learning table) and checked on seed 2, which chose nothing (docs/scenarios.md); kz, kw, the
# plant and the reference are the paper's, as in tuned.yaml. The lattice design that was
# "general" until 2026-12-25 is general-lattice.yaml.
/**:
  ros__parameters:
    scenario: 'general'
    duration: 20.0                      # [s] long enough to show learning (docs/scenarios.md)
ibnlf_controller:
  ros__parameters:
    kc: [0.25, 1.3, 1.3]                # constraint half-widths [m], (36)
    kz: [5.0, 5.0, 5.0]                 # kappa_z1..3 = 5 (section 4)
    kw: [100.0, 10.0, 10.0]             # K_w = diag(100, 10, 10) (section 4)
    gamma: [300.0, 300.0, 300.0]        # one Gamma for the shared theta (R3); 11 weights
    sigma: [3.0e-4, 3.0e-4, 3.0e-4]     # leakage: Gamma sigma = 0.09 /s (docs/scenarios.md)
    sigma_p: [0.1, 0.1, 0.1]            # docs/spec.md: not given by the paper
    delta: [0.1, 0.1, 0.1]              # docs/spec.md: not given by the paper [m/s]
    p_hat_initial: [0.1, 0.1, 0.1]      # docs/spec.md: p_hat(0) > 0 required by (23), value not given
    weight_initial: 0.0                 # W_hat(0) = 0 (section 4)
    effort_limit: [1000.0, 1000.0, 1000.0]  # docs/spec.md: the paper has no limit; nothing clips
    # no adaptation while a safety brake acts (not only while the limits bind), nor while the
    # tracking error is 0.1 m or more: what a far start or a load the limits cannot hold
    # would teach theta is not the arm, and 9 of 200 runs of the safety study at limits of 100
    # left the box without the second (docs/safety.md)
    adaptation_freeze: 'brakes'
    adaptation_max_error: 0.1           # [m]
    nn:
      basis: 'regressor_shared'         # the rigid-body regressor, one theta (R3)
      velocity_scale: 1.5               # v_s [m/s, rad/s]: about the joints' speeds (1: a tour 2.5 mm)
      acceleration_scale: 3.0           # a_s [m/s^2]
      friction_width: 0.02              # eps_f [rad/s, m/s]
      factor_limit: 10.0                # clip factors: bounded S near the keep-out cylinder
plant:
  ros__parameters:
    masses: [1.0, 0.85, 1.0]            # m1, m2, m3 [kg] (docs/derivations.md)
    l1: 0.3                             # [m] (docs/derivations.md)
    l2: 0.4                             # [m] (docs/derivations.md)
    gravity: 9.8                        # [m/s^2] along -x1 (docs/derivations.md)
    friction_viscous: 2.0               # f_v (docs/derivations.md)
    friction_coulomb: 1.5               # f_c (docs/derivations.md)
    friction_epsilon: 0.01              # eps_c (docs/derivations.md)
    initial_space: 'task'
    initial_position: [0.21, 0.64, 0.84]  # x(0) (section 4)
    initial_velocity: [0.0, 0.0, 0.0]   # the paper's second "x = [0, 0, 0]" is dx(0) (docs/spec.md)
    dt: 0.001                           # controller sample 1 ms (docs/scenarios.md)
    substeps: 4                         # RK4 substeps per sample (docs/scenarios.md)
    effort_limit: [1000.0, 1000.0, 1000.0]  # docs/spec.md: actuator limits; the paper has none
reference:
  ros__parameters:
    type: 'sinusoid'                    # x_d = [0.2, -cos(pi t), sin(pi t)] (35)
    offset: [0.2, 0.0, 0.0]             # x_d1 = 0.2 (35)
    sin_amplitude: [0.0, 0.0, 1.0]      # x_d3 = sin(pi t) (35)
    cos_amplitude: [0.0, -1.0, 0.0]     # x_d2 = -cos(pi t) (35)
    omega: [3.141592653589793, 3.141592653589793, 3.141592653589793]  # pi [rad/s]
