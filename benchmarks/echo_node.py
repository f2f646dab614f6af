"""A bare rclpy echo: answers each JointState on /bench/ping with a Float64MultiArray of 3
on /bench/pong. The limit of this stack for a JointState -> command round trip."""

import rclpy
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray


def main() -> None:
    rclpy.init()
    node = rclpy.create_node('bench_echo')
    pub = node.create_publisher(Float64MultiArray, '/bench/pong', 10)
    out = Float64MultiArray(data=[0.0, 0.0, 0.0])
    node.create_subscription(JointState, '/bench/ping', lambda m: pub.publish(out), 10)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
