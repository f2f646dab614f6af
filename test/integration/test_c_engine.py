"""The C engine (``ibnlf_ros/offline/engine/engine.c`` through ``clib``) against the numpy
reference, to 1e-9, plus the build: the library is named by a hash of its source (a changed
source builds a new one), a missing compiler is an error naming it, and an installed package
carries its library and compiles nothing. These tests do not skip: without a C compiler they
fail (``.ci/run`` installs gcc where it can). The first test builds the library into a
per-session cache (about 1 s): the source tree has no packaged library.
"""

import dataclasses

import numpy as np
import pytest
from engine_check import KEYS, agree

from ibnlf_ros.offline.draws import (
    draw_feasible,
    sample_initial_states,
    step_disturbance,
    with_limits,
)
from ibnlf_ros.offline.engine import clib as cengine
from ibnlf_ros.offline.engine.batch import factor_centres, simulate_batch_fast
from ibnlf_ros.offline.simulate import simulate, simulate_batch

pytestmark = pytest.mark.numeric        # against the numpy path, whatever its kernels


@pytest.fixture(scope='module', autouse=True)
def c_cache(tmp_path_factory):
    """A private build cache: the tests build the library themselves, never reuse a stale one."""
    d = tmp_path_factory.mktemp('cengine-cache')
    mp = pytest.MonkeyPatch()
    mp.setenv('IBNLF_CACHE_DIR', str(d))
    mp.setattr(cengine, '_LIB', None)
    yield d
    mp.undo()


def test_paper_one_robot_matches_the_numpy_path(paper):
    sc = paper.with_duration(2.0)
    a, b = simulate(sc), simulate(sc, engine='c')
    agree(a, b)
    assert np.array_equal(a['t'], b['t']) and np.array_equal(a['kc'], b['kc'])


def batch_agrees(sc, seed: int, track: int) -> None:
    """20 robots from seeded random starts: the engine's batch equals the numpy batch."""
    q0, payload, _ = sample_initial_states(sc, 20, seed=seed)
    args = (sc, q0, np.zeros_like(q0), payload)
    a = simulate_batch(*args, track=track)
    b = simulate_batch_fast(*args, track=track, engine='c')
    agree(a, b)
    assert np.allclose(a['summary']['track_x'], b['summary']['track_x'], rtol=0, atol=1e-9)
    return a


def test_tuned_batch_from_random_starts_matches_the_numpy_path(tuned):
    """Grid layout (the factored product over distinct centres), 20 robots: two threads."""
    batch_agrees(tuned.with_duration(0.3), seed=4, track=7)


def test_under_limits_noise_and_disturbances_with_the_safety_filter_acting(tuned):
    """The study's setting: effort limits of 30, noise, step disturbances; the brake, the
    allocation and the push-back all act (checked on the reference run): ten times the
    promised disturbance pushes some runs out of the box."""
    sc = with_limits(tuned, 30.0, (1e-4, 1e-3), 0.6, seed=2)
    draws = draw_feasible(sc.with_duration(1.0), 4, seed=2)
    d = 10.0 * draws['d']                                  # beyond the promise, on purpose
    args = (sc, draws['q0'], np.zeros_like(draws['q0']), draws['payload'])
    a = simulate_batch(*args, disturbance=step_disturbance(d, draws['t_on'], draws['t_off']),
                       track=1)
    b = simulate_batch_fast(*args, step_disturbance=(d, draws['t_on'], draws['t_off']),
                            track=1, engine='c')
    assert np.count_nonzero(a['saturated']) > 50 and np.max(a['shortfall']) > 0.0
    assert np.count_nonzero(a['violation']) > 0                  # the push-back acted
    agree(a, b)


def test_the_distance_form_of_the_layer_matches_too(tuned):
    """Random centres: no factoring (one exp per node), the |a - b|^2 form of RBFNetwork."""
    ctrl = dict(tuned.controller, **{'nn.centers': 'random', 'nn.nodes': 64})
    sc = type(tuned)(tuned.name, tuned.path, 0.3, ctrl, tuned.plant, tuned.reference)
    assert not factor_centres(sc.controller_params.nn.make_centers(), np.arange(12))[0]
    agree(simulate_batch(sc, batch=2), simulate_batch_fast(sc, batch=2, engine='c'))


