"""The ``hot_path`` fixture: a module that uses it runs each of its tests with the
controller's 1 kHz path in Python (rclpy and numpy) and compiled (the C thread on rcl,
ibnlf_ros/nodes/hotpath_rt.c), so SPEC section 8's rows are held on both paths by the same
tests. ``plant_hot_path`` does the same for the plant's 1 kHz loop (sim_plant/plant_rt.c).
"""

import pytest
import rosutil

HOT_PATHS = ('python', 'compiled')


@pytest.fixture(params=HOT_PATHS)
def hot_path(request, monkeypatch):
    monkeypatch.setattr(rosutil, 'HOT_PATH', request.param)
    return request.param


@pytest.fixture(params=HOT_PATHS)
def plant_hot_path(request, monkeypatch):
    monkeypatch.setattr(rosutil, 'PLANT_HOT_PATH', request.param)
    return request.param
