"""Pure core of ibnlf_ros: iBLF math, RBF network, adaptive laws, kinematics, references.

Imports numpy and nothing of ROS (a test scans the imports).
"""