@pytest.fixture(scope='module')
def general():
    from ibnlf_ros.scenario import load_scenario
    return load_scenario('general')


@pytest.fixture(scope='module')
def lattice():
    from ibnlf_ros.scenario import load_scenario
    return load_scenario('general-lattice')


def test_lattice_one_robot_from_the_paper_start_matches_the_numpy_path(lattice):
    """The structured basis (nn.basis structured, general-lattice): the paper's start is far
    from the reference, so the start transient saturates (the allocation acts) while W
    learns."""
    from ibnlf_ros.offline.simulate import choose_engine
    assert choose_engine(lattice)[0] == 'c'                 # auto picks the compiled engine
    sc = lattice.with_duration(0.6)
    a, b = simulate(sc), simulate(sc, engine='c')
    assert np.count_nonzero(a['saturated']) > 10 and np.max(a['weight_norms']) > 1.0
    agree(a, b)


def test_lattice_batch_from_random_starts_matches_the_numpy_path(lattice):
    """20 robots (two threads) on the numpy path's batched basis (``direct``)."""
    batch_agrees(lattice.with_duration(0.2), seed=5, track=3)


def test_general_one_robot_from_the_paper_start_matches_the_numpy_path(general):
    """The regressor basis with one theta (nn.basis regressor_shared, general): from the
    paper's start the tracking error is above adaptation_max_error for the first 0.4 s (no
    adaptation), then theta learns; the numpy path's one robot takes RegressorBasis._one."""
    from ibnlf_ros.offline.simulate import choose_engine
    assert general.controller_params.nn.basis == 'regressor_shared'
    assert choose_engine(general)[0] == 'c'                 # auto picks the compiled engine
    sc = general.with_duration(1.0)
    a, b = simulate(sc), simulate(sc, engine='c')
    far = np.linalg.norm(a['z'], axis=-1) >= general.controller_params.adaptation_max_error
    assert far[:100].all() and not far[-100:].any()          # the freeze acted, then not
    assert a['weight_norms'][100, 0] == 0.0 and a['weight_norms'][-1, 0] > 1.0
    agree(a, b)


def _adapting(general):
    """general adapting at any error: from random starts ||z|| stays above its
    adaptation_max_error of 0.1 m, which would leave W at 0 and the regressor untested."""
    return dataclasses.replace(general, controller=dict(general.controller,
                                                        adaptation_max_error=0.0))


def test_general_batch_from_random_starts_matches_the_numpy_path(general):
    """20 robots (two threads) on the numpy path's batched regressor (``np.linalg``), the
    weights adapting (the one-robot test above has the error freeze act). 0.1 s: the loop
    grows rounding differences fast here, numpy's own batched and one-robot paths (LAPACK
    against the adjugate) are 4e-5 N apart after 0.2 s on robot 14."""
    a = batch_agrees(_adapting(general).with_duration(0.1), seed=5, track=3)
    assert np.min(np.max(a['weight_norms'], axis=0)) > 1.0      # every robot learned


@pytest.mark.parametrize('name', ['general', 'general-lattice'])
def test_general_under_limits_and_noise_matches_the_numpy_path(name, general, lattice):
    """Limits of 30 and measurement noise (the Coulomb factors tanh(dq / eps_f) see the
    noisy joint velocities), with step disturbances that push some runs out of the box; the
    weights adapt where no limit or brake stops them."""
    sc = with_limits({'general': _adapting(general), 'general-lattice': lattice}[name], 30.0,
                     (1e-4, 1e-3), 0.4, seed=3)
    draws = draw_feasible(sc.with_duration(1.0), 3, seed=3)
    d = 10.0 * draws['d']
    args = (sc, draws['q0'], np.zeros_like(draws['q0']), draws['payload'])
    a = simulate_batch(*args, disturbance=step_disturbance(d, draws['t_on'], draws['t_off']))
    b = simulate_batch_fast(*args, step_disturbance=(d, draws['t_on'], draws['t_off']),
                            engine='c')
    assert np.count_nonzero(a['saturated']) > 20 and np.max(a['shortfall']) > 0.0
    assert np.max(a['weight_norms']) > 0.1
    agree(a, b)


