"""A recorder stopped mid-run (SIGSTOP, 300 ms) in lockstep (issue 10, docs/history.md): the bag
holds every message of every topic, the plant's and the controller's (``lossless_outputs``), and
reports no loss. Both ends are KEEP_ALL: the writers keep what the recorder has not acknowledged,
and the recorder's readers reject what they cannot hold yet instead of overwriting it (with a
KEEP_LAST 1000 reader this lost 11-98 samples per topic in about 1 run of 3 under load).
The controller publishes its state in both forms (``state_vector_topics``): the labelled
~/controller_state and the eight older Vector3Stamped topics, every one lossless."""

import os
import signal
import time

import numpy as np
import pytest
import rosutil
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock
from rosutil import Procs, plant_summary, spin_until

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.usefixtures("hot_path")]
NS = '/ibnlf_controller'
STATE_TOPICS = ('task_position', 'task_reference', 'tracking_error', 'velocity_error',
                'task_force', 'weight_norms', 'robust_gains', 'barrier_margin',
                'controller_state')


def _counts(bag):
    """{topic: messages}, and the commands (label, efforts) in order."""
    from rosbags.highlevel import AnyReader
    cmds = []
    with AnyReader([bag]) as r:
        counts = {c.topic: 0 for c in r.connections}
        for c, _, raw in r.messages():
            counts[c.topic] += 1
            if c.topic == '/effort_controller/commands':
                m = r.deserialize(raw, c.msgtype)
                cmds.append((m.layout.dim[0].label if m.layout.dim else '', list(m.data)))
    return counts, cmds


def test_a_recorder_stopped_for_300ms_mid_run_loses_nothing_silently(ros, tmp_path):
    from ibnlf_ros.scenario import load_scenario
    scenario = str(load_scenario('paper').path)
    bag = tmp_path / 'bag'
    procs = Procs(tmp_path, ros.domain)
    try:
        rec = procs.start('record', 'record', '-o', str(bag))
        procs.start('reference', 'reference', '--ros-args', '--params-file', scenario,
                    '-p', 'duration:=3.0')
        procs.start('controller', 'controller', '--ros-args', '--params-file', scenario,
                    '-p', 'state_timeout:=5.0', '-p', 'lossless_outputs:=true',
                    '-p', 'state_vector_topics:=true')
        n = ros.node
        matched = []
        n.create_subscription(DiagnosticArray, '/diagnostics', lambda m: matched.extend(
            int(kv.value) for st in m.status for kv in st.values
            if kv.key == 'outputs_matched'), 10)
        spin_until(ros.executor, lambda: matched and matched[-1] >= 1, 60,
                   'the recorder to be matched on every controller output')
        plant = procs.start('plant', 'plant', '--ros-args', '--params-file', scenario,
                            '-p', 'duration:=3.0', '-p', 'wait_for_subscribers:=2',
                            '-p', 'start_delay:=2.0',
                            # the plant's loop on the controller's path: both C, or neither
                            '-p', f'hot_path:={rosutil.HOT_PATH or "python"}')
        sim = [0.0]
        n.create_subscription(Clock, '/clock', lambda m: sim.__setitem__(
            0, m.clock.sec + 1e-9 * m.clock.nanosec), 10)
        spin_until(ros.executor, lambda: sim[0] >= 1.0, 120, 'sim time 1 s (mid-run)')
        os.kill(rec.pid, signal.SIGSTOP)
        time.sleep(0.3)
        os.kill(rec.pid, signal.SIGCONT)
        assert plant.wait(120) == 0
        assert procs.stop('controller') == 0
        assert procs.stop('record') == 0
    finally:
        if procs.procs['record'].poll() is None:
            os.kill(procs.procs['record'].pid, signal.SIGCONT)   # never leave it stopped
        procs.stop_all()
    summary = plant_summary(procs.log('plant'))
    states = summary['steps'] + 1             # one state per step, plus the first
    assert states == 3001
    counts, cmds = _counts(bag)
    from ibnlf_ros.bag.reader import bag_losses
    want = {'/joint_states': states, '/clock': states, '/plant/end_effector': states,
            **{f'{NS}/{s}': states for s in STATE_TOPICS}}
    missing = {t: n - counts.get(t, 0) for t, n in want.items()}
    # every answer (labelled with its state's stamp), then only zero efforts: the stop's
    # (SIGINT) as the very last command, and the stale-state fault's if the plant's wait for
    # its readers' acknowledgements at the end outlasted state_timeout (as test_e2e_demo)
    answers = [c for c in cmds if c[0].startswith('stamp=')]
    missing['/effort_controller/commands'] = states - len(answers)
    assert all(v == 0 for v in missing.values()), f'missing from the bag: {missing}'
    assert cmds[:states] == answers, 'a command other than an answer during the run'
    assert len(cmds) > states and cmds[-1][1] == [0.0, 0.0, 0.0], 'the last is the stop zero'
    assert all(d == [0.0, 0.0, 0.0] for _, d in cmds[states:]), cmds[states:]
    assert bag_losses(bag) == {}
    # the same run read from either form of the state: the same arrays and metrics
    from ibnlf_ros.analysis.analyze import analyze, load_run
    runs = {f: load_run(bag, state_form=f) for f in ('message', 'vector3')}
    assert [r['state_form'] for r in runs.values()] == ['message', 'vector3']
    for k in ('t_ns', 'x', 'x_ref', 'z', 'tau', 'weight_norms', 'kc'):
        assert np.array_equal(runs['message'][k], runs['vector3'][k]), k
    assert runs['message']['t_ns'].size == states
    items = {f: analyze([bag], tmp_path / f, state_form=f)['items'] for f in runs}
    for a, b in zip(items['message'], items['vector3']):
        assert a.keys() == b.keys()
        for k, v in a.items():
            if isinstance(v, (int, float, list)) and not isinstance(v, bool) and \
                    all(isinstance(u, (int, float)) for u in np.ravel(v)):
                assert np.allclose(v, b[k], rtol=1e-12, atol=1e-15), k   # sums regrouped
            elif k != 'learning':
                assert v == b[k], k
