"""The analysis on synthetic bags written with BagWriter (CDR from rosbags' own serialiser):
streaming metrics against compute_metrics on the full arrays, gain segments located by
~/parameters_in_effect in both time bases, the /parameter_events fallback, losses and
recovery reported, and every bad input refused with one line and status 2."""

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.typesys import Stores, get_typestore

from ibnlf_ros.analysis import analyze as an
from ibnlf_ros.bag.msgdefs import msgdef
from ibnlf_ros.bag.writer import BagWriter, TopicInfo
from ibnlf_ros.core.metrics import compute_metrics
from ibnlf_ros.state_layout import STATE_LABELS

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
NS = '/ibnlf_controller'
VEC = 'geometry_msgs/msg/Vector3Stamped'
CMD = 'std_msgs/msg/Float64MultiArray'
PEV = 'rcl_interfaces/msg/ParameterEvent'
JS = 'sensor_msgs/msg/JointState'
STATE = f'{NS}/controller_state'
GAINS = {'kc': [0.25, 1.3, 1.3], 'kz': [5.0, 5.0, 5.0], 'kw': [100.0, 10.0, 10.0],
         'gamma': [100.0] * 3, 'sigma': [1.0] * 3, 'sigma_p': [0.1] * 3, 'delta': [0.1] * 3,
         'effort_limit': [1000.0] * 3}
WALL0 = 1_797_000_000_000_000_000          # a wall-clock epoch for log times [ns]


