"""The performance figures of docs/performance.md, each beside its baseline in the same run.

``benchmarks/run [--quick] [--only NAME ...] [--save]`` prints one JSON document. Timings are
medians and p99 with min and max; every figure has a ``ratio`` against a baseline measured
in the same run, because this machine is shared and noisy. Nothing here is asserted in the
tests.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import platform
import signal
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
LIB = ROOT / 'install' / 'ibnlf_ros' / 'lib' / 'ibnlf_ros'
PAPER = ROOT / 'config' / 'scenarios' / 'paper.yaml'


def stats(samples_s) -> dict:
    a = np.asarray(samples_s, dtype=float) * 1e6
    return {'median_us': float(np.median(a)), 'p99_us': float(np.percentile(a, 99)),
            'min_us': float(a.min()), 'max_us': float(a.max()), 'n': int(a.size)}


def progress(msg: str) -> None:
    print(f'bench: {msg}', file=sys.stderr, flush=True)


# -- 1. the core step ------------------------------------------------------------------

def bench_core(quick: bool) -> dict:
    from ibnlf_ros.core.controller import IblfController
    from ibnlf_ros.core.kinematics import RRPKinematics
    from ibnlf_ros.core.rbf import RBFNetwork
    from ibnlf_ros.scenario import load_scenario
    p = load_scenario('paper').controller_params
    c = IblfController(p)
    q = RRPKinematics().ik(np.array([0.21, 0.64, 0.84]))
    dq = np.array([0.1, -0.2, 0.05])
    xd, dxd, ddxd = np.array([0.2, 0.6, 0.8]), np.array([0.0, 0.3, -0.2]), np.zeros(3)
    net = RBFNetwork(p.nn)
    Z = np.linspace(-1, 1, 12)
    n = 3000 if quick else 20000
    step, rbf = [], []
    for _ in range(n):                     # interleaved: both see the same machine state
        t0 = time.perf_counter()
        c.step(q, dq, xd, dxd, ddxd, 0.001)
        t1 = time.perf_counter()
        net(Z)
        t2 = time.perf_counter()
        step.append(t1 - t0)
        rbf.append(t2 - t1)
    l_ = p.nn.nodes
    flops = {'rbf': l_ * 12 * 3 + l_, 'output': 3 * l_ * 2, 'adaptation': 3 * l_ * 5,
             'iblf_and_kinematics': 400}
    s, b = stats(step), stats(rbf)
    return {'step': s, 'bare_rbf_eval': b, 'nodes': l_, 'inputs': 12,
            'flops_per_step': sum(flops.values()), 'flops': flops,
            'ratio_step_to_rbf': s['median_us'] / b['median_us']}


# -- helpers for processes ---------------------------------------------------------------

class Env:
    def __init__(self, domain: int) -> None:
        self.tmp = Path(tempfile.mkdtemp(prefix='ibnlf-bench-'))
        self.env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                        ROS_DOMAIN_ID=str(domain), ROS_LOG_DIR=str(self.tmp / 'log'),
                        ROS_HOME=str(self.tmp / 'ros-home'))   # where ~/save_weights writes
        os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(domain))
        self.procs = []

    def start(self, argv, name):
        log = open(self.tmp / f'{name}.log', 'w')
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=self.env,
                             start_new_session=True)
        p.name, p.log_path = name, self.tmp / f'{name}.log'
        self.procs.append(p)
        return p

    def stop_all(self):
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        for p in self.procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


def _node(domain):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node('bench', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    return ctx, node, ex


@contextlib.contextmanager
def _test_node(domain):
    """The benchmark's own node and executor, torn down whatever happens."""
    import rclpy
    ctx, node, ex = _node(domain)
    try:
        yield node, ex
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _dead(procs) -> str:
    """Which of the benchmark's processes has exited, with its status and log, or ''."""
    gone = [p for p in procs if p.poll() is not None]
    return ''.join(f'; {p.name} exited with {p.returncode} (log: {p.log_path})' for p in gone)


def _round_trips(node, ex, ping_topic, pong_topic, make_msg, n, wait_subs=1, procs=(),
                 sent_at=None, min_seconds=0.0):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    # Only a count of the answers is kept, the entities go at the end, and the collector is
    # off while timing: a benchmark that kept every answer of every phase (and a subscription
    # per phase) measured its own gen-2 collections, 100-500 ms by the last phases, as gaps.
    got = [0]

    def answered(_msg):
        got[0] += 1

    sub = node.create_subscription(Float64MultiArray, pong_topic, answered, 10)
    pub = node.create_publisher(JointState, ping_topic, 10)
    try:
        end = time.monotonic() + 30
        while pub.get_subscription_count() < wait_subs or node.count_publishers(pong_topic) < 1:
            ex.spin_once(timeout_sec=0.05)
            if time.monotonic() > end:
                raise RuntimeError(f'no peer on {ping_topic}/{pong_topic} within 30 s'
                                   f'{_dead(procs)}')
        time.sleep(0.5)
        msgs = [make_msg(k) for k in range(n + 50)]
        rtt = []
        gc.collect()
        gc.disable()
        try:
            k, began = 0, time.perf_counter()
            # n answers, and at least min_seconds (a disturbance that comes every 1.5 s must
            # come during the timed phase, not only before or after it)
            while k < len(msgs) or time.perf_counter() - began < min_seconds:
                m = msgs[k] if k < len(msgs) else make_msg(k)   # built before the timing
                before = got[0]
                t0 = time.perf_counter()
                pub.publish(m)
                while got[0] == before:
                    ex.spin_once(timeout_sec=0.5)
                    if time.perf_counter() - t0 > 2.0:
                        raise RuntimeError(f'lost a round trip: no answer on {pong_topic} to '
                                           f'message {k} within 2 s{_dead(procs)}')
                if k >= 50:                        # warm-up
                    rtt.append(time.perf_counter() - t0)
                    if sent_at is not None:        # wall time, to match other logs
                        sent_at.append(time.time() - (time.perf_counter() - t0))
                k += 1
        finally:
            gc.enable()
        return rtt
    finally:
        node.destroy_subscription(sub)
        node.destroy_publisher(pub)


def _joint_state(k):
    from sensor_msgs.msg import JointState

    from ibnlf_ros.core.kinematics import RRPKinematics
    from ibnlf_ros.nodes.conversions import ns_to_time
    q = RRPKinematics().ik(np.array([0.21, 0.64, 0.84]))
    m = JointState(name=['joint1', 'joint2', 'joint3'], position=q.tolist(),
                   velocity=[0.0, 0.0, 0.0])
    m.header.stamp = ns_to_time((k + 1) * 1_000_000)
    return m


# -- 2 and 5. node latency and the lockstep loop, beside a bare ping-pong -----------------

def bench_pingpong(quick: bool, domain: int) -> dict:
    e = Env(domain)
    n = 500 if quick else 3000
    try:
        e.start([sys.executable, str(ROOT / 'benchmarks' / 'echo_node.py')], 'echo')
        e.start([str(LIB / 'controller'), '--ros-args', '--params-file', str(PAPER),
                 '-p', 'state_decimation:=1', '-p', 'state_timeout:=10.0'], 'controller')
        with _test_node(domain) as (node, ex):
            bare = _round_trips(node, ex, '/bench/ping', '/bench/pong', _joint_state, n,
                                procs=e.procs)
            ctl = _round_trips(node, ex, '/joint_states', '/effort_controller/commands',
                               _joint_state, n, procs=e.procs)
    finally:
        e.stop_all()
    b, c = stats(bare), stats(ctl)
    return {'controller_round_trip': c, 'bare_pingpong_round_trip': b,
            'pingpong_rate_hz': 1e6 / b['median_us'],
            'controller_overhead_median_us': c['median_us'] - b['median_us'],
            'ratio_controller_to_pingpong': c['median_us'] / b['median_us']}


