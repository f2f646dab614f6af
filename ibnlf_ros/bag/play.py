"""``play BAG``: publish a recorded bag back to ROS, as ``ros2 bag play`` does.

    play BAG [--rate R] [--clock [HZ]] [--topics T ...] [--exclude REGEX] [--start S]
             [--duration S] [--loop] [--delay S] [--wait-for-subscribers N]
             [--wait-for-all-acked S]

BAG is a rosbag2 directory or an .mcap file, written by ``record`` or by rosbag2 itself; a
truncated MCAP (a killed recording) is recovered first and played up to its last complete
chunk. Messages go out as the CDR bytes recorded, with no deserialise/serialise round trip.

- QoS: each topic gets the QoS it was recorded with (``offered_qos_profiles``), as rosbag2's
  player adapts it: when every recorded publisher agrees, their reliability and durability
  (latched topics are transient local again) and a finite lifespan; otherwise the default
  (reliable, volatile) and a message. The history is KEEP_LAST with a depth of at least
  ``DEPTH``, so a late subscriber of a latched topic gets its history and a reliable reader
  that stalls for a moment loses nothing.
- Timing: message k goes out ``(log_time_k - log_time_first) / rate`` seconds after the start
  of the playback (``--start`` skips into the bag, ``--duration`` stops early, both in bag
  seconds). ``--clock [HZ]`` publishes ``/clock`` (default 40 Hz) with the bag time being
  played, so nodes with ``use_sim_time`` follow; the bag's own ``/clock`` is not played then.
- A topic whose message type is not installed is skipped, and ``play`` says so. Nothing to
  play at all is an error (status 1); a bag that is missing or not a bag is status 2.
- Progress on the terminal (stderr); SIGINT or SIGTERM stop the playback cleanly (status 0).

``--wait-for-subscribers N`` (not in ``ros2 bag play``) waits before playing until every
publisher has N matched subscriptions: a recorder started beside ``play`` then gets every
message of volatile topics too, whatever the discovery takes.

``--wait-for-all-acked S`` (default 30; 0: no wait): after the last message, ``play`` waits
up to S seconds until every reliable subscriber has acknowledged every message before it
exits, as rosbag2's option of that name does. A sample lost on the way can only be sent
again while its publisher exists: exiting right after the last publish could lose the tail
for a subscriber that is a little behind (a recorder).
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .reader import BagInputError, IndexedMcap, find_mcap, open_run

__all__ = ['main', 'PlayTopic', 'open_playback', 'playback_qos', 'DEPTH', 'PLAYER_NODE']

DEPTH = 1000                       # history depth of every playback publisher (at least)
PLAYER_NODE = 'rosbag2_player'     # the node name of ``ros2 bag play``
_INFINITE_S = 9223372036           # rmw's "infinite" duration, in seconds
PROGRESS_TTY_S = 0.25              # progress line refresh on a terminal
PROGRESS_LOG_S = 5.0               # ... and into a log file


@dataclass
class PlayTopic:
    name: str
    type: str
    profiles: list = field(default_factory=list)    # the recorded QoS dicts
    count: int = 0
    skip_reason: str = ''


def _profiles(text) -> list[dict]:
    if not text:
        return []
    try:
        got = yaml.safe_load(text)
    except yaml.YAMLError:
        return []
    return [p for p in got if isinstance(p, dict)] if isinstance(got, list) else []


def playback_qos(topic: PlayTopic):
    """(QoSProfile, note) for a topic, from its recorded offers (rosbag2's adaptation)."""
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    offers = topic.profiles
    depth = max([DEPTH] + [int(p.get('depth', 0) or 0) for p in offers])
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    if not offers:
        return qos, 'no recorded QoS: reliable, volatile'
    pairs = {(int(p.get('reliability', 1)), int(p.get('durability', 2))) for p in offers}
    if len(pairs) != 1:
        return qos, (f'recorded publishers disagree on QoS {sorted(pairs)}: playing reliable, '
                     'volatile')
    rel, dur = pairs.pop()
    if rel in (1, 2):
        qos.reliability = ReliabilityPolicy(rel)
    if dur in (1, 2):
        qos.durability = DurabilityPolicy(dur)
    spans = {(int(p.get('lifespan', {}).get('sec', _INFINITE_S)),
              int(p.get('lifespan', {}).get('nsec', 0))) for p in offers}
    if len(spans) == 1:
        sec, nsec = spans.pop()
        if 0 <= sec < _INFINITE_S and (sec or nsec):
            qos.lifespan = Duration(seconds=sec, nanoseconds=nsec)
    return qos, ''


def _msg_class(typename: str):
    parts = typename.split('/')
    if len(parts) != 3:
        raise ImportError(f'{typename!r} is not a pkg/msg/Type name')
    pkg, kind, name = parts
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


class _Messages:
    """(channel id, log time [ns], CDR bytes) of a finished MCAP in log-time order:
    chunk by chunk through its index (``IndexedMcap``), else with the mcap reader."""

    def __init__(self, mcap: Path) -> None:
        self.mcap = mcap
        self.indexed = IndexedMcap.open(mcap)

    def __iter__(self):
        if self.indexed is not None:
            for cid, log, data in self.indexed.messages():
                yield cid, log, bytes(data)
            return
        from mcap.reader import make_reader
        with open(self.mcap, 'rb') as f:
            for _, ch, m in make_reader(f).iter_messages(log_time_order=True):
                yield ch.id, m.log_time, bytes(m.data)


@dataclass
class Playback:
    """What a bag holds for playback: topics by channel id, and its messages."""
    source: Path
    mcap: Path
    channels: dict                 # channel id -> PlayTopic
    start_ns: int
    end_ns: int
    run: object = None             # keeps a recovered temporary file alive
    recovered: dict | None = None

    def messages(self):
        return iter(_Messages(self.mcap))


def open_playback(path) -> Playback:
    """Open a bag for playback; BagInputError (clear message) when it is not one."""
    run = open_run(path)
    mcap = run.open_path if run.recovered else run.mcap
    if mcap is None or Path(mcap).is_dir():
        mcap, _ = find_mcap(run.open_path)
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    try:
        with open(mcap, 'rb') as f:
            summary = make_reader(f).get_summary()
    except (McapError, ValueError, OSError) as exc:
        raise BagInputError(f'{mcap}: cannot read its summary ({exc})') from None
    if summary is None:
        raise BagInputError(f'{mcap}: MCAP without a summary; expected a finished bag')
    meta_qos = {}
    info = run.metadata or {}
    for t in info.get('topics_with_message_count') or []:
        tm = t.get('topic_metadata', {}) if isinstance(t, dict) else {}
        meta_qos[tm.get('name')] = tm.get('offered_qos_profiles', '')
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    channels = {}
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id)
        typename = schema.name if schema is not None else ''
        text = ch.metadata.get('offered_qos_profiles') or meta_qos.get(ch.topic, '')
        channels[cid] = PlayTopic(ch.topic, typename, _profiles(text), int(counts.get(cid, 0)))
    st = summary.statistics
    start = int(st.message_start_time) if st else 0
    end = int(st.message_end_time) if st else 0
    return Playback(Path(path), Path(mcap), channels, start, end, run, run.recovered)


