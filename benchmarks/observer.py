"""A third party on the blackout's loop: the arrival time of every /joint_states and
/effort_controller/commands message, by stamp, written as JSON when it is stopped
(``observer.py OUT.json``; bench.py ``--observe``). Beside the benchmark's own round trips
it tells a late answer (the controller's) from a late reception (the benchmark's): the
observer sees the state and its command arrive, whatever the benchmark's subscription saw."""

import json
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray


def main() -> None:
    out = sys.argv[1]
    rclpy.init()
    node = rclpy.create_node('bench_observer')
    states, commands = [], []
    node.create_subscription(JointState, '/joint_states', lambda m: states.append(
        (time.time(), m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)), 100)
    node.create_subscription(Float64MultiArray, '/effort_controller/commands',
                             lambda m: commands.append((time.time(), m.layout.dim[0].label
                                                        if m.layout.dim else '')), 100)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        with open(out, 'w') as f:
            json.dump({'joint_states': states, 'commands': commands}, f)
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
