"""The reference node ``reference``: publishes a scenario's task-space reference.

Messages are MultiDOFJointTrajectory segments on ``/ibnlf_controller/reference`` with a
transient-local (latched) QoS, so a controller started later still receives them. Segments
that start within the first PRELOAD seconds go out at once; later ones (long or endless
trajectories) go out ``lookahead`` seconds before they start, following the node's clock
(sim time when ``use_sim_time`` is set). Each is stamped with its absolute start time on that
clock; before a sim clock runs that is 0 for the first segment, which means "now".
"""

from __future__ import annotations

import math

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ..core.reference import make_reference
from ..params import REFERENCE_NODE, REFERENCE_SCHEMA
from ..ros_params import declare_schema, read_schema
from .controller_node import REFERENCE_QOS
from .conversions import trajectory_to_msg

__all__ = ['ReferenceNode', 'segment_points', 'main']

PRELOAD = 60.0      # [s] of trajectory sent at start-up


def segment_points(ref, t0: float, t1: float, spacing: float):
    """Sample times (relative to t0) and (x, dx, ddx) of [t0, t1] with the given spacing."""
    n = max(int(math.ceil((t1 - t0) / spacing - 1e-9)), 1)
    rel = np.linspace(0.0, t1 - t0, n + 1)
    x, dx, ddx = ref.sample(t0 + rel)
    return rel, x, dx, ddx


class ReferenceNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(REFERENCE_NODE, **kwargs)
        declare_schema(self, REFERENCE_SCHEMA)
        v = read_schema(self, REFERENCE_SCHEMA)
        try:
            self.ref = make_reference(v)
        except ValueError as exc:
            raise SystemExit(f'reference: invalid parameters: {exc}') from None
        self.spacing = v['point_spacing']
        self.segment = v['segment_duration']
        self.lookahead = v['lookahead']
        self.duration = v['duration']
        self.pub = self.create_publisher(MultiDOFJointTrajectory, '/ibnlf_controller/reference',
                                         REFERENCE_QOS)
        self._t0_ns = None
        self._next = 0          # index of the next segment to send
        self.create_timer(0.05, self._tick)
        self._tick()

    def _segment_bounds(self, k: int):
        t0 = k * self.segment
        t1 = t0 + self.segment
        if self.duration > 0:
            t1 = min(t1, self.duration)
        return t0, t1

    def _done(self) -> bool:
        return self.duration > 0 and self._next * self.segment >= self.duration - 1e-12

    def _tick(self) -> None:
        now_ns = self.get_clock().now().nanoseconds
        if self._t0_ns is None:
            self._t0_ns = now_ns            # 0 before a sim clock runs: then "now" is the start
        elapsed = (now_ns - self._t0_ns) * 1e-9
        while not self._done():
            t0, t1 = self._segment_bounds(self._next)
            if t0 > PRELOAD and t0 - self.lookahead > elapsed:
                break
            rel, x, dx, ddx = segment_points(self.ref, t0, t1, self.spacing)
            # absolute start on this node's clock; before a sim clock runs t0 is 0, and the
            # first segment's zero stamp means "now", the start of the simulation
            start = self._t0_ns + int(round(t0 * 1e9))
            self.pub.publish(trajectory_to_msg(start, rel, x, dx, ddx))
            self._next += 1
            self.get_logger().info(f'sent segment {self._next}: [{t0:g}, {t1:g}] s, '
                                   f'{len(rel)} points', throttle_duration_sec=5.0)


def main(args=None) -> int:
    rclpy.init(args=args)
    try:
        node = ReferenceNode()
    except SystemExit as exc:
        print(exc, flush=True)
        rclpy.try_shutdown()
        return 2
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
