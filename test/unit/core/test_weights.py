"""The weights file (ibnlf_ros.core.weights): an exact round trip, every kind of mismatch refused
with the difference named, corrupt, truncated and foreign files refused, and a controller
started from a saved snapshot commanding what the saved one commands."""

import json
import zipfile

import numpy as np
import pytest

from ibnlf_ros.core.baselines import make_law
from ibnlf_ros.core.kinematics import RRPKinematics, UrdfKinematics, read_urdf
from ibnlf_ros.core.weights import (
    WeightsFileError,
    WeightsMismatchError,
    differences,
    load_into,
    read_weights,
    snapshot,
    write_weights,
)
from ibnlf_ros.params.controller import controller_params_from, weights_identity
from ibnlf_ros.scenario import load_scenario

pytestmark = pytest.mark.numeric
RRP_URDF = 'package://ibnlf_ros/config/robots/rrp.urdf'
URDF_VALUES = {'robot': 'urdf', 'robot_description_file': RRP_URDF, 'base_frame': 'base_link',
               'tip_frame': 'link3', 'joints': [], 'effort_limit': [100.0] * 3}


def _identity(sc_or_values, kin=None, law=None):
    if hasattr(sc_or_values, 'controller'):
        sc = sc_or_values
        return weights_identity(sc.controller, sc.kinematics, law, sc.controller_params)
    return weights_identity(sc_or_values, kin or RRPKinematics(), law)


@pytest.fixture(scope='module')
def general():
    return load_scenario('general')


@pytest.fixture(scope='module')
def lattice():
    return load_scenario('general-lattice')


def _random_weights(identity, seed=0):
    rng = np.random.default_rng(seed)
    l_ = identity['basis']['features']
    return rng.normal(size=(3, l_)) * 10.0 ** rng.uniform(-300, 300, (3, l_)), \
        rng.uniform(0.0, 5.0, 3)


@pytest.mark.parametrize('name', ['tuned', 'general', 'general-lattice', 'paper'])
def test_round_trip_is_exact(tmp_path, name):
    sc = load_scenario(name)
    ident = _identity(sc)
    W, p = _random_weights(ident)
    W[0, 0], W[1, 1] = 5e-324, -0.0                  # a subnormal and a negative zero
    path = write_weights(tmp_path / 'w.npz', W, p, ident, info={'scenario': name})
    got = read_weights(path, ident)
    assert got.W.tobytes() == W.tobytes() and got.p_hat.tobytes() == p.tobytes()
    assert got.identity == ident and got.info == {'scenario': name}
    assert not got.W.flags.writeable
    assert [f.name for f in tmp_path.iterdir()] == ['w.npz']       # no temporary left


def test_the_file_is_a_plain_npz_readable_without_pickle(tmp_path, tuned):
    ident = _identity(tuned)
    W, p = _random_weights(ident)
    write_weights(tmp_path / 'w.npz', W, p, ident)
    with np.load(tmp_path / 'w.npz', allow_pickle=False) as z:   # an independent reader
        assert sorted(z.files) == ['W', 'meta', 'p_hat']
        meta = json.loads(str(z['meta']))
        assert np.array_equal(z['W'], W)
    assert meta['format'] == 'ibnlf_ros.weights' and meta['version'] == 1
    assert meta['identity']['basis']['nodes'] == 400
    assert meta['identity']['kinematics'] == {'model': 'rrp', 'l1': 0.3}


def _refused(tmp_path, saved_identity, expected_identity):
    W, p = _random_weights(saved_identity)
    write_weights(tmp_path / 'w.npz', W, p, saved_identity)
    with pytest.raises(WeightsMismatchError, match='belongs to another controller, not '
                       'loaded') as e:
        read_weights(tmp_path / 'w.npz', expected_identity)
    return e.value


