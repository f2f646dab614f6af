"""A direct path for the high-rate subscriptions of a node, outside rclpy's executor.

rclpy's executor rebuilds its wait set from every entity of every node on each spin:
subscriptions, timers, the parameter services, QoS event handlers. Measured here that costs
0.3 to 1 ms per message, more than the control law itself. The hot subscriptions (the
controller's /joint_states, the plant's commands, every topic of the recorder) therefore
live on a small private node that no executor spins, and ``DirectLoop`` waits on them with a
wait set of their own. Everything else (parameters, services, timers, the reference) is
still served by the node's executor, at least every ``slow_period`` seconds.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import Executor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerGuardCondition

__all__ = ['DirectLoop']


class DirectLoop:
    def __init__(self, node: Node, executor: Executor, slow_period: float = 0.01) -> None:
        self.node = node
        self.executor = executor
        self.slow_period = slow_period
        self.io = rclpy.create_node(f'{node.get_name()}_io', namespace=node.get_namespace(),
                                    context=node.context, start_parameter_services=False,
                                    enable_rosout=False)
        self._subs: list = []
        self._sigint = SignalHandlerGuardCondition(context=node.context)
        self._ws = None
        self.running = True
        self._periodic: list[list] = []       # [period, next_time, callback]

    def periodic(self, period: float, callback: Callable[[], None]) -> None:
        """Call ``callback`` every ``period`` s of wall time, on time (a precise timer)."""
        self._periodic.append([period, time.monotonic() + period, callback])

    def subscribe(self, msg_type, topic: str, callback: Callable, qos, raw: bool = False):
        """A subscription served by this loop; ``callback(msg)`` with the message (or bytes)."""
        sub = self.io.create_subscription(
            msg_type, topic, callback, qos, raw=raw,
            event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
        self._subs.append(sub)
        self._ws = None
        return sub

    def unsubscribe(self, sub) -> None:
        self._subs.remove(sub)
        self.io.destroy_subscription(sub)
        self._ws = None

    def _wait_set(self):
        if self._ws is None:
            self._ws = _rclpy.WaitSet(len(self._subs), 1, 0, 0, 0, 0,
                                      self.node.context.handle)
        return self._ws

    def spin_once(self, timeout: float) -> int:
        """Wait up to ``timeout`` s for the direct subscriptions; run what arrived."""
        ws = self._wait_set()
        ws.clear_entities()
        for s in self._subs:
            ws.add_subscription(s.handle)
        ws.add_guard_condition(self._sigint.handle)
        ws.wait(int(timeout * 1e9))
        ready = ws.get_ready_entities('subscription')
        if not ready:
            return 0
        n = 0
        for s in list(self._subs):
            if s.handle.pointer not in ready:
                continue
            while True:                         # drain: take everything queued
                with s.handle:
                    got = s.handle.take_message(s.msg_type, s.raw)
                if got is None:
                    break
                s.callback(got[0])
                n += 1
        return n

    def spin(self, until: Callable[[], bool] | None = None) -> None:
        """Serve the direct subscriptions, and the executor every ``slow_period``."""
        next_slow = 0.0
        ctx = self.node.context
        while self.running and ctx.ok() and not (until and until()):
            now = time.monotonic()
            for p in self._periodic:
                if now >= p[1]:
                    p[1] += p[0]
                    if p[1] < now:              # fell behind: do not try to catch up
                        p[1] = now + p[0]
                    p[2]()
            if now >= next_slow:
                for _ in range(3):              # one ready callback per call
                    self.executor.spin_once(timeout_sec=0.0)
                next_slow = time.monotonic() + self.slow_period
            deadline = min([next_slow] + [p[1] for p in self._periodic])
            self.spin_once(max(deadline - time.monotonic(), 0.0))

    def destroy(self) -> None:
        self._sigint.destroy()
        self.io.destroy_node()