def _time(ns):
    return T['builtin_interfaces/msg/Time'](sec=int(ns // 1_000_000_000),
                                             nanosec=int(ns % 1_000_000_000))


def vec(ns, v):
    m = T[VEC](header=T['std_msgs/msg/Header'](stamp=_time(ns), frame_id='world'),
               vector=T['geometry_msgs/msg/Vector3'](x=float(v[0]), y=float(v[1]),
                                                     z=float(v[2])))
    return bytes(TS.serialize_cdr(m, VEC))


def state(ns, values, labels=STATE_LABELS, velocity=(), frame='world'):
    """~/controller_state as the controller publishes it, serialised by rosbags."""
    m = T[JS](header=T['std_msgs/msg/Header'](stamp=_time(ns), frame_id=frame),
              name=list(labels), position=np.asarray(values, dtype=float),
              velocity=np.asarray(velocity, dtype=float), effort=np.zeros(0))
    return bytes(TS.serialize_cdr(m, JS))


def state_values(x, x_ref, wn, margin):
    """The 24 values of a sample in the order of STATE_LABELS (the quantities that the
    analysis does not read get distinct filler values)."""
    fill = np.arange(3.0)
    return np.concatenate([x, x_ref, x - x_ref, fill + 10, fill + 20, wn, fill + 30, margin])


def cmd(ns, tau):
    m = T[CMD](layout=T['std_msgs/msg/MultiArrayLayout'](
        dim=[T['std_msgs/msg/MultiArrayDimension'](label=f'stamp={ns}', size=3, stride=3)],
        data_offset=0), data=np.array(tau, dtype=float))
    return bytes(TS.serialize_cdr(m, CMD))


def pevent(ns, params, node=NS, changed=True):
    plist = []
    for name, value in params.items():
        scalar = np.ndim(value) == 0
        pv = T['rcl_interfaces/msg/ParameterValue'](
            type=3 if scalar else 8, bool_value=False, integer_value=0,
            double_value=float(value) if scalar else 0.0, string_value='',
            byte_array_value=np.zeros(0, np.uint8), bool_array_value=np.zeros(0, bool),
            integer_array_value=np.zeros(0, np.int64),
            double_array_value=np.zeros(0) if scalar else np.array(value, dtype=float),
            string_array_value=[])
        plist.append(T['rcl_interfaces/msg/Parameter'](name=name, value=pv))
    m = T[PEV](stamp=_time(ns), node=node, new_parameters=[] if changed else plist,
               changed_parameters=plist if changed else [], deleted_parameters=[])
    return bytes(TS.serialize_cdr(m, PEV))


def series(n, dt_ns=1_000_000, t0_ns=0, seed=0):
    """A run's arrays: stamps, x, x_ref, tau, weight norms (a reference and noise)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    stamps = t0_ns + k * dt_ns
    s = stamps * 1e-9
    x_ref = np.stack([0.2 + 0 * s, -np.cos(np.pi * s), np.sin(np.pi * s)], axis=1)
    x = x_ref + 0.01 * np.exp(-s)[:, None] * rng.standard_normal((n, 3))
    x[n // 3, 0] = 0.26                     # one sample outside kc_1 = 0.25
    tau = rng.standard_normal((n, 3)) * [5.0, 2.0, 1.0]
    wn = np.abs(rng.standard_normal((n, 3))) + np.linspace(0, 1, n)[:, None]
    return stamps, x, x_ref, tau, wn


def write_bag(path, stamps, x, x_ref, tau, wn, in_effect=(), parameter_events=(),
              log_ns=None, params_topic=f'{NS}/parameters_in_effect', margin=True,
              close=True, flush_every=0, form='vector3'):
    """A controller bag: the state of each sample at its log time, parameter sets on
    ~/parameters_in_effect [(state stamp, params, log index)] or /parameter_events
    [(log index, params, new?)]. ``form``: the older Vector3Stamped topics ('vector3'),
    ~/controller_state ('message') or both, as with state_vector_topics ('both')."""
    vectors, message = form in ('vector3', 'both'), form in ('message', 'both')
    bag = BagWriter(Path(path)).open()
    for name, typ in ((f'{NS}/task_position', VEC), (f'{NS}/task_reference', VEC),
                      (f'{NS}/weight_norms', VEC), (f'{NS}/barrier_margin', VEC),
                      (STATE, JS),
                      ('/effort_controller/commands', CMD), (params_topic, PEV),
                      ('/parameter_events', PEV)):
        if name == f'{NS}/barrier_margin' and not margin or \
                (typ == VEC and not vectors) or (typ == JS and not message):
            continue
        bag.add_topic(TopicInfo(name, typ, msgdef(typ)))
    log = WALL0 + np.arange(len(stamps)) * 1_000_000 if log_ns is None else log_ns
    ie = {int(i): (s, p) for s, p, i in in_effect}
    pe = {int(i): (p, new) for i, p, new in parameter_events}
    kc = np.array(GAINS['kc'])
    for k, st in enumerate(stamps):
        lt = int(log[k])
        if k in pe:
            p, new = pe[k]
            bag.write('/parameter_events', pevent(lt, p, changed=not new), lt)
        m_k = 1.0 - np.abs(x[k]) / kc
        if message:
            bag.write(STATE, state(st, state_values(x[k], x_ref[k], wn[k], m_k)), lt)
        if vectors:
            bag.write(f'{NS}/task_position', vec(st, x[k]), lt)
            bag.write(f'{NS}/task_reference', vec(st, x_ref[k]), lt)
            bag.write(f'{NS}/weight_norms', vec(st, wn[k]), lt)
            if margin:
                bag.write(f'{NS}/barrier_margin', vec(st, m_k), lt)
        bag.write('/effort_controller/commands', cmd(st, tau[k]), lt)
        if k in ie:                          # published after the sample that used it
            s, p = ie[k]
            bag.write(params_topic, pevent(s, p), lt)
        if flush_every and k % flush_every == 0:
            bag.flush()
    if close:
        bag.close()
    else:
        bag.flush()
    return bag


def run_cli(*args):
    return subprocess.run([sys.executable, '-m', 'ibnlf_ros.analysis.analyze', *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def metrics_of(t, x, x_ref, tau, wn, kc, window):
    return compute_metrics(t, x, x_ref, tau, wn, kc, window=window)


def assert_same_metrics(got, ref, tol=1e-12):
    for key, v in ref.items():
        if key in ('scenario',):
            continue
        g = got[key]
        if isinstance(v, list) and v and v[0] is None or v is None:
            assert g == v, key
        elif isinstance(v, (list, float, int)) and not isinstance(v, bool):
            a, b = np.array(g, dtype=float), np.array(v, dtype=float)
            assert np.allclose(a, b, rtol=tol, atol=tol, equal_nan=True), (key, g, v)
        else:
            assert g == v, (key, g, v)


# -- streaming equals the full computation ---------------------------------------------------

@pytest.fixture(scope='module', params=['vector3', 'message'])
def streaming_bag(tmp_path_factory, request):
    """One 6000-sample bag (and its arrays) that every window's test reads, none writes:
    with the older Vector3Stamped topics, and with ~/controller_state."""
    path = tmp_path_factory.mktemp('streaming') / 'b'
    arrays = series(6000)
    write_bag(path, *arrays, in_effect=[(arrays[0][0], GAINS, 0)], form=request.param)
    return path, arrays


@pytest.mark.parametrize('window', [0.5, 4.0, 100.0])
def test_streaming_metrics_equal_compute_metrics_on_the_full_arrays(tmp_path, monkeypatch,
                                                                    window, streaming_bag):
    monkeypatch.setattr(an, 'BATCH', 997)       # many batches, odd sizes, in a short bag
    monkeypatch.setattr(an, 'LAG_ROWS', 313)
    bag, (stamps, x, x_ref, tau, wn) = streaming_bag
    res = an.analyze([bag], tmp_path / 'out', window=window)
    assert len(res['items']) == 1
    t = (stamps - stamps[0]) * 1e-9
    ref = metrics_of(t, x, x_ref, tau, wn, GAINS['kc'], window)
    assert ref['violations'] == 1
    assert_same_metrics(res['items'][0], ref)
    doc = json.loads((tmp_path / 'out' / 'metrics.json').read_text())
    assert_same_metrics(doc, ref)
    assert doc['lost_messages'] == {}


@pytest.mark.parametrize('form', ['vector3', 'message'])
def test_the_rosbags_path_gives_the_same_metrics(tmp_path, monkeypatch, form):
    """Bags without a chunk index are read with rosbags: same numbers."""
    stamps, x, x_ref, tau, wn = series(4000)
    write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn,
              in_effect=[(stamps[0], GAINS, 0), (stamps[2500], dict(GAINS, kw=[1.0] * 3),
                                                 2510)], flush_every=300, form=form)
    ours = an.analyze([tmp_path / 'b'], tmp_path / 'o1', window=0.5)['items']
    monkeypatch.setattr(an.IndexedMcap, 'open', classmethod(lambda cls, p: None))
    ref = an.analyze([tmp_path / 'b'], tmp_path / 'o2', window=0.5)['items']
    assert len(ours) == len(ref) == 2
    for a, b in zip(ours, ref):
        assert a == b


@pytest.mark.parametrize('form', ['vector3', 'message'])
def test_the_full_arrays_of_load_run_are_what_was_written(tmp_path, form):
    stamps, x, x_ref, tau, wn = series(3000)
    write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn, in_effect=[(stamps[0], GAINS, 0)],
              form=form)
    run = an.load_run(tmp_path / 'b')
    assert run['state_form'] == form
    assert np.array_equal(run['t_ns'], stamps)
    assert np.array_equal(run['x'], x) and np.array_equal(run['tau'], tau)
    assert np.array_equal(run['weight_norms'], wn) and np.array_equal(run['x_ref'], x_ref)


def test_the_figure_envelope_keeps_a_spike_of_one_sample(tmp_path, monkeypatch):
    monkeypatch.setattr(an, 'FIGURE_BINS', 50)
    stamps, x, x_ref, tau, wn = series(5000)
    tau[1234, 2] = 500.0
    write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn, in_effect=[(stamps[0], GAINS, 0)])
    run = an._read(tmp_path / 'b', 4.0)
    (_, s), = run.items('b', '')
    assert s['t'].size <= 2 * 51 and s['tau'][:, 2].max() == 500.0
    assert s['tau'][:, 0].min() == tau[:, 0].min()


def test_a_bag_whose_log_times_step_back_is_analysed_like_any_other(tmp_path):
    """Log times stepped back 5 s mid-run (a writer on the raw wall clock): the index keeps
    every reader in log-time order, and the analysis joins on stamps anyway."""
    stamps, x, x_ref, tau, wn = series(3000)
    log = WALL0 + np.arange(3000) * 1_000_000
    log[1500:] -= 5_000_000_000
    write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn, in_effect=[(stamps[0], GAINS, 0)],
              log_ns=log, flush_every=100)
    res = an.analyze([tmp_path / 'b'], tmp_path / 'o')
    t = (stamps - stamps[0]) * 1e-9
    assert_same_metrics(res['items'][0], metrics_of(t, x, x_ref, tau, wn, GAINS['kc'], 4.0))


# -- gain segments ---------------------------------------------------------------------------

@pytest.mark.parametrize('base', ['sim', 'wall'])
def test_segments_follow_parameters_in_effect_in_the_states_time_base(tmp_path, base):
    """The change is stamped with the state stamp of its first sample, whatever the states
    carry; the log times (recorder's wall clock) play no part."""
    n = 4000
    t0 = 0 if base == 'sim' else WALL0 + 123_456_789
    stamps, x, x_ref, tau, wn = series(n, t0_ns=t0)
    k1, k2 = 1500, 2700
    tighter = dict(GAINS, kc=[0.2, 1.3, 1.3])            # x_1 = 0.2 + noise: about half hit
    stiffer = dict(tighter, kw=[200.0, 20.0, 20.0])
    # published one to 30 samples after the sample that first used them
    ie = [(stamps[0], GAINS, 0), (stamps[k1], tighter, k1 + 1), (stamps[k2], stiffer, k2 + 30)]
    write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn, in_effect=ie,
              params_topic='/robot1/ibnlf_controller/parameters_in_effect')
    res = an.analyze([tmp_path / 'b'], tmp_path / 'o', window=0.5)
    items = res['items']
    assert [m['samples'] for m in items] == [k1, k2 - k1, n - k2]
    t = (stamps - stamps[0]) * 1e-9
    assert [m['t_start'] for m in items] == [t[0], t[k1], t[k2]]
    assert [m['kc'] for m in items] == [GAINS['kc'], tighter['kc'], tighter['kc']]
    assert items[1]['label'].endswith('#1 kc') and items[2]['label'].endswith('#2 kw')
    for m, (a, b, g) in zip(items, ((0, k1, GAINS), (k1, k2, tighter), (k2, n, stiffer))):
        ref = metrics_of(t[a:b], x[a:b], x_ref[a:b], tau[a:b], wn[a:b], g['kc'], 0.5)
        assert_same_metrics(m, ref)
    # judged against their own kc (against the initial 0.25 they would have none)
    assert items[0]['violations'] == 1
    assert items[1]['violations'] > 300 and items[2]['violations'] > 300
    assert not np.any(np.abs(x[k1:, 0]) >= 0.25)


def test_a_parameter_set_that_changes_no_gain_opens_no_segment(tmp_path):
    stamps, x, x_ref, tau, wn = series(2000)
    other = dict(GAINS, state_timeout=0.5)
    write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn,
              in_effect=[(stamps[0], GAINS, 0), (stamps[1000], other, 1001)])
    res = an.analyze([tmp_path / 'b'], tmp_path / 'o')
    assert len(res['items']) == 1 and res['items'][0]['samples'] == 2000


