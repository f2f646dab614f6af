"""The live view (docs/live.md) with a real client: ``demo --live`` runs the paper scenario
through the real nodes, the controller publishing its state in both forms (the labelled
~/controller_state and, with --state-vector-topics, the eight older Vector3Stamped topics);
two WebSocket clients of our own (test/live_client.py, not the
Foxglove SDK) connect to it. What they see is checked against the bag the same run recorded
(read with the ``mcap`` reader and decoded with the ROS message classes), the parameters
are set through the app's protocol, and the server's socket is checked to be on loopback.

One run serves every test of the module: it starts once both clients have subscribed
(``--live-wait 2``) and lasts 12 s of sim time, far longer than the few requests made
during it. The fixture's teardown stops the demo (and so every node) by process group.
"""

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from live_client import FoxgloveClient
from mcap.reader import make_reader
from rcl_interfaces.msg import ParameterEvent
from rclpy.serialization import deserialize_message
from rosutil import LIB, new_domain, require_install, ros_env
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker

STATE = ('task_position', 'task_reference', 'tracking_error', 'velocity_error', 'task_force',
         'weight_norms', 'robust_gains', 'barrier_margin')
CTRL = '/ibnlf_controller'
MESSAGE = 'controller_state'
DURATION = 12.0
NEW_KZ = [6.5, 5.5, 5.0]


def _url(log: Path, proc, timeout: float = 120.0) -> str:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = re.search(r'live view on (ws://\S+):', log.read_text())
        if m:
            return m.group(1)
        assert proc.poll() is None, f'demo exited with {proc.returncode}:\n{log.read_text()}'
        time.sleep(0.1)
    raise AssertionError(f'no live view within {timeout:g} s:\n{log.read_text()}')


def _stamp(m) -> int:
    return m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec


_BAGS: dict = {}


def _bag(out: Path) -> dict:
    """{topic: [(log_time, bytes)]} of the run's bag, by the mcap reader (read once)."""
    if out in _BAGS:
        return _BAGS[out]
    (mcap,) = sorted((out / 'bag').glob('*.mcap'))
    topics: dict = {}
    with open(mcap, 'rb') as f:
        for _, channel, message in make_reader(f).iter_messages():
            topics.setdefault(channel.topic, []).append((message.log_time, message.data))
    _BAGS[out] = topics
    return topics


def _listening(port: int) -> list[str]:
    """The local addresses with a TCP socket listening on ``port`` (/proc/net/tcp{,6})."""
    found = []
    for name in ('tcp', 'tcp6'):
        path = Path('/proc/net') / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            addr, p = fields[1].split(':')
            state = fields[3]
            if int(p, 16) == port and state == '0A':          # 0A: LISTEN
                found.append(addr)
    return found


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    require_install()
    tmp = tmp_path_factory.mktemp('live')
    env = ros_env(tmp, new_domain())
    log = tmp / 'demo.log'
    with open(log, 'w') as f:
        proc = subprocess.Popen(
            [str(LIB / 'demo'), '--scenario', 'paper', '--duration', str(DURATION), '--out',
             str(tmp / 'run'), '--live', '--live-port', '0', '--live-wait', '2',
             '--state-vector-topics'],
            stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    clients = []
    state = {'tmp': tmp, 'proc': proc, 'log': log, 'clients': clients}
    try:
        url = _url(log, proc)
        state['url'] = url
        a = FoxgloveClient(url)
        clients.append(a)
        a.wait(lambda: len(a.channels) >= len(STATE) + 8, 30.0, 'every channel advertised')
        state['advertised'] = {c['topic']: dict(c) for c in a.channels.values()}
        state['listening'] = _listening(int(url.rsplit(':', 1)[1]))
        a.subscribe(sorted(state['advertised']))
        b = FoxgloveClient(url)                      # the second client starts the run
        clients.append(b)
        b.subscribe([f'{CTRL}/task_position'])
        b.wait(lambda: b.count(f'{CTRL}/task_position') >= 5, 120.0, 'samples for client B')
        b.close()                                    # gone mid-stream
        state['b_count'] = b.count(f'{CTRL}/task_position')
        state['a_at_b_close'] = a.count(f'{CTRL}/task_position')
        # parameters through the app's protocol, while the arm runs
        state['got'] = a.get_parameters([], 'get-1')
        state['bad'] = a.set_parameters({f'{CTRL}.kz': [-1.0, 5.0, 5.0]}, 'set-bad')
        state['bad_status'] = a.wait(lambda: [s for s in a.statuses if 'refused' in
                                              s['message']], 30.0, 'the refusal')
        state['got_after_bad'] = a.get_parameters([f'{CTRL}.kz'], 'get-2')
        state['good'] = a.set_parameters({f'{CTRL}.kz': NEW_KZ}, 'set-good')
        state['change'] = json.loads(a.wait(
            lambda: next((m for _, m in a.messages['/live/parameter_changes']
                          if json.loads(m)['changed'].get('kz') == NEW_KZ), None), 60.0,
            'the new kz in force'))
        # the status that names this change's sample (not merely the first 'in force' one)
        ts = state['change']['timestamp']
        at = f"{(ts['sec'] * 1_000_000_000 + ts['nsec']) / 1e9:.6f}"
        try:
            state['in_force_status'] = a.wait(lambda: [
                s for s in a.statuses if 'in force from' in s['message'] and at in
                s['message']], 30.0, f'the status naming t = {at} s')
        except (AssertionError, TimeoutError):        # the test says what came instead
            state['in_force_status'] = []
        state['statuses_seen'] = [s['message'] for s in a.statuses]
        state['changes_seen'] = [m for _, m in a.messages['/live/parameter_changes']]
        code = proc.wait(600)
        state['code'] = code
        summary = (tmp / 'run' / 'logs' / 'plant.log').read_text().split('plant summary: ')
        print('\nplant summary:', summary[-1][:300])
        a.wait(lambda: a.closed, 30.0, 'the server to close with the run')
        yield state
    finally:
        for c in clients:
            c.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)


