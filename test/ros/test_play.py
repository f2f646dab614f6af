"""``play``: a bag published back through ROS (issue 14 in docs/history.md; docs/playback.md).

record -> play -> record gives the same messages, byte for byte, in the same order on every
topic, and the same analysis; a topic whose type is not installed is played without, and
``play`` says so; the QoS of each topic is the one it was recorded with."""

import json
import os
import subprocess
import time

import pytest
from repo import REFERENCE_BAGS
from rosutil import LIB, Procs, new_domain, require_install

REFERENCE_BAGS = REFERENCE_BAGS
# topics on which the live nodes of the second recording (the recorder, the player) publish
# too: there the played messages must come in order, and everything else must be theirs
SHARED = {'/rosout': 'name', '/parameter_events': 'node'}
LIVE = {'recorder', 'rosbag2_player', '/recorder', '/rosbag2_player'}


def messages(bag):
    """{topic: [CDR bytes in log-time order]} read with the mcap library."""
    from mcap.reader import make_reader

    from ibnlf_ros.bag.reader import find_mcap
    mcap, _ = find_mcap(bag)
    out = {}
    with open(mcap, 'rb') as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=True):
            out.setdefault(ch.topic, []).append(bytes(m.data))
    return out


def record_play(tmp_path, bag, *play_args, name='bag2'):
    """Record everything while ``play`` publishes ``bag``; the second bag and play's log."""
    require_install()
    procs = Procs(tmp_path, new_domain())
    out = tmp_path / name
    try:
        procs.start('record', 'record', '-o', str(out))
        p = procs.start('play', 'play', str(bag), '--wait-for-subscribers', '1', *play_args)
        # play exits once the recorder acknowledged everything (--wait-for-all-acked)
        assert p.wait(180) == 0, procs.log('play')
        assert procs.stop('record') == 0, procs.log('record')
    finally:
        procs.stop_all()
    return out, procs.log('play'), procs.env


def assert_same_messages(first, second):
    """Every topic of ``first`` holds the same bytes in ``second``, in the same order; on the
    topics live nodes share, the other messages are all from the live nodes."""
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {'/rosout': 'rcl_interfaces/msg/Log',
             '/parameter_events': 'rcl_interfaces/msg/ParameterEvent'}
    a, b = messages(first), messages(second)
    for topic, recorded in a.items():
        got = b.get(topic, [])
        if topic not in SHARED:
            assert got == recorded, (f'{topic}: {len(recorded)} messages recorded, '
                                     f'{len(got)} after playback, or different bytes/order')
            continue
        wanted = set(recorded)
        assert [m for m in got if m in wanted] == recorded, f'{topic}: played out of order'
        for m in got:
            if m not in wanted:
                who = getattr(store.deserialize_cdr(m, types[topic]), SHARED[topic])
                assert who in LIVE, f'{topic}: a message from {who!r} that the bag did not hold'
    extra = sorted(set(b) - set(a) - set(SHARED))
    assert not extra, f'topics that the first bag does not have: {extra}'