def test_parameter_events_fallback_places_a_change_by_the_recorders_clock(tmp_path):
    """A bag from another setup: /parameter_events stamped with the controller's wall clock
    while the states carry sim time. The change is placed at the first state logged after
    the event."""
    stamps, x, x_ref, tau, wn = series(3000)
    new = dict(GAINS, kw=[200.0, 20.0, 20.0])
    pe = [(0, GAINS, True), (1200, {'kw': new['kw']}, False)]
    write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn, parameter_events=pe,
              params_topic='/unrelated')
    res = an.analyze([tmp_path / 'b'], tmp_path / 'o', window=0.5)
    assert [m['samples'] for m in res['items']] == [1200, 1800]
    assert 'kw' in res['items'][1]['label']
    assert res['items'][0]['kc'] == GAINS['kc']


@pytest.mark.parametrize('form', ['vector3', 'message'])
def test_kc_comes_from_the_barrier_margin_when_nothing_else_gives_it(tmp_path, form):
    stamps, x, x_ref, tau, wn = series(2000)
    write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn, params_topic='/unrelated', form=form)
    res = an.analyze([tmp_path / 'b'], tmp_path / 'o')
    assert np.allclose(res['items'][0]['kc'], GAINS['kc'], rtol=1e-9)


# -- losses, recovery --------------------------------------------------------------------------

