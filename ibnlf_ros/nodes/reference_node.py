"""The reference node ``reference``: publishes a scenario's task-space reference.

Messages are MultiDOFJointTrajectory segments on ``/ibnlf_controller/reference`` with a
transient-local (latched) QoS, so a controller started later still receives them.

- A trajectory of at most PRELOAD seconds goes out whole, as one message with a zero stamp:
  it starts "now", at the controller's next state, whatever clock either node runs on.
- A longer or endless one goes out in segments of ``segment_duration``, each ``lookahead``
  seconds before it starts on this node's clock (run it with ``use_sim_time`` in a
  simulation). The first carries a zero stamp; the others their start time on this clock, so
  the two clocks must be the same one (sim time in simulation, or synchronised wall time).
"""

from __future__ import annotations

import math

import numpy as np
from rclpy.node import Node
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ..core.reference import make_reference
from ..params.reference import REFERENCE_NODE, REFERENCE_SCHEMA
from ..params.ros import declare_schema, read_schema
from .controller_node import REFERENCE_QOS
from .conversions import trajectory_to_msg
from .hotpath import StartupError, run_node

__all__ = ['ReferenceNode', 'segment_points', 'main']

PRELOAD = 30.0      # [s]: a trajectory this short goes out whole, as one message


def segment_points(ref, t0: float, t1: float, spacing: float):
    """Sample times (relative to t0) and (x, dx, ddx) of [t0, t1] with the given spacing."""
    n = max(int(math.ceil((t1 - t0) / spacing - 1e-9)), 1)
    rel = np.linspace(0.0, t1 - t0, n + 1)
    x, dx, ddx = ref.sample(t0 + rel)
    return rel, x, dx, ddx


class ReferenceNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(REFERENCE_NODE, **kwargs)
        try:
            declare_schema(self, REFERENCE_SCHEMA)
            v = read_schema(self, REFERENCE_SCHEMA)
            self.ref = make_reference(v)
        except Exception as exc:       # noqa: BLE001 - any bad start-up value: one line
            raise StartupError(f'reference: invalid parameters: {exc}') from None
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
        if 0 < self.duration <= PRELOAD:
            return 0.0, self.duration          # short: the whole trajectory at once
        t0 = k * self.segment
        t1 = t0 + self.segment
        if self.duration > 0:
            t1 = min(t1, self.duration)
        return t0, t1

    def _done(self) -> bool:
        if 0 < self.duration <= PRELOAD:
            return self._next >= 1
        return self.duration > 0 and self._next * self.segment >= self.duration - 1e-12

    def _tick(self) -> None:
        now_ns = self.get_clock().now().nanoseconds
        if self._t0_ns is None:
            self._t0_ns = now_ns            # 0 before a sim clock runs: then "now" is the start
        elapsed = (now_ns - self._t0_ns) * 1e-9
        while not self._done():
            t0, t1 = self._segment_bounds(self._next)
            if self._next > 0 and t0 - self.lookahead > elapsed:
                break
            rel, x, dx, ddx = segment_points(self.ref, t0, t1, self.spacing)
            # the first message starts "now" (zero stamp); later segments are stamped with
            # their start on this node's clock, counted from when the first went out
            start = 0 if self._next == 0 else self._t0_ns + int(round(t0 * 1e9))
            self.pub.publish(trajectory_to_msg(start, rel, x, dx, ddx))
            self._next += 1
            self.get_logger().info(f'sent segment {self._next}: [{t0:g}, {t1:g}] s, '
                                   f'{len(rel)} points', throttle_duration_sec=5.0)


def main(args=None) -> int:
    return run_node(lambda ex: ReferenceNode(), args, prog='reference')


if __name__ == '__main__':
    raise SystemExit(main())
