"""Simulated robots for ibnlf_ros: the RRP arm's dynamics, integrators and the plant node.

The arrow points from here to ``ibnlf_ros.core`` (kinematics), never back: the controller
must never see the dynamics.
"""
