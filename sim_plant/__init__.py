"""The simulated plant: the RRP arm's and URDF arms' dynamics, the integrator, the batched arm,
its configuration, and the plant node.

The arrow points from here to ``ibnlf_ros.core`` (kinematics), never back: the controller
must never see the dynamics. The offline runner and the studies are in ``ibnlf_ros.offline``.
"""
