"""End to end: the paper scenario through separate processes (plant in lockstep, reference,
controller, recorder), recorded to MCAP, read back independently, analysed, and compared
with the offline simulation of the same scenario."""

import json
import subprocess

import numpy as np
import pytest
import yaml
from repo import REFERENCE_BAGS
from rosutil import LIB, Procs, new_domain, pid_alive, require_install

from ibnlf_ros.analysis.analyze import load_run
from ibnlf_ros.core.metrics import METRIC_KEYS
from ibnlf_ros.offline.simulate import metrics_of, simulate
from ibnlf_ros.scenario import load_scenario
from ibnlf_ros.state_layout import STATE_LABELS, STATE_TOPICS

pytestmark = [pytest.mark.ros, pytest.mark.slow]
# copies of ../shared/reference-bags (rosbag2 0.26.5 test resources, Apache-2.0)
REFERENCE_BAGS = REFERENCE_BAGS
NS = '/ibnlf_controller'


@pytest.fixture(scope='module')
def demo(tmp_path_factory):
    require_install()
    tmp = tmp_path_factory.mktemp('demo')
    env = Procs(tmp, new_domain()).env
    out = tmp / 'paper'
    r = subprocess.run([str(LIB / 'demo'), '--scenario', 'paper', '--out', str(out)], env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    return {'out': out, 'stdout': r.stdout, 'stderr': r.stderr}


@pytest.fixture(scope='module')
def offline():
    sc = load_scenario('paper')
    run = simulate(sc)
    return sc, run


def test_demo_ends_in_a_bag_and_a_report(demo):
    out = demo['out']
    assert (out / 'bag' / 'metadata.yaml').is_file()
    assert (out / 'bag' / 'bag_0.mcap').is_file()
    m = json.loads((out / 'metrics.json').read_text())
    assert all(k in m for k in METRIC_KEYS)
    assert (out / 'figure.png').read_bytes()[:4] == b'\x89PNG'
    assert 'demo: bag' in demo['stdout'] and 'real-time factor' in demo['stdout']
    assert 'sim time' in demo['stderr']          # progress in sim time


def test_no_process_is_left_behind(demo):
    pids = json.loads((demo['out'] / 'logs' / 'pids.json').read_text())
    assert set(pids) == {'record', 'reference', 'controller', 'plant'}
    assert not [n for n, pid in pids.items() if pid_alive(pid)]


def test_the_demo_runs_the_compiled_hot_path_where_it_can(demo):
    """hot_path auto (the default): the paper's controller runs its 1 kHz path in C when
    the library builds here (rcl headers, a compiler), else python, and says which."""
    from ibnlf_ros.nodes import rt
    try:
        rt.library()
        want = 'compiled'
    except (rt.HotPathUnavailable, OSError):
        want = 'python'
    log = (demo['out'] / 'logs' / 'controller.log').read_text()
    assert f'hot_path {want}' in log, log[-2000:]


def test_lockstep_run_reproduces_the_offline_simulation(demo, offline):
    sc, sim = offline
    run = load_run(demo['out'] / 'bag')
    assert run['t'].size == sim['t'].size == 10001
    assert np.allclose(run['t'], sim['t'], atol=1e-12)
    assert np.max(np.abs(run['x'] - sim['x'])) <= 1e-6
    assert np.max(np.abs(run['tau'] - sim['tau'])) <= 1e-6 * np.max(np.abs(sim['tau']))


def test_metrics_from_the_bag_equal_the_offline_metrics(demo, offline):
    sc, sim = offline
    bag = json.loads((demo['out'] / 'metrics.json').read_text())
    ref = metrics_of(sc, sim)
    for key in ('rms_z', 'max_abs_z', 'max_abs_x_over_kc', 'min_barrier_margin', 'peak_tau',
                'rms_tau', 'final_weight_norms'):
        assert np.allclose(bag[key], ref[key], rtol=0, atol=1e-6), key
    assert bag['violations'] == ref['violations'] == 0
    assert bag['window'] == pytest.approx(ref['window'])
    for a, b in zip(bag['settling_time'], ref['settling_time']):
        assert (a is None and b is None) or a == pytest.approx(b, abs=1e-9)


def test_two_independent_readers_agree_with_what_was_published(demo):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    bag = demo['out'] / 'bag'
    states = 10001                       # one state per ms from 0 to 10 s, one answer each
    # the state: one labelled message a sample; the eight older topics are off by default
    expected = {'/joint_states': states, f'{NS}/controller_state': states,
                **{f'{NS}/{t}': None for t in STATE_TOPICS}}
    with AnyReader([bag]) as r:
        counts = {c.topic: 0 for c in r.connections}
        for c, _, _raw in r.messages():
            counts[c.topic] += 1
        conn = next(c for c in r.connections if c.topic == '/joint_states')
        last = None
        js_stamps = []
        for c, _, raw in r.messages(connections=[conn]):
            last = r.deserialize(raw, c.msgtype)
            js_stamps.append(last.header.stamp.sec * 10 ** 9 + last.header.stamp.nanosec)
        assert list(last.name) == ['joint1', 'joint2', 'joint3'] and len(last.effort) == 3
        # ~/controller_state by rosbags: JointState, the documented labels, the values in
        # position, nothing else, stamped exactly with the state it answers (to the ns)
        conn = next(c for c in r.connections if c.topic == f'{NS}/controller_state')
        assert conn.msgtype == 'sensor_msgs/msg/JointState'
        st = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=[conn])]
        assert all(tuple(m.name) == STATE_LABELS and len(m.position) == 24 and
                   len(m.velocity) == 0 and len(m.effort) == 0 for m in st)
        assert {m.header.frame_id for m in st} == {'world'}
        st_stamps = [m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for m in st]
        assert st_stamps == js_stamps[:states] and len(set(st_stamps)) == states
        conn = next(c for c in r.connections if c.topic == '/effort_controller/commands')
        cmds = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=[conn])]
        # one answer per state (labelled with its stamp), then only zero efforts: the stop's
        # (SIGINT) as the very last command, and the stale-state fault's zero effort if the
        # plant's wait for its readers' acknowledgements outlasts the demo's 5 s state_timeout
        answers = [m for m in cmds if m.layout.dim[0].label.startswith('stamp=')]
        assert len(answers) == states
        assert [int(m.layout.dim[0].label[6:]) for m in answers] == st_stamps
        assert list(cmds[-1].data) == [0.0, 0.0, 0.0], 'the last command is the stop zero'
        assert all(list(m.data) == [0.0, 0.0, 0.0] for m in cmds[len(answers):])
    for topic, n in expected.items():
        assert counts.get(topic) == n, (topic, counts.get(topic))
    first = dict(zip(STATE_LABELS, st[0].position))
    assert first['tracking_error.x'] == pytest.approx(
        first['task_position.x'] - first['task_reference.x'], abs=1e-12)
    # declared parameters go out before discovery matches the recorder (volatile QoS), so the
    # channel is what must be there; changes during a run are counted in test_ros_recorder
    assert '/parameter_events' in counts and counts.get('/rosout', 0) >= 1
    # a 10 s trajectory goes out whole, as one latched message
    assert counts.get('/diagnostics', 0) >= 1 and counts.get(f'{NS}/reference', 0) == 1
    mc = {}
    with open(bag / 'bag_0.mcap', 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {'ros2msg'}
        assert {c.message_encoding for c in summary.channels.values()} == {'cdr'}
        for c in summary.channels.values():
            assert 'offered_qos_profiles' in c.metadata and 'topic_type_hash' in c.metadata
        js = next(s for s in summary.schemas.values() if s.name == 'sensor_msgs/msg/JointState')
        assert b'MSG: std_msgs/Header' in js.data            # full definition with deps
        state_schema = next(s for s in summary.schemas.values() if any(
            c.schema_id == s.id and c.topic == f'{NS}/controller_state'
            for c in summary.channels.values()))
        assert state_schema.name == 'sensor_msgs/msg/JointState'
        mc_stamps, xs = [], []
        for _, channel, _, decoded in reader.iter_decoded_messages():
            mc[channel.topic] = mc.get(channel.topic, 0) + 1
            if channel.topic == f'{NS}/controller_state':
                assert tuple(decoded.name) == STATE_LABELS
                stamp = decoded.header.stamp.sec * 10 ** 9 + decoded.header.stamp.nanosec
                mc_stamps.append(stamp)
                xs.append(dict(zip(decoded.name, decoded.position))['task_position.x'])
    assert mc == {t: n for t, n in counts.items() if n}
    assert mc_stamps == st_stamps                  # the mcap reader: the same exact stamps
    assert max(abs(x) for x in xs) < 0.25 and xs == [m.position[0] for m in st]
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['message_count'] == sum(counts.values())
    per_topic = {t['topic_metadata']['name']: t['message_count']
                 for t in meta['topics_with_message_count']}
    assert per_topic == counts


def test_metadata_has_the_keys_rosbag2_reads(demo):
    ours = yaml.safe_load((demo['out'] / 'bag' / 'metadata.yaml').read_text())
    theirs = yaml.safe_load((REFERENCE_BAGS / 'rosbag2-jazzy' / 'metadata.yaml').read_text())
    a, b = ours['rosbag2_bagfile_information'], theirs['rosbag2_bagfile_information']
    assert set(a) == set(b)
    assert set(a['topics_with_message_count'][0]['topic_metadata']) == \
        set(b['topics_with_message_count'][0]['topic_metadata'])
    assert set(a['files'][0]) == set(b['files'][0])
    assert a['storage_identifier'] == 'mcap' and a['version'] == b['version']
    qos = yaml.safe_load(a['topics_with_message_count'][0]['topic_metadata']
                         ['offered_qos_profiles'])
    assert isinstance(qos, list) and 'reliability' in qos[0] and 'durability' in qos[0]


def test_analyze_compares_an_iblf_bag_with_a_blf_bag_recorded_through_the_nodes(demo, tmp_path):
    """law:=blf through the real nodes (issue 12, docs/history.md): its bag reproduces the offline
    blf run, and `analyze` of the two bags gives one table with a column a law."""
    from ibnlf_ros.offline.simulate import simulate_batch
    d = yaml.safe_load(load_scenario('paper').path.read_text())
    d['/**']['ros__parameters'].update(scenario='paper-blf', duration=3.0)
    d['ibnlf_controller']['ros__parameters']['law'] = 'blf'
    path = tmp_path / 'paper-blf.yaml'
    path.write_text(yaml.safe_dump(d))
    procs = Procs(tmp_path, new_domain())
    env = procs.env
    out = tmp_path / 'blf'
    try:                     # a demo that hangs is stopped (SIGINT: it stops its nodes)
        procs.start('demo', 'demo', '--scenario', str(path), '--out', str(out))
        assert procs.wait('demo', 600) == 0, procs.log('demo')[-3000:]
    finally:
        procs.stop_all()
    run = load_run(out / 'bag')
    sim = simulate_batch(load_scenario(str(path)), law='blf')
    assert run['t'].size == sim['t'].size == 3001
    assert np.max(np.abs(run['x'] - sim['x'][:, 0])) <= 1e-6
    assert np.max(np.abs(run['tau'] - sim['tau'][:, 0])) <= 1e-6 * np.max(np.abs(sim['tau']))
    cmp_dir = tmp_path / 'cmp'
    r = subprocess.run([str(LIB / 'analyze'), str(demo['out'] / 'bag'), str(out / 'bag'),
                        '--out', str(cmp_dir)], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    law_row = [ln for ln in r.stdout.splitlines() if ln.startswith('law ')]
    assert law_row and law_row[0].split()[1:] == ['iblf', 'blf'], r.stdout
    doc = json.loads((cmp_dir / 'metrics.json').read_text())
    assert doc['comparison'] and [m['law'] for m in doc['runs']] == ['iblf', 'blf']
    assert (cmp_dir / 'figure.png').read_bytes()[:4] == b'\x89PNG'
