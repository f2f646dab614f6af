"""Pure core of ibnlf_ros: iBLF math, RBF network, adaptive laws, kinematics, references, and
saved weights (``weights``).

Imports numpy and nothing of ROS (a test scans the imports).
"""
