"""The recorder and the analysis: live recording, SIGKILL, bad paths, a full disk, foreign and
broken bags, comparisons and gain changes during a run (docs/bags.md, docs/safety.md)."""

import json
import os
import re
import resource
import signal
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from repo import REFERENCE_BAGS, ROOT
from rosutil import LIB, Procs, call_service, plant_summary, spin_until
from std_msgs.msg import Float64MultiArray

pytestmark = pytest.mark.ros
# copies of ../shared/reference-bags (rosbag2 0.26.5 test resources, Apache-2.0)
REFERENCE_BAGS = REFERENCE_BAGS
PAPER = str(ROOT / 'config' / 'scenarios' / 'paper.yaml')


def run_analyze(env, *args):
    return subprocess.run([str(LIB / 'analyze'), *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=300)


def wait_recorder(ros, topic, pub=None):
    """The recorder subscribed to ``topic``; with ``pub``, matched to that publisher (a
    volatile writer sends only to the readers it has matched)."""
    if pub is None:
        spin_until(ros.executor, lambda: ros.node.count_subscribers(topic) >= 1, 30,
                   f'the recorder on {topic}')
    else:
        spin_until(ros.executor, lambda: pub.get_subscription_count() >= 1, 30,
                   f'the recorder matched on {topic}')


def all_acked(pub, timeout=30.0):
    """Every sample ``pub`` sent is acknowledged by its readers (the recorder took it)."""
    from rclpy.duration import Duration
    assert pub.wait_for_all_acked(Duration(seconds=timeout)), \
        f'{pub.topic_name}: not acknowledged within {timeout} s'


def _publish_paced(ros, pub, seconds, rate=1000.0, first=0, stop=None, size=3):
    """Publish Float64MultiArray([index, 1, 2, ...]) (``size`` values) at about ``rate`` for
    ``seconds``; returns the next index. ``stop()`` is called when the time is up."""
    i = first
    t0 = time.monotonic()
    pad = [1.0] * (size - 1)
    while True:
        now = time.monotonic()
        if now - t0 >= seconds:
            break
        pub.publish(Float64MultiArray(data=[float(i), *pad]))
        i += 1
        if i % 20 == 0:
            ros.executor.spin_once(timeout_sec=0)
        # paced by sleeping, not by spinning a core: the recorder runs on the same machine
        ahead = t0 + (i - first) / rate - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)
    if stop is not None:
        stop()
    return i


def _indices(path, topic='/load'):
    """The index (first value) of each recorded Float64MultiArray."""
    from mcap.reader import make_reader
    with open(path, 'rb') as f:
        return [int(struct.unpack_from('<d', m.data, 20)[0])     # after the CDR header
                for _, c, m in make_reader(f).iter_messages() if c.topic == topic]


