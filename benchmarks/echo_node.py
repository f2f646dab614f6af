"""A bare rclpy echo: answers each JointState on /bench/ping with a Float64MultiArray of 3
on /bench/pong. The limit of this stack for a JointState -> command round trip.

``echo_node.py [single|events]``: spun by rclpy's default SingleThreadedExecutor (default),
or by the experimental ``rclpy.experimental.events_executor.EventsExecutor`` of rclpy 7.1
(bench.py's ``executors`` compares the two)."""

import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray


def main() -> None:
    kind = sys.argv[1] if len(sys.argv) > 1 else 'single'
    if kind not in ('single', 'events'):
        raise SystemExit(f'echo_node.py: executor {kind!r}: expected single or events')
    rclpy.init()
    node = rclpy.create_node('bench_echo')
    pub = node.create_publisher(Float64MultiArray, '/bench/pong', 10)
    out = Float64MultiArray(data=[0.0, 0.0, 0.0])
    node.create_subscription(JointState, '/bench/ping', lambda m: pub.publish(out), 10)
    if kind == 'events':
        from rclpy.experimental.events_executor import EventsExecutor
        ex = EventsExecutor()
    else:
        ex = rclpy.executors.SingleThreadedExecutor()
    ex.add_node(node)
    print(f'echo: spinning with {type(ex).__name__}', flush=True)
    try:
        ex.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    print('echo: stopped', flush=True)


if __name__ == '__main__':
    main()
