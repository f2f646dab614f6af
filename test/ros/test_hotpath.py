"""hotpath's two uses of rclpy internals (a wait set over chosen subscriptions, taking a
message with its info) and its public contract: the executor never runs a direct
subscription, the loop does, in its own thread. This test fails when rclpy changes them."""

import threading
import time

import pytest
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import Int64

from ibnlf_ros.nodes import hotpath

pytestmark = pytest.mark.ros


@pytest.fixture
def node(ros):
    n = ros.node.__class__('hotpath_test', context=ros.context)
    try:
        yield n
    finally:
        n.destroy_node()


def test_internals_wait_and_take_with_message_info(ros, node):
    got = []
    ex = SingleThreadedExecutor(context=ros.context)
    loop = hotpath.DirectLoop(node, ex)
    sub = loop.subscribe(Int64, '/hotpath_test', lambda m, info: got.append((m, info)), 10,
                         with_info=True)
    pub = node.create_publisher(Int64, '/hotpath_test', 10)
    end = time.monotonic() + 10
    while pub.get_subscription_count() < 1 and time.monotonic() < end:
        time.sleep(0.01)
    for k in range(3):
        pub.publish(Int64(data=k))
    end = time.monotonic() + 10
    while len(got) < 3 and time.monotonic() < end:
        loop.spin_once(0.05)
    assert [m.data for m, _ in got] == [0, 1, 2]
    seq = [info['publication_sequence_number'] for _, info in got]
    assert seq == sorted(seq) and len(set(seq)) == 3
    assert hotpath._take(sub) is None                 # drained
    ready = hotpath._wait_set([sub], [], ros.context, 1_000_000)
    assert ready == []                                 # nothing queued: nothing ready
    loop.destroy()
    ex.shutdown()


def test_the_executor_never_runs_a_direct_subscription(ros, node):
    ran_in = []
    ex = SingleThreadedExecutor(context=ros.context)
    loop = hotpath.DirectLoop(node, ex)
    loop.subscribe(Int64, '/hotpath_direct', lambda m: ran_in.append(
        threading.current_thread().name), 10)
    ex.add_node(node)
    pub = node.create_publisher(Int64, '/hotpath_direct', 10)
    end = time.monotonic() + 10
    while pub.get_subscription_count() < 1 and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.01)
    pub.publish(Int64(data=1))
    for _ in range(20):
        ex.spin_once(timeout_sec=0.01)           # the executor must not take it
    assert ran_in == []
    end = time.monotonic() + 10
    while not ran_in and time.monotonic() < end:
        loop.spin_once(0.05)                     # the loop does, in this thread
    assert ran_in == [threading.current_thread().name]
    loop.destroy()
    ex.shutdown()