@pytest.mark.parametrize('change,key,seen,expected', [
    ({'law': 'blf'}, 'law', '"iblf"', '"blf"'),
    ({'joints': ['a1', 'a2', 'a3']}, 'joints', '["joint1", "joint2", "joint3"]',
     '["a1", "a2", "a3"]'),
    ({'box_center': [0.0, 0.1, 0.0]}, 'box_center', '[0.0, 0.0, 0.0]', '[0.0, 0.1, 0.0]'),
    ({'nn.width': 0.07}, 'basis.width', '0.06', '0.07'),
    ({'nn.nodes': 441}, 'basis.nodes', '400', '441'),
    ({'nn.centers': 'halton'}, 'basis.centers', '"grid"', '"halton"'),
    ({'nn.input_scale': [0.0, 1.0, 2.0] + [0.0] * 9}, 'basis.input_scale',
     '[0.0, 1.0, 1.0, 0.0', '[0.0, 1.0, 2.0, 0.0'),
    ({'nn.range_high': [1.3] * 12}, 'basis.range_high', '[1.2,', '[1.3,'),
])
def test_each_mismatch_is_refused_naming_the_value_seen_and_expected(tmp_path, tuned, change,
                                                                    key, seen, expected):
    saved = _identity(tuned)
    values = dict(tuned.controller, **change)
    exp = _identity(values, law=change.get('law', 'iblf'))
    err = _refused(tmp_path, saved, exp)
    keys = [k for k, _, _ in err.differences]
    assert key in keys
    msg = str(err)
    part = msg[msg.index(f'{key}: '):]
    assert part.startswith(f'{key}: file {seen}') and f', expected {expected}' in part, msg
    if key in ('law', 'joints', 'box_center', 'basis.width'):
        assert keys == [key]            # only what changed is named
    if change == {'nn.nodes': 441}:     # 441 = 21^2 nodes: the length of S changes too
        assert {'basis.features', 'basis.nodes', 'basis.centres_sha256'} <= set(keys)


def test_a_structured_preset_refuses_the_weights_of_an_rbf_preset(tmp_path, tuned, lattice):
    err = _refused(tmp_path, _identity(tuned), _identity(lattice))
    d = {k: (a, b) for k, a, b in err.differences}
    assert d['basis.basis'] == ('rbf', 'structured')
    assert d['basis.features'] == (400, 6897)
    assert d['basis.lattice'] == (None, [3, 11, 11]) and d['basis.nodes'] == (400, None)
    assert 'basis.basis: file "rbf", expected "structured"' in str(err)
    assert 'basis.lattice: file (none), expected [3, 11, 11]' in str(err)
    # and the other way round
    err = _refused(tmp_path, _identity(lattice), _identity(tuned))
    assert 'basis.basis: file "structured", expected "rbf"' in str(err)


def test_general_refuses_the_weights_of_general_before_2026_12_25(tmp_path, general, lattice):
    """A weights file saved with general's lattice (now general-lattice) is refused by
    today's general, the regressor basis, naming the basis and its length."""
    err = _refused(tmp_path, _identity(lattice), _identity(general))
    d = {k: (a, b) for k, a, b in err.differences}
    assert d['basis.basis'] == ('structured', 'regressor_shared')
    assert d['basis.features'] == (6897, 11)
    assert 'basis.basis: file "structured", expected "regressor_shared"' in str(err)


@pytest.mark.parametrize('change,key', [
    ({'nn.lattice': [3, 9, 9]}, 'basis.lattice'),
    ({'nn.lattice_low': [-0.25, -1.2, -1.3]}, 'basis.lattice_low'),
    ({'nn.lattice_width': 1.5}, 'basis.lattice_width'),
    ({'nn.velocity_scale': 2.0}, 'basis.velocity_scale'),
    ({'nn.acceleration_scale': 5.0}, 'basis.acceleration_scale'),
    ({'nn.friction_width': 0.05}, 'basis.friction_width'),
    ({'nn.factor_limit': 0.0}, 'basis.factor_limit'),
])
def test_a_structured_layout_change_is_refused(tmp_path, lattice, change, key):
    values = dict(lattice.controller, **change)
    err = _refused(tmp_path, _identity(lattice), _identity(values))
    keys = [k for k, _, _ in err.differences]
    assert keys == [key] or (key == 'basis.lattice' and keys == ['basis.features', key])
    name = key.replace('basis.', 'nn.')
    seen, expected = json.dumps(lattice.controller[name]), json.dumps(change[name])
    assert f'{key}: file {seen}, expected {expected}' in str(err)


