"""The simulated robot node ``plant`` (docs/topics.md): lockstep or realtime.

- lockstep (deterministic): publish the state at t_k, wait for the one command that answers
  it, integrate to t_k + dt, publish /clock and the next state. A command answers the state
  only when it carries that state's stamp (``stamp=<ns>`` in its layout label, see
  ``ibnlf_ros.nodes.conversions.command_msg``); the controller's fault commands (``fault``
  label) and unstamped commands from other publishers are counted and never integrated. A
  missing answer is reported after ``command_timeout`` of wall time and the state is sent
  again; nothing is integrated with a stale command. Lossless: the state, /clock and
  end-effector topics are KEEP_ALL (``hotpath.LOSSLESS_QOS``), so every sample stays queued
  until each reliable subscriber has acknowledged it; a stalled recorder loses nothing.
  When a subscriber stalls so long that the queue is full (5,000 samples), publishing
  blocks and the plant retries: the simulation pauses instead of losing messages, and the
  time spent waiting is in the summary (``publish_wait_s``). (``wait_for_all_acked`` was
  measured and refused: Fast DDS acknowledges with its 3 s heartbeat, so each wait took
  0.1 to 3 s.)
- realtime: integrate on a wall-clock timer at 1/dt with the latest command held, like a
  real robot; late or missing commands are counted and reported.

At ``duration`` (if > 0) the node prints a JSON summary line and exits with status 0. A
diverging state stops it with status 1 and a message naming the time and state.

``hot_path: compiled`` (sim_plant/compiled.py, plant_rt.c): the same loop, rule by rule, in
a C thread on this node's rcl handle; this node then creates none of the fast topics' Python
entities and keeps the start check, the diagnostics, the log lines and the summary, read
from the thread's counters and rings (``_poll``).
"""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ibnlf_ros.nodes.conversions import command_is_fault, command_stamp, ns_to_time
from ibnlf_ros.nodes.hotpath import (
    HIGH_RATE_DEPTH,
    LOSSLESS_QOS,
    DirectLoop,
    StartupError,
    run_node,
    stop_requested,
)
from ibnlf_ros.nodes.sched import apply_realtime_priority
from ibnlf_ros.params.ros import declare_schema, read_schema

from .arm import SimulatedArm
from .config import PLANT_NODE, PLANT_SCHEMA, PlantConfig
from .dynamics import PlantDivergedError
from .integrator import check_state

POLL_PERIOD = 0.01          # [s] hot_path compiled: the main thread reads the C thread this often

__all__ = ['PlantNode', 'main']


