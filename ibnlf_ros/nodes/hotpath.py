"""The runtime of every node: a direct path for the high-rate subscriptions, and a clean stop.

rclpy's executor rebuilds its wait set from every entity of a node on each spin:
subscriptions, timers, parameter and lifecycle services, QoS event handlers. Measured here
that costs 0.3 to 1 ms per message, more than the control law itself. So a node's hot
subscriptions (the controller's /joint_states, the plant's commands, every recorded topic)
belong to a ``DirectCallbackGroup``, which the executor never waits on or runs, and the main
thread serves them from a wait set of their own (``DirectLoop.spin``), with precise periodic
callbacks beside them (the realtime plant's 1/dt tick, the stale-state check). The executor
(parameters, services, lifecycle transitions, slow timers, the reference) spins in a
background thread, where its overhead never delays a sample. Each executable is one node in
the graph: nothing here creates a second one.

Shutdown: ``run_node`` initialises rclpy without its signal handlers and installs its own.
SIGINT or SIGTERM only asks the loop to stop; the node then finishes its last sample, runs
its ``on_stop`` (the controller publishes a zero effort), and rclpy is shut down after the
node is destroyed, so nothing ever publishes on an invalid context. The exit status is 0.

rclpy internals: rclpy has no public API to wait on a chosen set of subscriptions or to take
a message from one. Those two uses are here and nowhere else (``_wait_set``, ``_take``);
``test/ros/test_hotpath.py`` fails when rclpy changes them.
"""

from __future__ import annotations

import functools
import gc
import signal
import sys
import threading
import time
from collections.abc import Callable

import rclpy
from rclpy.callback_groups import CallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

__all__ = ['DirectLoop', 'DirectCallbackGroup', 'HIGH_RATE_DEPTH', 'LOSSLESS_QOS', 'run_node',
           'StartupError', 'stop_requested', 'locked', 'install_signal_handlers', 'take_latest']

# History depth of the 1 kHz publishers. A reliable KEEP_LAST writer overwrites what a slow
# reader has not acknowledged yet; with the default 10 a recorder that stalls for 10 ms (GIL,
# disk) loses a burst. 100 samples is 100 ms of slack at 1 kHz, and costs a few kB.
HIGH_RATE_DEPTH = 100
# Lossless: a reliable KEEP_ALL writer keeps every sample until each reliable reader has
# acknowledged it (measured: a reader SIGSTOPped for 1 s at 1 kHz lost nothing, where KEEP_LAST
# 100 lost 243 of 3,000). Fast DDS's default resource limits cap the queue at 5,000 samples;
# beyond that a publish fails after blocking (100 ms), so use it where a pause is acceptable:
# the lockstep plant, and the controller in simulations (``lossless_outputs``).
LOSSLESS_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)

# SIGINT/SIGTERM seen by this process (set by the handlers of ``run_node``)
_stop = threading.Event()
_stop_signal: list[str] = []


def stop_requested() -> bool:
    return _stop.is_set()


class StartupError(Exception):
    """A node cannot start (bad parameters, unusable path): one line for the user, status 2."""


