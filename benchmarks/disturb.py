"""What a user does to a running controller, in a loop, for the blackout benchmark:
``disturb.py MODE SECONDS``, MODE one of

- params: an atomic set of kw and kz every 20 ms (what `ros2 param set` sends), alternating;
- params_1khz: the same sets at about 1 kHz, each sent 1 ms after the last without waiting
  for its answer (at most 20 unanswered);
- reference: a 100,000-point reference (1 ms apart, the paper's sinusoid) every 1.5 s;
- reference_30s: a 30 s reference of 3,001 points (10 ms apart) every 0.5 s;
- services: reset_adaptation and freeze_adaptation(false) every 20 ms;
- services_tight: the same two calls back to back, each as soon as the last is answered;
- save: save_weights every 20 ms (each writes the weights file, in $ROS_HOME of the controller).

References go out as the bytes rclpy serializes once (the same bytes on the wire as a typed
publish, without rebuilding 100,000 message objects per send). Prints ``disturb MODE:
started`` once when its disturbance begins (the benchmark times from that line: building a
100,000-point message takes seconds; a reference mode then waits 1 s, so its first reference
falls inside the timed phase), a line per reference sent with its Unix time, and at the end
how many it sent.
"""

import sys
import time

import numpy as np
import rclpy
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParametersAtomically
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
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
    try:
        return _run(sys.argv[1], float(sys.argv[2]))
    except KeyboardInterrupt:           # the benchmark ends a phase with SIGINT
        return 0


def _run(mode: str, seconds: float) -> int:
    rclpy.init()
    node = rclpy.create_node('bench_disturb')
    sent = 0
    end = time.monotonic() + seconds
    said = []

    def started():
        # once, as the first disturbance goes out: the benchmark times from here
        if not said:
            said.append(True)
            print(f'disturb {mode}: started', flush=True)
    if mode in ('params', 'params_1khz'):
        c = node.create_client(SetParametersAtomically,
                               '/ibnlf_controller/set_parameters_atomically')
        c.wait_for_service(timeout_sec=10)
        pending = []
        while time.monotonic() < end:
            k = 1.0 + 0.1 * (sent % 2)
            req = SetParametersAtomically.Request(parameters=[
                _p('kw', [100.0 * k, 10.0 * k, 10.0 * k]), _p('kz', [5.0 * k] * 3)])
            sent += 1
            started()
            if mode == 'params':
                _call(node, c, req)
                time.sleep(0.02)
                continue
            pending = [f for f in pending if not f.done()]
            if len(pending) < 20:
                pending.append(c.call_async(req))
            next_at = time.monotonic() + 0.001
            while time.monotonic() < next_at:
                rclpy.spin_once(node, timeout_sec=max(next_at - time.monotonic(), 0.0))
        for f in pending:
            c.remove_pending_request(f)
    elif mode in ('reference', 'reference_30s'):
        # transient local, as the controller's subscription asks: a volatile writer does not
        # match it (until 2026-12-22 this phase sent nothing: the QoS were incompatible)
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        pub = node.create_publisher(MultiDOFJointTrajectory, '/ibnlf_controller/reference', qos)
        ref = Sinusoid(np.array([0.2, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]),
                       np.array([0.0, -1.0, 0.0]), np.full(3, np.pi))
        n, dt, every = (100_000, 1e-3, 1.5) if mode == 'reference' else (3001, 0.01, 0.5)
        t = np.arange(n) * dt
        data = serialize_message(trajectory_to_msg(0, t, *ref.sample(t)))
        while pub.get_subscription_count() < 1:
            rclpy.spin_once(node, timeout_sec=0.05)
        # built and matched: the benchmark starts timing now, and the first reference (the
        # first transfer to this reader) goes out inside its timed phase, 1 s later
        started()
        time.sleep(1.0)
        while time.monotonic() < end:
            pub.publish(data)
            sent += 1
            print(f'disturb {mode}: reference {sent} published at {time.time():.3f}', flush=True)
            rclpy.spin_once(node, timeout_sec=every)
    elif mode in ('services', 'services_tight'):
        pause = 0.02 if mode == 'services' else 0.0
        r = node.create_client(Trigger, '/ibnlf_controller/reset_adaptation')
        f = node.create_client(SetBool, '/ibnlf_controller/freeze_adaptation')
        r.wait_for_service(timeout_sec=10)
        f.wait_for_service(timeout_sec=10)
        while time.monotonic() < end:
            _call(node, r, Trigger.Request())
            _call(node, f, SetBool.Request(data=False))
            sent += 2
            started()
            if pause:
                time.sleep(pause)
    elif mode == 'save':
        c = node.create_client(Trigger, '/ibnlf_controller/save_weights')
        c.wait_for_service(timeout_sec=10)
        while time.monotonic() < end:
            _call(node, c, Trigger.Request())
            sent += 1
            started()
            time.sleep(0.02)
    else:
        print(f'disturb: unknown mode {mode!r}', file=sys.stderr)
        return 2
    print(f'disturb {mode}: sent {sent}', flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