def test_another_kinematic_model_is_refused(tmp_path, tuned):
    """The RRP arm by l1; a URDF model by its text: an edited URDF is another model."""
    saved = _identity(tuned)
    ctrl = dict(tuned.controller)
    p = controller_params_from(ctrl)
    from ibnlf_ros.core.weights import identity_of
    err = _refused(tmp_path, saved, identity_of(p, RRPKinematics(l1=0.35), 'iblf',
                                                ['joint1', 'joint2', 'joint3']))
    assert [k for k, _, _ in err.differences] == ['kinematics.l1']
    assert 'kinematics.l1: file 0.3, expected 0.35' in str(err)
    text = read_urdf('', RRP_URDF)
    kin = UrdfKinematics(text, 'base_link', 'link3')
    edited = UrdfKinematics(text.replace('<robot', '<!-- edited -->\n<robot', 1),
                            'base_link', 'link3')
    urdf = _identity(dict(tuned.controller, **URDF_VALUES), kin)
    assert urdf['kinematics']['model'] == 'urdf'
    err = _refused(tmp_path, urdf, _identity(dict(tuned.controller, **URDF_VALUES), edited))
    assert [k for k, _, _ in err.differences] == ['kinematics.urdf_sha256']
    # the RRP arm as a URDF is not the hand-written model: refused too, naming the model
    err = _refused(tmp_path, saved, urdf)
    assert 'kinematics.model: file "rrp", expected "urdf"' in str(err)


def test_differences_compare_exact_values_and_types():
    assert differences({'a': 1, 'b': [1.0, 2.0]}, {'a': 1.0, 'b': [1.0, 2.0]}) == []
    assert differences({'a': True}, {'a': 1}) == [('a', True, 1)]
    assert differences({'a': 0.1 + 0.2}, {'a': 0.3}) == [('a', 0.1 + 0.2, 0.3)]
    assert differences({'x': {'y': 1}}, {'x': {'y': 1, 'z': 2}}) == [('x.z', None, 2)]


def _saved(tmp_path, tuned):
    ident = _identity(tuned)
    W, p = _random_weights(ident)
    return write_weights(tmp_path / 'w.npz', W, p, ident), ident, W, p