def test_the_run_completes_unharmed_by_two_clients_and_a_disconnect(run):
    log = run['log'].read_text()
    assert run['code'] == 0, log[-3000:]
    assert 'INCOMPLETE' not in log and 'LEFT THE BOX' not in log
    assert run['b_count'] >= 5
    a = run['clients'][0]
    # client A went on receiving after B left
    assert a.count(f'{CTRL}/task_position') > run['a_at_b_close']
    codes = re.search(r'nodes exited with (.*)', log)
    assert codes is None, codes


def test_the_server_listens_on_loopback_only(run):
    assert run['url'].startswith('ws://127.0.0.1:')
    # 0100007F is 127.0.0.1 in /proc/net/tcp; no wildcard or other address on that port
    assert run['listening'] == ['0100007F'], run['listening']


def test_the_advertised_channels(run):
    adv = run['advertised']
    for name in STATE:
        ch = adv[f'{CTRL}/{name}']
        assert (ch['encoding'], ch['schemaEncoding'], ch['schemaName']) == (
            'cdr', 'ros2msg', 'geometry_msgs/msg/Vector3Stamped')
        assert 'geometry_msgs/Vector3 vector' in ch['schema']
    ch = adv[f'{CTRL}/{MESSAGE}']
    assert (ch['encoding'], ch['schemaEncoding'], ch['schemaName']) == (
        'cdr', 'ros2msg', 'sensor_msgs/msg/JointState')
    assert 'string[] name' in ch['schema'] and 'float64[] position' in ch['schema']
    assert adv['/diagnostics']['schemaName'] == 'diagnostic_msgs/msg/DiagnosticArray'
    assert adv[f'{CTRL}/parameters_in_effect']['schemaName'] == \
        'rcl_interfaces/msg/ParameterEvent'
    for m in ('constraint_box', 'reference_path'):
        assert adv[f'{CTRL}/{m}']['schemaName'] == 'visualization_msgs/msg/Marker'
    scene = adv['/live/scene']
    assert (scene['encoding'], scene['schemaEncoding'], scene['schemaName']) == (
        'json', 'jsonschema', 'foxglove.SceneUpdate')
    assert json.loads(scene['schema'])['title'] == 'foxglove.SceneUpdate'
    assert adv['/live/bounds']['encoding'] == 'json'
    a = run['clients'][0]
    assert a.subprotocol == 'foxglove.sdk.v1'
    assert 'parameters' in a.server_info['capabilities']


