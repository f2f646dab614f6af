"""The compiled path's /joint_states subscription has a network flow of its own.

On the node's shared flow (Fast DDS: one port, one receive thread for every reader of the
participant) a state waited behind the fragments of an 18 MB reference: the compiled
``reference`` blackout phase lost 6-13 ms there (docs/performance.md). The C thread asks rcl
for unique network flow endpoints; this checks that the middleware gave them, i.e. that the
state's port is one no other subscription of the node listens on."""

import os

import pytest
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ibnlf_ros.nodes.controller_node import REFERENCE_QOS

pytestmark = pytest.mark.ros


@pytest.fixture
def hot(ros):
    from ibnlf_ros.nodes.rt import HotPath, HotPathUnavailable
    try:
        hp = HotPath(ros.node, ['joint1', 'joint2', 'joint3'], False, 10)
    except HotPathUnavailable as exc:       # no compiler or rcl headers: said, not skipped
        pytest.fail(f'the compiled hot path is not available here: {exc}')
    try:
        yield hp
    finally:
        hp.destroy()


@pytest.mark.skipif(os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') !=
                    'rmw_fastrtps_cpp', reason='network flow endpoints are what rmw_fastrtps '
                    'reports; other middlewares answer UNSUPPORTED')
def test_the_state_subscription_has_a_network_flow_of_its_own(ros, hot):
    ref = ros.node.create_subscription(MultiDOFJointTrajectory, '/ibnlf_test/reference',
                                       lambda m: None, REFERENCE_QOS, raw=True)
    other = ros.node.create_subscription(JointState, '/joint_states_elsewhere',
                                         lambda m: None, 10)
    mine = hot.state_flow_ports()
    shared = set(hot.state_flow_ports(ref)) | set(hot.state_flow_ports(other))
    assert mine and shared, (mine, shared)
    assert not set(mine) & shared, (f'the state subscription listens on {mine}, which the '
                                    f'node\'s other subscriptions share ({sorted(shared)})')