def test_losses_in_the_metadata_are_printed_and_put_in_metrics_json(tmp_path):
    stamps, x, x_ref, tau, wn = series(1500)
    bag = write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn, close=False,
                    in_effect=[(stamps[0], GAINS, 0)])
    bag.losses.update({f'{NS}/task_position': 7, '/joint_states': 3})
    bag.close()
    r = run_cli(tmp_path / 'b', '--out', tmp_path / 'o')
    assert r.returncode == 0, r.stderr
    assert f'the recorder lost 7 messages on {NS}/task_position' in r.stdout
    assert 'the recorder lost 3 messages on /joint_states' in r.stdout
    doc = json.loads((tmp_path / 'o' / 'metrics.json').read_text())
    assert doc['lost_messages'] == {f'{NS}/task_position': 7, '/joint_states': 3}


def test_a_truncated_bag_is_analysed_and_the_recovery_reported(tmp_path):
    stamps, x, x_ref, tau, wn = series(3000)
    write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn, in_effect=[(stamps[0], GAINS, 0)],
              close=False, flush_every=100)
    mcap = tmp_path / 'b' / 'b_0.mcap'
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) - 30_000])        # into the last chunk (about 50 kB)
    r = run_cli(tmp_path / 'b', '--out', tmp_path / 'o')
    assert r.returncode == 0, r.stderr
    assert 'was truncated; recovered' in r.stderr
    doc = json.loads((tmp_path / 'o' / 'metrics.json').read_text())
    assert 2700 <= doc['samples'] < 3000 and doc['recovered']['truncated']