def locked(method):
    """Run a node method under its DirectLoop's ``lock``. The loop itself never takes it:
    a direct callback that shares state with executor callbacks takes it explicitly."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        loop = getattr(self, 'loop', None)
        if loop is None:
            return method(self, *args, **kwargs)
        with loop.lock:
            return method(self, *args, **kwargs)
    return wrapper


class DirectCallbackGroup(CallbackGroup):
    """Entities in this group are never waited on nor run by an executor: a DirectLoop
    serves them. (rclpy's executors skip every entity whose group says it cannot execute.)"""

    def can_execute(self, entity) -> bool:
        return False

    def beginning_execution(self, entity) -> bool:
        return False

    def ending_execution(self, entity) -> None:
        pass


# -- the only two uses of rclpy internals --------------------------------------------------
def _wait_set(subs, guards, context, timeout_ns: int):
    """Wait on the given subscriptions and guard conditions; the ready subscriptions."""
    ws = _rclpy.WaitSet(len(subs), len(guards), 0, 0, 0, 0, context.handle)
    for s in subs:
        ws.add_subscription(s.handle)
    for g in guards:
        ws.add_guard_condition(g.handle)
    ws.wait(timeout_ns)
    ready = ws.get_ready_entities('subscription')
    return [s for s in subs if s.handle.pointer in ready]


def _take(sub):
    """(message or bytes, message info dict) from a subscription, or None when it is empty."""
    with sub.handle:
        return sub.handle.take_message(sub.msg_type, sub.raw)


def take_latest(sub):
    """The newest (message or bytes, message info) queued on a subscription of a
    ``DirectCallbackGroup``, the older ones dropped; None when nothing came. For a reader
    that looks at a high-rate topic at its own pace (the live view at display rate) instead
    of waking for every message."""
    last = None
    while True:
        got = _take(sub)
        if got is None:
            return last
        last = got


class DirectLoop:
    """Serve a node's hot subscriptions in the calling thread, its executor in another."""

    def __init__(self, node: Node, executor: Executor) -> None:
        self.node = node
        self.executor = executor
        self.group = DirectCallbackGroup()
        self.lock = threading.RLock()
        self._subs: list = []
        self._with_info: dict = {}
        self._wake = GuardCondition(None, None, context=node.context)
        self._periodic: list[list] = []       # [period, next_time, callback]
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self.running = True

    def subscribe(self, msg_type, topic: str, callback: Callable, qos, raw: bool = False,
                  with_info: bool = False):
        """A subscription served by this loop; ``callback(msg)`` with the message (or bytes),
        or ``callback(msg, info)`` with ``with_info``: info is rmw's message info, a dict with
        ``publication_sequence_number``, ``source_timestamp`` and ``received_timestamp``.
        May be called from any thread: the loop picks the new subscription up at once."""
        sub = self.node.create_subscription(
            msg_type, topic, callback, qos, raw=raw, callback_group=self.group,
            event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
        self._with_info[sub] = with_info
        self._subs = self._subs + [sub]        # replaced whole: the loop reads a snapshot
        self.wake()
        return sub

    def unsubscribe(self, sub) -> None:
        self._subs = [s for s in self._subs if s is not sub]
        self._with_info.pop(sub, None)
        self.wake()
        self.node.destroy_subscription(sub)

    def periodic(self, period: float, callback: Callable[[], None]) -> None:
        """Call ``callback`` every ``period`` s of steady time, in the loop's thread."""
        self._periodic = self._periodic + [[period, time.monotonic() + period, callback]]
        self.wake()

    def wake(self) -> None:
        try:
            self._wake.trigger()
        except Exception:                      # noqa: BLE001 - already destroyed
            pass

    def stop(self) -> None:
        self.running = False
        self.wake()

    def spin_once(self, timeout: float) -> int:
        """Wait up to ``timeout`` s for the direct subscriptions; run what arrived."""
        subs = self._subs
        try:
            ready = _wait_set(subs, [self._wake], self.node.context, int(timeout * 1e9))
        except Exception:                      # noqa: BLE001
            if self.node.context.ok() and self.running:
                raise
            return 0
        n = 0
        for s in ready:
            info = self._with_info.get(s, False)
            while True:                         # drain: take everything queued
                got = _take(s)
                if got is None:
                    break
                if info:
                    s.callback(got[0], got[1])
                else:
                    s.callback(got[0])
                n += 1
        return n

    def drain(self, quiet: float = 0.2, limit: float = 5.0) -> int:
        """Take what is still queued until nothing arrives for ``quiet`` s (at most
        ``limit`` s): a recorder calls it after a stop request, before closing its bag."""
        n, end = 0, time.monotonic() + limit
        while time.monotonic() < end:
            got = self.spin_once(quiet)
            n += got
            if got == 0:
                break
        return n

    def _executor_thread(self) -> None:
        try:
            while self.running and self.node.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except BaseException as exc:           # noqa: BLE001 - handed to the main thread
            self._error = exc
        finally:
            self.running = False
            self.wake()

    def spin(self, until: Callable[[], bool] | None = None) -> None:
        """Serve the direct subscriptions here and the executor in a background thread,
        until ``stop()``, a signal, ``until()`` or an error of either thread."""
        # what exists now lives as long as the node: keep it out of the cyclic collector,
        # whose full passes over it were millisecond pauses in a 1 kHz loop
        gc.collect()
        gc.freeze()
        self._thread = threading.Thread(target=self._executor_thread, name='executor',
                                        daemon=True)
        self._thread.start()
        ctx = self.node.context
        try:
            while self.running and not _stop.is_set() and ctx.ok() and not (until and until()):
                now = time.monotonic()
                periodic = self._periodic
                for p in periodic:
                    if now >= p[1]:
                        p[1] += p[0]
                        if p[1] < now:          # fell behind: do not try to catch up
                            p[1] = now + p[0]
                        p[2]()
                deadline = min([now + 0.1] + [p[1] for p in periodic])
                self.spin_once(max(deadline - time.monotonic(), 0.0))
        finally:
            self.running = False
            self.join()
        if self._error is not None:
            raise self._error

    def join(self) -> None:
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    def destroy(self) -> None:
        self.running = False
        self.join()
        try:
            self._wake.destroy()
        except Exception:                      # noqa: BLE001
            pass

    def shutdown(self) -> None:
        """Tear down in order: executor, this loop, the node, then rclpy."""
        self.executor.shutdown(timeout_sec=1.0)
        self.destroy()
        self.node.destroy_node()
        rclpy.try_shutdown()


def _on_signal(signum, frame) -> None:
    # never raise here: a signal during the teardown (a recorder closing its bag) must not
    # interrupt it; SIGKILL is there for a node that does not stop
    _stop_signal.append(signal.Signals(signum).name)
    _stop.set()


def install_signal_handlers() -> None:
    """SIGINT and SIGTERM ask for a clean stop (see the module docstring); one that came
    during start-up (``ibnlf_ros.entry``) counts too."""
    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    from .. import entry
    if entry.early_signals:
        _stop.set()


def run_node(factory: Callable[[Executor], Node], args=None, *, prog: str) -> int:
    """The ``main`` of every node executable.

    ``factory(executor)`` builds the node (and its ``loop``, a DirectLoop, if it has one);
    ``StartupError`` or ``SystemExit`` from it ends the process with status 2 and one line.
    The node may define ``on_start()`` (after construction, e.g. lifecycle autostart),
    ``on_stop()`` (after the loop ended, context still valid) and ``exit_code``.
    """
    install_signal_handlers()
    from ..params.ros import check_params_files
    try:
        check_params_files(args)
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:           # noqa: BLE001 - a bad file or --ros-args: one line
        text = ' '.join(str(exc).split())
        print(f'{prog}: cannot start: {text}', file=sys.stderr, flush=True)
        return 2
    ex = SingleThreadedExecutor()
    node = None
    code = 0
    try:
        try:
            node = factory(ex)
        except (StartupError, SystemExit, ValueError) as exc:
            msg = str(exc) if str(exc).startswith(prog) else f'{prog}: {exc}'
            print(msg, file=sys.stderr, flush=True)
            return 2
        ex.add_node(node)
        if _stop.is_set():
            return 0
        start = getattr(node, 'on_start', None)
        if start is not None:
            start()
        loop = getattr(node, 'loop', None)
        if loop is None:
            loop = DirectLoop(node, ex)
            node.loop = loop
        loop.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            loop = getattr(node, 'loop', None)
            if loop is not None:
                loop.running = False
                loop.join()
            stop = getattr(node, 'on_stop', None)
            if stop is not None:
                try:
                    stop()
                except Exception as exc:       # noqa: BLE001 - teardown must go on
                    print(f'{prog}: while stopping: {exc}', file=sys.stderr, flush=True)
            code = int(getattr(node, 'exit_code', 0) or 0)
            ex.shutdown(timeout_sec=1.0)
            if loop is not None:
                loop.destroy()
            node.destroy_node()
        rclpy.try_shutdown()
    return code
