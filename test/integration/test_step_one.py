"""engine.c's one-robot step (``ibnlf_step_one``, through ``offline.engine.one``), which the
controller node's compiled hot path runs, against ``IblfController.step`` (numpy), to 1e-9:
a few hundred random feasible states per scenario (paper, tuned, general, general-lattice),
with measured intervals of every kind (zero, negative, capped), parameter changes (gains, and
a new NN),
``reset_adaptation``, freezing and a discarded pending step in between. Every field the
node reads (tau, x, z, omega, tau_x, tau_unsaturated, weight norms, p_hat, barrier margin,
shortfall, saturated, violation, dt_capped) and the weights themselves are compared.
"""

import dataclasses

import numpy as np
import pytest

from ibnlf_ros.core.controller import IblfController
from ibnlf_ros.core.errors import ReferenceError_
from ibnlf_ros.core.kinematics import make_kinematics
from ibnlf_ros.core.weights import load_into, snapshot
from ibnlf_ros.offline.draws import sample_initial_states
from ibnlf_ros.offline.engine import clib as cengine
from ibnlf_ros.offline.engine.one import CompiledModel

pytestmark = pytest.mark.numeric

TOL = 1e-9
FIELDS = ('x', 'z', 'omega', 'tau_x', 'tau_unsaturated', 'weight_norms', 'p_hat',
          'barrier_margin', 'shortfall')


@pytest.fixture(scope='module', autouse=True)
def c_cache(tmp_path_factory):
    d = tmp_path_factory.mktemp('cengine-one-cache')
    mp = pytest.MonkeyPatch()
    mp.setenv('IBNLF_CACHE_DIR', str(d))
    mp.setattr(cengine, '_LIB', None)
    yield d
    mp.undo()


@pytest.fixture(scope='module')
def general():
    from ibnlf_ros.scenario import load_scenario
    return load_scenario('general')


@pytest.fixture(scope='module')
def lattice():
    from ibnlf_ros.scenario import load_scenario
    return load_scenario('general-lattice')


def close(a, b, what):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    err = np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b)), initial=0.0)
    assert err <= TOL, f'{what}: C {a.tolist()} vs numpy {b.tolist()} (rel err {err:.3g})'