# -- bad input ---------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def good_template(tmp_path_factory):
    """A good 3000-sample bag, written once; each test damages its own copy (``good``)."""
    root = tmp_path_factory.mktemp('template')
    stamps, x, x_ref, tau, wn = series(3000)
    write_bag(root / 'good', stamps, x, x_ref, tau, wn, in_effect=[(stamps[0], GAINS, 0)])
    return root / 'good'


@pytest.fixture
def good(tmp_path, good_template):
    """tmp_path/good: a copy of the good bag, this test's to break."""
    return Path(shutil.copytree(good_template, tmp_path / 'good'))


def _flip(path, where):
    """Flip 16 bytes: in the middle of a chunk (a fraction of the file), in the message
    index after a chunk, or in the summary."""
    from mcap.reader import make_reader
    with open(path, 'rb') as f:
        r = make_reader(f)
        s = r.get_summary()
        f.seek(-8 - 29 + 9, 2)
        summary_start = int.from_bytes(f.read(8), 'little')
    data = bytearray(path.read_bytes())
    if where == 'index':
        c = s.chunk_indexes[len(s.chunk_indexes) // 2]
        i = c.chunk_start_offset + c.chunk_length + c.message_index_length // 2
    elif where == 'summary':
        i = summary_start + 20
    else:
        i = int(len(data) * where)
    data[i:i + 16] = bytes(b ^ 0xFF for b in data[i:i + 16])
    path.write_bytes(bytes(data))


@pytest.mark.parametrize('where', [0.3, 0.5, 0.7, 'summary'])
def test_a_corrupted_bag_is_refused_in_one_line(tmp_path, where, good):
    bag = good
    _flip(bag / 'good_0.mcap', where)
    r = run_cli(bag, '--out', tmp_path / 'o')
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and 'Traceback' not in r.stderr, r.stderr
    assert str(bag) in lines[0] and 'corrupted' in lines[0]


def test_flipped_bytes_in_a_message_index_never_give_wrong_metrics(tmp_path, good):
    """The message indexes carry no CRC; the readers only count with them. Either the bag is
    refused in one line, or its metrics are those of the intact bag."""
    bag = good
    ok = run_cli(bag, '--out', tmp_path / 'ok')
    _flip(bag / 'good_0.mcap', 'index')
    r = run_cli(bag, '--out', tmp_path / 'o')
    assert 'Traceback' not in r.stderr
    if r.returncode == 2:
        assert len(r.stderr.strip().splitlines()) == 1
    else:
        assert ok.returncode == r.returncode == 0
        a, b = (json.loads((tmp_path / d / 'metrics.json').read_text()) for d in ('ok', 'o'))
        assert a == b


def _meta(bag):
    return yaml.safe_load((bag / 'metadata.yaml').read_text())


def test_metadata_listing_no_files_is_refused(tmp_path, good):
    bag = good
    m = _meta(bag)
    m['rosbag2_bagfile_information']['relative_file_paths'] = []
    m['rosbag2_bagfile_information']['files'] = []
    (bag / 'metadata.yaml').write_text(yaml.safe_dump(m))
    r = run_cli(bag, '--out', tmp_path / 'o')
    assert r.returncode == 2 and 'lists no files' in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_missing_listed_file_is_called_missing(tmp_path, good):
    bag = good
    (bag / 'good_0.mcap').rename(tmp_path / 'elsewhere.mcap')
    (tmp_path / 'elsewhere.mcap').rename(bag / 'other.mcap')
    r = run_cli(bag, '--out', tmp_path / 'o')
    assert r.returncode == 2 and 'good_0.mcap' in r.stderr and 'is missing' in r.stderr
    assert 'MCAP' not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_bag_without_metadata_yaml_is_read_from_its_mcap(tmp_path, good):
    bag = good
    (bag / 'metadata.yaml').unlink()
    r = run_cli(bag, '--out', tmp_path / 'o')
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / 'o' / 'metrics.json').read_text())['samples'] == 3000