def _select(pb: Playback, topics: list[str], exclude: str | None, clock: bool) -> list[str]:
    """Mark the topics not played (with the reason); returns the messages for the user."""
    notes = []
    rx = re.compile(exclude) if exclude else None
    names = {t.name for t in pb.channels.values()}
    for want in topics:
        if want not in names:
            notes.append(f'play: {want}: not in the bag (it has {sorted(names)})')
    for t in pb.channels.values():
        if topics and t.name not in topics:
            t.skip_reason = 'not selected'
        elif rx is not None and rx.search(t.name):
            t.skip_reason = 'excluded'
        elif clock and t.name == '/clock':
            t.skip_reason = 'replaced by --clock'
            notes.append('play: /clock of the bag not played: --clock publishes it')
        else:
            try:
                _msg_class(t.type)
            except (ImportError, AttributeError) as exc:
                t.skip_reason = 'type not installed'
                notes.append(f'play: skipping {t.name}: its type {t.type} is not installed '
                             f'({type(exc).__name__}: {exc}); {t.count} messages not played')
    return notes


def _fmt_s(ns: int) -> str:
    return f'{ns * 1e-9:.3f}'


class _PlayLoop:
    """The playback in the main thread, the executor in a background one (parameter
    services); the interface ``hotpath.run_node`` drives (spin, running, join, destroy)."""

    def __init__(self, node) -> None:
        self.node = node
        self.running = True
        self._thread: threading.Thread | None = None

    def _executor(self) -> None:
        from rclpy.executors import ExternalShutdownException
        try:
            while self.running and self.node.context.ok():
                self.node.executor_.spin_once(timeout_sec=0.05)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:                     # noqa: BLE001 - shutting down
            pass

    def spin(self) -> None:
        self._thread = threading.Thread(target=self._executor, name='executor', daemon=True)
        self._thread.start()
        try:
            self.node.play(lambda: self.running)
        finally:
            self.running = False

    def join(self) -> None:
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def destroy(self) -> None:
        self.running = False
        self.join()


