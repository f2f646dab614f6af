# Scenario "paper": the simulation of the paper's section 4, taken literally.
# Equation numbers (n) are the paper's; "docs/spec.md" marks a value the spec fixes where the paper is
# silent. One file drives the offline simulator (`simulate paper`) and every node of the ROS
# run (`demo --scenario paper`, or `--ros-args --params-file` on each node).
/**:
  ros__parameters:
    scenario: 'paper'
    duration: 10.0                      # T [s] (docs/scenarios.md)
ibnlf_controller:
  ros__parameters:
    kc: [0.25, 1.3, 1.3]                # constraint half-widths [m], (36)
    kz: [5.0, 5.0, 5.0]                 # kappa_z1..3 = 5 (section 4)
    kw: [100.0, 10.0, 10.0]             # K_w = diag(100, 10, 10) (section 4)
    gamma: [100.0, 100.0, 100.0]        # Gamma_1..3 = 100 (section 4)
    sigma: [1.0, 1.0, 1.0]              # sigma_1..3 = 1 (section 4)
    sigma_p: [0.1, 0.1, 0.1]            # docs/spec.md: not given by the paper
    delta: [0.1, 0.1, 0.1]              # docs/spec.md: not given by the paper [m/s]
    p_hat_initial: [0.1, 0.1, 0.1]      # docs/spec.md: p_hat(0) > 0 required by (23), value not given
    weight_initial: 0.0                 # W_hat(0) = 0 (section 4)
    effort_limit: [1000.0, 1000.0, 1000.0]  # docs/spec.md: the paper has no limit; nothing clips
    nn:
      nodes: 512                        # 2^9 nodes (section 4)
      centers: 'literal'                # all centres mu_j = 0.0 (section 4)
      width: 25.0                       # eta^2 = 25 (section 4)
      input_scale: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]  # unscaled Z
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