@pytest.mark.parametrize('value', ['-1', 'nan', 'inf', '0', 'four'])
def test_a_bad_window_is_refused(tmp_path, value, good):
    bag = good
    r = run_cli(bag, '--out', tmp_path / 'o', f'--window={value}')
    assert r.returncode == 2, r.stderr
    assert '--window' in r.stderr and value in r.stderr and 'Traceback' not in r.stderr


def test_out_pointing_at_an_existing_file_is_refused(tmp_path, good):
    bag = good
    (tmp_path / 'file').write_text('keep me')
    r = run_cli(bag, '--out', tmp_path / 'file')
    assert r.returncode == 2 and 'existing file' in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert (tmp_path / 'file').read_text() == 'keep me'


def test_window_check_names_the_value():
    with pytest.raises(an.BagInputError, match='got -2'):
        an.check_window(-2)
    assert an.check_window('2.5') == 2.5 and math.isfinite(an.check_window(1))


# -- how learning went -------------------------------------------------------------------------

def _learning_bag(path, n=12001, dt_ns=1_000_000):
    """12 s at 1 kHz: |z| = 0.1, 0.01, 0.001 m in the windows [0, 4), [4, 8), [8, 12] (along
    a direction that turns), and |W_i| ramping as i t."""
    stamps = np.arange(n, dtype=np.int64) * dt_ns
    t = stamps * 1e-9
    level = np.where(t < 4.0, 0.1, np.where(t < 8.0, 0.01, 0.001))
    x_ref = np.stack([0.2 + 0 * t, -np.cos(np.pi * t), np.sin(np.pi * t)], axis=1)
    u = np.stack([0.6 * np.cos(t), 0.8 * np.cos(t), np.sin(t)], axis=1)     # |u| = 1
    x = x_ref + level[:, None] * u
    wn = np.outer(t, [1.0, 2.0, 3.0])
    tau = np.ones((n, 3))
    write_bag(path, stamps, x, x_ref, tau, wn, in_effect=[(stamps[0], GAINS, 0)])
    return t, x, x_ref, wn


def test_learning_windows_give_the_late_rms_over_time_and_the_weight_norms(tmp_path):
    t, x, x_ref, wn = _learning_bag(tmp_path / 'b')
    r = run_cli(tmp_path / 'b', '--out', tmp_path / 'o')
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / 'o' / 'metrics.json').read_text())
    lg = m['learning']
    assert lg['window'] == 4.0
    assert np.allclose(lg['rms_z'], [0.1, 0.01, 0.001], rtol=1e-9, atol=0)
    # the last window is the late window of the metrics
    assert lg['rms_z'][-1] == pytest.approx(m['rms_z_total'], rel=1e-12)
    assert np.allclose(lg['t_end'], [3.999, 7.999, 12.0], atol=1e-9)
    assert np.allclose(lg['weight_norms'], [wn[3999], wn[7999], wn[12000]], rtol=1e-12)
    assert 'learning b: RMS |z| of each 4 s window, from the start [m]: 0.1, 0.01, 0.001 ' \
           '(first / last 100x); final |W_i| 12, 24, 36' in r.stdout
    assert (tmp_path / 'o' / 'learning.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert 'learning.png' in r.stdout


def test_the_learning_curve_is_the_rms_over_the_window_before_each_time(tmp_path):
    """The curve against a direct computation from the arrays, at every bin end."""
    t, x, x_ref, wn = _learning_bag(tmp_path / 'b')
    (_, s), = an._read(tmp_path / 'b', 2.0).items('b', '')
    c = s['learning']
    assert c['bin'] == 2.0 / 16 and c['t'].size == 12 * 8 + 1
    zz = np.sum((x - x_ref) ** 2, axis=1)
    k = np.floor(t / c['bin'] + 1e-9).astype(int)          # the bin of each sample
    for j, (te, v) in enumerate(zip(c['t'], c['rms_z'])):
        inside = (k <= j) & (k > j - 16)
        assert te == t[inside][-1]
        assert v == pytest.approx(np.sqrt(np.mean(zz[inside])), rel=1e-12)
    assert np.array_equal(c['weight_norms'][-1], wn[-1])


def test_a_long_run_merges_learning_bins_and_keeps_the_windows(tmp_path, monkeypatch):
    _learning_bag(tmp_path / 'b')
    ref = an._read(tmp_path / 'b', 4.0).items('b', '')[0][0]['learning']
    from ibnlf_ros.analysis import streaming
    monkeypatch.setattr(streaming.LearningCurve, 'MAX_BINS', 20)       # 12 s: 48 bins
    got = an._read(tmp_path / 'b', 4.0).items('b', '')[0][0]['learning']
    assert got['bin'] == 1.0                         # 0.25 s bins merged twice
    assert np.allclose(got['rms_z'], ref['rms_z'], rtol=1e-12) and \
        got['t_end'] == ref['t_end'] and got['weight_norms'] == ref['weight_norms']


def test_old_synthetic_bags_and_several_runs_still_analyse_with_the_learning_figure(tmp_path):
    stamps, x, x_ref, tau, wn = series(3000)
    write_bag(tmp_path / 'a', stamps, x, x_ref, tau, wn, in_effect=[(stamps[0], GAINS, 0)])
    write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn, params_topic='/unrelated')
    res = an.analyze([tmp_path / 'a', tmp_path / 'b'], tmp_path / 'o')
    assert len(res['items']) == 2
    for m in res['items']:
        assert len(m['learning']['rms_z']) == 1            # 3 s: one (short) window
        assert m['learning']['rms_z'][0] == pytest.approx(m['rms_z_total'], rel=1e-12)
    assert (tmp_path / 'o' / 'learning.png').stat().st_size > 20_000


