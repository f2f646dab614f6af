"""The floor of the realtime benchmark in bare rclpy: a "plant" on a 1 kHz rclpy timer
(the default executor) publishing a JointState each tick, counting the answers of
benchmarks/echo_node.py (a Float64MultiArray per JointState) as sim_plant does in realtime
mode: a tick with no answer since the previous tick's state is late (missing before the
first answer). ``floor_plant.py SECONDS`` prints one line, ``floor summary: {json}``."""

import json
import sys
import time

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray


def main() -> int:
    seconds = float(sys.argv[1])
    rclpy.init()
    node = rclpy.create_node('bench_floor_plant')
    pub = node.create_publisher(JointState, '/bench/ping', 10)
    st = {'ticks': 0, 'late': 0, 'missing': 0, 'answers': 0, 'stale_answers': 0}
    fresh, any_answer = [False], [False]
    ticks, answers = [], []
    while pub.get_subscription_count() < 1 or node.count_publishers('/bench/pong') < 1:
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.5)

    def on_answer(msg):
        answers.append(time.monotonic())
        if fresh[0]:
            st['stale_answers'] += 1
            return
        fresh[0] = any_answer[0] = True
        st['answers'] += 1

    m = JointState(name=['joint1', 'joint2', 'joint3'], position=[0.1, 0.2, 0.3],
                   velocity=[0.0, 0.0, 0.0])
    end = [None]

    def tick():
        now = time.monotonic()
        if end[0] is None:
            end[0] = now + seconds
        elif now >= end[0]:
            raise SystemExit
        ticks.append(now)
        if st['ticks'] > 0 and not fresh[0]:
            st['missing' if not any_answer[0] else 'late'] += 1
        st['ticks'] += 1
        fresh[0] = False
        ns = time.monotonic_ns()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(ns, 1_000_000_000)
        pub.publish(m)

    node.create_subscription(Float64MultiArray, '/bench/pong', on_answer, 10)
    node.create_timer(0.001, tick)
    try:
        rclpy.spin(node)
    except (SystemExit, KeyboardInterrupt, ExternalShutdownException):
        pass
    per = np.diff(ticks) * 1e3
    gaps = np.diff(answers) * 1e3 if len(answers) > 1 else np.zeros(1)
    steps = max(st['ticks'] - 1, 1)
    out = dict(st, late_or_missing_percent=100.0 * (st['late'] + st['missing']) / steps,
               period_median_ms=float(np.median(per)), period_p99_ms=float(np.percentile(per, 99)),
               period_max_ms=float(per.max()), command_gap_p99_ms=float(np.percentile(gaps, 99)),
               command_gap_max_ms=float(gaps.max()))
    print('floor summary: ' + json.dumps(out), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
