"""``replay``: the recorded states through the core with the recorded or new gains (issue 14,
docs/history.md).

With the recorded gains the replay reproduces every recorded command to 1e-12: on a demo bag,
and on a run whose reference came late (the controller held its position until then) and
whose gains changed live (the change applied at its recorded sample). With new gains the
efforts change and the motion does not: it is open loop."""

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from repo import REFERENCE_BAGS, ROOT
from rosutil import Procs, call_service, spin_until

from ibnlf_ros.analysis.replay import (
    TOLERANCE,
    ReplayError,
    main,
    overrides_from_file,
    parse_set,
)

PAPER = str(ROOT / 'config' / 'scenarios' / 'paper.yaml')
REFERENCE_BAGS = REFERENCE_BAGS
KW_LIVE = [200.0, 20.0, 20.0]


def run_replay(bag, out, *args):
    """replay in a fresh interpreter, which must not import rclpy (replay is pure)."""
    code = ('import sys; from ibnlf_ros.analysis.replay import main; '
            f'code = main({[str(bag), "--out", str(out), *map(str, args)]!r}); '
            'ros = sorted(m for m in sys.modules if m.split(".")[0] == "rclpy"); '
            'print("rclpy modules:", ros); sys.exit(code)')
    r = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                       timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert 'rclpy modules: []' in r.stdout, r.stdout
    return json.loads((Path(out) / 'replay.json').read_text()), r.stdout


def table(out):
    with open(Path(out) / 'replay.csv') as f:
        rows = list(csv.DictReader(f))

    def cols(key):
        return np.array([[float(r[f'{key}_{i}']) for i in (1, 2, 3)] for r in rows])
    return rows, cols


# -- pure: the command line and its errors ------------------------------------------------

def test_set_reads_yaml_values_and_names_what_is_wrong():
    assert parse_set('kw:=[200.0, 20, 20.0]') == ('kw', [200.0, 20, 20.0])
    assert parse_set('nn.nodes:=64') == ('nn.nodes', 64)
    with pytest.raises(ReplayError, match="expected name:=value, e.g. kw"):
        parse_set('kw=[1.0, 2.0, 3.0]')
    with pytest.raises(ReplayError, match="unknown parameter 'kq'"):
        parse_set('kq:=[1.0, 2.0, 3.0]')


def test_params_file_is_read_like_ros_and_bad_files_are_named(tmp_path):
    got = overrides_from_file(PAPER)                     # a scenario is a params file too
    assert got['kc'] == [0.25, 1.3, 1.3] and 'duration' not in got
    (tmp_path / 'none.yaml').write_text('plant:\n  ros__parameters:\n    dt: 0.001\n')
    with pytest.raises(ReplayError, match='no ibnlf_controller parameter in it'):
        overrides_from_file(tmp_path / 'none.yaml')
    (tmp_path / 'bad.yaml').write_text('ibnlf_controller: [1, 2\n')
    with pytest.raises(ReplayError, match='not valid YAML'):
        overrides_from_file(tmp_path / 'bad.yaml')
    with pytest.raises(ReplayError, match='cannot read it'):
        overrides_from_file(tmp_path / 'missing.yaml')


@pytest.mark.parametrize('bag,expected', [
    ('missing', 'no such file or directory'),
    (REFERENCE_BAGS / 'rosbag2-jazzy', "the bag lacks ['/joint_states', "
                                       "'/effort_controller/commands']"),
])
def test_a_bag_that_is_missing_or_not_a_controller_run_is_status_2(tmp_path, capsys, bag,
                                                                  expected):
    path = tmp_path / bag if isinstance(bag, str) else bag
    assert main([str(path), '--out', str(tmp_path / 'out')]) == 2
    assert expected in capsys.readouterr().err


# -- real runs ----------------------------------------------------------------------------