def test_a_truncated_file_is_refused(tmp_path, tuned):
    path, ident, _, _ = _saved(tmp_path, tuned)
    data = path.read_bytes()
    for cut in (0, 10, len(data) // 2, len(data) - 30):
        bad = tmp_path / f'cut{cut}.npz'
        bad.write_bytes(data[:cut])
        with pytest.raises(WeightsFileError, match='not a readable weights file'):
            read_weights(bad, ident)


def test_a_flipped_byte_is_refused(tmp_path, tuned):
    path, ident, W, _ = _saved(tmp_path, tuned)
    data = bytearray(path.read_bytes())
    i = bytes(data).index(W[1].tobytes()[:16])      # inside the stored W
    data[i + 3] ^= 0x40
    path.write_bytes(bytes(data))
    with pytest.raises(WeightsFileError, match='not a readable weights file.*CRC'):
        read_weights(path, ident)


def test_arrays_edited_behind_the_digest_are_refused(tmp_path, tuned):
    path, ident, W, p = _saved(tmp_path, tuned)
    with np.load(path, allow_pickle=False) as z:
        meta = z['meta']
    with open(tmp_path / 'edited.npz', 'wb') as f:     # a consistent zip, other numbers
        np.savez(f, meta=meta, W=W + 1.0, p_hat=p)
    with pytest.raises(WeightsFileError, match='do not match their recorded SHA-256'):
        read_weights(tmp_path / 'edited.npz', ident)


def _npz(path, **arrays):
    with open(path, 'wb') as f:
        np.savez(f, **arrays)
    return path


def test_foreign_files_are_refused_with_what_they_hold(tmp_path, tuned):
    ident = _identity(tuned)
    run = _npz(tmp_path / 'run.npz', t=np.zeros(3), z=np.zeros((3, 3)))
    with pytest.raises(WeightsFileError, match=r"not an ibnlf_ros weights file: it holds "
                       r"the arrays \['t', 'z'\], expected \['meta', 'W', 'p_hat'\]"):
        read_weights(run, ident)
    text = tmp_path / 'weights.yaml'
    text.write_text('W: [1, 2, 3]\n')
    with pytest.raises(WeightsFileError, match='not a readable weights file'):
        read_weights(text, ident)
    other = _npz(tmp_path / 'o.npz', meta=np.array(json.dumps({'format': 'other'})),
                 W=np.zeros((3, 400)), p_hat=np.zeros(3))
    with pytest.raises(WeightsFileError, match="format 'other', expected 'ibnlf_ros.weights'"):
        read_weights(other, ident)
    newer = _npz(tmp_path / 'n.npz', meta=np.array(json.dumps(
        {'format': 'ibnlf_ros.weights', 'version': 2, 'identity': ident})),
        W=np.zeros((3, 400)), p_hat=np.zeros(3))
    with pytest.raises(WeightsFileError, match='format version 2; this reads version 1'):
        read_weights(newer, ident)
    pickled = _npz(tmp_path / 'p.npz', meta=np.array([{'format': 'x'}], dtype=object),
                   W=np.zeros((3, 400)), p_hat=np.zeros(3))
    with pytest.raises(WeightsFileError, match='not a readable weights file.*pickle'):
        read_weights(pickled, ident)
    with pytest.raises(WeightsFileError, match='no such file'):
        read_weights(tmp_path / 'missing.npz', ident)


def test_wrong_shapes_and_non_finite_weights_are_refused(tmp_path, tuned):
    ident = _identity(tuned)
    with pytest.raises(WeightsFileError, match=r'W must be float64 of shape \(3, 400\), got '
                       r'float64 \(3, 399\)'):
        write_weights(tmp_path / 'w.npz', np.zeros((3, 399)), np.zeros(3), ident)
    W = np.zeros((3, 400))
    W[2, 7] = np.nan
    with pytest.raises(WeightsFileError, match='W must be finite, it holds 1 NaN or inf'):
        write_weights(tmp_path / 'w.npz', W, np.zeros(3), ident)
    with pytest.raises(WeightsFileError, match=r'p_hat must be >= 0'):
        write_weights(tmp_path / 'w.npz', np.zeros((3, 400)), [0.1, -0.1, 0.0], ident)
    assert not (tmp_path / 'w.npz').exists()
    # a file with a W that does not fit the recorded basis
    bad = _npz(tmp_path / 'b.npz', meta=np.array(json.dumps(
        {'format': 'ibnlf_ros.weights', 'version': 1, 'identity': ident})),
        W=np.zeros((3, 12)), p_hat=np.zeros(3))
    with pytest.raises(WeightsFileError, match=r'W must be float64 of shape \(3, 400\)'):
        read_weights(bad, ident)


@pytest.mark.parametrize('name', ['tuned', 'general', 'general-lattice'])
def test_a_controller_started_from_a_snapshot_commands_what_the_saved_one_commands(
        tmp_path, name):
    sc = load_scenario(name)
    p = sc.controller_params
    kin = sc.kinematics
    a = make_law('iblf', p, kin)
    q = kin.ik(np.array([0.2, 0.7, 0.6]))
    t = 0.0
    for k in range(300):                     # learn something on a moving reference
        t = k * 1e-3
        xd = np.array([0.2, 0.7 + 0.1 * np.sin(3 * t), 0.6 + 0.1 * np.cos(3 * t)])
        a.step(q + 0.01 * np.sin(5 * t), [0.1, -0.2, 0.05], xd, [0.0, 0.3, 0.0],
               [0.0, 0.0, 0.9], 1e-3 if k else 0.0)
    W, ph = snapshot(a)
    assert np.linalg.norm(W) > 0.0
    ident = _identity(sc)
    saved = read_weights(write_weights(tmp_path / 'w.npz', W, ph, ident), ident)
    b = make_law('iblf', p, kin)
    load_into(b, saved.W, saved.p_hat)
    c = make_law('iblf', p, kin, batch=2)     # a batch: every robot starts from them
    load_into(c, saved.W, saved.p_hat)
    assert not b.state.active.any() and not c.state.active.any()
    args = (q, [0.2, 0.1, -0.1], [0.2, 0.75, 0.55], [0.0, 0.1, 0.2], [0.0, 0.5, 0.0])
    ta, da = a.step(*args, 0.0)              # dt = 0: no adaptation step on either side
    tb, db = b.step(*args, 0.0)
    tc, _ = c.step(np.tile(q, (2, 1)), *args[1:], 0.0)
    assert np.array_equal(tb, ta) and np.array_equal(db.weight_norms, da.weight_norms)
    # the batch path evaluates the same law with array arithmetic: equal to rounding
    assert np.allclose(tc, ta, rtol=1e-12, atol=1e-9)


def test_load_into_refuses_a_shape_that_is_not_the_laws(tuned):
    law = make_law('iblf', tuned.controller_params, tuned.kinematics)
    with pytest.raises(ValueError, match=r'W must have shape \(3, 400\) or \(1, 3, 400\), got '
                       r'\(3, 512\)'):
        load_into(law, np.zeros((3, 512)), np.zeros(3))


def test_the_zip_holds_only_npy_members(tmp_path, tuned):
    path, _, _, _ = _saved(tmp_path, tuned)
    with zipfile.ZipFile(path) as z:
        assert sorted(z.namelist()) == ['W.npy', 'meta.npy', 'p_hat.npy']