@pytest.mark.parametrize('name', ['tuned', 'general-lattice'])
def test_adaptation_freeze_brakes_matches_the_numpy_path_where_the_brakes_act(
        name, tuned, lattice):
    """adaptation_freeze brakes (IblfParams.freeze_on_brake) in the safety study's setting:
    limits of 100, noise, the promised disturbances, from rest. The brakes act where no limit
    binds, so the weights differ from those of adaptation_freeze limits (the option acted:
    numpy against numpy), and the C engine equals the numpy path to 1e-9 (the RBF network of
    tuned, the structured basis of general-lattice)."""
    base = {'tuned': tuned, 'general-lattice': lattice}[name]
    runs = {}
    for mode in ('limits', 'brakes'):
        sc = with_limits(dataclasses.replace(base, controller=dict(
            base.controller, adaptation_freeze=mode)), 100.0, (1e-4, 1e-3), 0.3, seed=7)
        assert sc.controller_params.adaptation_freeze == mode
        draws = draw_feasible(sc.with_duration(1.0), 3, seed=7)
        steps = (draws['d'], draws['t_on'], draws['t_off'])
        args = (sc, draws['q0'], np.zeros_like(draws['q0']), draws['payload'])
        runs[mode] = simulate_batch(*args, disturbance=step_disturbance(*steps))
    c = simulate_batch_fast(*args, step_disturbance=steps, engine='c')
    agree(runs['brakes'], c)
    on, off = runs['brakes']['weight_norms'], runs['limits']['weight_norms']
    # the option acted: |W_i| differ by 24 % (tuned) and 29 % (general-lattice) of their largest
    assert np.max(np.abs(on - off)) > 0.05 * np.max(np.abs(off)), name


def test_the_ctypes_records_are_laid_out_as_the_c_structs():
    """sizeof, field names in order, offsetof and sizeof of every field, from the compiler."""
    import ctypes
    lib = cengine.library()
    for record, cls in enumerate(cengine.RECORDS):
        size, fields = cengine.c_layout(record, lib)
        assert ctypes.sizeof(cls) == size, cls.__name__
        assert [(name, getattr(cls, name).offset, getattr(cls, name).size)
                for name, _ in cls._fields_] == fields, cls.__name__
        assert cengine.layout_mismatches(cls, lib) == []
    assert cengine.c_layout(len(cengine.RECORDS), lib) == (0, [])     # no record beyond


def test_a_record_out_of_step_with_c_is_caught(monkeypatch):
    """A field reordered, retyped or missing on the ctypes side is named (a narrower last
    field that the padding hides from sizeof by its own size); library() refuses a library
    whose records disagree."""
    import ctypes
    lib = cengine.library()
    P = cengine.PlantParams
    swapped = [P._fields_[1], P._fields_[0], *P._fields_[2:]]
    narrow = [(n, ctypes.c_int32 if n == 'substeps' else t) for n, t in P._fields_]
    single = [(n, ctypes.c_float if n == 'g' else t) for n, t in P._fields_]
    short = P._fields_[:-1]
    for fields, what in ((swapped, "PlantParams: fields ['I1', 'm2'"),
                         (narrow, 'PlantParams.substeps: offset 96 size 4 in ctypes, offset 96 '
                                  'size 8 in C'),
                         (single, 'PlantParams.g: offset 56 size 4'),
                         (short, 'PlantParams: sizeof 96 in ctypes, 104 in C')):
        wrong = type('PlantParams', (ctypes.Structure,), {'_fields_': fields})
        bad = cengine.layout_mismatches(wrong, lib, record=1)
        assert any(what in m for m in bad), bad
    wrong = type('PlantParams', (ctypes.Structure,), {'_fields_': swapped})
    monkeypatch.setattr(cengine, 'RECORDS', (cengine.IblfParams, wrong, cengine.RbfLayout))
    monkeypatch.setattr(cengine, '_LIB', None)
    with pytest.raises(cengine.LayoutError, match=r"does not lay out its records .* "
                                                  r"PlantParams: fields \['I1', 'm2'"):
        cengine.library()
    monkeypatch.setattr(cengine, '_LIB', None)