@pytest.mark.ros
@pytest.mark.slow
def test_the_recorded_gains_reproduce_a_demo_run_to_the_tolerance(demo_bag, tmp_path):
    doc, stdout = run_replay(demo_bag, tmp_path / 'same')
    assert doc['samples'] == 1001 and doc['states_without_recorded_command'] == 0
    assert doc['max_abs_effort_diff'] <= TOLERANCE and doc['reproduces_recording']
    assert doc['gains'] == 'recorded' and doc['first_mismatch'] is None
    assert [r['sample'] for r in doc['references']] == [0]
    rows, cols = table(tmp_path / 'same')
    assert len(rows) == 1001
    for key in ('tau', 'z', 'omega', 'margin'):
        np.testing.assert_allclose(cols(f'{key}_replayed'), cols(f'{key}_recorded'), rtol=0,
                                   atol=TOLERANCE, err_msg=key)
    assert (tmp_path / 'same' / 'replay.png').stat().st_size > 20000
    assert f'reproduce the recorded commands to {TOLERANCE:g}' in stdout and 'open loop' in stdout


@pytest.mark.ros
@pytest.mark.slow
def test_new_gains_change_the_efforts_but_not_the_recorded_motion(demo_bag, tmp_path):
    doc, stdout = run_replay(demo_bag, tmp_path / 'stiff', '--set', 'kw:=[200.0, 20.0, 20.0]',
                             '--set', 'kz:=[8.0, 8.0, 8.0]')
    assert doc['gains'] == 'recorded with overrides'
    assert doc['overrides'] == {'kw': KW_LIVE, 'kz': [8.0, 8.0, 8.0]}
    assert doc['max_abs_effort_diff'] > 1.0                 # [N m, N]: other efforts
    assert doc['recorded_gains_max_abs_effort_diff'] <= TOLERANCE and doc['reproduces_recording']
    _, cols = table(tmp_path / 'stiff')
    # open loop: x is the recorded one, so z = x - x_d is too; omega = dx - alpha(kz) is not
    np.testing.assert_allclose(cols('z_replayed'), cols('z_recorded'), rtol=0, atol=TOLERANCE)
    assert np.max(np.abs(cols('omega_replayed') - cols('omega_recorded'))) > 1e-3
    assert 'RMS tau' in stdout and 'replayed' in stdout


class LateReferenceRun:
    """plant (lockstep) + controller + recorder, wired as the README does (the controller on
    wall time). The test node publishes the scenario's reference (as the reference node
    would, latched) only once sim time passed ``reference_after``: until it is in force the
    controller holds its position. Once it is (the controller's x_d moved) and the recorder
    has it, K_w changes live. Everything the run needs (the publisher matched by the
    controller and the recorder, the parameter service answering) is set up before the
    plant starts, so nothing races the simulation."""

    def __init__(self, ros, tmp_path, duration=6.0, reference_after=0.2):
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import MultiDOFJointTrajectory

        from ibnlf_ros.nodes.controller_node import REFERENCE_QOS
        from ibnlf_ros.nodes.conversions import trajectory_to_msg
        from ibnlf_ros.nodes.reference_node import segment_points
        from ibnlf_ros.scenario import load_scenario
        sc = load_scenario(PAPER, duration=duration)
        rel, x, dx, ddx = segment_points(sc.make_reference(), 0.0, duration,
                                         sc.reference['point_spacing'])
        self.procs = p = Procs(tmp_path, ros.domain)
        self.bag = tmp_path / 'bag'
        dur = f'duration:={duration}'
        node, ex = ros.node, ros.executor
        try:
            p.start('record', 'record', '-o', str(self.bag))
            spin_until(ex, lambda: node.count_subscribers('/parameter_events') >= 1, 30,
                       'the recorder')
            # lossless outputs, as the demo runs it: a recorder that stalls while it
            # subscribes to the new reference topic must not lose commands
            p.start('controller', 'controller', '--ros-args', '--params-file', PAPER, '-p',
                    'state_decimation:=1', '-p', 'state_timeout:=5.0', '-p',
                    'lossless_outputs:=true')
            ref_pub = node.create_publisher(MultiDOFJointTrajectory,
                                            '/ibnlf_controller/reference', REFERENCE_QOS)
            spin_until(ex, lambda: node.count_subscribers(
                '/ibnlf_controller/controller_state') >= 1 and node.count_subscribers(
                '/effort_controller/commands') >= 1 and ref_pub.get_subscription_count() >= 2,
                60, 'recorder and controller')
            client = node.create_client(SetParameters, '/ibnlf_controller/set_parameters')
            # an empty set changes nothing and proves the service answers: the live change
            # below then goes out once (a resent SetParameters would add a parameter set)
            call_service(ex, client, SetParameters.Request())
            t, xd = [0.0], []
            node.create_subscription(Clock, '/clock', lambda m: t.__setitem__(
                0, m.clock.sec + 1e-9 * m.clock.nanosec), 10)
            # x_d from ~/controller_state: the values labelled task_reference.x, .y, .z
            node.create_subscription(JointState, '/ibnlf_controller/controller_state',
                                     lambda m: xd.append(tuple(
                                         v for n, v in zip(m.name, m.position)
                                         if n.startswith('task_reference.'))), 100)
            p.start('plant', 'plant', '--ros-args', '--params-file', PAPER, '-p', dur,
                    '-p', 'wait_for_subscribers:=2', '-p', 'start_delay:=2.0')
            spin_until(ex, lambda: t[0] >= reference_after, 120,
                       f'sim time {reference_after} s')
            ref_pub.publish(trajectory_to_msg(0, rel, x, dx, ddx))
            spin_until(ex, lambda: xd and xd[-1] != xd[0], 120, 'the reference in force')
            res = call_service(ex, client, SetParameters.Request(parameters=[
                Parameter(name='kw', value=ParameterValue(
                    type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=KW_LIVE))]),
                attempts=1)
            assert res.results[0].successful, res.results[0].reason
            self.changed_during_run = p.procs['plant'].poll() is None
            assert p.wait('plant', 300) == 0, p.log('plant')
            from rclpy.duration import Duration
            assert ref_pub.wait_for_all_acked(Duration(seconds=30))
        finally:
            p.stop_all()


