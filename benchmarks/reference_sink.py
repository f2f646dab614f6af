"""A bare rclpy sink for ~/reference: the controller's subscription (raw, REFERENCE_QOS) and
nothing else, the bytes dropped at once. The floor of the controller's RSS after a
100,000-point reference (bench.py's ``reference_rss_floor``): what the middleware and rclpy
keep of an 18 MB sample, with no decode and no trajectory held. The process pins glibc's
mmap threshold as the controller does (``tune_process``), so the two are compared alike.
``reference_sink.py NAME``: the node is NAME (default ``ibnlf_controller``), still on the
controller's topic; bench.py's ``blackout_compiled_transport_floor`` runs it beside a
controller that does not subscribe there, so what the loop loses is the transport's alone."""

import ctypes
import ctypes.util
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ibnlf_ros.nodes.controller_node import REFERENCE_QOS

_M_MMAP_THRESHOLD = -3


def main() -> None:
    libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
    libc.mallopt(_M_MMAP_THRESHOLD, 128 * 1024)
    rclpy.init()
    node = rclpy.create_node(sys.argv[1] if len(sys.argv) > 1 else 'ibnlf_controller')
    got = [0]

    def taken(data: bytes) -> None:
        got[0] += 1
        print(f'reference_sink: {got[0]} received, {len(data)} bytes', flush=True)

    node.create_subscription(MultiDOFJointTrajectory, '/ibnlf_controller/reference', taken,
                             REFERENCE_QOS, raw=True)
    print('reference_sink: ready', flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
