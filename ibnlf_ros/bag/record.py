"""``record -o DIR [TOPIC ...]``: record topics to a rosbag2 directory with one MCAP file.

Like ``ros2 bag record``: with no topic it records every topic, including ones that appear
later (``/parameter_events`` and ``/rosout`` too). Messages are written as received from raw
subscriptions, with no deserialise/serialise round trip. SIGINT or SIGTERM close the bag
cleanly. The MCAP is chunked and indexed like rosbag2's (``writer.py``); the writer thread
closes a chunk and hands it to the kernel at least every ``FLUSH_INTERVAL`` (50 ms) of wall
time, so a SIGKILL loses at most the last 100 ms, and ``analyze`` recovers the rest. An
existing or unwritable output path is refused at start; a full disk stops the recording
cleanly and keeps what was written (exit status 3).

Losses: each message comes with its publisher's sequence number; a gap is logged as
``lost N messages on TOPIC`` (at most once a second per topic, N since the last line), and
the totals go into metadata.yaml's ``custom_data`` (``ibnlf_ros.lost_messages``, JSON) and
into the MCAP. See ``losses.py`` for what the count can and cannot see.

Log times: the wall clock when the message was taken, kept non-decreasing (``LogClock``):
if the wall clock steps back, log times advance with the monotonic clock until it catches up.
"""

from __future__ import annotations

import argparse
import collections
import importlib
import json
import re
import sys
import threading
import time

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from ..nodes.hotpath import DirectLoop, install_signal_handlers, locked
from .losses import LossTracker
from .msgdefs import UnknownTypeError, msgdef
from .writer import BagError, BagWriter, DiskFullError, LogClock, TopicInfo, qos_yaml

__all__ = ['RecorderNode', 'main']