@pytest.mark.ros
@pytest.mark.slow
def test_a_late_reference_and_a_live_gain_change_are_reproduced_at_their_samples(ros,
                                                                                tmp_path):
    run = LateReferenceRun(ros, tmp_path)
    assert run.changed_during_run, 'the run ended before the gain change: make it longer'
    doc, _ = run_replay(run.bag, tmp_path / 'same')
    assert doc['max_abs_effort_diff'] <= TOLERANCE and doc['reproduces_recording'], doc
    assert doc['states_without_recorded_command'] == 0
    # held its position until the reference came, after 0.2 s of sim time (1 kHz)
    (ref,) = doc['references']
    assert ref['sample'] > 200
    first, change = doc['parameter_sets']
    assert first['sample'] == 0 and change['sample'] > ref['sample']
    # the initial K_w throughout instead: the same commands up to the change, then others
    kw0 = overrides_from_file(PAPER).get('kw', [100.0, 10.0, 10.0])
    doc2, _ = run_replay(run.bag, tmp_path / 'no-change', '--set', f'kw:={kw0}')
    assert doc2['max_abs_effort_diff'] > 1e-3
    rows, cols = table(tmp_path / 'no-change')
    sample = np.array([int(r['sample']) for r in rows])
    diff = np.max(np.abs(cols('tau_replayed') - cols('tau_recorded')), axis=1)
    assert np.all(diff[sample < change['sample']] <= TOLERANCE)
    assert diff[sample == change['sample']][0] > 0.0


