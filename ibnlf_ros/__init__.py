"""ibnlf_ros: adaptive NN task-space control with an integral barrier Lyapunov functional.

- ``ibnlf_ros.core``: the pure control law (numpy only, no ROS);
- ``ibnlf_ros.nodes``: the ROS 2 nodes (controller, reference) and their message conversions;
- ``ibnlf_ros.params``: one schema per node, and the ROS declarations derived from it;
- ``ibnlf_ros.bag``: MCAP bags: writing, reading, recovery, and the ``record`` node;
- ``ibnlf_ros.analysis``: bags to metrics, figures and tables;
- ``ibnlf_ros.offline``: offline runs without ROS (simulate, the studies, the C engine);
- ``ibnlf_ros.demo``, ``ibnlf_ros.scenario``: the end-to-end run and the scenario loader.
"""