# -- the two forms of the controller state ----------------------------------------------------

def _same_item(a, b):
    """Two metrics items equal to 1e-12 (the learning summary too)."""
    assert a.keys() == b.keys()
    assert_same_metrics({k: v for k, v in a.items() if k != 'learning'},
                        {k: v for k, v in b.items() if k != 'learning'})
    la, lb = a['learning'], b['learning']
    assert la.keys() == lb.keys()
    for k in la:
        assert np.allclose(np.asarray(la[k], float), np.asarray(lb[k], float), rtol=1e-12,
                           atol=1e-15, equal_nan=True), k


def test_a_bag_with_both_forms_gives_the_same_analysis_from_either(tmp_path, monkeypatch):
    """state_vector_topics on: the same run read from ~/controller_state and from the eight
    Vector3Stamped topics gives the same metrics, segments and figure data."""
    monkeypatch.setattr(an, 'BATCH', 1009)
    monkeypatch.setattr(an, 'FIGURE_BINS', 300)
    stamps, x, x_ref, tau, wn = series(5000)
    ie = [(stamps[0], GAINS, 0), (stamps[3000], dict(GAINS, kw=[1.0] * 3), 3004)]
    write_bag(tmp_path / 'b', stamps, x, x_ref, tau, wn, in_effect=ie, form='both')
    res = {f: an.analyze([tmp_path / 'b'], tmp_path / f, window=0.5, state_form=f)
           for f in ('message', 'vector3', 'auto')}
    assert [r['runs'][0]['state_form'] for r in res.values()] == ['message', 'vector3',
                                                                   'message']
    items = {f: r['items'] for f, r in res.items()}
    assert len(items['message']) == 2
    # equal but for the last bits of sums: the batches hold 1 message a sample in one form
    # and 5 in the other, so the streaming sums are added in other groupings
    for f in ('vector3', 'auto'):
        for a, b in zip(items['message'], items[f]):
            assert a.keys() == b.keys()
            _same_item(a, b)
    t = (stamps - stamps[0]) * 1e-9
    ref = metrics_of(t[:3000], x[:3000], x_ref[:3000], tau[:3000], wn[:3000], GAINS['kc'], 0.5)
    assert_same_metrics(items['message'][0], ref)
    docs = [json.loads((tmp_path / f / 'metrics.json').read_text())['runs'] for f in res]
    for runs in docs[1:]:
        for a, b in zip(docs[0], runs):
            _same_item(a, b)
    # the figure's data: the envelopes and learning curves of each segment
    series_of = {f: [s for _, s in an._read(tmp_path / 'b', 0.5, form=f).items('b', '')]
                 for f in ('message', 'vector3')}
    for a, b in zip(*series_of.values()):
        for k in ('t', 'x', 'x_ref', 'z', 'tau', 'weight_norms'):
            assert np.array_equal(a[k], b[k]), k          # min/max envelopes: no sums
        assert a['envelope'] and b['envelope'] and a['kc'].tolist() == b['kc'].tolist()
        for k in ('t', 'rms_z', 'weight_norms'):
            assert np.allclose(a['learning'][k], b['learning'][k], rtol=1e-12, atol=1e-15), k
    full = {f: an.load_run(tmp_path / 'b', state_form=f) for f in ('message', 'vector3')}
    for k in ('t_ns', 'x', 'x_ref', 'tau', 'weight_norms'):
        assert np.array_equal(full['message'][k], full['vector3'][k]), k
    assert np.array_equal(full['message']['t_ns'], stamps)