def compare(sc, seed, n=300, freeze=None):
    """``freeze``: the adaptation_freeze to start with (None: the scenario's); from n / 4 to
    3 n / 4 the other one is in effect (a live change through set_params)."""
    rng = np.random.default_rng(seed)
    kin = make_kinematics('rrp')
    p = sc.controller_params
    if freeze is not None:
        p = dataclasses.replace(p, adaptation_freeze=freeze)
    ref = IblfController(p, kin)
    c = CompiledModel(p, kin)
    q0, _, _ = sample_initial_states(sc, n, seed, fill=0.95)
    kc = p.kc
    gains = dataclasses.replace(p, kz=p.kz * 1.3, kw=p.kw * 0.7, gamma=p.gamma * 0.5,
                                delta=p.delta * 2.0)
    other_nn = dataclasses.replace(p, nn=dataclasses.replace(p.nn, width=p.nn.width * 1.5))
    toggled = dataclasses.replace(gains, adaptation_freeze={'limits': 'brakes', 'brakes':
                                                            'limits'}[p.adaptation_freeze])
    events = {n // 6: 'gains', n // 4: 'toggle', n // 3: 'reset', n // 2: 'freeze',
              2 * n // 3: 'thaw', 3 * n // 4: 'nn', 5 * n // 6: 'discard', n - 20: 'load'}
    stats = dict(saturated=0, violation=0, capped=0, adapted=0)
    # samples after which no adaptation is pending though no limit bound, the box held and
    # nothing froze it: a brake acted under adaptation_freeze 'brakes'
    braked = {'limits': 0, 'brakes': 0}
    far = 0             # ... or the tracking error was adaptation_max_error or more
    for k in range(n):
        what = events.get(k)
        if what == 'gains':
            ref.set_params(gains)
            c.set_params(gains)
        elif what == 'toggle':
            ref.set_params(toggled)
            c.set_params(toggled)
        elif what == 'nn':
            ref.set_params(other_nn)
            c.set_params(other_nn)
        elif what == 'reset':
            ref.reset_adaptation()
            c.reset_adaptation()
        elif what in ('freeze', 'thaw'):
            ref.frozen = c.frozen = what == 'freeze'
        elif what == 'discard':
            ref.discard_pending()
            c.discard_pending()
        elif what == 'load':
            W, ph = snapshot(ref)
            W = W + rng.normal(0.0, 0.1, W.shape)
            load_into(ref, W, ph * 1.5)
            load_into(c, W, ph * 1.5)
        q = q0[k] + rng.normal(0.0, 0.02, 3)
        dq = rng.normal(0.0, 0.5, 3) * (8.0 if k % 5 == 0 else 1.0)
        xd = rng.uniform(-0.9, 0.9, 3) * kc
        if p.adaptation_max_error > 0.0 and k % 2:
            # every other reference next to the arm: inside adaptation_max_error there
            xd = np.clip(kin.fk(q) + rng.normal(0.0, 0.02, 3), -0.9 * kc, 0.9 * kc)
        dxd = rng.normal(0.0, 0.3, 3)
        ddxd = rng.normal(0.0, 1.0, 3)
        dt = rng.choice([0.001, 0.001, 0.001, 0.0, -0.001, 0.05, 0.0005])
        tau_r, d = ref.step(q, dq, xd, dxd, ddxd, dt)
        tau_c, o = c.step(q, dq, xd, dxd, ddxd, dt)
        close(tau_c, tau_r, f'tau at sample {k}')
        for f in FIELDS:
            if f == 'tau_unsaturated' and d.violation[0]:
                continue            # documented: the nominal effort only without violation
            close(getattr(o, f)[:], getattr(d, f)[0], f'{f} at sample {k}')
        assert bool(o.saturated) == bool(d.saturated[0]), k
        assert bool(o.violation) == bool(d.violation[0]), k
        assert bool(o.dt_capped) == bool(d.dt_capped), k
        close(o.adapted_dt, d.adapted_dt[0], f'adapted_dt at {k}')
        assert bool(c.state.active[0]) == bool(ref.state.active[0]), k
        if not (ref.state.active[0] or d.saturated[0] or d.violation[0] or ref.frozen):
            e = ref.params.adaptation_max_error
            if e > 0.0 and np.linalg.norm(d.z[0]) >= e:
                far += 1
            else:
                braked[ref.params.adaptation_freeze] += 1
        stats['saturated'] += bool(o.saturated)
        stats['violation'] += bool(o.violation)
        stats['capped'] += bool(o.dt_capped)
        stats['adapted'] += o.adapted_dt > 0.0
    close(c.state.W, ref.state.W, 'W at the end')
    close(c.state.p_hat, ref.state.p_hat, 'p_hat at the end')
    stats.update({f'braked_{k}': v for k, v in braked.items()}, far=far)
    return stats


@pytest.mark.parametrize('name,freeze', [('paper', None), ('tuned', None), ('general', None),
                                         ('tuned', 'brakes'), ('general', 'limits'),
                                         ('general-lattice', None),
                                         ('general-lattice', 'limits')])
def test_one_step_matches_the_numpy_step(name, freeze, paper, tuned, general, lattice):
    """Each scenario as its YAML says (general and general-lattice: adaptation_freeze brakes)
    and with the other adaptation_freeze first; either way the other one is in effect for half
    the samples. general is the regressor basis (one theta, adaptation_max_error 0.1),
    general-lattice the structured basis."""
    sc = {'paper': paper, 'tuned': tuned, 'general': general, 'general-lattice': lattice}[name]
    far = sc.controller_params.adaptation_max_error > 0.0
    stats = compare(sc, seed={'paper': 1, 'tuned': 2, 'general': 3, 'general-lattice': 3}[name],
                    n=600 if far else 300, freeze=freeze)
    # the draws reach the branches that matter: adaptation steps, capped gaps, and the
    # safety filter (a state held to numpy only in the quiet branch would prove little)
    assert stats['adapted'] > 50 and stats['capped'] > 10, stats
    assert stats['saturated'] + stats['violation'] > 5, stats
    # adaptation_freeze brakes froze where only a brake acted, and limits never did
    # (with adaptation_max_error most frozen samples are far from the reference: see below)
    assert stats['braked_brakes'] > (0 if far else 5) and stats['braked_limits'] == 0, stats
    # adaptation_max_error froze where only the tracking error was large (general)
    assert (stats['far'] > 5) == far, stats


def test_a_reference_outside_the_box_is_refused_and_changes_nothing(paper):
    kin = make_kinematics('rrp')
    p = paper.controller_params
    c = CompiledModel(p, kin)
    q = np.array([0.0, 1.2, 0.5])
    c.step(q, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0.001)
    W = c.state.W.copy()
    with pytest.raises(ReferenceError_, match='leaves the constraint set'):
        c.step(q, np.zeros(3), p.kc * np.array([1.0, 0.0, 0.0]), np.zeros(3), np.zeros(3),
               0.001)
    with pytest.raises(ValueError, match='finite'):
        c.step(q * np.nan, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0.001)
    np.testing.assert_array_equal(c.state.W, W)


def test_what_it_cannot_run_is_refused_by_name(paper):
    p = paper.controller_params
    with pytest.raises(ValueError, match='box_center'):
        CompiledModel(dataclasses.replace(p, box_center=np.array([0.1, 0.0, 0.0])),
                      make_kinematics('rrp'))