class PlantNode(Node):
    """Everything runs in the main thread, from a DirectLoop (ibnlf_ros/nodes/hotpath.py):
    the commands, the realtime 1/dt tick, the start check, the lockstep watchdog and the
    diagnostics. The executor thread serves only the parameter services."""

    def __init__(self, executor, **kwargs) -> None:
        super().__init__(PLANT_NODE, **kwargs)
        try:
            declare_schema(self, PLANT_SCHEMA)
            values = read_schema(self, PLANT_SCHEMA)
            self.cfg = PlantConfig(values)
            self.arm = SimulatedArm(self.cfg)
        except Exception as exc:       # noqa: BLE001 - any bad start-up value: one line
            raise StartupError(f'plant: invalid parameters: {exc}') from None
        try:
            self.kin = self.cfg.kinematics()
        except Exception as exc:       # noqa: BLE001 - any bad start-up value: one line
            raise StartupError(f'plant: invalid parameters: {exc}') from None
        self.frame_id = self.cfg.base_frame or 'world'
        self.wait_subs = int(values['wait_for_subscribers'])
        self.start_delay = float(values['start_delay'])
        self._ready_since = None
        self.joints = self.cfg.joints
        # hot_path compiled: the commands, the integration and the fast topics in a C thread
        self.rt = None
        self.hot_path, why = self._choose_hot_path(values['hot_path'])
        apply_realtime_priority(values['realtime_priority'], self.rt is not None,
                                self.get_logger())
        self.state_pub = self.clock_pub = self.ee_pub = self.cmd_sub = None
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.loop = DirectLoop(self, executor)
        if self.rt is None:
            # lockstep is lossless (KEEP_ALL: see hotpath.LOSSLESS_QOS); realtime never blocks
            qos = LOSSLESS_QOS if self.cfg.mode == 'lockstep' else HIGH_RATE_DEPTH
            self.state_pub = self.create_publisher(JointState, '/joint_states', qos)
            quiet = PublisherEventCallbacks(use_default_callbacks=False)   # fewer waitables
            self.clock_pub = self.create_publisher(Clock, '/clock', qos, event_callbacks=quiet)
            self.ee_pub = self.create_publisher(PointStamped, '~/end_effector', qos,
                                                event_callbacks=quiet)
            self.cmd_sub = self.loop.subscribe(Float64MultiArray,
                                               '/effort_controller/commands',
                                               self._on_command, 10)
        self.stats = dict(steps=0, bad_commands=0, stale_answers=0, fault_commands=0,
                          foreign_commands=0, missing=0, late=0, timeouts=0, resent_states=0,
                          dropped_states=0, dropped_commands=0, publish_waits=0,
                          publish_wait_s=0.0)
        self._held = np.zeros(self.cfg.n)        # the command in effect (lockstep)
        self._commands_seen = 0
        self._periods: list[float] = []
        self._latest: np.ndarray | None = None      # latest valid command (realtime)
        self._fresh = False
        self._started = False
        self._t_first = None
        self._waiting_since = None
        self._finished = False
        self._summary_printed = False
        self.exit_code = 0
        self._last_tick = None
        self.loop.periodic(0.05, self._try_start)
        if self.rt is not None:
            self.loop.periodic(POLL_PERIOD, self._poll)
        elif self.cfg.mode == 'lockstep':
            self.loop.periodic(max(self.cfg.command_timeout / 4, 0.01), self._check_timeout)
        self.loop.periodic(1.0, self._publish_diagnostics)
        if values['hot_path'] == 'auto' and self.rt is None:
            self.get_logger().info(f'hot_path auto: python, because {why}')
        self.get_logger().info(f'{self.cfg.mode} plant, dt {self.cfg.dt:g} s, {self.cfg.substeps} '
                               f'RK4 substeps, q0 {self.arm.q.tolist()}, hot_path '
                               f'{self.hot_path}')

    def _choose_hot_path(self, asked: str) -> tuple[str, str]:
        """('python' or 'compiled', why); the C thread created for compiled. StartupError
        when compiled was asked for and cannot run here."""
        if asked == 'python':
            return 'python', 'hot_path python'
        from . import compiled
        kind, why = compiled.choose(self.cfg, asked)
        if kind == 'compiled':
            try:
                self.rt = compiled.CompiledPlant(self, self.cfg, self.arm.q, self.arm.dq,
                                                 self.frame_id)
            except compiled.PlantUnavailable as exc:
                kind, why = ('python' if asked == 'auto' else 'error'), str(exc)
        if kind == 'error':
            raise StartupError(f'plant: hot_path {asked} cannot run here: {why}')
        return kind, why

    # -- start: wait for the controller (lockstep) -----------------------------------------
    def _try_start(self) -> None:
        if self._started:
            return
        # matched readers, not graph entries: a recorder subscribes each topic only once it
        # has seen it, so every topic must be matched before the first state, or its first
        # samples go to nobody. The same for the commands: a controller's writer in the graph
        # but not matched yet would answer the first state to nobody (a command_timeout lost)
        if self.rt is not None:
            subs, others, pubs = self.rt.count(0), min(self.rt.count(1), self.rt.count(2)), \
                self.rt.count(3)
        else:
            subs = self.state_pub.get_subscription_count()
            others = min(self.clock_pub.get_subscription_count(),
                         self.ee_pub.get_subscription_count())
            pubs = self.cmd_sub.get_publisher_count()
        if subs < self.wait_subs or others < self.wait_subs - 1 or \
                (self.wait_subs > 0 and pubs < 1):
            return
        if self._ready_since is None:
            self._ready_since = time.monotonic()
        if time.monotonic() - self._ready_since < self.start_delay:
            return
        self._started = True
        self._t_first = time.monotonic()
        self.get_logger().info(f'starting: {subs} subscriber(s) on /joint_states, {pubs} '
                               f'command publisher(s)')
        if self.rt is not None:
            self.rt.begin()                       # the C thread publishes the first state
            return
        self._publish_state()
        if self.cfg.mode == 'realtime':
            self.loop.periodic(self.cfg.dt, self._tick)

    # -- commands ------------------------------------------------------------------------
    def _valid(self, msg: Float64MultiArray) -> np.ndarray | None:
        data = list(msg.data)
        if len(data) != self.cfg.n or not all(math.isfinite(v) for v in data):
            self.stats['bad_commands'] += 1
            self.get_logger().warning(f'command ignored: expected {self.cfg.n} finite efforts '
                                      f'in the '
                                      f'joints order {self.joints}, got {data}',
                                      throttle_duration_sec=1.0)
            return None
        return np.array(data)

    def _on_command(self, msg: Float64MultiArray) -> None:
        tau = self._valid(msg)
        if tau is None or self._finished:
            return
        if not self._started:                     # nothing asked for it yet
            self.stats['stale_answers'] += 1
            return
        if self.cfg.mode == 'realtime':
            # the answer to the last state: integrate the interval now, so that the tick has
            # only to publish (a later answer in the same interval is counted as stale)
            if self._fresh:
                self.stats['stale_answers'] += 1
                return
            self._latest, self._fresh = tau, True
            if not self._at_end():
                self._advance(tau)
            return
        if command_is_fault(msg):
            self.stats['fault_commands'] += 1     # the controller's fault action: no answer
            return
        answered = command_stamp(msg)
        if answered is None:
            self.stats['foreign_commands'] += 1   # another publisher's: not an answer
            return
        if self._waiting_since is None or answered != self.arm.stamp_ns:
            self.stats['stale_answers'] += 1      # the answer to an older state
            return
        self._commands_seen += 1
        n = self.cfg.drop_command_every
        if n and self._commands_seen % n == 0:
            self.stats['dropped_commands'] += 1   # injected: lost, the previous one stays held
            tau = self._held
        self._held = tau
        self._waiting_since = None
        if self._at_end():
            self._finish()
            return
        if self._advance(tau):
            self._publish_state()

    def _at_end(self) -> bool:
        return self.cfg.duration > 0 and \
            self.arm.step_index >= round(self.cfg.duration / self.cfg.dt)

    def _advance(self, tau: np.ndarray) -> bool:
        """Integrate one sample; False (and the run finished, status 1) if it diverged."""
        try:
            self.arm.advance(tau)
        except PlantDivergedError as exc:
            self.get_logger().error(str(exc))
            print(f'plant: {exc}', file=sys.stderr, flush=True)
            self.exit_code = 1
            self._finish()
            return False
        self.stats['steps'] += 1
        return True

    def _check_timeout(self) -> None:
        if self._waiting_since is None or self._finished:
            return
        waited = time.monotonic() - self._waiting_since
        if waited > self.cfg.command_timeout:
            self.stats['timeouts'] += 1
            self.get_logger().error(
                f'no command answered the state at t = {self.arm.t:.6f} s within '
                f'{self.cfg.command_timeout:g} s: is the controller running? Not integrating; '
                'sending the state again')
            self._publish_diagnostics(missing=True)
            self.stats['resent_states'] += 1
            self._publish_state()

    # -- realtime ------------------------------------------------------------------------
    def _tick(self) -> None:
        now = time.monotonic()
        if self._last_tick is not None:
            self._periods.append(now - self._last_tick)
        self._last_tick = now
        if self._at_end():
            self._finish()
            return
        if not self._fresh:
            # no answer in time: the arm moves on with the command held, as a real one would
            if self._latest is None:
                self.stats['missing'] += 1
            else:
                self.stats['late'] += 1
            held = self._latest if self._latest is not None else np.zeros(self.cfg.n)
            if not self._advance(held):
                return
        self._fresh = False
        self._publish_state()

    # -- output --------------------------------------------------------------------------
    def _publish_clock(self) -> None:
        self._publish(self.clock_pub, Clock(clock=ns_to_time(self.arm.stamp_ns)))

    def _publish_state(self) -> None:
        n = self.cfg.drop_state_every
        if self.cfg.mode == 'lockstep':
            # injected faults: a lost state (the arm moves on with the command held), a delay
            while n and self.arm.step_index > 0 and self.arm.step_index % n == 0 \
                    and not self._at_end():
                self.stats['dropped_states'] += 1
                if not self._advance(self._held):
                    return
            if self.cfg.state_delay > 0.0:
                time.sleep(self.cfg.state_delay)
        elif n and self.arm.step_index > 0 and self.arm.step_index % n == 0:
            self.stats['dropped_states'] += 1
            return
        q, dq = self.arm.measure()
        stamp = ns_to_time(self.arm.stamp_ns)
        m = JointState()
        m.header.stamp = stamp
        m.name = list(self.joints)
        m.position = q.tolist()
        m.velocity = dq.tolist()
        m.effort = self.arm.applied.tolist()
        self._waiting_since = time.monotonic()
        self._publish(self.state_pub, m)   # first: the controller starts while we go on
        self._publish_clock()
        x = self.kin.fk(self.arm.q)
        p = PointStamped()
        p.header.stamp = stamp
        p.header.frame_id = self.frame_id
        p.point.x, p.point.y, p.point.z = x.tolist()
        self._publish(self.ee_pub, p)

    def _publish(self, pub, msg) -> None:
        """Publish; when a KEEP_ALL queue is full (a stalled subscriber), wait and retry."""
        t0 = None
        while True:
            try:
                pub.publish(msg)
                break
            except Exception:                   # noqa: BLE001 - rclpy's RCLError
                if stop_requested() or not self.loop.running or not self.context.ok():
                    return
                if t0 is None:
                    t0 = time.monotonic()
                self.get_logger().warning(
                    f'a subscriber of {pub.topic_name} has not acknowledged the last 5,000 '
                    f'samples (a stalled recorder?): the simulation waits at t = '
                    f'{self.arm.t:.6f} s, nothing is lost', throttle_duration_sec=5.0)
                time.sleep(0.01)
        if t0 is not None:
            self.stats['publish_waits'] += 1
            self.stats['publish_wait_s'] += time.monotonic() - t0

    # -- hot_path compiled: the C thread's counters, rings and end ------------------------
    def _sync(self) -> None:
        """The C thread's counters into ``stats`` and its sample index into ``arm``."""
        if self.rt is not None and self.rt.h is not None:
            self.stats.update(self.rt.stats())
            self.arm.step_index = self.rt.step_index
            self._periods.extend(self.rt.periods().tolist())

    def _poll(self) -> None:
        """Every POLL_PERIOD in the main thread: the thread's log events, and its end."""
        if self._finished or self.rt is None:
            return
        from . import compiled as c
        self._sync()
        for e in self.rt.events():
            t = e.k * self.cfg.dt
            if e.kind == c.E_BAD:
                data = list(e.v[:min(e.n, 16)])
                more = f' (and {e.n - 16} more)' if e.n > 16 else ''
                self.get_logger().warning(f'command ignored: expected {self.cfg.n} finite '
                                          f'efforts in the joints order {self.joints}, got '
                                          f'{data}{more}', throttle_duration_sec=1.0)
            elif e.kind == c.E_TIMEOUT:
                self.get_logger().error(
                    f'no command answered the state at t = {t:.6f} s within '
                    f'{self.cfg.command_timeout:g} s: is the controller running? Not '
                    'integrating; sending the state again')
                self._publish_diagnostics(missing=True)
            elif e.kind == c.E_PUBLISH_WAIT:
                topic = self.resolve_topic_name(c.TOPICS[e.topic])
                self.get_logger().warning(
                    f'a subscriber of {topic} has not acknowledged the last 5,000 samples (a '
                    f'stalled recorder?): the simulation waits at t = {t:.6f} s, nothing is '
                    'lost', throttle_duration_sec=5.0)
        status = self.rt.status
        if status == c.S_DONE:
            self._finish()
        elif status == c.S_DIVERGED:
            q, dq = self.rt.diverged()
            try:
                check_state(self.arm.t, q, dq)
                text = f'plant state diverged at t = {self.arm.t:.6f} s'   # not reached
            except PlantDivergedError as exc:
                text = str(exc)
            self.get_logger().error(text)
            print(f'plant: {text}', file=sys.stderr, flush=True)
            self.exit_code = 1
            self._finish()
        elif status == c.S_FAILED:
            text = f'the compiled plant stopped: {self.rt.error()}'
            self.get_logger().error(text)
            print(f'plant: {text}', file=sys.stderr, flush=True)
            self.exit_code = 1
            self._finish()

    def summary(self) -> dict:
        self._sync()
        per = np.array(self._periods) if self._periods else np.zeros(1)
        steps = max(self.stats['steps'], 1)
        run_wall = time.monotonic() - self._t_first if self._t_first else 0.0
        return dict(self.stats, mode=self.cfg.mode, sim_time=self.arm.t, run_wall=run_wall,
                    real_time_factor=self.arm.t / run_wall if run_wall > 0 else 0.0,
                    late_or_missing_percent=100.0 * (self.stats['late'] + self.stats['missing'])
                    / steps,
                    period_median_ms=float(np.median(per) * 1e3),
                    period_p99_ms=float(np.percentile(per, 99) * 1e3),
                    period_max_ms=float(np.max(per) * 1e3))

    def _finish(self) -> None:
        """The run is over (duration reached, or diverged): in lockstep, every reliable
        reader acknowledges every sample first (a recorder behind after a stall still gets
        the tail); then the summary, and the loop ends."""
        if self._finished:
            return
        self._finished = True
        self._waiting_since = None
        if self.cfg.mode == 'lockstep':
            t0 = time.monotonic()
            if self.rt is not None:
                waits = [lambda i=i: self.rt.wait_acked(i, 0.1) for i in range(3)]
            else:
                waits = [lambda p=p: p.wait_for_all_acked(Duration(nanoseconds=100_000_000))
                         for p in (self.state_pub, self.clock_pub, self.ee_pub)]
            for acked in waits:
                while not acked():
                    if stop_requested() or time.monotonic() - t0 > 30.0:
                        break
            self.stats['final_ack_wait_s'] = time.monotonic() - t0
        self._print_summary()
        self.loop.stop()

    def _print_summary(self) -> None:
        if not self._summary_printed:
            self._summary_printed = True
            print('plant summary: ' + json.dumps(self.summary()), flush=True)

    def on_stop(self) -> None:
        if self.rt is not None:
            self.rt.stop()                        # joined: its counters are final
        self._print_summary()

    def destroy_node(self):
        if self.rt is not None:
            self.rt.destroy()
        return super().destroy_node()

    def _publish_diagnostics(self, missing: bool = False) -> None:
        self._sync()
        level = DiagnosticStatus.OK
        msg = f'{self.cfg.mode}: t = {self.arm.t:.3f} s'
        if missing:
            level = DiagnosticStatus.ERROR
            msg = f'no command for the state at t = {self.arm.t:.6f} s: controller missing'
        elif self.stats['bad_commands']:
            level = DiagnosticStatus.WARN
            msg += f'; {self.stats["bad_commands"]} bad commands ignored'
        st = DiagnosticStatus(level=level, name=f'{self.get_name()}: simulation', message=msg,
                              hardware_id='sim_plant')
        st.values = [KeyValue(key=k, value=str(v)) for k, v in self.summary().items()]
        st.values.append(KeyValue(key='hot_path', value=self.hot_path))
        if self.rt is not None and self.rt.h is not None:
            from . import compiled as c
            # records the C thread's rings had no room for (log events, tick periods) and
            # rcl errors: 0 unless something is wrong, and never silent
            for key, which in (('dropped_events', c.C_EVENTS_DROPPED),
                               ('dropped_periods', c.C_PERIODS_DROPPED),
                               ('rcl_errors', c.C_ERRORS)):
                st.values.append(KeyValue(key=key, value=str(self.rt.counter(which))))
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = ns_to_time(self.arm.stamp_ns)
        self.diag_pub.publish(arr)


def main(args=None) -> int:
    return run_node(lambda ex: PlantNode(ex), args, prog='plant')


if __name__ == '__main__':
    raise SystemExit(main())