def _state_bag(path, raws, with_cmd=True, typ=JS):
    bag = BagWriter(Path(path)).open()
    bag.add_topic(TopicInfo(STATE, typ, msgdef(typ)))
    if with_cmd:
        bag.add_topic(TopicInfo('/effort_controller/commands', CMD, msgdef(CMD)))
    for k, raw in enumerate(raws):
        lt = WALL0 + k * 1_000_000
        bag.write(STATE, raw, lt)
        if with_cmd:
            bag.write('/effort_controller/commands', cmd(k * 1_000_000, [0.0] * 3), lt)
    bag.close()
    return path


@pytest.mark.parametrize('case, raws, words', [
    ('labels', [state(k * 1_000_000, np.zeros(24), labels=[f'v{i}' for i in range(24)])
                for k in range(5)],
     ["'v0'", "lack ['task_position.x'", 'expected the labels']),
    ('short', [state(k * 1_000_000, np.zeros(21), labels=STATE_LABELS[:21])
               for k in range(5)], ["lack ['barrier_margin.x'"]),
    ('repeated', [state(k * 1_000_000, np.zeros(24),
                        labels=('task_position.x',) * 2 + STATE_LABELS[2:]) for k in range(5)],
     ["repeat ['task_position.x']"]),
    ('velocity', [state(k * 1_000_000, np.zeros(24), velocity=np.zeros(24)) for k in range(5)],
     ['24 velocities', 'expected one position per name and no velocity']),
    ('changed', [state(0, np.zeros(24))] + [state(k * 1_000_000, np.zeros(24), labels=[
        lab.replace('task_', 'cartesian_') for lab in STATE_LABELS]) for k in range(1, 5)],
     ['two layouts in one run', 'cartesian_position.x']),
])
def test_a_foreign_or_bad_state_layout_is_refused_naming_what_was_seen(tmp_path, case, raws,
                                                                       words):
    bag = _state_bag(tmp_path / case, raws)
    r = run_cli(bag, '--out', tmp_path / 'o')
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and 'Traceback' not in r.stderr, r.stderr
    assert str(bag) in lines[0] and STATE in lines[0]
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_a_state_topic_of_another_type_is_refused_naming_the_type(tmp_path):
    bag = _state_bag(tmp_path / 'b', [vec(k * 1_000_000, [0.0, 0.0, 0.0]) for k in range(3)],
                     typ=VEC)
    with pytest.raises(an.BagInputError, match=r'controller_state is geometry_msgs/msg/'
                       r'Vector3Stamped; expected sensor_msgs/msg/JointState'):
        an.load_run(bag)
    # --state-form vector3 on a bag with only the new form: says what is missing
    stamps, x, x_ref, tau, wn = series(100)
    write_bag(tmp_path / 'm', stamps, x, x_ref, tau, wn, form='message')
    with pytest.raises(an.BagInputError, match=r"lacks the topics \['/ibnlf_controller/"
                       r"task_position'"):
        an.load_run(tmp_path / 'm', state_form='vector3')
    with pytest.raises(an.BagInputError, match=r"state form 'vectors'; expected one of"):
        an.load_run(tmp_path / 'm', state_form='vectors')


def test_a_bag_with_commands_but_no_state_names_both_forms(tmp_path):
    bag = BagWriter(tmp_path / 'b').open()
    bag.add_topic(TopicInfo('/effort_controller/commands', CMD, msgdef(CMD)))
    bag.write('/effort_controller/commands', cmd(0, [0.0] * 3), WALL0)
    bag.close()
    r = run_cli(tmp_path / 'b', '--out', tmp_path / 'o')
    assert r.returncode == 2
    assert f'neither {STATE} (sensor_msgs/msg/JointState) nor the older' in r.stderr, r.stderr
