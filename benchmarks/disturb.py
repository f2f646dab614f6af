"""What a user does to a running controller, in a loop, for the blackout benchmark:
``disturb.py params|reference|services|save SECONDS``.

- params: an atomic set of kw and kz every 20 ms (what `ros2 param set` sends), alternating;
- reference: a 100,000-point reference (1 ms apart, the paper's sinusoid) every 1.5 s;
- services: reset_adaptation and freeze_adaptation(false) every 20 ms;
- save: save_weights every 20 ms (each writes the weights file, in $ROS_HOME of the controller).
Prints one line: how many it sent.
"""

import sys
import time

import numpy as np
import rclpy
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParametersAtomically
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ibnlf_ros.core.reference import Sinusoid
from ibnlf_ros.nodes.conversions import trajectory_to_msg


def _p(name, values):
    return Parameter(name=name, value=ParameterValue(
        type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=list(values)))


def _call(node, client, req, timeout=2.0):
    fut = client.call_async(req)
    end = time.monotonic() + timeout
    while not fut.done() and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.005)
    if not fut.done():
        client.remove_pending_request(fut)


def main() -> int:
    mode, seconds = sys.argv[1], float(sys.argv[2])
    rclpy.init()
    node = rclpy.create_node('bench_disturb')
    sent = 0
    end = time.monotonic() + seconds
    if mode == 'params':
        c = node.create_client(SetParametersAtomically,
                               '/ibnlf_controller/set_parameters_atomically')
        c.wait_for_service(timeout_sec=10)
        while time.monotonic() < end:
            k = 1.0 + 0.1 * (sent % 2)
            _call(node, c, SetParametersAtomically.Request(parameters=[
                _p('kw', [100.0 * k, 10.0 * k, 10.0 * k]), _p('kz', [5.0 * k] * 3)]))
            sent += 1
            time.sleep(0.02)
    elif mode == 'reference':
        qos = QoSProfile(depth=64, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        pub = node.create_publisher(MultiDOFJointTrajectory, '/ibnlf_controller/reference', qos)
        ref = Sinusoid(np.array([0.2, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]),
                       np.array([0.0, -1.0, 0.0]), np.full(3, np.pi))
        t = np.arange(100_000) * 1e-3
        msg = trajectory_to_msg(0, t, *ref.sample(t))
        while pub.get_subscription_count() < 1:
            rclpy.spin_once(node, timeout_sec=0.05)
        while time.monotonic() < end:
            pub.publish(msg)
            sent += 1
            rclpy.spin_once(node, timeout_sec=1.5)
    elif mode == 'services':
        r = node.create_client(Trigger, '/ibnlf_controller/reset_adaptation')
        f = node.create_client(SetBool, '/ibnlf_controller/freeze_adaptation')
        r.wait_for_service(timeout_sec=10)
        f.wait_for_service(timeout_sec=10)
        while time.monotonic() < end:
            _call(node, r, Trigger.Request())
            _call(node, f, SetBool.Request(data=False))
            sent += 2
            time.sleep(0.02)
    elif mode == 'save':
        c = node.create_client(Trigger, '/ibnlf_controller/save_weights')
        c.wait_for_service(timeout_sec=10)
        while time.monotonic() < end:
            _call(node, c, Trigger.Request())
            sent += 1
            time.sleep(0.02)
    print(f'disturb {mode}: sent {sent}', flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