@pytest.mark.ros
@pytest.mark.slow
def test_record_play_record_gives_the_same_bytes_and_the_same_analysis(demo_bag, tmp_path):
    from ibnlf_ros.bag.reader import bag_losses
    second, log, env = record_play(tmp_path, demo_bag)
    assert_same_messages(demo_bag, second)
    assert 'play: published' in log and '(interrupted)' not in log
    docs = []
    for bag, out in ((demo_bag, tmp_path / 'an1'), (second, tmp_path / 'an2')):
        r = subprocess.run([str(LIB / 'analyze'), str(bag), '--out', str(out), '--window',
                            '0.5'], env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        doc = json.loads((out / 'metrics.json').read_text())
        # named after the path; lost_messages is what each recorder says of its own recording
        for key in ('label', 'source', 'scenario', 'lost_messages'):
            doc.pop(key, None)
        docs.append(doc)
    assert docs[0] == docs[1]
    assert bag_losses(second) == {}


@pytest.mark.ros
def test_a_topic_whose_type_is_not_installed_is_skipped_and_named(tmp_path):
    """The bare rosbag2 bag: /parameter_events (7 messages) and /rosout play; its
    /events/write_split (rosbag2_interfaces, not installed here) does not, with a message."""
    bag = REFERENCE_BAGS / 'rosbag2-jazzy-bare' / 'only_topics.mcap'
    second, log, _ = record_play(tmp_path, bag)
    assert ('play: skipping /events/write_split: its type '
            'rosbag2_interfaces/msg/WriteSplitEvent is not installed') in log
    assert len(messages(bag)['/parameter_events']) == 7
    assert_same_messages(bag, second)


def test_a_bag_with_nothing_installed_to_play_is_refused(tmp_path):
    """rosbag2's own bag holds only test_msgs types: nothing to play, status 1, each named."""
    require_install()
    env = Procs(tmp_path, new_domain()).env
    r = subprocess.run([str(LIB / 'play'), str(REFERENCE_BAGS / 'rosbag2-jazzy')], env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stderr
    assert 'skipping /test_topic1: its type test_msgs/msg/Strings is not installed' in r.stderr
    assert 'nothing to play' in r.stderr


@pytest.mark.parametrize('content,expected', [
    (None, 'no such file or directory'),
    ('not a bag', 'not MCAP: the file does not start with the MCAP magic'),
])
def test_missing_or_foreign_bag_is_status_2_with_the_reason(tmp_path, content, expected):
    require_install()
    env = Procs(tmp_path, new_domain()).env
    path = tmp_path / 'x.mcap'
    if content is not None:
        path.write_text(content)
    r = subprocess.run([str(LIB / 'play'), str(path)], env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and expected in r.stderr, r.stderr


def test_play_and_replay_are_installed_and_answer_help(tmp_path):
    require_install()
    env = Procs(tmp_path, new_domain()).env
    for exe, words in (('play', ('--rate', '--clock', '--exclude', '--loop')),
                       ('replay', ('--out', '--params', '--set'))):
        r = subprocess.run([str(LIB / exe), '--help'], env=env, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0 and 'usage' in r.stdout, (exe, r.stderr)
        assert all(w in r.stdout for w in words), r.stdout


def test_bad_arguments_are_refused_by_name(tmp_path):
    require_install()
    env = Procs(tmp_path, new_domain()).env
    for args, expected in ((['--rate', '0'], 'expected a finite number > 0, got 0'),
                           (['--exclude', '('], 'not a regular expression')):
        r = subprocess.run([str(LIB / 'play'), str(REFERENCE_BAGS / 'rosbag2-jazzy'), *args],
                           env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and expected in r.stderr, r.stderr


def test_each_topic_gets_its_recorded_qos():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from ibnlf_ros.bag.play import DEPTH, PlayTopic, open_playback, playback_qos
    pb = open_playback(REFERENCE_BAGS / 'rosbag2-jazzy-bare' / 'only_topics.mcap')
    by_name = {t.name: t for t in pb.channels.values()}
    rosout, _ = playback_qos(by_name['/rosout'])           # latched, lifespan 10 s
    assert rosout.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert rosout.reliability == ReliabilityPolicy.RELIABLE
    assert rosout.lifespan.nanoseconds == 10 * 10 ** 9
    events, note = playback_qos(by_name['/parameter_events'])
    assert events.durability == DurabilityPolicy.VOLATILE and note == ''
    assert events.depth >= DEPTH
    best = {'reliability': 2, 'durability': 2}
    qos, note = playback_qos(PlayTopic('/a', 'std_msgs/msg/Empty', [best, best]))
    assert qos.reliability == ReliabilityPolicy.BEST_EFFORT and note == ''
    qos, note = playback_qos(PlayTopic('/a', 'std_msgs/msg/Empty',
                                       [best, {'reliability': 1, 'durability': 1}]))
    assert qos.reliability == ReliabilityPolicy.RELIABLE
    assert qos.durability == DurabilityPolicy.VOLATILE and 'disagree' in note


@pytest.mark.ros
def test_clock_publishes_the_bag_time_being_played(ros, tmp_path):
    """--clock: /clock runs through the bag's log times at the playback rate, never back,
    and ends on the last message played."""
    from rcl_interfaces.msg import ParameterEvent
    from rosgraph_msgs.msg import Clock
    from rosutil import spin_until

    from ibnlf_ros.bag.play import open_playback
    bag = REFERENCE_BAGS / 'rosbag2-jazzy-bare' / 'only_topics.mcap'
    pb = open_playback(bag)                  # 7 messages over 6.5 ms
    got, events = [], []
    ros.node.create_subscription(Clock, '/clock', lambda m: got.append(
        m.clock.sec * 10 ** 9 + m.clock.nanosec), 1000)
    ros.node.create_subscription(ParameterEvent, '/parameter_events', events.append, 100)

    def played():
        return [e for e in events if e.node not in LIVE | {'/ibnlf_test', 'ibnlf_test'}]
    procs = Procs(tmp_path, ros.domain)
    try:
        # at 1 % speed the 6.5 ms take 0.65 s: about 130 ticks at 200 Hz
        p = procs.start('play', 'play', str(bag), '--clock', '200', '--rate', '0.01',
                        '--wait-for-subscribers', '1', '--topics', '/parameter_events')
        spin_until(ros.executor, lambda: p.poll() is not None, 60, 'the end of play')
        try:
            # the bag's 7 events; the live nodes' own (the player's, this test node's) apart
            spin_until(ros.executor, lambda: len(played()) == 7 and got and got[-1] == pb.end_ns,
                       30, 'the last messages')
        except AssertionError as exc:
            raise AssertionError(f'{len(played())} events, clock {got[:3]} .. {got[-3:]} '
                                 f'for {pb.start_ns} .. {pb.end_ns}; {procs.log("play")}') from exc
    finally:
        procs.stop_all()
    assert procs.procs['play'].returncode == 0, procs.log('play')
    # about 130 ticks at 200 Hz over the 0.65 s; a stalled player sends fewer, never none
    assert len(got) >= 10, len(got)
    assert got == sorted(got) and pb.start_ns <= got[0] and got[-1] == pb.end_ns


@pytest.mark.ros
@pytest.mark.parametrize('sig', ['SIGINT', 'SIGTERM'])
def test_a_signal_stops_the_playback_cleanly(tmp_path, sig):
    """Ctrl-C while a looping playback runs: status 0, and play says it was interrupted."""
    import signal

    from rosutil import pid_alive
    require_install()
    procs = Procs(tmp_path, new_domain())
    bag = REFERENCE_BAGS / 'rosbag2-jazzy-bare' / 'only_topics.mcap'
    p = procs.start('play', 'play', str(bag), '--loop', '--rate', '0.001')
    try:
        end = time.monotonic() + 60
        while 'play: bag time' not in procs.log('play'):          # playing (first progress)
            assert p.poll() is None and time.monotonic() < end, procs.log('play')
            time.sleep(0.05)
        os.killpg(p.pid, getattr(signal, sig))
        assert p.wait(15) == 0, procs.log('play')
    finally:
        procs.stop_all()
    assert '(interrupted)' in procs.log('play') and not pid_alive(p.pid)
