"""ibnlf_ros: adaptive NN task-space control with an integral barrier Lyapunov functional.

- ``ibnlf_ros.core``: the pure control law (numpy only, no ROS);
- ``ibnlf_ros.nodes``: the ROS 2 nodes (controller, reference, recorder);
- ``ibnlf_ros.analyze``, ``ibnlf_ros.demo``: command-line tools.
"""
