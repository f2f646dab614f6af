# Scenario "general-lattice": general's lattice design until 2026-12-25, kept for reproduction
# (docs/scenarios.md): the paper's task (35)-(36) with a basis that covers the arm, not one
# circle (issue 18). Its weights are a fit along the path it ran, so a warm start helps only
# on the reference it was learned on; general.yaml now uses the regressor basis. The NN is
# the structured lattice of docs/derivations.md (D4): normalised Gaussians on a 3 x 11 x 11
# lattice over the box, each times the factors [1, dalpha, dx alpha^T, dx,
# tanh(dq)] that the task-space dynamics M_x dalpha + C_x alpha + G_x + F_x are linear in, so
# what is learned at a position holds for any speed and direction there. Gamma, the factor
# limit and v_s were chosen on the seed-0 draws of ibnlf_ros/offline/references.py (the
# learning table reports other seeds) and on the paper's start (docs/scenarios.md);
# kz, kw, the plant and the reference are the paper's, as in tuned.yaml.
/**:
  ros__parameters:
    scenario: 'general-lattice'
    duration: 20.0                      # [s] long enough to show learning (docs/scenarios.md)
ibnlf_controller:
  ros__parameters:
    kc: [0.25, 1.3, 1.3]                # constraint half-widths [m], (36)
    kz: [5.0, 5.0, 5.0]                 # kappa_z1..3 = 5 (section 4)
    kw: [100.0, 10.0, 10.0]             # K_w = diag(100, 10, 10) (section 4)
    gamma: [20000.0, 20000.0, 20000.0]  # general: the factors are O(1) and S sums to <= |v|
    sigma: [1.0e-5, 1.0e-5, 1.0e-5]     # as tuned; with this Gamma the leakage time is 5 s
    sigma_p: [0.1, 0.1, 0.1]            # docs/spec.md: not given by the paper
    delta: [0.1, 0.1, 0.1]              # docs/spec.md: not given by the paper [m/s]
    p_hat_initial: [0.1, 0.1, 0.1]      # docs/spec.md: p_hat(0) > 0 required by (23), value not given
    weight_initial: 0.0                 # W_hat(0) = 0 (section 4)
    effort_limit: [1000.0, 1000.0, 1000.0]  # docs/spec.md: the paper has no limit; nothing clips
    # general: no adaptation while a safety brake acts either (not only while the limits bind):
    # Gamma = 2e4 on O(1) factors otherwise winds W up against the brakes and 7 of 3000 runs of
    # the safety study at limits of 100 left the box; with it 0 (docs/safety.md)
    adaptation_freeze: 'brakes'
    nn:
      basis: 'structured'               # general: the structured lattice basis (issue 18)
      lattice: [3, 11, 11]              # lattice nodes over x1, x2, x3: 363 nodes x 19 = 6897
      lattice_low: [-0.25, -1.3, -1.3]  # the box (36)
      lattice_high: [0.25, 1.3, 1.3]
      lattice_width: 1.0                # Gaussian std = one lattice spacing
      velocity_scale: 3.0               # v_s [m/s]: pi^2 / v_s^2 = 1.1 on (35), below the limit
      acceleration_scale: 10.0          # a_s [m/s^2]
      friction_width: 0.02              # eps_f [rad/s, m/s]
      factor_limit: 3.0                 # clip factors: bounded S in the start transient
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