def make_player(pb: Playback, a, executor):
    """The player node (rclpy imported here, after the bag was checked)."""
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock

    from ..nodes.hotpath import stop_requested

    class Player(Node):
        def __init__(self) -> None:
            super().__init__(PLAYER_NODE)
            self.executor_ = executor
            self.loop = _PlayLoop(self)
            self.exit_code = 0
            self.pubs = {}
            by_name = {}
            for cid, t in pb.channels.items():
                if t.skip_reason:
                    continue
                if t.name not in by_name:
                    qos, note = playback_qos(t)
                    if note:
                        print(f'play: {t.name}: {note}', file=sys.stderr, flush=True)
                    by_name[t.name] = self.create_publisher(_msg_class(t.type), t.name, qos)
                self.pubs[cid] = by_name[t.name]
            self.clock_pub = None
            if a.clock is not None:
                from rclpy.qos import QoSProfile
                self.clock_pub = self.create_publisher(Clock, '/clock', QoSProfile(depth=10))

        def _wait(self, running) -> bool:
            pubs = list({id(p): p for p in self.pubs.values()}.values())
            if self.clock_pub is not None:
                pubs.append(self.clock_pub)
            last = time.monotonic()
            while running() and not stop_requested():
                short = [p.topic_name for p in pubs
                         if p.get_subscription_count() < a.wait_for_subscribers]
                if not short:
                    return True
                if time.monotonic() - last >= 5.0:
                    last = time.monotonic()
                    print(f'play: waiting for {a.wait_for_subscribers} subscribers on '
                          f'{len(short)} topics, e.g. {short[:3]}', file=sys.stderr, flush=True)
                time.sleep(0.02)
            return False

        def play(self, running) -> None:
            if a.wait_for_subscribers > 0 and not self._wait(running):
                return
            end_wall = time.monotonic() + a.delay
            while time.monotonic() < end_wall and running() and not stop_requested():
                time.sleep(0.01)
            first = True
            while running() and not stop_requested() and (first or a.loop):
                first = False
                self._play_once(running)
            if running() and not stop_requested() and a.wait_for_all_acked > 0:
                self._wait_acked(running)

        def _wait_acked(self, running) -> None:
            """Until every reliable reader acknowledged every sample (best-effort
            publishers answer at once), at most ``--wait-for-all-acked`` seconds."""
            from rclpy.duration import Duration
            pubs = list({id(p): p for p in self.pubs.values()}.values())
            if self.clock_pub is not None:
                pubs.append(self.clock_pub)
            end = time.monotonic() + a.wait_for_all_acked
            step = Duration(nanoseconds=100_000_000)
            for pub in pubs:
                while not pub.wait_for_all_acked(step):
                    if not running() or stop_requested():
                        return
                    if time.monotonic() > end:
                        print(f'play: not every subscriber acknowledged every message within '
                              f'{a.wait_for_all_acked:g} s (e.g. on {pub.topic_name})',
                              file=sys.stderr, flush=True)
                        return

        def _play_once(self, running) -> None:
            start = pb.start_ns + int(round(a.start * 1e9))
            stop = start + int(round(a.duration * 1e9)) if a.duration is not None else None
            span = (min(stop, pb.end_ns) if stop is not None else pb.end_ns) - start
            tty = sys.stderr.isatty()
            every = PROGRESS_TTY_S if tty else PROGRESS_LOG_S
            t0 = time.perf_counter()
            next_progress = t0 + every
            clock_dt = 1.0 / a.clock if a.clock else None
            next_clock = t0
            self._clock_floor = start           # each pass (--loop) starts the clock anew
            sent = 0
            bag_now = start
            pubs = self.pubs
            for cid, log, data in pb.messages():
                if log < start:
                    continue
                if stop is not None and log > stop:
                    break
                pub = pubs.get(cid)
                if pub is None:
                    continue
                due = t0 + (log - start) * 1e-9 / a.rate
                while True:
                    now = time.perf_counter()
                    if not running() or stop_requested():
                        self._done(sent, t0, interrupted=True)
                        return
                    if clock_dt is not None and now >= next_clock:
                        # the bag time being played: never past the message not played yet
                        # (a loaded machine runs late), so /clock never steps back
                        self._publish_clock(min(start + int((now - t0) * a.rate * 1e9), log))
                        next_clock += clock_dt
                    if now >= next_progress:
                        self._progress(bag_now - start, span, sent, tty)
                        next_progress = now + every
                    wait = due - now
                    if wait <= 0:
                        break
                    if clock_dt is not None:
                        wait = min(wait, max(next_clock - now, 0.0))
                    if wait > 0.002:
                        time.sleep(min(wait - 0.001, 0.05))
                pub.publish(data)
                sent += 1
                bag_now = log
            if clock_dt is not None:
                self._publish_clock(bag_now)
            self._progress(bag_now - start, span, sent, tty)
            self._done(sent, t0)

        def _publish_clock(self, t_ns: int) -> None:
            t_ns = max(int(t_ns), self._clock_floor)      # monotonic within one pass
            self._clock_floor = t_ns
            m = Clock()
            m.clock.sec, m.clock.nanosec = divmod(int(t_ns), 1_000_000_000)
            self.clock_pub.publish(m)

        def _progress(self, done_ns: int, span_ns: int, sent: int, tty: bool) -> None:
            pct = 100.0 * done_ns / span_ns if span_ns > 0 else 100.0
            text = (f'play: bag time {_fmt_s(done_ns)} / {_fmt_s(span_ns)} s ({pct:5.1f} %), '
                    f'{sent} messages')
            print(('\r' + text) if tty else text, end='' if tty else '\n', file=sys.stderr,
                  flush=True)

        def _done(self, sent: int, t0: float, interrupted: bool = False) -> None:
            wall = time.perf_counter() - t0
            end = ' (interrupted)' if interrupted else ''
            lead = '\n' if sys.stderr.isatty() else ''
            print(f'{lead}play: published {sent} messages on {len(set(self.pubs.values()))} '
                  f'topics in {wall:.3f} s{end}', file=sys.stderr, flush=True)

    return Player()


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected a number, got {text!r}') from None
    if not v > 0 or v != v or v == float('inf'):
        raise argparse.ArgumentTypeError(f'expected a finite number > 0, got {text}')
    return v