def _values(m) -> tuple:
    return tuple(m.position) if isinstance(m, JointState) else \
        (m.vector.x, m.vector.y, m.vector.z)


def test_the_samples_shown_are_the_bags_samples(run):
    """Both forms: each shown sample is a recorded one, the very bytes."""
    bag = _bag(run['tmp'] / 'run')
    a = run['clients'][0]
    for name in (MESSAGE, *STATE):
        topic = f'{CTRL}/{name}'
        cls = JointState if name == MESSAGE else Vector3Stamped
        recorded = {}
        for _, data in bag[topic]:
            m = deserialize_message(data, cls)
            recorded[_stamp(m)] = (data, m)
        shown = a.messages[topic]
        assert len(shown) >= 20, (topic, len(shown))
        # each shown sample once, in order (the newest at each display tick)
        stamps = [t for t, _ in shown]
        assert stamps == sorted(set(stamps)), topic
        for log_time, data in shown:
            m = deserialize_message(data, cls)
            t = _stamp(m)
            assert log_time == t                      # the app's time axis: the stamps
            assert t in recorded, f'{topic}: the sample at {t} ns is not in the bag'
            assert _values(m) == _values(recorded[t][1]), (topic, t)
            assert data == recorded[t][0]             # the very bytes


def _in_effect(bag: dict, name: str) -> list:
    """[(stamp [ns], value)] of parameter ``name`` in each recorded parameters_in_effect."""
    out = []
    for _, data in bag[f'{CTRL}/parameters_in_effect']:
        ev = deserialize_message(data, ParameterEvent)
        value = next(list(p.value.double_array_value) for p in ev.changed_parameters
                     if p.name == name)
        out.append((ev.stamp.sec * 1_000_000_000 + ev.stamp.nanosec, value))
    return out


def test_bounds_and_scene_follow_the_sets_in_force(run):
    bag = _bag(run['tmp'] / 'run')
    sets = _in_effect(bag, 'kc')
    a = run['clients'][0]
    x = {}
    for _, data in bag[f'{CTRL}/task_position']:
        m = deserialize_message(data, Vector3Stamped)
        x[_stamp(m)] = (m.vector.x, m.vector.y, m.vector.z)
    bounds = [json.loads(m) for _, m in a.messages['/live/bounds']]
    assert len(bounds) >= 20
    for b in bounds:
        t = b['timestamp']['sec'] * 1_000_000_000 + b['timestamp']['nsec']
        assert t in x
        kc = [k for s, k in sets if s <= t][-1] if any(s <= t for s, _ in sets) else sets[0][1]
        assert b['kc'] == kc
        c = b['center']
        assert [b['upper'][k] for k in 'xyz'] == pytest.approx([ci + k for ci, k in zip(c, kc)])
        assert [b['lower'][k] for k in 'xyz'] == pytest.approx([ci - k for ci, k in zip(c, kc)])
    scenes = [json.loads(m) for _, m in a.messages['/live/scene']]
    assert scenes
    ents = {e['id']: e for e in scenes[-1]['entities']}
    assert {'constraint_box', 'reference_path', 'end_effector'} <= set(ents)
    size = ents['constraint_box']['cubes'][0]['size']
    assert [size[k] for k in 'xyz'] == [2 * k for k in sets[-1][1]]
    trail = ents['end_effector']['lines'][0]['points']
    assert len(trail) >= 20
    values = set(x.values())
    assert all((p['x'], p['y'], p['z']) in values for p in trail)


def test_the_diagnostics_reach_the_app(run):
    a = run['clients'][0]
    names = set()
    for _, data in a.messages['/diagnostics']:
        names |= {s.name for s in deserialize_message(data, DiagnosticArray).status}
    assert 'ibnlf_controller: control' in names
    assert 'ibnlf_live: view' in names


def test_parameters_get_and_a_refused_set_keeps_the_old_value(run):
    got = run['got']
    assert got[f'{CTRL}.kz'] == [5.0, 5.0, 5.0]        # the paper scenario's kz
    assert f'{CTRL}.kc' in got and f'{CTRL}.law' in got
    assert run['bad'] == {f'{CTRL}.kz': [5.0, 5.0, 5.0]}  # the reply: the old value
    (status,) = run['bad_status']
    assert status['level'] == 2                       # error
    # the controller's own reason, as ros2 param set would print it
    assert 'kz: expected every value > 0, got [-1.0, 5.0, 5.0]' in status['message'], status
    assert 'the old value stays' in status['message']
    assert run['got_after_bad'] == {f'{CTRL}.kz': [5.0, 5.0, 5.0]}