def test_records_are_filled_by_name_every_field_once():
    with pytest.raises(TypeError, match=r"missing \['substeps'\], not fields \['substep'\]"):
        cengine.PlantParams.of(m2=1, I1=1, I2=1, l1=1, fv=0, fc=0, eps=1, g=9.8, dt=1e-3,
                               effort_limit=10.0, substep=4)
    r = cengine.PlantParams.of(m2=1, I1=2, I2=3, l1=4, fv=5, fc=6, eps=7, g=8, dt=9,
                               effort_limit=[10, 11, 12], substeps=4)
    assert (r.l1, list(r.effort_limit), r.substeps) == (4.0, [10.0, 11.0, 12.0], 4)
    c = np.zeros(2)
    r = cengine.StructuredLayout.of(lattice=[2, 3, 4], centres_x1=c, centres_x2=c,
                                    centres_x3=c, inv_width=[1, 2, 3], inv_acceleration=0.1,
                                    inv_velocity=1, inv_friction=50, factor_limit=3,
                                    n_joints=3, factors=19, size=456)
    assert (list(r.lattice), list(r.inv_width), r.size) == ([2, 3, 4], [1.0, 2.0, 3.0], 456)


def test_what_it_does_not_support_is_refused_by_name(paper):
    with pytest.raises(NotImplementedError, match="law iblf only, got 'pd'"):
        simulate_batch_fast(paper, law='pd', engine='c')
    with pytest.raises(NotImplementedError, match='no lost states or delays'):
        simulate_batch_fast(paper, delay_steps=2, engine='c')
    with pytest.raises(ValueError, match="got 'fortran'"):
        simulate_batch_fast(paper, engine='fortran')
    moved = type(paper)(paper.name, paper.path, 0.01,
                        dict(paper.controller, box_center=[0.0, 0.05, 0.0]), paper.plant,
                        paper.reference)
    with pytest.raises(NotImplementedError, match=r'centred at the origin, got box_center '
                                                  r'\[0.0, 0.05, 0.0\]'):
        simulate_batch_fast(moved, engine='c')
    for basis in ('regressor', 'regressor_axes'):      # of the regressor bases, shared only
        other = type(paper)(paper.name, paper.path, 0.01, dict(paper.controller, **{
            'nn.basis': basis, 'nn.velocity_scale': 1.0, 'nn.acceleration_scale': 3.0}),
            paper.plant, paper.reference)
        with pytest.raises(NotImplementedError, match=f'no nn.basis {basis} .*runs '
                                                      'regressor_shared'):
            simulate_batch_fast(other, engine='c')


def test_a_changed_source_builds_a_new_library(tmp_path, monkeypatch):
    src = cengine.SOURCE.read_bytes()
    monkeypatch.setenv('IBNLF_CACHE_DIR', str(tmp_path))
    p1 = cengine.library_path(src)
    changed = src + b'\n/* changed */\n'
    p2 = cengine.library_path(changed)
    assert p1 != p2 and p1.parent == p2.parent == tmp_path
    cengine.build(changed, p2)
    assert p2.is_file() and not p1.exists()
    assert not list(tmp_path.glob('.ibnlf-engine-*'))           # no temporary left behind
    # the flags are part of the name too
    monkeypatch.setattr(cengine, 'FLAGS', cengine.FLAGS + ('-g',))
    assert cengine.library_path(src) != p1
    # and library() builds what is missing, into the cache directory
    monkeypatch.setattr(cengine, 'FLAGS', cengine.FLAGS[:-1])
    monkeypatch.setattr(cengine, '_LIB', None)
    lib = cengine.library()
    assert p1.is_file() and hasattr(lib, 'ibnlf_block')