@pytest.mark.ros
def test_a_bad_state_and_a_stale_state_are_reproduced_as_faults(ros, tmp_path):
    """The controller alone, fed state by state (each waits for its answer): no reference
    (it holds its position), a NaN state (the fault action at that sample) and a pause past
    state_timeout (the stale fault between two samples, which drops the pending adaptation
    step). replay makes the same decisions and reproduces every command."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    procs = Procs(tmp_path, ros.domain)
    bag = tmp_path / 'bag'
    node, ex = ros.node, ros.executor
    labels = []
    node.create_subscription(Float64MultiArray, '/effort_controller/commands',
                             lambda m: labels.append(m.layout.dim[0].label), 1000)
    pub = node.create_publisher(JointState, '/joint_states', QoSProfile(
        history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE))
    q0 = np.array([-0.363, 1.366, 1.034])         # x = [0.21, 0.64, 0.84], inside kc
    try:
        procs.start('record', 'record', '-o', str(bag))
        procs.start('controller', 'controller', '--ros-args', '-p', 'lossless_outputs:=true',
                    '-p', 'state_timeout:=1.0')
        spin_until(ex, lambda: node.count_subscribers('/joint_states') >= 2 and
                   node.count_subscribers('/effort_controller/commands') >= 2, 60,
                   'the controller and the recorder')
        time.sleep(1.0)                           # the recorder subscribed to every topic
        t0 = 10 ** 9
        for k in range(400):
            m = JointState(name=['joint1', 'joint2', 'joint3'])
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(t0 + k * 10 ** 6, 10 ** 9)
            q = q0 + 0.05 * np.sin(0.01 * k + np.arange(3))
            m.position = [float('nan')] * 3 if k == 150 else q.tolist()
            m.velocity = (0.0005 * np.cos(0.01 * k + np.arange(3))).tolist()
            n = len(labels)
            pub.publish(m)
            spin_until(ex, lambda n=n: len(labels) > n, 30, f'the answer to state {k}')
            if k == 250:                          # past state_timeout: one stale fault
                spin_until(ex, lambda: labels[-1] == 'fault', 30, 'the stale fault')
        time.sleep(0.5)
    finally:
        procs.stop_all()
    # (a stall of the test beyond 1 s would add a stale fault: replay must follow it too)
    assert 'fault stamp=1150000000' in labels and labels.count('fault') >= 1
    doc, _ = run_replay(bag, tmp_path / 'same')
    assert doc['max_abs_effort_diff'] <= TOLERANCE and doc['reproduces_recording'], doc
    assert doc['samples'] == 400 and doc['faults'] == 1 and doc['references'] == []


@pytest.mark.ros
@pytest.mark.slow
def test_a_run_that_started_from_a_weights_file_is_reproduced_from_it(tmp_path, capsys):
    """A demo whose controller starts from a weights file (learned offline by `simulate
    --weights-out`, read by the node's weights_file at configure): replay starts from the
    same file and reproduces every command. From weight_initial instead (--set
    weights_file:="") the commands differ, so the file mattered; without the file the
    replay refuses, naming it."""
    import yaml
    from rosutil import LIB, Procs, new_domain, require_install
    require_install()
    w = tmp_path / 'paper.weights.npz'
    r = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.simulate', PAPER,
                        '--duration', '1', '--no-figure', '--out', str(tmp_path / 'sim'),
                        '--weights-out', str(w)], capture_output=True, text=True, timeout=600,
                       cwd=ROOT)
    assert r.returncode == 0 and w.is_file(), r.stderr[-3000:]
    sc = yaml.safe_load(open(PAPER))
    sc['ibnlf_controller']['ros__parameters']['weights_file'] = str(w)
    scenario = tmp_path / 'paper-warm.yaml'
    scenario.write_text(yaml.safe_dump(sc))
    env = Procs(tmp_path, new_domain()).env
    r = subprocess.run([str(LIB / 'demo'), '--scenario', str(scenario), '--out',
                        str(tmp_path / 'run'), '--duration', '1'], env=env, capture_output=True,
                       text=True, timeout=600, start_new_session=True)
    assert r.returncode == 0, r.stdout + r.stderr
    bag = tmp_path / 'run' / 'bag'
    doc, _ = run_replay(bag, tmp_path / 'same')
    assert doc['weights_file'] == str(w) and doc['recorded_gains_weights_file'] == str(w)
    assert doc['max_abs_effort_diff'] <= TOLERANCE and doc['reproduces_recording'], doc
    doc0, _ = run_replay(bag, tmp_path / 'zero', '--set', 'weights_file:=""')
    assert doc0['weights_file'] is None and doc0['recorded_gains_weights_file'] == str(w)
    assert doc0['reproduces_recording'] and doc0['max_abs_effort_diff'] > 1e-3
    w.rename(tmp_path / 'elsewhere.npz')
    assert main([str(bag), '--out', str(tmp_path / 'gone')]) == 2
    err = capsys.readouterr().err
    assert f"the run started from weights_file {str(w)!r}" in err and 'no such file' in err
    assert "--set 'weights_file:=PATH'" in err