def _msg_class(typename: str):
    pkg, kind, name = typename.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def _qos_dict(q) -> dict:
    def dur(d):
        ns = d.nanoseconds
        return (ns // 1_000_000_000, ns % 1_000_000_000) if ns < 2 ** 62 else \
            (9223372036, 854775807)
    return {'history': int(q.history), 'depth': int(q.depth),
            'reliability': int(q.reliability), 'durability': int(q.durability),
            'deadline': dur(q.deadline), 'lifespan': dur(q.lifespan),
            'liveliness': int(q.liveliness),
            'liveliness_lease_duration': dur(q.liveliness_lease_duration)}


class _Stop(Exception):
    pass


class RecorderNode(Node):
    def __init__(self, bag: BagWriter, topics: list[str], executor, regex: str | None = None,
                 **kwargs) -> None:
        super().__init__('recorder', **kwargs)
        # every recorded topic is served by the direct loop (hotpath.py): the executor's
        # per-message overhead would cap the rate far below a 1 kHz run's dozen topics
        self.loop = DirectLoop(self, executor)
        self.bag = bag
        self.wanted = set(topics)
        self.regex = re.compile(regex) if regex else None
        self.subs = {}
        self.trackers: dict[str, LossTracker] = {}
        self.reported: dict[str, int] = {}
        self._blind: set[str] = set()
        self.clock = LogClock()
        self.failed: BagError | None = None
        # Messages are queued by the taking thread and written by a writer thread: a disk
        # that stalls for tens of ms must not stop the taking, or the publishers' KEEP_LAST
        # history overwrites what the recorder has not acknowledged yet.
        self._queue: collections.deque = collections.deque()
        self._bag_lock = threading.Lock()
        self._stopping = threading.Event()
        self._writer = threading.Thread(target=self._write_loop, name='bag-writer', daemon=True)
        self._writer.start()
        self.create_timer(0.1, self._discover)
        self.create_timer(1.0, self._count_publishers)
        self._discover()

    def _want(self, name: str) -> bool:
        if self.wanted:
            return name in self.wanted
        if self.regex is not None:
            return bool(self.regex.search(name))
        return True

    @locked
    def _discover(self) -> None:
        for name, types in self.get_topic_names_and_types():
            if name in self.subs or not self._want(name) or not types:
                continue
            typename = types[0]
            try:
                cls = _msg_class(typename)
                text = msgdef(typename)
            except (ImportError, AttributeError, UnknownTypeError, ValueError) as exc:
                self.get_logger().warning(f'not recording {name} ({typename}): {exc}',
                                          throttle_duration_sec=10.0)
                self.subs[name] = None
                continue
            pubs = self.get_publishers_info_by_topic(name)
            if not pubs:
                continue
            profiles = [_qos_dict(p.qos_profile) for p in pubs]
            latched = all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                          for p in pubs)
            reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in pubs)
            # KEEP_ALL on the reader too. A KEEP_LAST reader whose history fills (the burst
            # of retransmissions after the recorder was stopped arrives faster than this loop
            # takes) discards its oldest unread samples, already acknowledged: lost for good.
            # A KEEP_ALL reader rejects what it cannot hold and leaves it unacknowledged, so a
            # reliable writer sends it again. Measured under load: with KEEP_LAST 1000 the
            # test_ros_lossless.py SIGSTOP lost samples in 1 run of 3 (CI: 98 on one topic);
            # with KEEP_ALL 0 of 16 loaded runs lost anything.
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_ALL,
                reliability=ReliabilityPolicy.RELIABLE if reliable
                else ReliabilityPolicy.BEST_EFFORT,
                durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                else DurabilityPolicy.VOLATILE)
            type_hash = str(pubs[0].topic_type_hash) if pubs[0].topic_type_hash else ''
            try:
                with self._bag_lock:
                    self.bag.add_topic(TopicInfo(name, typename, text, qos_yaml(profiles),
                                                 type_hash))
                    self.trackers[name] = LossTracker(len(pubs), self._counter(name))
            except BagError as exc:
                self._fail(exc)
                return
            self.subs[name] = self.loop.subscribe(cls, name, self._writer_for(name), qos,
                                                  raw=True, with_info=True)
            self.get_logger().info(f'recording {name} ({typename})')

    def _counter(self, name: str):
        """The graph's publisher count of ``name``, for the tracker to ask when a message
        may be from a publisher that appeared since the last refresh (writer thread)."""
        return lambda: self.count_publishers(name)

    def _count_publishers(self) -> None:
        """Publisher counts for the loss heuristic of topics with several publishers."""
        for name, tracker in list(self.trackers.items()):
            try:
                tracker.publishers = max(self.count_publishers(name), 1)
            except Exception:                           # noqa: BLE001 - shutting down
                return

    def _writer_for(self, name: str):
        push = self._queue.append
        clock = self.clock

        def on_message(data: bytes, info: dict) -> None:
            # written by the writer thread
            push((name, data, clock(), info.get('source_timestamp', 0),
                  info.get('publication_sequence_number', 0)))
        return on_message

    def _report_losses(self) -> None:
        """Log new losses (``lost N messages on TOPIC``) and hand the totals to the bag."""
        for name, tracker in list(self.trackers.items()):
            if tracker.unsupported and name not in self._blind:
                self._blind.add(name)
                self.get_logger().warning(
                    f'no publication sequence numbers on {name} from this rmw: losses on it '
                    'cannot be detected')
            new = tracker.lost - self.reported.get(name, 0)
            if new > 0:
                self.reported[name] = tracker.lost
                self.bag.losses[name] = tracker.lost
                self.get_logger().warning(f'lost {new} messages on {name}')

    def _write_loop(self) -> None:
        """Write what was taken, in order; close a chunk at least every flush_interval;
        drain on stop."""
        q, bag, trackers = self._queue, self.bag, self.trackers
        last_flush = last_report = time.monotonic()
        try:
            while True:
                if not q:
                    if self._stopping.is_set():
                        break
                    time.sleep(0.001)
                with self._bag_lock:
                    for _ in range(len(q)):
                        name, data, t, src, seq = q.popleft()
                        trackers[name].feed(seq)
                        bag.write(name, data, t, src, seq)
                    now = time.monotonic()
                    if now - last_report >= 1.0:
                        self._report_losses()
                        last_report = now
                    if now - last_flush >= bag.flush_interval:
                        bag.flush()
                        last_flush = now
            with self._bag_lock:
                self._report_losses()
        except BagError as exc:
            self.failed = exc
            self.loop.running = False                   # stops the taking loop too
            self.loop._wake.trigger()

    def stop_writing(self) -> None:
        """Drain the queue into the bag and stop the writer thread."""
        self._stopping.set()
        self._writer.join(timeout=30.0)

    def _fail(self, exc: BagError) -> None:
        self.failed = exc
        raise _Stop()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ros_args = []
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        argv, ros_args = argv[:i], argv[i:]
    ap = argparse.ArgumentParser(prog='record', description=__doc__.split('\n\n')[0])
    ap.add_argument('-o', '--output', required=True, help='bag directory to create')
    ap.add_argument('-e', '--regex', default=None, help='record topics matching this regex')
    ap.add_argument('topics', nargs='*', help='topics to record (default: all)')
    a = ap.parse_args(argv)
    bag = BagWriter(a.output)
    try:
        bag.open()
    except BagError as exc:
        print(f'record: {exc}', file=sys.stderr, flush=True)
        return 2
    # SIGINT/SIGTERM only ask the loop to stop (hotpath): the bag is then closed in the
    # finally below; a second signal during the close does not kill the process
    install_signal_handlers()
    rclpy.init(args=['record', *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    ex = SingleThreadedExecutor()
    node = RecorderNode(bag, a.topics, ex, a.regex)
    ex.add_node(node)
    code = 0
    try:
        node.loop.spin()
    except _Stop:
        pass
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        try:
            node.loop.drain()           # what DDS still holds for us goes into the bag too
        except Exception:               # noqa: BLE001 - the context may be gone already
            pass
        node.stop_writing()
        if node.failed is not None:
            code = 3 if isinstance(node.failed, DiskFullError) else 1
            print(f'record: {node.failed}', file=sys.stderr, flush=True)
        bag.close()
        lost = sum(bag.losses.values())
        print(f'record: closed {bag.path} with {bag.count} messages on {len(bag.topics)} '
              f'topics; lost {lost} messages' + (f' {json.dumps(bag.losses, sort_keys=True)}'
                                                 if lost else ''), file=sys.stderr, flush=True)
        node.loop.shutdown()
    return code


if __name__ == '__main__':
    raise SystemExit(main())