def test_a_missing_compiler_is_an_error_naming_it(tmp_path, monkeypatch, paper):
    monkeypatch.setenv('IBNLF_CACHE_DIR', str(tmp_path))       # nothing built here yet
    monkeypatch.setenv('IBNLF_CC', str(tmp_path / 'no-such-cc'))
    monkeypatch.setattr(cengine, '_LIB', None)
    assert not cengine.available()
    with pytest.raises(cengine.CompilerNotFoundError, match='no-such-cc.*IBNLF_CC.*gcc'):
        simulate_batch_fast(paper.with_duration(0.01), engine='c')
    monkeypatch.setattr(cengine, '_LIB', None)


def test_a_compiler_error_names_the_status(tmp_path, monkeypatch):
    monkeypatch.setenv('IBNLF_CACHE_DIR', str(tmp_path))
    with pytest.raises(cengine.CompileError, match='exited with status 1, expected 0'):
        cengine.build(b'this is not C', tmp_path / 'bad.so')
    assert not list(tmp_path.iterdir())


def test_numba_the_removed_engine_s_name_runs_the_c_engine(paper):
    sc = paper.with_duration(0.05)
    a, b = simulate(sc, engine='c'), simulate(sc, engine='numba')
    for k in KEYS + ('violation', 'saturated'):
        assert np.array_equal(a[k], b[k]), k


def test_study_chunks_on_the_c_engine_match_the_numpy_path():
    from ibnlf_ros.offline.study import StudySpec, run_chunk
    base = dict(scenario='tuned', runs=3, chunk=3, duration=0.3, limit=30.0)
    a = run_chunk(StudySpec(**base), 'iblf', 0)
    b = run_chunk(StudySpec(**base, compiled='c'), 'iblf', 0)
    assert a.keys() == b.keys()
    for k in a:
        if k != 'step_seconds':
            assert np.allclose(a[k], b[k], rtol=1e-9, atol=1e-12), k
    with pytest.raises(ValueError, match="'numba' or 'c', got 'fortran'"):
        StudySpec(**base, compiled='fortran')


def test_a_column_major_or_misshapen_start_is_read_right_or_refused(tuned):
    """The kernels index raw C-ordered memory: a Fortran-ordered q0 must give the same run."""
    sc = tuned.with_duration(0.05)
    q0, payload, _ = sample_initial_states(sc, 3, seed=4)
    a = simulate_batch_fast(sc, q0, np.zeros_like(q0), payload, engine='c')
    b = simulate_batch_fast(sc, np.asfortranarray(q0), np.asfortranarray(np.zeros_like(q0)),
                            payload, engine='c')
    agree(a, b, tol=0.0)
    with pytest.raises(ValueError, match=r'q0 and dq0 must both be \(N, 3\), got \(3, 3\) and '
                                         r'\(1, 3\)'):
        simulate_batch_fast(sc, q0, np.zeros((1, 3)), payload, engine='c')


def test_an_unwritable_cache_is_a_clear_error(tmp_path, monkeypatch):
    # a cache "directory" under a regular file cannot be made, whoever runs the test
    blocker = tmp_path / 'a-file'
    blocker.write_text('')
    monkeypatch.setenv('IBNLF_CACHE_DIR', str(blocker / 'cache'))
    monkeypatch.setattr(cengine, '_LIB', None)
    with pytest.raises(cengine.CompileError, match='is not writable .* IBNLF_CACHE_DIR'):
        cengine.library()