def _non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected a number, got {text!r}') from None
    if not v >= 0 or v == float('inf'):
        raise argparse.ArgumentTypeError(f'expected a finite number >= 0, got {text}')
    return v


def parse_args(argv):
    ap = argparse.ArgumentParser(prog='play', description=__doc__.split('\n\n')[0])
    ap.add_argument('bag', help='rosbag2 directory or .mcap file')
    ap.add_argument('-r', '--rate', type=_positive, default=1.0,
                    help='playback speed factor (default 1)')
    ap.add_argument('--clock', type=_positive, nargs='?', const=40.0, default=None,
                    metavar='HZ', help='publish /clock at HZ (default 40) with the bag time')
    ap.add_argument('--topics', nargs='+', default=[], metavar='T',
                    help='play only these topics')
    ap.add_argument('-x', '--exclude', default=None, metavar='REGEX',
                    help='do not play topics matching this regular expression')
    ap.add_argument('--start', type=_non_negative, default=0.0, metavar='S',
                    help='start this many bag seconds after the first message')
    ap.add_argument('--duration', type=_positive, default=None, metavar='S',
                    help='play this many bag seconds')
    ap.add_argument('-l', '--loop', action='store_true', help='play again and again')
    ap.add_argument('-d', '--delay', type=_non_negative, default=0.0, metavar='S',
                    help='wait this long [s] before playing')
    ap.add_argument('--wait-for-subscribers', type=int, default=0, metavar='N',
                    help='before playing, wait until each topic has N subscribers')
    ap.add_argument('--wait-for-all-acked', type=_non_negative, default=30.0, metavar='S',
                    help='after the last message, wait up to S seconds (default 30; 0: '
                    'not at all) until every reliable subscriber acknowledged every message')
    a = ap.parse_args(argv)
    if a.exclude is not None:
        try:
            re.compile(a.exclude)
        except re.error as exc:
            ap.error(f'--exclude: not a regular expression: {a.exclude!r} ({exc})')
    if a.wait_for_subscribers < 0:
        ap.error(f'--wait-for-subscribers: expected N >= 0, got {a.wait_for_subscribers}')
    return a


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ros_args = []
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        argv, ros_args = argv[:i], argv[i:]
    a = parse_args(argv)
    try:
        pb = open_playback(a.bag)
    except BagInputError as exc:
        print(f'play: {exc}', file=sys.stderr, flush=True)
        return 2
    for note in _select(pb, a.topics, a.exclude, a.clock is not None):
        print(note, file=sys.stderr, flush=True)
    if pb.recovered is not None:
        print(f'play: {a.bag} was truncated; playing the {pb.recovered["messages"]} messages '
              'recovered', file=sys.stderr, flush=True)
    playing = [t for t in pb.channels.values() if not t.skip_reason]
    if not playing:
        print(f'play: nothing to play in {a.bag}: no topic selected with an installed type',
              file=sys.stderr, flush=True)
        return 1
    print(f'play: {a.bag}: {len(playing)} topics, {sum(t.count for t in playing)} messages '
          f'over {_fmt_s(pb.end_ns - pb.start_ns)} s, at rate {a.rate:g}', file=sys.stderr,
          flush=True)
    from ..nodes.hotpath import run_node
    return run_node(lambda ex: make_player(pb, a, ex), ['play', *ros_args], prog='play')


if __name__ == '__main__':
    raise SystemExit(main())
