# Scenario "tuned": the paper's task (35)-(36) with NN settings that actually learn.
# Why the paper's literal NN cannot learn: with sigma = 1 and Gamma = 100 the weights leak away
# within 1/(Gamma sigma) = 10 ms, and 512 identical centres act as one node. Here the centres
# form a 20 x 20 grid over the plane of the circle (x2, x3), the other inputs are ignored
# (scale 0: along this periodic task the position fixes the phase), and the leakage is small.
# Gains kz, kw, the plant and the reference are the paper's (see paper.yaml for sources).
# One file drives `simulate tuned` and every node of `demo --scenario tuned`.
/**:
  ros__parameters:
    scenario: 'tuned'
    duration: 20.0                      # [s] long enough to show learning (docs/scenarios.md)
ibnlf_controller:
  ros__parameters:
    kc: [0.25, 1.3, 1.3]                # constraint half-widths [m], (36)
    kz: [5.0, 5.0, 5.0]                 # kappa_z1..3 = 5 (section 4)
    kw: [100.0, 10.0, 10.0]             # K_w = diag(100, 10, 10) (section 4)
    gamma: [100.0, 100.0, 100.0]        # Gamma_1..3 = 100, as the paper
    sigma: [1.0e-5, 1.0e-5, 1.0e-5]     # tuned: leakage time 1/(Gamma sigma) = 1000 s
    sigma_p: [0.1, 0.1, 0.1]            # docs/spec.md: not given by the paper
    delta: [0.1, 0.1, 0.1]              # docs/spec.md: not given by the paper [m/s]
    p_hat_initial: [0.1, 0.1, 0.1]      # docs/spec.md: p_hat(0) > 0 required by (23), value not given
    weight_initial: 0.0                 # W_hat(0) = 0 (section 4)
    effort_limit: [1000.0, 1000.0, 1000.0]  # docs/spec.md: the paper has no limit; nothing clips
    nn:
      nodes: 400                        # tuned: a 20 x 20 grid
      centers: 'grid'
      grid_inputs: [1, 2]               # over x2, x3 (Z = [x, dx, alpha, dalpha])
      range_low: [-1.2, -1.2, -1.2, -1.2, -1.2, -1.2, -1.2, -1.2, -1.2, -1.2, -1.2, -1.2]
      range_high: [1.2, 1.2, 1.2, 1.2, 1.2, 1.2, 1.2, 1.2, 1.2, 1.2, 1.2, 1.2]
      width: 0.06                       # eta^2 [m^2]: about 1.9 grid spacings of 0.126 m
      input_scale: [0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # x2, x3 only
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
