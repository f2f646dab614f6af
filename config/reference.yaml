# Defaults of node reference, generated from its schema. Do not edit by hand:
# regenerate: python -m ibnlf_ros.params reference > config/reference.yaml
reference:
  ros__parameters:
    # Trajectory kind (read-only)
    type: 'sinusoid'
    # sinusoid: centre [m] (read-only)
    offset: [0.2, 0.0, 0.0]
    # sinusoid: amplitude of sin(omega t) [m] (read-only)
    sin_amplitude: [0.0, 0.0, 1.0]
    # sinusoid: amplitude of cos(omega t) [m] (read-only)
    cos_amplitude: [0.0, -1.0, 0.0]
    # sinusoid: angular frequency [rad/s] (read-only)
    omega: [3.141592653589793, 3.141592653589793, 3.141592653589793]
    # waypoints: arrival times [s] (read-only)
    waypoint_times: [0.0]
    # waypoints: positions, 3 numbers per time (rest-to-rest quintic between them) [m] (read-only)
    waypoints: [0.2, 0.64, 0.84]
    # Spacing of the points sent [s] (read-only)
    point_spacing: 0.01
    # Length of each message of a trajectory longer than 30 s or endless [s] (read-only)
    segment_duration: 2.0
    # A segment is sent this long before the previous one ends [s] (read-only)
    lookahead: 1.0
    # Length of the trajectory (the scenario duration); 0 means endless [s] (read-only)
    duration: 0.0