def test_an_accepted_set_comes_into_force_live_and_in_the_bag(run):
    assert run['good'] == {f'{CTRL}.kz': NEW_KZ}
    change = run['change']
    t = change['timestamp']['sec'] * 1_000_000_000 + change['timestamp']['nsec']
    assert change['changed'] == {'kz': NEW_KZ}
    assert change['parameters']['kz'] == NEW_KZ
    assert any(f'{t / 1e9:.6f}' in s['message'] for s in run['in_force_status']), (
        f'no status names t = {t / 1e9:.6f} s; statuses: {run["statuses_seen"]}; '
        f'parameter changes: {run["changes_seen"]}')
    # the bag holds the same set with the same stamp, and that stamp is a sample's
    bag = _bag(run['tmp'] / 'run')
    stamps = [stamp for stamp, kz in _in_effect(bag, 'kz') if kz == NEW_KZ]
    assert stamps == [t]
    samples = {_stamp(deserialize_message(d, Vector3Stamped))
               for _, d in bag[f'{CTRL}/task_force']}
    assert t in samples
    # the analysis splits the run there: two segments, the second with the new kz
    metrics = json.loads((run['tmp'] / 'run' / 'metrics.json').read_text())
    assert metrics.get('comparison') is True and len(metrics['runs']) == 2, metrics.keys()


def test_live_bridges_a_controller_started_on_its_own(tmp_path):
    """``ros2 run ibnlf_ros live`` beside a running system: a controller in a namespace,
    started by itself (no plant, so no samples), and the live node told its name. The app
    sees its latched box, gets and sets its parameters (a read-only one refused with the
    controller's reason), and the node stops cleanly on SIGINT."""
    from rosutil import Procs
    procs = Procs(tmp_path, new_domain())
    try:
        procs.start('controller', 'controller', '--ros-args', '-r', '__ns:=/arm', '-p',
                    'kz:=[4.0, 4.0, 4.0]')
        procs.start('live', 'live', '--port', '0', '--controller', '/arm/ibnlf_controller')
        log = tmp_path / 'live.log'
        end = time.monotonic() + 60
        while not re.search(r'on (ws://127\.0\.0\.1:\d+)', log.read_text()):
            assert procs.procs['live'].poll() is None, log.read_text()
            assert time.monotonic() < end, log.read_text()
            time.sleep(0.1)
        url = re.search(r'on (ws://127\.0\.0\.1:\d+)', log.read_text()).group(1)
        c = FoxgloveClient(url)
        try:
            box = '/arm/ibnlf_controller/constraint_box'
            c.subscribe([box])
            c.wait(lambda: c.count(box) >= 1, 60, 'the latched box')
            m = deserialize_message(c.messages[box][0][1], Marker)
            assert (m.scale.x, m.scale.y, m.scale.z) == (0.5, 2.6, 2.6)   # 2 kc, defaults
            name = '/arm/ibnlf_controller.'
            got = c.get_parameters([name + 'kz', name + 'nn.nodes'], 'g')
            assert got == {name + 'kz': [4.0, 4.0, 4.0], name + 'nn.nodes': 512}
            assert c.set_parameters({name + 'kz': [3, 3, 3]}, 's1') == {
                name + 'kz': [3.0, 3.0, 3.0]}        # integers taken as doubles, as ros2 param
            assert c.set_parameters({name + 'nn.nodes': 64}, 's2') == {name + 'nn.nodes': 512}
            refusal = c.wait(lambda: [s for s in c.statuses if 'nn.nodes' in s['message']],
                             30, 'the refusal of a read-only parameter')
            assert refusal[0]['level'] == 2 and 'read-only' in refusal[0]['message'], refusal
            assert c.set_parameters({'/other.kz': [1.0, 1.0, 1.0]}, 's3') == {}
            assert any('no such parameter of /arm/ibnlf_controller' in s['message']
                       for s in c.statuses)
        finally:
            c.close()
        assert procs.stop('live') == 0
    finally:
        procs.stop_all()