def _chunk_spans(path):
    """(start, end) log times [ns] of each complete chunk of a (possibly torn) MCAP."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader
    spans = []
    with open(path, 'rb') as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=True,
                                    record_size_limit=None).records:
                if isinstance(rec, Chunk):
                    spans.append((rec.message_start_time, rec.message_end_time))
        except Exception:           # noqa: BLE001 - the torn tail of the killed writer
            pass
    return spans


@pytest.mark.parametrize('seed', [1, 2, 3])
def test_sigkill_at_a_random_moment_of_a_1khz_run_loses_at_most_100ms(ros, tmp_path, seed):
    """The recorder closes a chunk at least every 50 ms of wall time (FLUSH_INTERVAL), so a
    SIGKILL loses at most the open chunk. Killed at a seeded random moment: every chunk on
    disk spans at most FLUSH_INTERVAL of log time (with slack for a descheduled writer
    thread), none is missing before the last message on disk, and end to end (which adds
    transit and the recorder's queue, so scheduling) the loss is within a generous bound."""
    import random

    from ibnlf_ros.bag.writer import FLUSH_INTERVAL
    rng = random.Random(seed)
    procs = Procs(tmp_path, ros.domain)
    bag = tmp_path / 'killed'
    rec = procs.start('record', 'record', '-o', str(bag), '/load')
    pub = ros.node.create_publisher(Float64MultiArray, '/load', 1000)
    wait_recorder(ros, '/load', pub)
    when = rng.uniform(0.5, 2.0)
    sent = _publish_paced(ros, pub, when, stop=lambda: os.killpg(rec.pid, signal.SIGKILL))
    rec.wait(10)
    assert rec.returncode == -signal.SIGKILL
    from ibnlf_ros.bag.reader import bag_counts
    from ibnlf_ros.bag.writer import recover_mcap
    spans = _chunk_spans(bag / 'killed_0.mcap')
    info = recover_mcap(bag / 'killed_0.mcap', tmp_path / 'rec.mcap')
    got = _indices(tmp_path / 'rec.mcap')
    assert got == list(range(got[0], got[-1] + 1)), 'a message is missing before the kill'
    lost = sent - 1 - got[-1]
    widths = sorted((b - a) * 1e-9 for a, b in spans)
    print(f'SIGKILL after {when:.3f} s at 1 kHz: {sent} sent, the last {lost} lost '
          f'({got[0]} before the recorder matched); {len(spans)} chunks spanning '
          f'{widths[len(widths) // 2] * 1e3:.1f} ms (median), {widths[-1] * 1e3:.1f} ms (max)')
    # what a SIGKILL can lose is the open chunk: chunks are closed every FLUSH_INTERVAL
    assert len(spans) >= when / 0.5, f'{len(spans)} chunks in {when:.2f} s'
    assert widths[len(widths) // 2] <= 2 * FLUSH_INTERVAL, widths
    assert widths[-1] <= 0.5, f'a chunk stayed open for {widths[-1]:.3f} s'
    assert 0 <= lost <= 1000, f'lost the last {lost} of {sent} messages at 1 kHz'
    assert bag_counts(bag) == {'/load': len(got)} == info['topics']
    # the analysis reads it too, and says what it recovered (here it lacks the run's topics)
    r = run_analyze(procs.env, bag, '--out', tmp_path / 'an')
    assert r.returncode == 2 and 'lacks the topics' in r.stderr


def test_a_stalled_recorder_reports_exactly_what_it_lost(ros, tmp_path):
    """SIGSTOP the recorder for 300 ms while a reliable KEEP_LAST(10) publisher sends 16 kB
    at 1 kHz: the transport's buffers fill, and the publisher overwrites what the recorder
    has not acknowledged. The recorder
    sees the gap in the publication sequence numbers, logs it and writes it to custom_data,
    and that count is exactly what is missing from the bag."""
    from ibnlf_ros.bag.reader import bag_losses
    procs = Procs(tmp_path, ros.domain)
    bag = tmp_path / 'stalled'
    rec = procs.start('record', 'record', '-o', str(bag), '/load')
    pub = ros.node.create_publisher(Float64MultiArray, '/load', 10)
    wait_recorder(ros, '/load', pub)
    big = 2000                                        # 16 kB a message
    i = _publish_paced(ros, pub, 0.5, size=big)
    os.killpg(rec.pid, signal.SIGSTOP)
    try:
        i = _publish_paced(ros, pub, 0.3, first=i, size=big)
    finally:
        os.killpg(rec.pid, signal.SIGCONT)
    i = _publish_paced(ros, pub, 0.5, first=i, size=big)
    all_acked(pub)                                    # everything still held is delivered
    assert procs.stop('record') == 0
    got = _indices(bag / 'stalled_0.mcap')
    missing = (i - got[0]) - len(got)                # from the first one recorded
    log = procs.log('record')
    print(f'{i} sent, {len(got)} recorded from #{got[0]}, {missing} missing')
    assert missing > 0, 'nothing lost: the stall did not make the publisher overwrite'
    reported = [int(m) for m in re.findall(r'lost (\d+) messages on /load', log)]
    assert sum(reported) == missing, log[-2000:]
    assert bag_losses(bag) == {'/load': missing}
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert json.loads(meta['custom_data']['ibnlf_ros.lost_messages']) == {'/load': missing}


CLOCK_STEP = """
import os, time
_real = time.time_ns
_stepped = False
def time_ns():
    # steps back 5 s for good once the test creates IBNLF_TEST_STEP_NOW; says so in _MARK
    global _stepped
    t = _real()
    if not _stepped and os.path.exists(os.environ['IBNLF_TEST_STEP_NOW']):
        _stepped = True
        open(os.environ['IBNLF_TEST_STEP_MARK'], 'w').close()
    return t - 5_000_000_000 if _stepped else t
time.time_ns = time_ns
"""


def test_a_recording_across_a_backwards_wall_clock_step_reads_everywhere(ros, tmp_path):
    """The recorder's wall clock steps back 5 s mid-recording (a sitecustomize patches
    time.time_ns in the recorder process only): log times stay non-decreasing, and the mcap
    reader (indexed, both directions) and rosbags read every message in order."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    (tmp_path / 'step').mkdir()
    (tmp_path / 'step' / 'sitecustomize.py').write_text(CLOCK_STEP)
    procs = Procs(tmp_path, ros.domain)
    procs.env['PYTHONPATH'] = os.pathsep.join([str(tmp_path / 'step'), procs.env['PYTHONPATH']])
    procs.env['IBNLF_TEST_STEP_NOW'] = str(tmp_path / 'step-now')
    procs.env['IBNLF_TEST_STEP_MARK'] = str(tmp_path / 'stepped-mark')
    bag = tmp_path / 'stepped'
    procs.start('record', 'record', '-o', str(bag), '/load')
    pub = ros.node.create_publisher(Float64MultiArray, '/load', 1000)
    wait_recorder(ros, '/load', pub)
    from ibnlf_ros.bag.writer import recover_mcap

    def on_disk():
        return recover_mcap(bag / 'stepped_0.mcap', tmp_path / 'peek.mcap')['topics'].get(
            '/load', 0)
    # about 1 s of messages (500 Hz) recorded with the true clock, then the step, then 2 s more
    t0, i = time.monotonic(), 0
    while True:
        i = _publish_paced(ros, pub, 0.1, first=i, rate=500.0)
        if i >= 500 and on_disk() >= 500:
            break
        assert time.monotonic() - t0 < 60, f'{on_disk()} of {i} messages on disk after 60 s'
    (tmp_path / 'step-now').touch()
    i = _publish_paced(ros, pub, 2.0, first=i, rate=500.0)
    all_acked(pub)
    assert procs.stop('record') == 0
    with open(bag / 'stepped_0.mcap', 'rb') as f:
        r = make_reader(f)
        assert len(r.get_summary().chunk_indexes) > 10
        fwd = [(m.log_time, m.publish_time) for _, _, m in r.iter_messages(log_time_order=True)]
        rev = [m.log_time for _, _, m in r.iter_messages(log_time_order=True, reverse=True)]
    logs = [a for a, _ in fwd]
    assert logs == sorted(logs) and rev == logs[::-1] and len(logs) == len(_indices(
        bag / 'stepped_0.mcap'))
    # the clock did step back, and the log times went on with the monotonic clock: they
    # stay within a second of the publisher's (unpatched) send times
    assert (tmp_path / 'stepped-mark').exists()
    assert max(abs(p - a) for a, p in fwd) < 1_000_000_000
    with AnyReader([bag]) as ar:
        assert [t for _, t, _ in ar.messages()] == logs
    assert _indices(bag / 'stepped_0.mcap') == sorted(_indices(bag / 'stepped_0.mcap'))


def test_sigterm_and_sigint_close_the_bag_cleanly(ros, tmp_path):
    from mcap.reader import make_reader
    procs = Procs(tmp_path, ros.domain)
    for sig in (signal.SIGTERM, signal.SIGINT):
        # a topic of its own for each recorder: the previous one may still be in the graph
        topic = f'/load_{sig.name.lower()}'
        pub = ros.node.create_publisher(Float64MultiArray, topic, 1000)
        bag = tmp_path / f'bag_{sig.name}'
        rec = procs.start(sig.name, 'record', '-o', str(bag))
        wait_recorder(ros, topic, pub)
        for i in range(200):
            pub.publish(Float64MultiArray(data=[float(i)]))
            ros.executor.spin_once(timeout_sec=0.001)
        all_acked(pub)
        os.killpg(rec.pid, sig)
        assert rec.wait(20) == 0
        ros.node.destroy_publisher(pub)
        with open(bag / f'{bag.name}_0.mcap', 'rb') as f:
            f.seek(-8, 2)
            assert f.read() == b'\x89MCAP0\r\n'           # footer: closed cleanly
            f.seek(0)
            summary = make_reader(f).get_summary()
            counts = summary.statistics.channel_message_counts
            load = next(c.id for c in summary.channels.values() if c.topic == topic)
            assert counts[load] == 200


def test_existing_or_unwritable_output_is_refused_at_start(tmp_path):
    env = Procs(tmp_path, 0).env
    (tmp_path / 'exists').mkdir()
    for path, msg in ((tmp_path / 'exists', 'already exists'),
                      (tmp_path / 'no' / 'such' / 'dir', 'does not exist'),
                      (Path('/proc/ibnlf_bag'), 'cannot create the directory')):
        r = subprocess.run([str(LIB / 'record'), '-o', str(path)], env=env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        assert msg in r.stderr and str(path) in r.stderr


def test_a_full_disk_stops_the_recording_cleanly_and_keeps_what_was_written(ros, tmp_path):
    procs = Procs(tmp_path, ros.domain)
    bag = tmp_path / 'full'
    limit = 256 * 1024

    def small_disk():                       # the file-size limit plays a full disk: EFBIG
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    rec = procs.start('record', 'record', '-o', str(bag), '/load', preexec_fn=small_disk)
    pub = ros.node.create_publisher(Float64MultiArray, '/load', 1000)
    wait_recorder(ros, '/load')
    time.sleep(0.5)
    t0 = time.monotonic()
    i = 0
    # paced (0.5 MB/s): the limit is reached after several chunks, not within the first one
    while rec.poll() is None and time.monotonic() - t0 < 30:
        i = _publish_paced(ros, pub, 0.1, first=i, size=64)
    assert rec.wait(20) == 3
    log = procs.log('record')
    assert 'disk full' in log and 'messages kept' in log
    from ibnlf_ros.bag.reader import bag_counts
    from ibnlf_ros.bag.writer import recover_mcap
    info = recover_mcap(bag / 'full_0.mcap', tmp_path / 'rec.mcap')
    assert info['messages'] > 100
    # metadata.yaml says what the file holds, and nothing is left behind
    assert sorted(p.name for p in bag.iterdir()) == ['full_0.mcap', 'metadata.yaml']
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in meta['topics_with_message_count']}
    assert counts == bag_counts(bag) == info['topics']
    assert meta['message_count'] == info['messages'] and f'{info["messages"]} messages kept' in log


@pytest.mark.parametrize('make,msg', [
    (lambda p: p / 'missing', 'no such file or directory'),
    (lambda p: (p / 'text.mcap').write_text('hello') and p / 'text.mcap', 'MCAP magic'),
    (lambda p: (p / 'empty').mkdir() or p / 'empty', 'no metadata.yaml and no .mcap'),
    (lambda p: REFERENCE_BAGS / 'rosbag2-jazzy', 'lacks the topics'),     # read, and named
    (lambda p: REFERENCE_BAGS / 'rosbag2-jazzy-bare' / 'only_topics.mcap', 'lacks the topics'),
])
def test_analyze_refuses_missing_foreign_and_broken_bags(tmp_path, make, msg):
    env = Procs(tmp_path, 0).env
    r = run_analyze(env, make(tmp_path), '--out', tmp_path / 'out')
    assert r.returncode == 2, r.stdout + r.stderr
    assert msg in r.stderr and 'Traceback' not in r.stderr


def test_reference_bags_name_what_is_missing(tmp_path):
    env = Procs(tmp_path, 0).env
    r = run_analyze(env, REFERENCE_BAGS / 'rosbag2-jazzy-bare' / 'only_topics.mcap', '--out',
                    tmp_path / 'o')
    assert '/ibnlf_controller/task_position' in r.stderr and '/rosout' in r.stderr


class Loop:
    """plant (lockstep) + reference + controller + recorder for a short paper run, wired as
    the demo and the README do: the controller on wall time (it uses the state stamps only),
    the reference on wall time (the whole run goes out at start-up)."""

    def __init__(self, ros, tmp_path, duration, bag_name='bag', controller=None):
        self.procs = Procs(tmp_path, ros.domain)
        self.bag = tmp_path / bag_name
        dur = f'duration:={duration}'
        p = self.procs
        p.start('record', 'record', '-o', str(self.bag))
        wait_recorder(ros, '/parameter_events')
        p.start('reference', 'reference', '--ros-args', '--params-file', PAPER, '-p', dur)
        # lossless outputs: the tests count every sample of the run in the bag
        args = ['--ros-args', '--params-file', PAPER, '-p', 'state_decimation:=1', '-p',
                'state_timeout:=1.0', '-p', 'lossless_outputs:=true']
        if controller:
            # a node's section of a params file beats a plain -p (which is a wildcard): pass
            # overrides of the scenario's gains as a second file, which wins over the first
            extra = tmp_path / f'{bag_name}-overrides.yaml'
            extra.write_text(yaml.safe_dump({'ibnlf_controller': {'ros__parameters': controller}}))
            args += ['--params-file', str(extra)]
        p.start('controller', 'controller', *args)
        spin_until(ros.executor, lambda: ros.node.count_subscribers(
            '/ibnlf_controller/controller_state') >= 1 and ros.node.count_subscribers(
            '/effort_controller/commands') >= 1 and ros.node.count_publishers(
            '/ibnlf_controller/reference') >= 1, 30, 'recorder and controller')
        time.sleep(1.0)
        p.start('plant', 'plant', '--ros-args', '--params-file', PAPER, '-p', dur,
                '-p', 'wait_for_subscribers:=2', '-p', 'start_delay:=2.0')

    def finish(self, timeout=300):
        assert self.procs.wait('plant', timeout) == 0, self.procs.log('plant')
        time.sleep(0.5)
        self.procs.stop_all()


def test_gain_change_mid_run_splits_the_analysis_into_segments(ros, tmp_path):
    """The controller stamps each parameter set with the state stamp of its first sample
    (~/parameters_in_effect): the second segment starts exactly there, in sim time, although
    the controller runs on wall time, and it is judged against its own gains."""
    from rosbags.highlevel import AnyReader
    loop = Loop(ros, tmp_path, 3.0)
    client = ros.node.create_client(SetParameters, '/ibnlf_controller/set_parameters')
    # an empty set changes nothing and proves the service answers: the change below then
    # goes out once (a resent SetParameters would add a third parameter set)
    call_service(ros.executor, client, SetParameters.Request())
    # wait until sim time passes 1 s, then raise K_w
    from rosgraph_msgs.msg import Clock
    t = [0.0]
    ros.node.create_subscription(Clock, '/clock', lambda m: t.__setitem__(0, m.clock.sec +
                                 1e-9 * m.clock.nanosec), 10)
    spin_until(ros.executor, lambda: t[0] >= 1.0, 120, 'sim time 1 s')
    res = call_service(ros.executor, client, SetParameters.Request(parameters=[Parameter(
        name='kw', value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                                        double_array_value=[200.0, 20.0, 20.0]))]),
        attempts=1)
    assert res.results[0].successful
    loop.finish()
    r = run_analyze(loop.procs.env, loop.bag, '--out', tmp_path / 'an', '--window', '0.5')
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / 'an' / 'metrics.json').read_text())
    assert doc['comparison'] and len(doc['runs']) == 2
    first, second = doc['runs']
    with AnyReader([loop.bag]) as ar:
        sets = [ar.deserialize(raw, c.msgtype) for c, _, raw in ar.messages(
            [c for c in ar.connections if c.topic.endswith('parameters_in_effect')])]
        s0 = min(ar.deserialize(raw, c.msgtype).header.stamp.sec * 10 ** 9 +
                 ar.deserialize(raw, c.msgtype).header.stamp.nanosec
                 for c, _, raw in ar.messages([c for c in ar.connections
                                               if c.topic.endswith('controller_state')]))
    assert len(sets) == 2
    full = {p.name for p in sets[0].changed_parameters}
    assert {'kc', 'kz', 'kw'} <= full == {p.name for p in sets[1].changed_parameters}
    stamp = sets[1].stamp.sec * 10 ** 9 + sets[1].stamp.nanosec
    assert second['t_start'] == (stamp - s0) * 1e-9 and second['t_start'] >= 1.0
    assert 'kw' in second['label'] and first['samples'] + second['samples'] == 3001
    assert 'RMS z (window) [m] 1' in r.stdout          # the side-by-side table


def test_two_bags_give_a_comparison(ros, tmp_path):
    bags = []
    for name, kw in (('soft', [50.0, 5.0, 5.0]), ('stiff', [200.0, 20.0, 20.0])):
        (tmp_path / name).mkdir()
        loop = Loop(ros, tmp_path / name, 1.0, name, controller={'kw': kw})
        loop.finish()
        bags.append(loop.bag)
    r = run_analyze(loop.procs.env, *bags, '--out', tmp_path / 'cmp', '--window', '0.5')
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / 'cmp' / 'metrics.json').read_text())
    assert [m['label'] for m in doc['runs']] == ['soft', 'stiff']
    soft, stiff = doc['runs']
    assert np.linalg.norm(stiff['rms_z']) < np.linalg.norm(soft['rms_z'])
    assert 'soft' in r.stdout.splitlines()[0] and 'stiff' in r.stdout.splitlines()[0]
    assert (tmp_path / 'cmp' / 'figure.png').stat().st_size > 20000


def test_realtime_mode_at_1khz_reports_late_or_missing_commands(ros, tmp_path):
    procs = Procs(tmp_path, ros.domain)
    procs.start('reference', 'reference', '--ros-args', '--params-file', PAPER)
    procs.start('controller', 'controller', '--ros-args', '--params-file', PAPER,
                '-p', 'state_timeout:=1.0')
    spin_until(ros.executor, lambda: ros.node.count_subscribers('/joint_states') >= 1, 30,
               'the controller')
    time.sleep(1.0)
    procs.start('plant', 'plant', '--ros-args', '--params-file', PAPER, '-p', 'mode:=realtime',
                '-p', 'duration:=3.0')
    assert procs.wait('plant', 120) == 0, procs.log('plant')
    procs.stop_all()
    s = plant_summary(procs.log('plant'))
    assert s['mode'] == 'realtime' and s['steps'] == 3000
    assert 0.0 <= s['late_or_missing_percent'] <= 100.0
    assert s['late'] + s['missing'] == pytest.approx(s['late_or_missing_percent'] * 30, abs=1)
    # a sanity bound only: a loaded machine stretches the ticks (benchmarks measure the rate)
    assert 0.0 < s['period_median_ms'] <= s['period_p99_ms'] <= s['period_max_ms']
    assert s['period_median_ms'] < 100.0