def _round_trips_lossy(node, ex, n, timeout=0.25, give_up=20):
    """(round-trip times, lost, pings sent): like _round_trips on /bench/ping -> /bench/pong,
    but a reply that does not come within ``timeout`` s is counted as lost instead of ending
    the run, and the loop goes on with the next ping; after ``give_up`` losses in a row the
    run stops (the echo has stopped answering)."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    got = []
    sub = node.create_subscription(Float64MultiArray, '/bench/pong', got.append, 10)
    pub = node.create_publisher(JointState, '/bench/ping', 10)
    end = time.monotonic() + 30
    while pub.get_subscription_count() < 1 or node.count_publishers('/bench/pong') < 1:
        ex.spin_once(timeout_sec=0.05)
        if time.monotonic() > end:
            raise RuntimeError('no echo on /bench/ping -> /bench/pong')
    time.sleep(0.5)
    rtt, lost, row, sent = [], 0, 0, 0
    for k in range(n + 50):
        before = len(got)
        t0 = time.perf_counter()
        pub.publish(_joint_state(k))
        sent += 1
        while len(got) == before and time.perf_counter() - t0 < timeout:
            ex.spin_once(timeout_sec=0.05)
        if len(got) == before:
            lost += 1
            row += 1
            if row >= give_up:
                break
            continue
        row = 0
        if k >= 50:
            rtt.append(time.perf_counter() - t0)
    node.destroy_subscription(sub)
    node.destroy_publisher(pub)
    return rtt, lost, sent


def bench_executors(quick: bool, domain: int) -> dict:
    """rclpy 7.1's experimental EventsExecutor beside the default SingleThreadedExecutor, as
    the spinner of the bare echo (benchmarks/echo_node.py): round-trip times, replies lost
    (none within 0.25 s; a run stops after 20 in a row), and whether the echo exits on
    SIGTERM within 10 s (else it is killed). Alternating, two runs of each, in one run of
    this command."""
    n = 500 if quick else 3000
    out: dict = {'runs': []}
    for _rep in range(2):
        for kind in ('single', 'events'):
            e = Env(domain)
            try:
                p = e.start([sys.executable, str(ROOT / 'benchmarks' / 'echo_node.py'), kind],
                            f'echo-{kind}')
                with _test_node(domain) as (node, ex):
                    rtt, lost, sent = _round_trips_lossy(node, ex, n)
                t0 = time.monotonic()
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                    exit_s, code = time.monotonic() - t0, p.returncode
                except subprocess.TimeoutExpired:
                    exit_s, code = None, None
            finally:
                e.stop_all()
            run = {'executor': kind, 'round_trip': stats(rtt) if rtt else None,
                   'answered': len(rtt), 'lost': lost, 'sent': sent,
                   'sigterm_exit_s': exit_s, 'exit_code': code}
            out['runs'].append(run)
            progress(f'  {kind}: {len(rtt)} answered, {lost} lost of {sent}, SIGTERM exit '
                     f'{exit_s}')
    for kind in ('single', 'events'):
        runs = [r for r in out['runs'] if r['executor'] == kind]
        timed = [r['round_trip'] for r in runs if r['round_trip']]
        out[kind] = {'median_us': float(np.median([t['median_us'] for t in timed]))
                     if timed else None,
                     'p99_us': float(np.median([t['p99_us'] for t in timed])) if timed else None,
                     'answered': sum(r['answered'] for r in runs),
                     'lost': sum(r['lost'] for r in runs),
                     'sigterm_ignored': sum(r['sigterm_exit_s'] is None for r in runs)}
    if out['events']['median_us'] and out['single']['median_us']:
        out['ratio_events_to_single_median'] = (out['events']['median_us'] /
                                                out['single']['median_us'])
    return out


def _wait_started(d, procs, timeout: float = 60.0) -> None:
    """Until disturb.py says its disturbance begins (a 100,000-point reference takes it
    seconds to build: the phase measured nothing when it was timed from a fixed 2 s; a
    reference phase's first reference goes out 1 s after, inside the timed phase)."""
    end = time.monotonic() + timeout
    while 'started' not in d.log_path.read_text():
        if time.monotonic() > end or d.poll() is not None:
            raise RuntimeError(f'{d.name} did not start its disturbance within {timeout:.0f} s'
                               f'{_dead(procs)}')
        time.sleep(0.05)
    time.sleep(0.2)


BLACKOUT_PHASES = ('params', 'reference', 'services', 'save', 'params_1khz', 'services_tight',
                   'reference_30s')


def bench_blackout(quick: bool, domain: int, hot_path: str = 'python',
                   phases=BLACKOUT_PHASES, observe: str | None = None,
                   priority: int = 0, transport_floor: bool = False) -> dict:
    """The worst gap between commands while a user reconfigures the controller: round trips
    JointState -> command, back to back, with nothing else going on (the baseline, taken in
    the same run) and while benchmarks/disturb.py sends parameter sets, 100k-point
    references, service calls or ~/save_weights calls (each writes the weights file).
    Target: each worst gap within 5 ms of the baseline's. ``hot_path``: the controller's
    1 kHz path (python or compiled); ``priority``: its ``realtime_priority`` (0: off).
    ``transport_floor``: the controller's ~/reference is remapped away and a bare sink
    (benchmarks/reference_sink.py) takes the references instead, so the loop loses only what
    moving 18 MB through this machine's loopback costs it (the floor of the ``reference``
    phase: no code of the controller runs for them)."""
    e = Env(domain)
    n = 1500 if quick else 4000
    out: dict = {'hot_path': hot_path, 'realtime_priority': priority,
                 'transport_floor': transport_floor}
    try:
        away = ['-r', '/ibnlf_controller/reference:=/ibnlf_bench/not_the_reference'] \
            if transport_floor else []
        ctl = e.start([str(LIB / 'controller'), '--ros-args', '--params-file', str(PAPER),
                       '-p', 'state_decimation:=1', '-p', 'state_timeout:=10.0',
                       '-p', f'hot_path:={hot_path}', '-p', f'realtime_priority:={priority}',
                       *away], 'controller')
        if transport_floor:
            sink = e.start([sys.executable, str(ROOT / 'benchmarks' / 'reference_sink.py'),
                            'bench_reference_sink'], 'reference-sink')
            _wait_log(sink, 'ready', 1, [ctl, sink])
        if observe:                        # benchmarks/observer.py: who was late
            e.start([sys.executable, str(ROOT / 'benchmarks' / 'observer.py'), observe],
                    'observer')
            time.sleep(2.0)
        with _test_node(domain) as (node, ex):
            for phase in ('none', *phases, 'none_again'):
                rss0, maps0 = _rss_mb(ctl.pid), _mappings_kb(ctl.pid)
                d = None
                if phase not in ('none', 'none_again'):
                    d = e.start([sys.executable, str(ROOT / 'benchmarks' / 'disturb.py'), phase,
                                 '600'], f'disturb-{phase}')
                    _wait_started(d, [ctl, d])
                k0 = {'none': 0, 'params': 1, 'reference': 2, 'services': 3, 'save': 5,
                      'none_again': 9, 'params_1khz': 6, 'services_tight': 7,
                      'reference_30s': 8}
                sent_at: list = []
                # three references at least (every 1.5 s / 0.5 s), whatever the round trip
                rtt = _round_trips(node, ex, '/joint_states', '/effort_controller/commands',
                                   lambda k, base=k0[phase] * 10**7: _joint_state(base + k), n,
                                   procs=[p for p in (ctl, d) if p is not None],
                                   sent_at=sent_at,
                                   min_seconds={'reference': 5.0,
                                                'reference_30s': 2.5}.get(phase, 0.0))
                if d is not None:
                    os.killpg(d.pid, signal.SIGINT)
                    d.wait(15)
                st = stats(rtt)
                # when the worst gap began (Unix time), to set beside the disturber's log
                st['max_at_unix'] = sent_at[int(np.argmax(rtt))]
                if phase.startswith('reference'):       # VmRSS of the controller process
                    # after a few more samples: the one after a hand-off drops the replaced
                    # trajectory (until then both are held)
                    _round_trips(node, ex, '/joint_states', '/effort_controller/commands',
                                 lambda k, base=k0[phase] * 10**7: _joint_state(base + 5 * 10**6
                                                                              + k), 10)
                    time.sleep(0.5)
                    st['controller_rss_mb'] = {'before': rss0, 'after': _rss_mb(ctl.pid)}
                    st['controller_rss_mb']['added'] = st['controller_rss_mb']['after'] - rss0
                    st['controller_rss_growth'] = _rss_growth(maps0, _mappings_kb(ctl.pid))
                out[phase] = st
        if priority:                   # the controller's own line: SCHED_FIFO was granted
            out['fifo_confirmed'] = (f'realtime_priority {priority}: SCHED_FIFO {priority} '
                                     f'for ' in ctl.log_path.read_text())
    finally:
        e.stop_all()
    # the baseline is taken before and after the disturbed phases; the worse one counts
    base = max(out['none']['max_us'], out['none_again']['max_us'])
    base99 = max(out['none']['p99_us'], out['none_again']['p99_us'])
    for phase in phases:
        out[phase]['added_worst_gap_ms'] = (out[phase]['max_us'] - base) / 1e3
        out[phase]['added_p99_gap_ms'] = (out[phase]['p99_us'] - base99) / 1e3
        out[phase]['ratio_worst_gap_to_undisturbed'] = out[phase]['max_us'] / base
    out['target_added_worst_gap_ms'] = 5.0       # references, parameter sets every 20 ms
    out['target_ratio_worst_gap'] = 2.0          # params_1khz, services_tight
    out['target_rss_added_mb'] = 30.0
    return out


def _wait_log(p, text: str, count: int, procs, timeout: float = 60.0) -> None:
    """Until p's log holds ``text`` ``count`` times."""
    end = time.monotonic() + timeout
    while p.log_path.read_text().count(text) < count:
        if time.monotonic() > end or p.poll() is not None:
            raise RuntimeError(f'{p.name}: {count} x {text!r} expected in its log within '
                               f'{timeout:.0f} s, saw {p.log_path.read_text().count(text)}'
                               f'{_dead(procs)}')
        time.sleep(0.05)


def bench_reference_rss_floor(domain: int, references: int = 4) -> dict:
    """The floor of the blackout's controller RSS figure: a bare rclpy process with only the
    controller's ~/reference subscription (benchmarks/reference_sink.py: raw, REFERENCE_QOS,
    the bytes dropped) receives the same 100,000-point references from disturb.py; its
    VmRSS before and after ``references`` of them. What it adds is the middleware's and
    rclpy's share, which no code of the controller can give back."""
    e = Env(domain)
    try:
        sink = e.start([sys.executable, str(ROOT / 'benchmarks' / 'reference_sink.py')],
                       'reference-sink')
        _wait_log(sink, 'ready', 1, [sink])
        time.sleep(1.0)
        before, maps0 = _rss_mb(sink.pid), _mappings_kb(sink.pid)
        d = e.start([sys.executable, str(ROOT / 'benchmarks' / 'disturb.py'), 'reference',
                     '600'], 'disturb-reference')
        _wait_log(sink, 'received', references, [sink, d], timeout=120.0)
        time.sleep(0.5)
        after = _rss_mb(sink.pid)
        return {'references': references,
                'sink_rss_growth': _rss_growth(maps0, _mappings_kb(sink.pid)),
                'sink_rss_mb': {'before': before, 'after': after, 'added': after - before}}
    finally:
        e.stop_all()


# -- the reference intake, and the floors of the realtime loop ------------------------------

def _paper_reference_bytes(n: int, dt: float) -> bytes:
    """A serialized n-point reference (the paper's sinusoid, dt apart), as disturb.py sends."""
    from rclpy.serialization import serialize_message

    from ibnlf_ros.core.reference import Sinusoid
    from ibnlf_ros.nodes.conversions import trajectory_to_msg
    ref = Sinusoid(np.array([0.2, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]),
                   np.array([0.0, -1.0, 0.0]), np.full(3, np.pi))
    t = np.arange(n) * dt
    return serialize_message(trajectory_to_msg(0, t, *ref.sample(t)))


def _gil_probe(fn, reps: int) -> tuple[list, float]:
    """Run fn reps times while a thread sleeps 1 ms in a loop (as a Python 1 kHz thread
    would); the durations of fn and the worst wake-up gap of the thread meanwhile."""
    import threading
    gaps, stop = [], threading.Event()

    def probe():
        last = time.perf_counter()
        while not stop.is_set():
            time.sleep(0.001)
            now = time.perf_counter()
            gaps.append(now - last)
            last = now
    th = threading.Thread(target=probe, daemon=True)
    th.start()
    time.sleep(0.05)
    took = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        took.append(time.perf_counter() - t0)
        time.sleep(0.01)
    stop.set()
    th.join()
    return took, max(gaps) * 1e3


def bench_intake(quick: bool) -> dict:
    """The controller's work per reference (no node: the same functions, in this process):
    the raw intake (nodes/cdr.py decode, PointTrajectory, the exact box check about a
    non-zero centre, the hand-off) beside rclpy's deserialization of the same bytes and the
    old message path (deserialize + trajectory_from_msg), with the switch interval of the
    controller process. ``probe_max_gap_ms``: the worst wake-up of a 1 ms sleeping thread
    while each runs (``idle``: the same thread with nothing else running)."""
    from rclpy.serialization import deserialize_message
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from ibnlf_ros.core.reference import ReferenceManager
    from ibnlf_ros.nodes.cdr import trajectory_from_cdr
    from ibnlf_ros.nodes.controller_node import SWITCH_INTERVAL
    from ibnlf_ros.nodes.conversions import trajectory_from_msg
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL)
    out: dict = {'switch_interval_s': SWITCH_INTERVAL}
    center = np.array([0.01, 0.0, 0.0])         # a centred box: peak_about shifts the copy
    try:
        _, idle = _gil_probe(lambda: time.sleep(0.05), 5)
        out['idle_probe_max_gap_ms'] = idle
        for n, dt, reps, old_reps in ((3001, 0.01, 20, 5), (100_000, 1e-3, 5, 1)):
            if quick:
                reps, old_reps = max(reps // 4, 2), 1
            data = _paper_reference_bytes(n, dt)

            def intake(data=data):
                start, traj = trajectory_from_cdr(data)
                traj.peak_about(center)
                ReferenceManager().add(start, traj)
            raw, raw_gap = _gil_probe(intake, reps)
            des, des_gap = _gil_probe(
                lambda data=data: deserialize_message(data, MultiDOFJointTrajectory), old_reps)
            old, old_gap = _gil_probe(lambda data=data: trajectory_from_msg(
                deserialize_message(data, MultiDOFJointTrajectory)), old_reps)
            r, d, o = stats(raw), stats(des), stats(old)
            out[f'points_{n}'] = {
                'bytes': len(data), 'raw_intake': r, 'rclpy_deserialize': d,
                'old_message_path': o, 'raw_intake_probe_max_gap_ms': raw_gap,
                'rclpy_deserialize_probe_max_gap_ms': des_gap,
                'old_message_path_probe_max_gap_ms': old_gap,
                'ratio_raw_intake_to_rclpy_deserialize': r['median_us'] / d['median_us'],
                'ratio_raw_intake_to_old_path': r['median_us'] / o['median_us']}
    finally:
        sys.setswitchinterval(old_switch)
    return out


_C_LOOP = r"""
#define _GNU_SOURCE
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
int main(int argc, char **argv) {
    long n = atol(argv[1]), period = 1000000, late = 0;
    struct timespec next, now;
    double worst = 0.0, *gap = malloc(sizeof(double) * n);
    clock_gettime(CLOCK_MONOTONIC, &next);
    long long prev = next.tv_sec * 1000000000LL + next.tv_nsec;
    for (long k = 0; k < n; k++) {
        next.tv_nsec += period;
        if (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
        clock_gettime(CLOCK_MONOTONIC, &now);
        long long t = now.tv_sec * 1000000000LL + now.tv_nsec;
        long long due = next.tv_sec * 1000000000LL + next.tv_nsec;
        if (t - due > period) late++;
        gap[k] = (t - prev) * 1e-6;
        if (gap[k] > worst) worst = gap[k];
        prev = t;
    }
    for (long k = 0; k < n; k++) printf("%.6f\n", gap[k]);
    fprintf(stderr, "%ld %ld %.6f\n", n, late, worst);
    return 0;
}
"""


def _c_loop_floor(seconds: float) -> dict:
    """A C clock_nanosleep 1 kHz loop (absolute deadlines, no ROS), compiled with cc here:
    a period whose wake-up is more than 1 ms past its deadline is late."""
    with tempfile.TemporaryDirectory(prefix='ibnlf-floor-') as tmp:
        src, exe = Path(tmp) / 'loop.c', Path(tmp) / 'loop'
        src.write_text(_C_LOOP)
        subprocess.run(['cc', '-O2', '-o', str(exe), str(src)], check=True)
        n = int(seconds * 1000)
        p = subprocess.run([str(exe), str(n)], capture_output=True, text=True, check=True)
    gaps = np.array(p.stdout.split(), dtype=float)
    _, late, worst = p.stderr.split()
    return {'periods': n, 'late': int(late), 'missing': 0,
            'late_or_missing_percent': 100.0 * int(late) / n,
            'gap_median_ms': float(np.median(gaps)), 'gap_p99_ms': float(np.percentile(gaps, 99)),
            'gap_max_ms': float(worst)}


def _rclpy_floor(seconds: float, domain: int) -> dict:
    """The plant-and-echo topology in bare rclpy, default executor, two processes:
    benchmarks/floor_plant.py (a 1 kHz timer publishing JointState, counting answers as
    sim_plant's realtime mode does) and benchmarks/echo_node.py (one Float64MultiArray per
    JointState)."""
    e = Env(domain)
    try:
        e.start([sys.executable, str(ROOT / 'benchmarks' / 'echo_node.py')], 'echo')
        plant = e.start([sys.executable, str(ROOT / 'benchmarks' / 'floor_plant.py'),
                         str(seconds)], 'floor-plant')
        plant.wait(120 + 2 * seconds)
    finally:
        e.stop_all()
    log = (e.tmp / 'floor-plant.log').read_text()
    return json.loads(log.split('floor summary: ')[-1].splitlines()[0])


_RCL_FLOOR: list = []          # (TemporaryDirectory, exe): built once per benchmark run


def _rcl_floor_exe() -> Path:
    """benchmarks/floor_rcl.c built once for this process (the floors' plant and echo, the
    realtime runs' listener)."""
    if not _RCL_FLOOR:
        tmp = tempfile.TemporaryDirectory(prefix='ibnlf-floor-rcl-')
        _RCL_FLOOR.append((tmp, _build_rcl_floor(Path(tmp.name))))
    return _RCL_FLOOR[0][1]


def _build_rcl_floor(tmp: Path) -> Path:
    """benchmarks/floor_rcl.c built with cc against the compiled hot paths' rcl."""
    from ibnlf_ros.nodes import rt_build
    prefix = rt_build.ros_prefix()
    inc = sorted(str(d) for d in (prefix / 'include').iterdir() if d.is_dir())
    lib = str(prefix / 'lib')
    exe = tmp / 'floor_rcl'
    # the PyPI wheels' librcl needs their rosidl_generator_py libraries, which need
    # libpython's symbols: linked, never initialised (no interpreter runs in the program)
    pylib = sysconfig.get_config_var('LIBDIR')
    py = [f'-L{pylib}', f'-Wl,-rpath,{pylib}', '-Wl,--no-as-needed',
          f'-lpython{sysconfig.get_config_var("LDVERSION")}', '-Wl,--as-needed'] \
        if pylib and sysconfig.get_config_var('Py_ENABLE_SHARED') else []
    subprocess.run([rt_build.compiler(), '-O2', '-pthread', '-Wno-unused-result',
                    *[f'-I{d}' for d in inc], '-o', str(exe),
                    str(ROOT / 'benchmarks' / 'floor_rcl.c'), f'-L{lib}', f'-Wl,-rpath,{lib}',
                    '-Wl,--disable-new-dtags', *[x for x in rt_build.LIBS if x != '-lm'], *py,
                    '-lm'], check=True)
    return exe


def _rcl_floor(seconds: float, domain: int, priority: int = 0) -> dict:
    """The plant-and-echo topology with both ends in C on rcl and no interpreter at all
    (benchmarks/floor_rcl.c): the floor of realtime_compiled_plant_compiled. ``priority``:
    both processes under ``chrt -f priority`` (SCHED_FIFO, every thread, the middleware's
    too; 0: normal priority); without the right to it, says so instead of a figure."""
    e = Env(domain)
    try:
        exe = _rcl_floor_exe()
        chrt = ['chrt', '-f', str(priority)] if priority else []
        if chrt and subprocess.run([*chrt, 'true'], capture_output=True).returncode != 0:
            return {'realtime_priority': priority, 'refused': 'chrt -f could not set '
                    'SCHED_FIFO here (needs root, CAP_SYS_NICE or an rtprio limit)'}
        echo = e.start([*chrt, str(exe), 'echo'], 'floor-rcl-echo')
        _wait_log(echo, 'ready', 1, [echo])
        plant = e.start([*chrt, str(exe), 'plant', str(seconds)], 'floor-rcl-plant')
        plant.wait(120 + 2 * seconds)
    finally:
        e.stop_all()
    log = (e.tmp / 'floor-rcl-plant.log').read_text()
    if 'floor summary: ' not in log:
        raise RuntimeError(f'floor_rcl plant printed no summary: {log[-2000:]}')
    out = json.loads(log.split('floor summary: ')[-1].splitlines()[0])
    out['realtime_priority'] = priority
    return out


def bench_floors(quick: bool, domain: int) -> dict:
    """The realtime benchmark beside its floors, in the same run: the package's realtime
    1 kHz closed loop (bench_realtime), a bare rclpy plant-and-echo, and a C 1 kHz loop."""
    dur = 3.0 if quick else 10.0
    progress('floors: C clock_nanosleep loop')
    c = _c_loop_floor(dur)
    progress('floors: bare rclpy plant and echo')
    bare = _rclpy_floor(dur, domain)
    progress('floors: plant and echo in C on rcl, no interpreter')
    rcl_c = _rcl_floor(dur, domain + 3)
    progress('floors: the package, realtime')
    pkg = bench_realtime(quick, domain + 1)
    progress('floors: the package, realtime, controller and plant compiled')
    pkg_c = bench_realtime(quick, domain + 2, 1, 'compiled', 'compiled')
    return {'duration_s': dur, 'c_clock_nanosleep_loop': c, 'bare_rclpy_plant_and_echo': bare,
            'c_rcl_plant_and_echo': rcl_c,
            'package_realtime': pkg, 'package_realtime_compiled': pkg_c,
            'ratio_package_compiled_to_c_rcl_late': (pkg_c['late_or_missing_percent'] /
                                                     max(rcl_c['late_or_missing_percent'],
                                                         1e-9)),
            'ratio_package_to_bare_rclpy_late': (pkg['late_or_missing_percent'] /
                                                 max(bare['late_or_missing_percent'], 1e-9)),
            'target_percent': 1.0}


def _rss_mb(pid: int) -> float:
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    return float('nan')


def _mappings_kb(pid: int) -> dict:
    """(size, Rss) [kB] of each mapping of ``pid`` (/proc/PID/smaps), keyed by (start,
    path): a mapping that grew in place (the heap, merged anonymous neighbours) keeps its
    key, so only its growth counts."""
    out, key, size = {}, None, 0
    for line in Path(f'/proc/{pid}/smaps').read_text().splitlines():
        head = line.split()
        if '-' in head[0] and not head[0].endswith(':'):
            start, end = (int(v, 16) for v in head[0].split('-'))
            key = (head[0].split('-')[0], head[5] if len(head) > 5 else '[anon]')
            size = (end - start) // 1024
        elif head[0] == 'Rss:' and key is not None:
            out[key] = (size, int(head[1]))
    return out


def _rss_growth(before: dict, after: dict, top: int = 8) -> list:
    """The mappings whose Rss grew most between two ``_mappings_kb``: where an RSS
    figure's megabytes went (a new 18 MB mapping, the heap, a thread's arena)."""
    grown = [(rss - before.get(k, (0, 0))[1], k, size) for k, (size, rss) in after.items()]
    grown.sort(reverse=True)
    return [{'start': k[0], 'path': k[1], 'size_kb': size, 'rss_added_kb': d,
             'new': k not in before} for d, k, size in grown[:top] if d > 0]


def bench_lockstep(quick: bool, domain: int, pingpong_rate: float, decimation: int = 1,
                   hot_path: str = 'python', plant_hot_path: str = 'python') -> dict:
    """The demo's wiring in lockstep; ``hot_path`` the controller's 1 kHz path,
    ``plant_hot_path`` the plant's (python or compiled: sim_plant/plant_rt.c)."""
    e = Env(domain)
    dur = 2.0 if quick else 5.0
    try:
        # wired as the demo: no /clock subscribers but the plant's own
        e.start([str(LIB / 'reference'), '--ros-args', '--params-file', str(PAPER), '-p',
                 f'duration:={dur}'], 'reference')
        e.start([str(LIB / 'controller'), '--ros-args', '--params-file', str(PAPER), '-p',
                 f'state_decimation:={decimation}', '-p', 'state_timeout:=1.0',
                 '-p', f'hot_path:={hot_path}'], 'controller')
        time.sleep(3.0)
        t0 = time.monotonic()
        plant = e.start([str(LIB / 'plant'), '--ros-args', '--params-file', str(PAPER), '-p',
                         f'duration:={dur}', '-p', f'hot_path:={plant_hot_path}'], 'plant')
        plant.wait(600)
        wall = time.monotonic() - t0
    finally:
        e.stop_all()
    log = (e.tmp / 'plant.log').read_text()
    summary = json.loads(log.split('plant summary: ')[-1].splitlines()[0])
    steps = summary['steps']
    run = summary['run_wall']            # from the first state to the end, start-up excluded
    return {'sim_time_s': dur, 'process_wall_s': wall, 'run_wall_s': run, 'steps': steps,
            'steps_per_second': steps / run, 'real_time_factor_at_1khz': dur / run,
            'pingpong_rate_hz': pingpong_rate,
            'ratio_steps_to_pingpong_rate': (steps / run) / pingpong_rate, 'target_ratio': 0.6,
            'state_decimation': decimation, 'hot_path': hot_path,
            'plant_hot_path': plant_hot_path,
            'final_ack_wait_s': summary.get('final_ack_wait_s')}


def bench_realtime(quick: bool, domain: int, decimation: int = 1,
                   hot_path: str = 'python', plant_hot_path: str = 'python',
                   priority: int = 0) -> dict:
    """The realtime 1 kHz closed loop; ``hot_path`` the controller's path, ``plant_hot_path``
    the plant's, ``priority`` both nodes' ``realtime_priority`` (0: off). Beside the plant's
    late/missing counts and tick periods: the gaps between the controller's answers
    (``command_gap_ms``), from their DDS source timestamps (when the controller published
    them, not when the listener took them), taken between the first answer and the plant's
    exit by ``floor_rcl listen`` (in C: an rclpy listener here took 40 % of a core, a load
    on the 2 cores it measured; docs/performance.md). So this run, like the floors, needs
    a C compiler and rcl's headers (the venv's wheels have them); a listener that fails is
    an error naming its log, never a gap of zero."""
    e = Env(domain)
    dur = 3.0 if quick else 10.0
    stamps = e.tmp / 'command-stamps.txt'
    try:
        e.start([str(LIB / 'reference'), '--ros-args', '--params-file', str(PAPER)], 'reference')
        e.start([str(LIB / 'controller'), '--ros-args', '--params-file', str(PAPER),
                 '-p', 'state_timeout:=1.0', '-p', f'state_decimation:={decimation}',
                 '-p', f'hot_path:={hot_path}', '-p', f'realtime_priority:={priority}'],
                'controller')
        e.env['FLOOR_RCL_PONG'] = '/effort_controller/commands'
        listener = e.start([str(_rcl_floor_exe()), 'listen', str(stamps)], 'listener')
        del e.env['FLOOR_RCL_PONG']
        _wait_log(listener, 'ready', 1, [listener])
        time.sleep(3.0)
        plant = e.start([str(LIB / 'plant'), '--ros-args', '--params-file', str(PAPER),
                         '-p', 'mode:=realtime', '-p', f'duration:={dur}',
                         '-p', f'hot_path:={plant_hot_path}',
                         '-p', f'realtime_priority:={priority}'], 'plant')
        plant.wait(600)
    finally:
        e.stop_all()
    log = (e.tmp / 'plant.log').read_text()
    s = json.loads(log.split('plant summary: ')[-1].splitlines()[0])
    if listener.returncode != 0 or not stamps.exists():
        raise RuntimeError(f'the command listener (floor_rcl listen) exited with '
                           f'{listener.returncode} and wrote {"a" if stamps.exists() else "no"} '
                           f'file; expected 0 and {stamps}; its log: '
                           f'{listener.log_path.read_text()[-2000:]}')
    sent = np.loadtxt(stamps, dtype=np.int64, ndmin=1)
    if len(sent) < 2:
        raise RuntimeError(f'the command listener saw {len(sent)} answering commands in a '
                           f'{dur:g} s realtime run; expected about {int(dur * 1000)} '
                           f'(controller log: {e.tmp / "controller.log"})')
    gaps = np.diff(sent) * 1e-6
    return {'duration_s': dur, 'late_or_missing_percent': s['late_or_missing_percent'],
            'late': s['late'], 'missing': s['missing'], 'steps': s['steps'],
            'stale_answers': s['stale_answers'],
            'state_period_ms': {'median': s['period_median_ms'], 'p99': s['period_p99_ms'],
                                'max': s['period_max_ms']},
            'command_gap_ms': {'commands': len(sent), 'median': float(np.median(gaps)),
                               'p99': float(np.percentile(gaps, 99)),
                               'max': float(np.max(gaps))},
            'target_percent': 1.0, 'state_decimation': decimation, 'hot_path': hot_path,
            'plant_hot_path': plant_hot_path, 'realtime_priority': priority,
            'fifo_applied': priority > 0 and all(
                f'realtime_priority {priority}: SCHED_FIFO {priority} for ' in
                (e.tmp / f'{n}.log').read_text() for n in ('plant', 'controller'))}


def bench_node_step(quick: bool) -> dict:
    """The node's step, compiled (engine.c's ibnlf_step_one as the hot path's C thread calls
    it, timed in C on the steady clock: no ctypes, no Python) beside the numpy step
    (IblfController.step, the python path's), on the same 1 kHz states of the paper
    scenario. Target: compiled <= 10 us median."""
    from ibnlf_ros.core.controller import IblfController
    from ibnlf_ros.core.kinematics import RRPKinematics
    from ibnlf_ros.core.supervisor import SupervisorSettings
    from ibnlf_ros.nodes import rt
    from ibnlf_ros.offline.engine.one import CompiledModel
    from ibnlf_ros.scenario import load_scenario
    out = {}
    n = 2000 if quick else 20000
    for name in ('paper', 'general'):
        sc = load_scenario(name)
        kin = RRPKinematics()
        p = sc.controller_params
        q0 = kin.ik(np.array([0.21, 0.64, 0.84]))
        k = np.arange(n)[:, None]
        q = np.ascontiguousarray(q0 + 0.02 * np.sin(1e-3 * k + np.arange(3)))
        dq = np.ascontiguousarray(0.02 * np.cos(1e-3 * k + np.arange(3)))
        xd = np.array([0.2, 0.64, 0.84])
        lib = rt.library()
        core = CompiledModel(p, kin, lib)
        m, keep = rt.model_record(core, SupervisorSettings(), 1)
        ns = np.zeros(n)
        lib.ibnlf_rt_time_steps(m, n, q.ctypes.data, dq.ctypes.data, xd.ctypes.data, 1e-3,
                                ns.ctypes.data)
        ref = IblfController(p, kin)
        t_np = []
        for i in range(n):
            t0 = time.perf_counter()
            ref.step(q[i], dq[i], xd, np.zeros(3), np.zeros(3), 1e-3)
            t_np.append(time.perf_counter() - t0)
        c, py = stats(ns[n // 10:] * 1e-9), stats(t_np[n // 10:])
        out[name] = {'compiled_step': c, 'numpy_step': py,
                     'ratio_numpy_to_compiled': py['median_us'] / c['median_us'],
                     'target_compiled_median_us': 10.0}
    return out


# -- 3 and 4. offline and batched -----------------------------------------------------------

def bench_offline(quick: bool) -> dict:
    from ibnlf_ros.offline.montecarlo import sample_initial_states
    from ibnlf_ros.offline.simulate import simulate, simulate_batch
    from ibnlf_ros.scenario import load_scenario
    dur = 1.0 if quick else 2.0
    sc = load_scenario('paper', dur)
    t0 = time.perf_counter()
    run = simulate(sc)
    single = time.perf_counter() - t0
    steps = run['t'].size
    n = 64
    tuned = load_scenario('tuned', dur)
    q0, pay, _ = sample_initial_states(tuned, n, seed=0)
    t0 = time.perf_counter()
    simulate_batch(tuned, q0, np.zeros_like(q0), pay, record=False)
    batch = time.perf_counter() - t0
    # the same runs one after another (4 of them, the rate is per robot-step)
    serial_runs = 4
    t0 = time.perf_counter()
    for i in range(serial_runs):
        simulate_batch(tuned, q0[i:i + 1], np.zeros((1, 3)), pay[i:i + 1], record=False)
    serial = time.perf_counter() - t0
    serial_rate = serial_runs * steps / serial
    batch_rate = n * steps / batch
    return {'paper_control_steps_per_second': steps / single, 'paper_sim_seconds': dur,
            'montecarlo_runs': n, 'batched_robot_steps_per_second': batch_rate,
            'serial_robot_steps_per_second': serial_rate,
            'ratio_batched_to_serial': batch_rate / serial_rate, 'target_ratio': 5.0}


# -- 6b. the compiled engine beside the numpy path ----------------------------------------------

def _cpu_peak_gflops() -> dict:
    """Peak double-precision flop rate from /proc/cpuinfo: cores x GHz x flops per cycle
    (16 with AVX2 + FMA: two 4-wide FMA units; 8 with AVX; 4 otherwise)."""
    try:
        info = Path('/proc/cpuinfo').read_text()
    except OSError:
        return {}
    mhz = [float(line.split(':')[1]) for line in info.splitlines() if line.startswith('cpu MHz')]
    flags = next((line for line in info.splitlines() if line.startswith('flags')), '')
    per_cycle = 16 if (' avx2' in flags and ' fma' in flags) else (8 if ' avx' in flags else 4)
    cores = os.cpu_count() or 1
    ghz = max(mhz) / 1000.0 if mhz else float('nan')
    return {'cores': cores, 'ghz': ghz, 'flops_per_cycle': per_cycle,
            'peak_gflops': cores * ghz * per_cycle}


def _step_cost(nodes: int, exps: int, factors: int, substeps: int) -> tuple[int, int]:
    """(flops, bytes) of one robot-step of the compiled loop, counted by hand.

    Per RBF node: the product of ``factors`` exponentials, 6 for W^T S, 4 x 3 for the Euler
    step of W and 2 x 3 for |W|; ``exps`` exponentials at ~20 flops; ~400 for the iBLF
    pieces, FK, J and the filter; per RK4 stage ~110 for the forward dynamics, 12 for the
    update. Bytes: W (3 nodes doubles) read and written, S written and read back.
    """
    flops = nodes * (factors + 6 + 12 + 6) + 20 * exps + 400 + substeps * 4 * (110 + 12)
    return flops, nodes * 8 * (3 * 2 + 2)


def bench_fast(quick: bool) -> dict:
    from ibnlf_ros.offline.engine.batch import simulate_batch_fast
    from ibnlf_ros.offline.montecarlo import sample_initial_states
    from ibnlf_ros.offline.simulate import simulate_batch
    from ibnlf_ros.scenario import load_scenario
    n = 512
    dur = 0.2 if quick else 1.0
    tuned = load_scenario('tuned', dur)
    q0, pay, _ = sample_initial_states(tuned, n, seed=0)
    args = (tuned, q0, np.zeros_like(q0), pay)
    steps = n * (round(dur / 0.001) + 1)
    t0 = time.perf_counter()
    simulate_batch_fast(tuned.with_duration(0.01), q0, np.zeros_like(q0), pay, record=False)
    warm = time.perf_counter() - t0                   # build the library, or load it
    c_runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        log = simulate_batch_fast(*args, record=False, timing=True)
        c_runs.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    simulate_batch(*args, record=False)
    numpy_s = time.perf_counter() - t0
    c_rate = steps / float(np.median(c_runs))
    numpy_rate = steps / numpy_s
    per_block = log['summary']['step_seconds'] / n         # one robot-step, per block
    from ibnlf_ros.core.rbf import RBFNetwork
    from ibnlf_ros.offline.engine.batch import factor_centres
    rbf = RBFNetwork(tuned.controller_params.nn)
    layout = rbf.layout()
    kidx = np.flatnonzero(layout.scale != 0.0)
    use, _, _, counts = factor_centres(layout.centres, kidx)
    nodes = tuned.controller_params.nn.nodes
    flops, nbytes = _step_cost(nodes, int(counts.sum()) if use else nodes,
                               kidx.size if use else 2 * kidx.size + 3, 4)
    peak = _cpu_peak_gflops()
    big = np.ones(8_000_000)                       # 64 MB: a STREAM-like copy, for scale
    dst = np.empty_like(big)
    copies = []
    for _ in range(5):
        t0 = time.perf_counter()
        np.copyto(dst, big)
        copies.append(time.perf_counter() - t0)
    stream = 2 * big.nbytes / min(copies) / 1e9    # read + write
    batched = {
        'scenario': 'tuned', 'robots': n, 'rbf_nodes': tuned.controller_params.nn.nodes,
        'sim_seconds': dur, 'warm_up_s': warm,
        'c_robot_steps_per_second': c_rate, 'c_runs_s': c_runs,
        'numpy_robot_steps_per_second': numpy_rate, 'ratio_c_to_numpy': c_rate / numpy_rate,
        'c_robot_step_us': stats(per_block), 'target_robot_steps_per_second': 300000,
        'rbf_factored': use, 'flops_per_robot_step': flops, 'bytes_per_robot_step': nbytes,
        'achieved_gflops': c_rate * flops / 1e9,
        'achieved_gbytes_per_second': c_rate * nbytes / 1e9,
        'numpy_copy_gbytes_per_second': stream, **peak}
    if peak.get('peak_gflops'):
        batched['share_of_peak'] = batched['achieved_gflops'] / peak['peak_gflops']
    # the whole process: simulate paper --duration 10 as a user types it (no --engine: the
    # compiled engine by default), beside --engine numpy and --engine c, without and with
    # the figure, in rounds (one of each per round, so that a change of load hits all alike),
    # after one warm-up run of each that fills the caches: the C library (a source tree
    # builds it into the cache; an installed package carries it) and the bytecode
    # (PYTHONDONTWRITEBYTECODE, if the caller's environment sets it, is dropped for these
    # processes, as a user's shell does not set it: without it every process compiles the
    # project's modules from source, 30-60 ms)
    whole = {}
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONDONTWRITEBYTECODE'}
    sim_s = 2.0 if quick else 10.0

    def timed(argv, e=env):
        t0 = time.perf_counter()
        subprocess.run(argv, cwd=ROOT, check=True, capture_output=True, env=e)
        return time.perf_counter() - t0

    cases = {'typed_s': ([], True), 'numpy_s': (['--engine', 'numpy'], True),
             'c_s': (['--engine', 'c'], True), 'typed_figure_s': ([], False),
             'numpy_figure_s': (['--engine', 'numpy'], False)}
    with tempfile.TemporaryDirectory() as tmp:
        def run(key, seconds=sim_s):
            extra, no_figure = cases[key]
            return timed([sys.executable, '-m', 'ibnlf_ros.offline.simulate', 'paper',
                          '--duration', f'{seconds:g}', '--out', f'{tmp}/{key}', *extra]
                         + (['--no-figure'] if no_figure else []))
        for key in cases:                                   # the warm-up runs
            run(key, seconds=0.1)
        rounds = 1 if quick else 3
        for key in cases:
            whole[key] = []
        for _ in range(rounds):
            for key in cases:
                whole[key].append(run(key))
        # the figure alone, from the run the last process wrote
        from ibnlf_ros.analysis.report import write_figure
        run_npz = dict(np.load(f'{tmp}/typed_figure_s/run.npz'))
        figs = []
        for _ in range(3):
            t0 = time.perf_counter()
            write_figure(f'{tmp}/fig.png', [dict(run_npz, label='paper')], title='paper')
            figs.append(time.perf_counter() - t0)
        whole['figure_alone_s'] = float(np.median(figs))
        # what any such process pays before it simulates: the floor of the C figure
        py = sys.executable
        for key, code in (('python_start_s', 'pass'), ('python_numpy_import_s', 'import numpy'),
                          ('python_import_simulate_s', 'import ibnlf_ros.offline.simulate')):
            whole[key] = float(np.median([timed([py, '-c', code]) for _ in range(5)]))
    med = {k: float(np.median(whole[k])) for k in cases}
    whole['median_s'] = med
    whole['ratio_numpy_to_typed'] = med['numpy_s'] / med['typed_s']
    whole['ratio_numpy_to_c'] = med['numpy_s'] / med['c_s']
    whole['ratio_numpy_to_typed_with_figure'] = med['numpy_figure_s'] / med['typed_figure_s']
    # the best any process importing numpy and the project could do: no work at all
    whole['ratio_numpy_to_import_floor'] = med['numpy_s'] / whole['python_import_simulate_s']
    whole['targets'] = {'ratio_numpy_to_typed': 13.0, 'ratio_numpy_to_typed_with_figure': 3.0,
                        'figure_alone_s': 1.5}
    whole['sim_seconds'] = sim_s
    whole['bytecode_caches'] = True
    return {'batched': batched, 'simulate_paper_whole_process': whole}


# -- 6c. the general preset (the regressor basis since 2026-12-25): the node's step, the engines

def _closed_loop_inputs(sc):
    """(q, dq, x_ref, dx_ref, ddx_ref) per sample of a closed loop of ``sc``, measured as the
    controller saw them (the C engine records them; numpy without a compiler)."""
    from ibnlf_ros.offline.simulate import choose_engine, simulate
    log = simulate(sc, engine=choose_engine(sc)[0])
    xd, dxd, ddxd = sc.make_reference().sample(log['t'])
    return log['q'], log['dq'], np.asarray(xd), np.asarray(dxd), np.asarray(ddxd)


def _baseline_controller(rev: str, tmp: Path):
    """``IblfController`` of git revision ``rev``: its ibnlf_ros (``git archive``) under
    ``tmp`` as the package ``ibnlf_ros_at_rev``, the absolute imports renamed, so that it
    runs in this process beside today's (the core imports only numpy and itself)."""
    import importlib
    import re
    arch = subprocess.run(['git', '-C', str(ROOT), 'archive', rev, 'ibnlf_ros'],
                          check=True, capture_output=True).stdout
    subprocess.run(['tar', '-x', '-C', str(tmp)], input=arch, check=True)
    pkg = tmp / 'ibnlf_ros_at_rev'
    (tmp / 'ibnlf_ros').rename(pkg)
    for f in pkg.rglob('*.py'):
        f.write_text(re.sub(r'\bibnlf_ros\b', 'ibnlf_ros_at_rev', f.read_text()))
    sys.path.insert(0, str(tmp))
    try:
        return importlib.import_module('ibnlf_ros_at_rev.core.controller').IblfController
    finally:
        sys.path.remove(str(tmp))


def bench_general_vs_baseline(quick: bool, rev: str) -> dict:
    """The node's step (as ``bench_general``: one robot, 1-D inputs, along each preset's own
    closed loop from the paper's start) of this tree beside git revision ``rev``'s, sample
    by sample, on ``general`` and ``tuned``; also the largest difference of the efforts and
    of |W_i| between the two (the change is to be exact to rounding)."""
    from ibnlf_ros.core.controller import IblfController
    from ibnlf_ros.scenario import load_scenario
    dur = 1.0 if quick else 4.0
    out = {'baseline_rev': subprocess.run(['git', '-C', str(ROOT), 'rev-parse', '--short',
                                           rev], check=True, capture_output=True,
                                          text=True).stdout.strip(), 'sim_seconds': dur}
    with tempfile.TemporaryDirectory(prefix='ibnlf-bench-rev-') as tmp:
        Old = _baseline_controller(rev, Path(tmp))
        for name in ('general', 'tuned'):
            sc = load_scenario(name, dur)
            q, dq, xd, dxd, ddxd = _closed_loop_inputs(sc)
            ctl = {'baseline': Old(sc.controller_params), 'this': IblfController(
                sc.controller_params)}
            times = {k: [] for k in ctl}
            diff = 0.0
            for k in range(q.shape[0]):          # interleaved: both see the same machine
                got = []
                for key, c in ctl.items():
                    t0 = time.perf_counter()
                    tau, d = c.step(q[k], dq[k], xd[k], dxd[k], ddxd[k], 0.001 if k else 0.0)
                    times[key].append(time.perf_counter() - t0)
                    got.append((tau, d.weight_norms))
                diff = max(diff, float(np.max(np.abs(got[0][0] - got[1][0]))),
                           float(np.max(np.abs(got[0][1] - got[1][1]))))
            b, t = stats(times['baseline']), stats(times['this'])
            out[name] = {'baseline': b, 'this': t,
                         'ratio_baseline_to_this_median': b['median_us'] / t['median_us'],
                         'ratio_baseline_to_this_p99': b['p99_us'] / t['p99_us'],
                         'max_abs_diff_tau_and_weight_norms': diff}
    return out


def bench_general(quick: bool) -> dict:
    """The node's step (``IblfController.step`` on one robot, 1-D inputs as the node passes
    them) with ``general`` beside ``tuned``'s, interleaved sample by sample along each
    preset's own closed loop from the paper's start (replayed: the controller goes through
    the states of that run, transient and tracking). Then the C engine beside the numpy path
    on ``general``: one robot (``simulate``) and a study-like batch."""
    from ibnlf_ros.core.controller import IblfController
    from ibnlf_ros.offline.engine.batch import simulate_batch_fast
    from ibnlf_ros.offline.montecarlo import sample_initial_states
    from ibnlf_ros.offline.simulate import simulate, simulate_batch
    from ibnlf_ros.scenario import load_scenario
    dur = 1.0 if quick else 4.0
    names = ('general', 'tuned')
    loops, times = {}, {}
    for name in names:
        sc = load_scenario(name, dur)
        loops[name] = (IblfController(sc.controller_params), _closed_loop_inputs(sc))
        times[name] = []
    steps = loops['general'][1][0].shape[0]
    for k in range(steps):                   # interleaved: both see the same machine state
        for name in names:
            c, (q, dq, xd, dxd, ddxd) = loops[name]
            t0 = time.perf_counter()
            c.step(q[k], dq[k], xd[k], dxd[k], ddxd[k], 0.001 if k else 0.0)
            times[name].append(time.perf_counter() - t0)
    g, t = stats(times['general']), stats(times['tuned'])
    p = load_scenario('general').controller_params
    step = {'general': g, 'tuned': t, 'ratio_general_to_tuned': g['median_us'] / t['median_us'],
            'general_features': p.nn.feature_count(), 'tuned_nodes':
            load_scenario('tuned').controller_params.nn.nodes, 'sim_seconds': dur,
            'target_general_median_us': 100.0}
    # the engines on general: one robot as simulate runs it, then a batch as a study chunk
    sim_s = 0.5 if quick else 2.0
    sc = load_scenario('general', sim_s)
    simulate(sc.with_duration(0.01), engine='c')           # build or load the library
    c_runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        simulate(sc, engine='c')
        c_runs.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    simulate(sc, engine='numpy')
    numpy_one = time.perf_counter() - t0
    n = 16
    bsc = load_scenario('general', 0.25 if quick else 1.0)
    q0, pay, _ = sample_initial_states(bsc, n, seed=0)
    args = (bsc, q0, np.zeros_like(q0), pay)
    cb = []
    for _ in range(3):
        t0 = time.perf_counter()
        simulate_batch_fast(*args, record=False)
        cb.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    simulate_batch(*args, record=False)
    numpy_batch = time.perf_counter() - t0
    one_steps = round(sim_s / 0.001) + 1
    batch_steps = n * (round(bsc.duration / 0.001) + 1)
    c1, cbm = float(np.median(c_runs)), float(np.median(cb))
    engines = {
        'one_robot': {'sim_seconds': sim_s, 'c_s': c_runs, 'numpy_s': numpy_one,
                      'c_robot_steps_per_second': one_steps / c1,
                      'numpy_robot_steps_per_second': one_steps / numpy_one,
                      'ratio_c_to_numpy': numpy_one / c1},
        'batch': {'robots': n, 'sim_seconds': bsc.duration, 'c_s': cb, 'numpy_s': numpy_batch,
                  'c_robot_steps_per_second': batch_steps / cbm,
                  'numpy_robot_steps_per_second': batch_steps / numpy_batch,
                  'ratio_c_to_numpy': numpy_batch / cbm},
        'target_ratio_c_to_numpy': 10.0}
    return {'node_step': step, 'engines': engines}


# -- 7. the recorder's write path, beside the raw mcap writer ---------------------------------

def bench_recorder_write(quick: bool) -> dict:
    """The recorder's writer thread (loss tracking + BagWriter, a chunk closed every
    FLUSH_INTERVAL of wall time) beside the raw mcap writer writing the same file (chunked,
    indexed, uncompressed, flushed as often), and beside the unchunked raw writer the
    recorder used before. Interleaved rounds; the ratio is of the medians."""
    from mcap.writer import CompressionType, Writer

    from ibnlf_ros.bag.losses import LossTracker
    from ibnlf_ros.bag.msgdefs import msgdef
    from ibnlf_ros.bag.writer import CHUNK_SIZE, FLUSH_INTERVAL, INDEXES, BagWriter, TopicInfo
    n = 100_000 if quick else 300_000
    rounds = 3 if quick else 5
    payload = bytes(range(64))
    tmp = Path(tempfile.mkdtemp(prefix='ibnlf-bench-rec-'))
    text = msgdef('geometry_msgs/msg/Vector3Stamped')

    def raw(k, chunked):
        with open(tmp / f'raw{k}{chunked}.mcap', 'wb') as f:
            t0 = time.perf_counter()
            w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.NONE,
                       index_types=INDEXES, use_chunking=chunked)
            w.start(profile='ros2')
            sid = w.register_schema('geometry_msgs/msg/Vector3Stamped', 'ros2msg',
                                    text.encode())
            cid = w.register_channel('/x', 'cdr', sid)
            last = time.monotonic()
            for i in range(n):
                w.add_message(cid, i, payload, i, i + 1)
                if i % 64 == 0:
                    now = time.monotonic()
                    if now - last >= FLUSH_INTERVAL:
                        w.flush()
                        last = now
            w.finish()
            return time.perf_counter() - t0

    def ours(k):
        t0 = time.perf_counter()
        bag = BagWriter(tmp / f'ours{k}').open()
        bag.add_topic(TopicInfo('/x', 'geometry_msgs/msg/Vector3Stamped', text))
        tracker = LossTracker(1)
        last = time.monotonic()
        for i in range(n):                     # as the writer thread: feed, write, flush
            tracker.feed(i + 1)
            bag.write('/x', payload, i, i, i + 1)
            if i % 64 == 0:
                now = time.monotonic()
                if now - last >= bag.flush_interval:
                    bag.flush()
                    last = now
        bag.close()
        return time.perf_counter() - t0

    t_raw, t_flat, t_ours = [], [], []
    for k in range(rounds):
        t_raw.append(raw(k, True))
        t_ours.append(ours(k))
        t_flat.append(raw(k, False))
    r, f, o = (float(np.median(x)) for x in (t_raw, t_flat, t_ours))
    return {'messages': n, 'rounds': rounds,
            'bag_writer_msgs_per_second': n / o,
            'raw_mcap_writer_msgs_per_second': n / r,
            'raw_unchunked_mcap_writer_msgs_per_second': n / f,
            'ratio_to_raw_writer': r / o, 'ratio_to_raw_unchunked_writer': f / o,
            'target_ratio': 0.8,
            'per_message_us': {'bag_writer': stats([t / n for t in t_ours]),
                               'raw_writer': stats([t / n for t in t_raw])}}


def bench_recorder_dds(quick: bool, domain: int) -> dict:
    """The whole recorder over DDS: the highest tried rate with nothing dropped."""
    from std_msgs.msg import Float64MultiArray
    rates = [1000, 5000] if quick else [1000, 2000, 5000, 10000]
    secs = 2.0
    result = {}
    best = 0
    for rate in rates:
        e = Env(domain)
        bag = e.tmp / 'bag'
        try:
            e.start([str(LIB / 'record'), '-o', str(bag), '/load'], 'record')
            ctx, node, ex = _node(domain)
            pub = node.create_publisher(Float64MultiArray, '/load', 1000)
            end = time.monotonic() + 30
            while pub.get_subscription_count() < 1 and time.monotonic() < end:
                ex.spin_once(timeout_sec=0.05)
            time.sleep(0.5)
            msg = Float64MultiArray(data=[0.0] * 8)
            n = int(rate * secs)
            t0 = time.perf_counter()
            for i in range(n):
                pub.publish(msg)
                target = t0 + (i + 1) / rate
                while time.perf_counter() < target:
                    pass
            sent_rate = n / (time.perf_counter() - t0)
            time.sleep(1.0)
            ex.shutdown()
            node.destroy_node()
            import rclpy
            rclpy.try_shutdown(context=ctx)
        finally:
            e.stop_all()
        import yaml
        meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
        got = sum(t['message_count'] for t in meta['topics_with_message_count']
                  if t['topic_metadata']['name'] == '/load')
        result[str(rate)] = {'sent': n, 'recorded': got, 'achieved_rate': sent_rate}
        if got == n:
            best = max(best, rate)
    return {'tried': result, 'highest_rate_with_zero_drops': best}


def _load_bag(path: Path, rate: float, n: int) -> None:
    """A bag of ``n`` Float64MultiArray on /load, ``rate`` a second apart in log time."""
    from ibnlf_ros.bag.msgdefs import msgdef
    from ibnlf_ros.bag.writer import BagWriter, TopicInfo, qos_yaml
    typ = 'std_msgs/msg/Float64MultiArray'
    bag = BagWriter(path).open()
    bag.add_topic(TopicInfo('/load', typ, msgdef(typ), qos_yaml([{}])))
    t0 = time.time_ns()
    for i in range(n):
        bag.write('/load', _cmd_cdr(i, (float(i), 1.0, 2.0)), t0 + int(i * 1e9 / rate))
    bag.close()


def bench_play(quick: bool, domain: int) -> dict:
    """``play`` into the recorder over DDS: the highest bag rate played with nothing lost,
    and the rate ``play`` reaches unpaced (``--rate 1000``), each message counted in the
    second bag. Beside it in the same run: the recorder's own figure (recorder_over_dds)."""
    import re

    import yaml
    rates = [1000, 5000] if quick else [1000, 2000, 5000, 10000]
    secs = 2.0
    result, best = {}, 0
    for rate, speed in [(r, 1.0) for r in rates] + [(rates[-1], 1000.0)]:
        e = Env(domain)
        n = int(rate * secs)
        src, out = e.tmp / 'src', e.tmp / 'out'
        _load_bag(src, rate, n)
        try:
            e.start([str(LIB / 'record'), '-o', str(out), '/load'], 'record')
            p = e.start([str(LIB / 'play'), str(src), '--wait-for-subscribers', '1',
                         '--rate', str(speed)], 'play')
            p.wait(120)
            time.sleep(1.0)
        finally:
            e.stop_all()
        log = (e.tmp / 'play.log').read_text()
        m = re.search(r'published (\d+) messages on \d+ topics in ([0-9.]+) s', log)
        wall = float(m.group(2)) if m else float('nan')
        meta = yaml.safe_load((out / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
        got = sum(t['message_count'] for t in meta['topics_with_message_count']
                  if t['topic_metadata']['name'] == '/load')
        key = str(rate) if speed == 1.0 else 'unpaced'
        result[key] = {'sent': n, 'recorded': got, 'achieved_rate': n / wall if wall else None}
        if speed == 1.0 and got == n:
            best = max(best, rate)
    return {'tried': result, 'highest_rate_with_zero_drops': best,
            'unpaced_msgs_per_second': result['unpaced']['achieved_rate']}


# -- 8. analysis of a long 1 kHz bag, beside a raw rosbags read --------------------------------

def _vec_cdr(sec, nsec, x, y, z):
    import struct
    frame = b'world\x00'
    head = struct.pack('<4siII', b'\x00\x01\x00\x00', sec, nsec, len(frame)) + frame
    pad = (-(len(head) - 4)) % 8
    return head + b'\x00' * pad + struct.pack('<3d', x, y, z)


def _cmd_cdr(stamp_ns, data):
    import struct
    label = f'stamp={stamp_ns}'.encode() + b'\x00'
    body = struct.pack('<II', 1, len(label)) + label
    body += b'\x00' * ((-len(body)) % 4) + struct.pack('<III', 3, 3, 0)
    body += struct.pack('<I', 3)
    body += b'\x00' * ((-len(body)) % 8)
    return b'\x00\x01\x00\x00' + body + struct.pack('<3d', *data)


LONG_T0 = 1_000_000_000_000       # first stamp [ns]: every command label has 13 digits


def _state_cdr():
    """~/controller_state with zeros, as rosbags serialises it, and where its values start."""
    from rosbags.typesys import Stores, get_typestore

    from ibnlf_ros.state_layout import STATE_LABELS, labels_of
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    m = T['sensor_msgs/msg/JointState'](
        header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=0, nanosec=0),
                                        frame_id='world'),
        name=list(STATE_LABELS), position=np.zeros(len(STATE_LABELS)), velocity=np.zeros(0),
        effort=np.zeros(0))
    data = bytes(ts.serialize_cdr(m, 'sensor_msgs/msg/JointState'))
    return data, labels_of(data)[3]


def make_long_bag(path: Path, seconds: float, chunk_s: float = 0.05,
                  form: str = 'vector3') -> int:
    """An MCAP like the recorder's of a 1 kHz run (task position, reference, weight norms,
    barrier margin, commands; a chunk every 50 ms with its message indexes; summary,
    statistics, chunk indexes), built with numpy a chunk at a time and mcap's record classes:
    a one-hour bag takes seconds, where writing 18 M messages one by one takes minutes.
    ``form``: the state as the four older Vector3Stamped topics the analysis reads
    ('vector3'), or as one ~/controller_state a sample ('message'). Returns the number of
    messages."""
    import struct
    import zlib

    from mcap.data_stream import RecordBuilder
    from mcap.records import (
        Channel,
        ChunkIndex,
        DataEnd,
        Footer,
        Header,
        Schema,
        Statistics,
        SummaryOffset,
    )
    from mcap.writer import MCAP0_MAGIC

    from ibnlf_ros.bag.msgdefs import msgdef
    ns = '/ibnlf_controller'
    vt, ct = 'geometry_msgs/msg/Vector3Stamped', 'std_msgs/msg/Float64MultiArray'
    jt = 'sensor_msgs/msg/JointState'
    if form == 'message':
        topics = [(f'{ns}/controller_state', jt), ('/effort_controller/commands', ct)]
    else:
        topics = [(f'{ns}/task_position', vt), (f'{ns}/task_reference', vt),
                  (f'{ns}/weight_norms', vt), (f'{ns}/barrier_margin', vt),
                  ('/effort_controller/commands', ct)]
    n = int(round(seconds * 1000))
    per = int(round(chunk_s * 1000))
    # one sample's message records: the template, where its fields sit, and where each of
    # the five value triples (x, x_ref, |W|, margin, tau) goes: [(offset in the data, k)]
    tmpl, fields = b'', []
    state, state_off = _state_cdr() if form == 'message' else (None, 0)
    vec = 0
    for cid, (_, typ) in enumerate(topics, 1):
        if typ == jt:
            data = state
            # labels task_position 0-2, task_reference 3-5, weight_norms 15-17,
            # barrier_margin 21-23 (state_layout.STATE_LABELS)
            put_at = [(state_off + 8 * c, k) for k, c in enumerate((0, 3, 15, 21))]
        elif typ == vt:
            data = _vec_cdr(0, 0, 0.0, 0.0, 0.0)
            put_at = [(len(data) - 24, vec)]
            vec += 1
        else:
            data = _cmd_cdr(LONG_T0, (0.0,) * 3)
            put_at = [(len(data) - 24, 4)]
        off = len(tmpl)
        tmpl += struct.pack('<BQHIQQ', 0x05, 22 + len(data), cid, 0, 0, 0) + data
        fields.append((cid, off, off + 31, len(data), typ, put_at))
    g = len(tmpl)
    tmpl = np.frombuffer(tmpl, np.uint8)
    rb = RecordBuilder()
    out = open(path, 'wb')
    out.write(MCAP0_MAGIC)
    Header(profile='ros2', library='ibnlf_ros benchmark generator').write(rb)
    st = jt if form == 'message' else vt
    schemas = [Schema(id=1, name=st, encoding='ros2msg', data=msgdef(st).encode()),
               Schema(id=2, name=ct, encoding='ros2msg', data=msgdef(ct).encode())]
    qos = {'offered_qos_profiles': '', 'topic_type_hash': ''}
    channels = [Channel(id=cid, topic=t, message_encoding='cdr',
                        schema_id=1 if typ != ct else 2, metadata=qos)
                for cid, (t, typ) in enumerate(topics, 1)]
    for r in (*schemas, *channels):
        r.write(rb)
    out.write(rb.end())
    chunk_indexes = []
    wall0 = 1_797_000_000_000_000_000
    block = per * 40                      # samples built at once (40 chunks)
    for k0 in range(0, n, block):
        k = np.arange(k0, min(k0 + block, n))
        s = k.size
        a = np.tile(tmpl, (s, 1))
        stamp = LONG_T0 + k * 1_000_000
        log = wall0 + k * 1_000_000 + 300_000
        ph = np.pi * k * 1e-3
        vals = [np.stack([0.2 + 0 * ph, -1.01 * np.cos(ph), 1.01 * np.sin(ph)], 1),
                np.stack([0.2 + 0 * ph, -np.cos(ph), np.sin(ph)], 1),
                np.stack([0.1 + 1e-6 * k, 0.2 + 0 * ph, 0.3 + 0 * ph], 1),
                1.0 - np.abs(np.stack([0.2 + 0 * ph, -1.01 * np.cos(ph), 1.01 * np.sin(ph)],
                                      1)) / [0.25, 1.3, 1.3],
                np.stack([np.sin(3 * ph), np.cos(2 * ph), 0.1 + 0 * ph], 1)]

        def put(col, v, dtype, a=a, s=s):
            v = np.ascontiguousarray(np.asarray(v).astype(dtype))
            w = v.dtype.itemsize * (v.shape[1] if v.ndim > 1 else 1)
            a[:, col:col + w] = v.view(np.uint8).reshape(s, w)

        for _, off, d, _, typ, put_at in fields:
            put(off + 11, k + 1, '<u4')                            # sequence
            put(off + 15, log, '<u8')                              # log time
            put(off + 23, log - 200_000, '<u8')                    # publish time
            if typ != ct:
                put(d + 4, stamp // 1_000_000_000, '<i4')
                put(d + 8, stamp % 1_000_000_000, '<u4')
            else:
                digits = (stamp[:, None] // 10 ** np.arange(12, -1, -1)) % 10 + 48
                put(d + 18, digits, np.uint8)
            for at, j in put_at:
                put(d + at, vals[j], '<f8')
        for c0 in range(0, s, per):
            sub = a[c0:c0 + per]
            lg = log[c0:c0 + per]
            m = sub.shape[0]
            records = sub.tobytes()
            crc = zlib.crc32(records)
            start = out.tell()
            out.write(struct.pack('<BQQQQIIQ', 0x06, 8 * 3 + 4 + 4 + 8 + len(records),
                                  int(lg[0]), int(lg[-1]), len(records), crc, 0,
                                  len(records)))
            out.write(records)
            chunk_len = out.tell() - start
            idx_start = out.tell()
            offsets = {}
            for cid, off, *_ in fields:
                pairs = np.empty((m, 2), dtype='<u8')
                pairs[:, 0] = lg
                pairs[:, 1] = np.arange(m) * g + off
                body = struct.pack('<HI', cid, 16 * m) + pairs.tobytes()
                offsets[cid] = out.tell()
                out.write(struct.pack('<BQ', 0x07, len(body)) + body)
            chunk_indexes.append(ChunkIndex(
                message_start_time=int(lg[0]), message_end_time=int(lg[-1]),
                chunk_start_offset=start, chunk_length=chunk_len,
                message_index_offsets=offsets, message_index_length=out.tell() - idx_start,
                compression='', compressed_size=len(records),
                uncompressed_size=len(records)))
    DataEnd(data_section_crc=0).write(rb)
    out.write(rb.end())
    summary_start = out.tell()
    groups = []
    sb = RecordBuilder()
    for opcode, recs in ((0x03, schemas), (0x04, channels),
                         (0x0B, [Statistics(
                             message_count=n * len(topics), schema_count=2,
                             channel_count=len(topics),
                             attachment_count=0, metadata_count=0,
                             chunk_count=len(chunk_indexes),
                             message_start_time=wall0 + 300_000,
                             message_end_time=wall0 + (n - 1) * 1_000_000 + 300_000,
                             channel_message_counts={c: n for c in range(1, len(topics) + 1)}
                             )]),
                         (0x08, chunk_indexes)):
        g0 = sb.count
        for r in recs:
            r.write(sb)
        groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + g0,
                                    group_length=sb.count - g0))
    offset_start = summary_start + sb.count
    for o in groups:
        o.write(sb)
    summary = sb.end()
    crc = zlib.crc32(summary)
    crc = zlib.crc32(struct.pack('<BQQQ', 0x02, 20, summary_start, offset_start), crc)
    out.write(summary)
    Footer(summary_start=summary_start, summary_offset_start=offset_start,
           summary_crc=crc).write(rb)
    out.write(rb.end())
    out.write(MCAP0_MAGIC)
    out.close()
    return n * len(topics)


def bench_analysis(quick: bool) -> dict:
    """The streaming analysis of a generated one-hour (quick: 10-minute) 1 kHz bag beside a
    raw rosbags read of the same bag (every message, no decoding), in the same run."""
    from rosbags.highlevel import AnyReader

    from ibnlf_ros.analysis.analyze import _read
    seconds = 600.0 if quick else 3600.0
    tmp = Path(tempfile.mkdtemp(prefix='ibnlf-bench-an-'))
    bag = tmp / 'long.mcap'
    progress(f'generating a {seconds:g} s 1 kHz bag')
    t0 = time.perf_counter()
    count = make_long_bag(bag, seconds)
    write = time.perf_counter() - t0
    progress('reading it with rosbags')
    t0 = time.perf_counter()
    with AnyReader([bag]) as r:
        n = sum(1 for _ in r.messages())
    raw = time.perf_counter() - t0
    progress('analysing it')
    t0 = time.perf_counter()
    run = _read(bag, 4.0)
    ours = time.perf_counter() - t0
    (m, _), = run.items('long', '')
    size = bag.stat().st_size
    # the same run with the state as one ~/controller_state a sample (2 messages a sample
    # instead of 5): the figure to compare is samples per second
    progress('the same run as ~/controller_state: generating, analysing')
    bag2 = tmp / 'long-message.mcap'
    count2 = make_long_bag(bag2, seconds, form='message')
    t0 = time.perf_counter()
    run2 = _read(bag2, 4.0)
    ours2 = time.perf_counter() - t0
    (m2, _), = run2.items('long', '')
    return {'bag_seconds': seconds, 'messages': count, 'messages_read_by_rosbags': n,
            'samples_analysed': m['samples'], 'bag_mb': size / 2 ** 20,
            'bag_generate_s': write, 'analysis_msgs_per_second': count / ours,
            'analysis_samples_per_second': m['samples'] / ours,
            'raw_rosbags_read_msgs_per_second': n / raw, 'ratio_to_raw_read': raw / ours,
            'target_ratio': 0.5, 'bag_path': str(bag),
            'message_form': {'messages': count2, 'samples_analysed': m2['samples'],
                             'bag_mb': bag2.stat().st_size / 2 ** 20,
                             'analysis_samples_per_second': m2['samples'] / ours2,
                             'ratio_to_vector3_form': ours / ours2,
                             'same_metrics': m2['rms_z'] == m['rms_z'] and
                             m2['max_abs_x_over_kc'] == m['max_abs_x_over_kc']}}


# -- memory -----------------------------------------------------------------------------------

def _child_peak_rss_mb(argv, env) -> float:
    """Peak RSS of a child program, from /proc/<pid>/status VmHWM polled until it exits
    (rusage would count the pages of this large parent the child was forked from)."""
    p = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    peak = 0.0
    while p.poll() is None:
        try:
            for line in Path(f'/proc/{p.pid}/status').read_text().splitlines():
                if line.startswith('VmHWM:'):
                    peak = max(peak, int(line.split()[1]) / 1024.0)
        except (OSError, ValueError):
            pass
        time.sleep(0.02)
    return peak


def bench_memory(quick: bool, domain: int, long_bag: Path | None) -> dict:
    e = Env(domain)
    bare = _child_peak_rss_mb([sys.executable, '-c', (
        'import rclpy, time; rclpy.init(); n = rclpy.create_node("bare"); '
        't = time.time()\nwhile time.time() - t < 1.0: rclpy.spin_once(n, timeout_sec=0.1)')],
        e.env)
    out = e.tmp / 'demo'
    subprocess.run([str(LIB / 'demo'), '--scenario', 'paper', '--duration', '2.0', '--out',
                    str(out)], env=e.env, capture_output=True, timeout=600)
    nodes = json.loads((out / 'logs' / 'rss.json').read_text())
    res = {'bare_rclpy_node_mb': bare, 'demo_nodes_peak_mb': nodes,
           'ratio_to_bare': {k: v / bare for k, v in nodes.items()}}
    short = e.tmp / 'short.mcap'
    make_long_bag(short, 30.0)
    res['analyze_30s_bag_mb'] = _child_peak_rss_mb(
        [str(LIB / 'analyze'), str(short), '--out', str(e.tmp / 'a1')], e.env)
    if long_bag is not None:
        res['analyze_long_bag_mb'] = _child_peak_rss_mb(
            [str(LIB / 'analyze'), str(long_bag), '--out', str(e.tmp / 'a2')], e.env)
        res['analyze_long_bag_seconds'] = 600.0 if quick else 3600.0
        res['analyze_long_bag_target_mb'] = 150.0
    return res


def bench_live(quick: bool, domain: int) -> dict:
    """The lockstep demo (recorder included) with ``--live`` and one client subscribed to
    every channel, against the same demo without, alternating in the same run; the
    real-time factor of each from the plant's summary (first state to the end)."""
    sys.path.insert(0, str(ROOT / 'test'))
    from live_client import FoxgloveClient
    dur = 3.0 if quick else 8.0
    reps = 1 if quick else 3
    rtf = {'without': [], 'with_live': []}
    received = []
    cpu: dict = {}
    for k in range(reps):
        for mode in ('without', 'with_live'):
            e = Env(domain)
            out = e.tmp / 'run'
            argv = [str(LIB / 'demo'), '--scenario', 'paper', '--duration', str(dur), '--out',
                    str(out)]
            if mode == 'with_live':
                argv += ['--live', '--live-port', '0', '--live-wait', '1']
            client = None
            try:
                p = e.start(argv, 'demo')
                if mode == 'with_live':
                    log = e.tmp / 'demo.log'
                    end = time.monotonic() + 120
                    while 'live view on ws://' not in log.read_text():
                        if time.monotonic() > end or p.poll() is not None:
                            raise RuntimeError('no live view:\n' + log.read_text()[-2000:])
                        time.sleep(0.1)
                    url = log.read_text().split('live view on ')[1].split(': ')[0]
                    client = FoxgloveClient(url)
                    client.wait(lambda c=client: len(c.channels) >= 15, 60, 'the channels')
                    client.subscribe(sorted(c['topic'] for c in client.channels.values()))
                cpu_s = _cpu_while(p, out / 'logs' / 'pids.json')
                for name, sec in cpu_s.items():
                    cpu.setdefault(mode, {}).setdefault(name, []).append(sec)
            finally:
                e.stop_all()
                if client is not None:
                    received.append(sum(len(v) for v in client.messages.values()))
                    client.close()
            plant = (out / 'logs' / 'plant.log').read_text()
            summary = json.loads(plant.split('plant summary: ')[-1].splitlines()[0])
            rtf[mode].append(summary['sim_time'] / summary['run_wall'])
            progress(f'  {mode} {k + 1}/{reps}: real-time factor {rtf[mode][-1]:.3f}')
    med = {m: float(np.median(v)) for m, v in rtf.items()}
    return {'sim_time_s': dur, 'runs_each': reps, 'real_time_factor': rtf,
            'median_without': med['without'], 'median_with_live': med['with_live'],
            'ratio': med['with_live'] / med['without'],
            'pair_ratios': [b / a for a, b in zip(rtf['without'], rtf['with_live'])],
            'messages_received_by_the_client': received,
            'cpu_s_per_sim_s': {m: {n: float(np.median(v)) / dur for n, v in per.items()}
                                for m, per in cpu.items()},
            'target_ratio': 0.9}


def _cpu_while(p, pids_file: Path) -> dict:
    """Wait for ``p``; the CPU seconds (user + system) each demo child had used when last
    seen alive (polled every 0.2 s from /proc)."""
    tick = os.sysconf('SC_CLK_TCK')
    last: dict = {}
    while p.poll() is None:
        try:
            pids = json.loads(pids_file.read_text())
        except (OSError, ValueError):
            pids = {}
        for name, pid in pids.items():
            try:
                f = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
                last[name] = (int(f[11]) + int(f[12])) / tick
            except (OSError, IndexError, ValueError):
                pass
        time.sleep(0.2)
    return last


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='benchmarks/run', description=__doc__.split('\n\n')[0])
    ap.add_argument('--quick', action='store_true', help='fewer samples, shorter runs')
    ap.add_argument('--only', nargs='*', default=None,
                    help='core offline fast general pingpong blackout intake floors lockstep '
                    'realtime node_step recorder play analysis memory live executors (core '
                    'offline fast general intake node_step start no ROS node; executors is not '
                    'in the default set)')
    ap.add_argument('--baseline', default=None, metavar='REV',
                    help='general: also time the node step of git revision REV beside this '
                    "tree's, interleaved (e.g. --baseline HEAD~1)")
    ap.add_argument('--blackout-phases', nargs='+', choices=BLACKOUT_PHASES,
                    default=BLACKOUT_PHASES, help='the disturbed phases of --only blackout '
                    '(default: all), each between the undisturbed none and none_again')
    ap.add_argument('--observe', metavar='PREFIX',
                    help='--only blackout: run benchmarks/observer.py beside each controller '
                    'and write PREFIX-<hot path>.json (arrival times of every state and '
                    'command, to set beside max_at_unix)')
    ap.add_argument('--hot-path', nargs='+', choices=('python', 'compiled'),
                    default=['python', 'compiled'],
                    help='the controller\'s 1 kHz path(s) for realtime, lockstep and blackout '
                    '(each in the same run; python keeps the old keys, compiled adds '
                    '<bench>_compiled); default both')
    ap.add_argument('--plant-hot-path', nargs='+', choices=('python', 'compiled'),
                    default=['python', 'compiled'],
                    help='the plant\'s 1 kHz loop(s) for realtime and lockstep, with each '
                    '--hot-path (python keeps the keys above, compiled adds _plant_compiled: '
                    'realtime_compiled_plant_compiled runs both in C); default both')
    ap.add_argument('--realtime-priority', type=int, default=0, metavar='N',
                    help='realtime: also run both loops compiled with realtime_priority N '
                    '(blackout: also the compiled controller, key blackout_compiled_fifoN) '
                    '(SCHED_FIFO; needs root, CAP_SYS_NICE or an rtprio limit), twice, '
                    'interleaved with two more runs at normal priority (keys _fifoN_runK, '
                    '_runK); default 0: not')
    ap.add_argument('--save', action='store_true',
                    help='also write benchmarks/baseline-<date>.json')
    a = ap.parse_args(argv)
    want = set(a.only or ['core', 'offline', 'fast', 'general', 'pingpong', 'blackout',
                          'intake', 'floors', 'lockstep', 'realtime', 'node_step', 'recorder',
                          'play', 'analysis', 'memory', 'live'])
    domain = 150 + os.getpid() % 50
    out = {'date': time.strftime('%Y-%m-%d'), 'host': platform.node(),
           'python': platform.python_version(), 'cpus': os.cpu_count(), 'quick': a.quick,
           'numpy': np.__version__}
    t_all = time.perf_counter()
    if 'core' in want:
        progress('core step')
        out['core_step'] = bench_core(a.quick)
    if 'offline' in want:
        progress('offline simulation and batched Monte Carlo')
        out['offline'] = bench_offline(a.quick)
    if 'fast' in want:
        progress('the compiled C engine beside the numpy path')
        out['fast_engine'] = bench_fast(a.quick)
    if 'general' in want:
        progress('general: the node step with its basis, and C beside numpy')
        out['general'] = bench_general(a.quick)
        if a.baseline:
            progress(f'general: the node step beside revision {a.baseline}\'s')
            out['general']['node_step_vs_baseline'] = bench_general_vs_baseline(a.quick,
                                                                              a.baseline)
    rate = None
    if 'pingpong' in want or 'lockstep' in want:
        progress('controller node latency and bare ping-pong')
        out['node_latency'] = bench_pingpong(a.quick, domain)
        rate = out['node_latency']['pingpong_rate_hz']
    paths = a.hot_path
    if 'blackout' in want:
        progress('blackout: worst command gap during parameter sets, references, services')
        for hp in paths:
            key = 'blackout' if hp == 'python' else f'blackout_{hp}'
            out[key] = bench_blackout(a.quick, domain + 7, hp, a.blackout_phases,
                                      a.observe and f'{a.observe}-{hp}.json')
            if a.realtime_priority and hp == 'compiled':
                # the C thread on SCHED_FIFO, as ros2_control runs its update loop, right
                # after the same path at normal priority (each run has its own baseline)
                fifo = f'{key}_fifo{a.realtime_priority}'
                out[fifo] = bench_blackout(a.quick, domain + 7, hp, a.blackout_phases,
                                           a.observe and f'{a.observe}-{hp}-fifo.json',
                                           a.realtime_priority)
        if 'reference' in a.blackout_phases and 'compiled' in paths:
            progress('blackout: the transport floor of the reference phase (a bare sink takes '
                     'the references)')
            out['blackout_compiled_transport_floor'] = bench_blackout(
                a.quick, domain + 7, 'compiled', ('reference',),
                a.observe and f'{a.observe}-floor.json', transport_floor=True)
        if 'reference' in a.blackout_phases:
            progress('blackout: the RSS floor of a 100,000-point reference (a bare sink)')
            out['reference_rss_floor'] = bench_reference_rss_floor(domain + 7)
    if 'intake' in want:
        progress('intake: raw reference decode beside rclpy deserialization')
        out['intake'] = bench_intake(a.quick)
    if 'floors' in want:
        progress('floors: realtime 1 kHz beside a C loop and bare rclpy')
        out['floors'] = bench_floors(a.quick, domain + 10)
    if 'lockstep' in want:
        progress('lockstep closed loop')
        for hp, pp in [(hp, pp) for hp in paths for pp in a.plant_hot_path]:
            sfx = ('' if hp == 'python' else f'_{hp}') + \
                ('' if pp == 'python' else f'_plant_{pp}')
            out[f'lockstep{sfx}'] = bench_lockstep(a.quick, domain + 1, rate, 1, hp, pp)
            out[f'lockstep_decimation_10{sfx}'] = bench_lockstep(a.quick, domain + 4, rate, 10,
                                                                hp, pp)
    if 'realtime' in want:
        progress('realtime mode at 1 kHz')
        for hp, pp in [(hp, pp) for hp in paths for pp in a.plant_hot_path]:
            sfx = ('' if hp == 'python' else f'_{hp}') + \
                ('' if pp == 'python' else f'_plant_{pp}')
            out[f'realtime{sfx}'] = bench_realtime(a.quick, domain + 2, 1, hp, pp)
            out[f'realtime_decimation_10{sfx}'] = bench_realtime(a.quick, domain + 6, 10, hp,
                                                                pp)
        if a.realtime_priority and 'compiled' in paths and 'compiled' in a.plant_hot_path:
            # both loops in C on SCHED_FIFO, beside the same pairing at normal priority
            # above: the same run, so the ratio is this machine's, not a quieter moment's
            fifo = f'_compiled_plant_compiled_fifo{a.realtime_priority}'
            for rep in (1, 2):
                out[f'realtime{fifo}_run{rep}'] = bench_realtime(
                    a.quick, domain + 2, 1, 'compiled', 'compiled', a.realtime_priority)
                out[f'realtime_compiled_plant_compiled_run{rep + 1}'] = bench_realtime(
                    a.quick, domain + 2, 1, 'compiled', 'compiled')
            # their floor, interleaved the same way: both ends in C, no interpreter
            dur = 3.0 if a.quick else 10.0
            for rep in (1, 2):
                out[f'realtime_floor_c_rcl_run{rep}'] = _rcl_floor(dur, domain + 3)
                out[f'realtime_floor_c_rcl_fifo{a.realtime_priority}_run{rep}'] = _rcl_floor(
                    dur, domain + 3, a.realtime_priority)
    if 'node_step' in want:
        progress('the node step: compiled (C) beside numpy')
        out['node_step'] = bench_node_step(a.quick)

    if 'executors' in want:
        progress('executors: EventsExecutor beside SingleThreadedExecutor on the bare echo')
        out['executors'] = bench_executors(a.quick, domain + 11)

    if 'recorder' in want:
        progress('recorder')
        out['recorder_write_path'] = bench_recorder_write(a.quick)
        out['recorder_over_dds'] = bench_recorder_dds(a.quick, domain + 3)
    if 'play' in want:
        progress('play: bag playback into the recorder')
        out['play_over_dds'] = bench_play(a.quick, domain + 8)
        rec = out.get('recorder_over_dds', {}).get('highest_rate_with_zero_drops')
        if rec:
            out['play_over_dds']['ratio_to_recorder'] = (
                out['play_over_dds']['highest_rate_with_zero_drops'] / rec)
    if 'analysis' in want:
        progress('analysis')
        out['analysis'] = bench_analysis(a.quick)
    if 'memory' in want:
        progress('memory')
        long_bag = Path(out['analysis']['bag_path']) if 'analysis' in out else None
        out['memory'] = bench_memory(a.quick, domain + 5, long_bag)
    if 'live' in want:
        progress('live view: lockstep demo with --live and a subscribed client, and without')
        out['live'] = bench_live(a.quick, domain + 9)
    out['total_s'] = time.perf_counter() - t_all
    text = json.dumps(out, indent=2)
    print(text)
    if a.save:
        path = ROOT / 'benchmarks' / f'baseline-{out["date"]}.json'
        path.write_text(text + '\n')
        progress(f'saved {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