@pytest.mark.parametrize('engine', ['c', 'numba'])        # numba: the removed engine's name
def test_a_diverging_run_is_flagged_not_fatal_with_freeze_diverged(tuned, engine):
    """As the numpy path's freeze_diverged: the study loses no chunk to one unstable run."""
    from sim_plant.dynamics import PlantDivergedError
    sc = with_limits(tuned, 1e9, (0.0, 0.0), 0.02)
    q0, payload, _ = sample_initial_states(sc, 2, seed=4)
    d = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1e8]])          # run 1: 1e8 N on joint 3
    dist = (d, np.zeros(2), np.full(2, np.inf))
    with pytest.raises(PlantDivergedError, match=r'run 1'):
        simulate_batch_fast(sc, q0, np.zeros_like(q0), payload, record=False,
                            step_disturbance=dist, engine=engine)
    s = simulate_batch_fast(sc, q0, np.zeros_like(q0), payload, record=False,
                            step_disturbance=dist, engine=engine,
                            freeze_diverged=True)['summary']
    ref = simulate_batch(sc, q0, np.zeros_like(q0), payload, record=False,
                         disturbance=lambda t: d, freeze_diverged=True)['summary']
    assert s['diverged'].tolist() == ref['diverged'].tolist() == [False, True]
    assert s['diverged_at'][1] == pytest.approx(ref['diverged_at'][1])
    assert np.isnan(s['diverged_at'][0])


def test_auto_falls_back_on_numpy_and_says_why(paper, tmp_path, monkeypatch):
    from ibnlf_ros.offline.simulate import choose_engine
    moved = type(paper)(paper.name, paper.path, 0.01,
                        dict(paper.controller, box_center=[0.0, 0.05, 0.0]), paper.plant,
                        paper.reference)
    engine, why = choose_engine(moved)
    assert engine == 'numpy' and 'centred at the origin, got box_center' in why
    # no library and no compiler: numpy, naming the compiler looked for
    monkeypatch.setenv('IBNLF_CACHE_DIR', str(tmp_path))
    monkeypatch.setenv('IBNLF_CC', str(tmp_path / 'no-such-cc'))
    monkeypatch.setattr(cengine, '_LIB', None)
    engine, why = choose_engine(paper)
    assert engine == 'numpy' and 'no C compiler' in why and 'no-such-cc' in why
    # a compiler, but the library cannot be built (an unwritable cache, a failing compiler):
    # numpy too, with the build's error, instead of stopping with it
    blocker = tmp_path / 'a-file'
    blocker.write_text('')
    monkeypatch.delenv('IBNLF_CC')
    monkeypatch.setenv('IBNLF_CACHE_DIR', str(blocker / 'cache'))
    monkeypatch.setattr(cengine, '_LIB', None)
    engine, why = choose_engine(paper)
    assert engine == 'numpy' and 'could not be built' in why and 'is not writable' in why
    monkeypatch.setenv('IBNLF_CACHE_DIR', str(tmp_path / 'cache'))
    monkeypatch.setenv('IBNLF_CC', 'false')
    monkeypatch.setattr(cengine, '_LIB', None)
    engine, why = choose_engine(paper)
    assert engine == 'numpy' and 'exited with status 1' in why
    monkeypatch.setattr(cengine, '_LIB', None)


def test_study_refuses_up_front_what_the_compiled_engine_cannot_run(paper, tmp_path):
    """--compiled on a box off the origin or a payload step: a ScenarioError naming why
    (the command prints it and exits 2), not a NotImplementedError from the first chunk."""
    from ibnlf_ros.core.errors import ScenarioError
    from ibnlf_ros.offline.study import StudySpec, study_scenario
    text = paper.path.read_text()
    cases = {'centred at the origin': text.replace(
                 '    nn:\n', '    box_center: [0.0, 0.05, 0.0]\n    nn:\n', 1),
             'no payload step': text.replace(
                 '    substeps: 4', '    payload_step_time: 0.5\n    payload_step_mass: 0.2\n'
                 '    substeps: 4', 1)}
    for why, yaml in cases.items():
        assert yaml != text
        path = tmp_path / f'{len(why)}.yaml'
        path.write_text(yaml)
        study_scenario(StudySpec(str(path), 1, duration=0.05))       # numpy: fine
        with pytest.raises(ScenarioError, match=f'--compiled: .*{why}.* without --compiled'):
            study_scenario(StudySpec(str(path), 1, duration=0.05, compiled=True))
