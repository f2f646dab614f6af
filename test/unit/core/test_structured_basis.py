"""The structured basis (nn.basis: structured, issue 18) and the function it has to learn.

Independent checks: the true task-space function F* of sim_plant.task_space against the plant
itself (finite differences of the forward kinematics), Property 2 for its C_x, the basis's
structure (partition of unity, linearity in dalpha and alpha, against finite differences),
and a least-squares fit of F* by the basis.
"""

from __future__ import annotations

import numpy as np
import pytest
from batch_check import one_equals_batched

from ibnlf_ros.core.controller import IblfController
from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.core.rbf import RBFParams, make_basis
from ibnlf_ros.core.structured import StructuredBasis
from ibnlf_ros.params.controller import controller_params_from
from sim_plant.dynamics import RRPDynamics
from sim_plant.task_space import task_space_function, task_space_matrices

KIN = RRPKinematics()
DYN = RRPDynamics()
LOW = np.array([-0.2, 0.5, -0.3])        # a region of the box off the singular cylinder
HIGH = np.array([0.2, 1.1, 0.3])


def _states(rng, n):
    x = rng.uniform(LOW, HIGH, (n, 3))
    dx = rng.normal(0.0, 1.0, (n, 3)) * [0.3, 1.0, 1.0]
    alpha = dx + rng.normal(0.0, 0.2, (n, 3))
    dalpha = rng.normal(0.0, 5.0, (n, 3))
    q = KIN.ik(x)
    dq = np.linalg.solve(KIN.jacobian(q), dx[..., None])[..., 0]
    return x, dx, alpha, dalpha, q, dq


def test_task_space_function_reproduces_the_plant():
    """tau = J^T F*(x, dx, alpha = dx, dalpha) makes the plant accelerate at x_ddot = dalpha."""
    rng = np.random.default_rng(1)
    x, dx, _, dalpha, q, dq = _states(rng, 50)
    F = task_space_function(DYN, KIN, x, dx, dx, dalpha)
    tau = (np.swapaxes(KIN.jacobian(q), -1, -2) @ F[..., None])[..., 0]
    ddq = DYN.acceleration(q, dq, tau)
    h = 1e-4                                 # x_ddot = J ddq + d^2/ds^2 p(q + s dq)
    curv = (KIN.fk(q + h * dq) - 2.0 * KIN.fk(q) + KIN.fk(q - h * dq)) / h ** 2
    ddx = (KIN.jacobian(q) @ ddq[..., None])[..., 0] + curv
    assert np.max(np.abs(ddx - dalpha)) < 1e-4 * np.max(np.abs(dalpha))


def test_task_space_coriolis_satisfies_property_2():
    """M_x_dot - 2 C_x is skew symmetric (Property 2), M_x_dot by a central difference."""
    rng = np.random.default_rng(2)
    _, _, _, _, q, dq = _states(rng, 20)
    Mx, Cx, _, _ = task_space_matrices(DYN, KIN, q, dq)
    h = 1e-6
    ddq = rng.normal(size=q.shape)           # any acceleration: M_x(q(t)) depends on q only
    Mp = task_space_matrices(DYN, KIN, q + h * dq + 0.5 * h * h * ddq, dq)[0]
    Mm = task_space_matrices(DYN, KIN, q - h * dq + 0.5 * h * h * ddq, dq)[0]
    N = (Mp - Mm) / (2.0 * h) - 2.0 * Cx
    assert np.max(np.abs(N + np.swapaxes(N, -1, -2))) < 1e-5 * np.max(np.abs(Mx))


def _basis(**kw):
    return make_basis(RBFParams(basis='structured', **kw))


def test_basis_shape_partition_of_unity_and_batching():
    b = _basis(lattice=(2, 3, 4), lattice_low=LOW, lattice_high=HIGH)
    assert isinstance(b, StructuredBasis) and b.size == 24 * 19
    assert RBFParams(basis='structured', lattice=(2, 3, 4)).feature_count() == b.size
    rng = np.random.default_rng(3)
    Z = rng.normal(size=(5, 12))
    dq = rng.normal(size=(5, 3))
    S = b(Z, dq)
    assert S.shape == (5, b.size)
    g = b.position(Z[:, :3])
    np.testing.assert_allclose(g.sum(-1), 1.0, rtol=1e-12)     # a partition of unity
    np.testing.assert_allclose(S.reshape(5, 24, 19)[:, :, 0], g)
    np.testing.assert_allclose(b(Z[2], dq[2]), S[2], rtol=1e-13)   # one robot = its row
    with pytest.raises(ValueError, match='dq'):
        b(Z)


def _plain_position(b, x):
    """g(x) by the formula of (D4) as written: prod_k exp(-u_k^2) / sum, no stabilisation."""
    g = np.ones(1)
    for i, (c, k) in enumerate(b.axes):
        e = np.exp(-(((x[i] - c) * k) ** 2))
        g = np.multiply.outer(g, e / e.sum()).ravel()
    return g


def test_one_robot_path_equals_the_direct_formula():
    """The scalar path (one robot: what the node's step runs) against S = g (x) v built from
    the plain Gaussians and the factor vector, to 1e-12; with and without the factor clip."""
    rng = np.random.default_rng(6)
    for limit in (0.0, 3.0):
        b = _basis(lattice=(3, 11, 11), lattice_low=[-0.25, -1.3, -1.3],
                   lattice_high=[0.25, 1.3, 1.3], factor_limit=limit)
        for _ in range(20):
            Z = rng.normal(size=12) * np.r_[0.2, 0.8, 0.8, [1.5] * 6, [8.0] * 3]
            dq = rng.normal(size=3) * 0.05
            want = np.outer(_plain_position(b, Z[:3]), b.factor_vector(Z, dq)).ravel()
            np.testing.assert_allclose(b(Z, dq), want, rtol=0, atol=1e-12)
            np.testing.assert_allclose(b(Z[None], dq[None])[0], want, rtol=0, atol=1e-12)
            np.testing.assert_allclose(b.direct(Z, dq), want, rtol=0, atol=1e-12)
        if limit:
            v = b.factor_vector(np.full(12, 10.0), np.ones(3))
            assert v.max() == limit and v[0] == 1.0           # the clip acts, the 1 stays


def test_far_from_the_lattice_the_gaussians_stay_a_partition_of_unity():
    """exp(-u^2) underflows 27 spacings away; the normalisation relative to the nearest node
    keeps g finite there (the nearest node gets the weight), on both paths."""
    b = _basis(lattice=(2, 3, 4), lattice_low=LOW, lattice_high=HIGH)
    Z = np.r_[50.0, -40.0, 0.05, np.zeros(9)]
    for S in (b(Z, np.zeros(3)), b.direct(Z[None], np.zeros((1, 3)))[0]):
        g = S.reshape(24, 19)[:, 0]
        assert np.isfinite(S).all() and abs(g.sum() - 1.0) < 1e-12
        assert g.argmax() == np.ravel_multi_index((1, 0, 2), (2, 3, 4))   # nearest node


def test_layout_reproduces_the_basis():
    """S rebuilt from ``layout()`` alone (what the compiled engine reads), entry
    ((a n2 + b) n3 + c) m + k, equals the basis."""
    b = _basis(lattice=(2, 3, 4), lattice_low=LOW, lattice_high=HIGH, factor_limit=2.0,
               acceleration_scale=7.0, velocity_scale=1.5, friction_width=0.05)
    L = b.layout()
    assert L.lattice == (2, 3, 4) and L.factors == 19 and L.size == b.size
    rng = np.random.default_rng(7)
    Z, dq = rng.normal(size=12), rng.normal(size=3)
    es = []
    for c, k, x in zip(L.centres, L.inv_width, Z[:3]):
        e = np.exp(-(((x - c) * k) ** 2))
        es.append(e / e.sum())
    dx, al, da = Z[3:6], Z[6:9], Z[9:12]
    v = np.r_[1.0, da * L.inv_acceleration, np.outer(dx, al).ravel() * L.inv_velocity ** 2,
              dx * L.inv_velocity, np.tanh(dq * L.inv_friction)]
    v = np.clip(v, -L.factor_limit, L.factor_limit)
    S = np.zeros(L.size)
    for a in range(2):
        for bb in range(3):
            for c in range(4):
                for k in range(19):
                    S[((a * 3 + bb) * 4 + c) * 19 + k] = es[0][a] * es[1][bb] * es[2][c] * v[k]
    np.testing.assert_allclose(b(Z, dq), S, rtol=0, atol=1e-13)


def test_one_robot_step_equals_the_batched_step():
    """The controller's one-robot path (scalar basis, BLAS products) and its batched path
    give the same effort, weights and weight norms over a stretch of adaptation."""
    p = controller_params_from({'nn.basis': 'structured', 'nn.lattice': [2, 5, 5],
                                'nn.factor_limit': 3.0, 'gamma': [2000.0] * 3,
                                'sigma': [1e-5] * 3})
    one_equals_batched(p, seed=8)


def test_basis_derivatives_against_finite_differences():
    """dS/d dalpha_j = g (x) e_j / a_s exactly; dS/d alpha_k = g (x) (dx_j e_jk) / v_s^2."""
    b = _basis(lattice=(2, 3, 3), lattice_low=LOW, lattice_high=HIGH, acceleration_scale=7.0,
               velocity_scale=1.5)
    rng = np.random.default_rng(4)
    Z, dq = rng.normal(size=12), rng.normal(size=3)
    g = b.position(Z[:3])
    h = 1e-5
    for j in range(3):
        e = np.zeros(12)
        e[9 + j] = h
        d = ((b(Z + e, dq) - b(Z - e, dq)) / (2 * h)).reshape(-1, 19)
        want = np.zeros(19)
        want[1 + j] = 1.0 / 7.0
        np.testing.assert_allclose(d, np.outer(g, want), atol=1e-9)
        e = np.zeros(12)
        e[6 + j] = h                       # alpha_j: the Coriolis products dx_k alpha_j
        d = ((b(Z + e, dq) - b(Z - e, dq)) / (2 * h)).reshape(-1, 19)
        want = np.zeros(19)
        want[4 + 3 * np.arange(3) + j] = Z[3:6] / 1.5 ** 2
        np.testing.assert_allclose(d, np.outer(g, want), atol=1e-9)


def test_basis_represents_the_task_space_dynamics():
    """Least squares of F* = M_x dalpha + C_x alpha + G_x + F_x over random states of a region
    of the box: the residual is a few per cent of F*'s scale on fresh samples."""
    rng = np.random.default_rng(5)
    b = _basis(lattice=(2, 4, 4), lattice_low=LOW, lattice_high=HIGH, friction_width=0.01)

    def data(n):
        x, dx, alpha, dalpha, _, dq = _states(rng, n)
        F = task_space_function(DYN, KIN, x, dx, alpha, dalpha)
        return b(np.concatenate([x, dx, alpha, dalpha], -1), dq), F

    A, F = data(2500)
    At, Ft = data(1000)
    W = np.linalg.lstsq(A, F, rcond=None)[0]
    rel = np.sqrt(np.mean((At @ W - Ft) ** 2) / np.mean(Ft ** 2))
    none = np.sqrt(np.mean((Ft - Ft.mean(0)) ** 2) / np.mean(Ft ** 2))
    assert rel < 0.06, rel                   # 3.4 % measured
    assert none > 0.5                        # F* is far from a constant there


def test_default_basis_is_unchanged_and_controller_uses_the_structured_one():
    p = controller_params_from({})
    assert p.nn.basis == 'rbf' and p.nn.feature_count() == p.nn.nodes
    p = controller_params_from({'nn.basis': 'structured', 'nn.lattice': [1, 2, 2]})
    c = IblfController(p, batch=2)
    assert c.state.W.shape == (2, 3, 4 * 19)
    q = KIN.ik(np.array([0.1, 0.8, 0.2]))
    tau, d = c.step(np.tile(q, (2, 1)), np.zeros((2, 3)), [0.1, 0.8, 0.2], [0, 0.3, 0],
                    [0, 0, 0], 0.0)
    assert tau.shape == (2, 3) and np.isfinite(tau).all()


def test_the_lattice_preset_runs_on_numpy_and_keeps_paper_and_tuned():
    from ibnlf_ros.offline.engine.batch import unsupported
    from ibnlf_ros.offline.simulate import choose_engine, simulate_batch
    from ibnlf_ros.scenario import load_scenario
    sc = load_scenario('general-lattice', 0.2)
    assert sc.controller_params.nn.basis == 'structured'
    assert choose_engine(sc, 'numpy')[0] == 'numpy'
    assert unsupported(sc) is None         # the C engine has it too (test_c_engine.py)
    for name in ('paper', 'tuned'):
        assert load_scenario(name).controller_params.nn.basis == 'rbf'
    s = simulate_batch(sc, record=False)['summary']
    assert s['violations'][0] == 0 and np.isfinite(s['sum_sq_z']).all()


def test_reference_suite_is_seeded_inside_the_box_and_off_the_cylinder():
    from ibnlf_ros.core.reference import check_inside, make_reference
    from ibnlf_ros.offline.references import INSIDE, KC, KINDS, R_MIN, suite
    a, b = suite(3, 1, duration=5.0), suite(3, 1, duration=5.0)
    assert a == b and [n.split('-')[0] for n, _ in a] == list(KINDS)
    assert suite(4, 1, duration=5.0) != a
    for _, spec in a:
        ref = make_reference(spec)
        check_inside(ref, INSIDE * KC, 0.0, 5.0)
        x = ref.sample(np.linspace(0.0, 5.0, 501))[0]
        assert np.min(np.hypot(x[:, 1], x[:, 2])) >= R_MIN - 1e-9
        assert np.ptp(x, axis=0)[1:].min() > 0.1          # it moves


def test_learning_table_columns():
    from ibnlf_ros.offline.references import format_table, learning_table, suite
    specs = suite(0, 1, kinds=('circle',), duration=0.3)
    t = learning_table(['tuned'], specs, duration=0.3, window=0.1)
    assert list(t['late_rms']) == ['tuned-off', 'tuned', 'ctc']
    assert all(np.isfinite(list(c.values())).all() for c in t['late_rms'].values())
    assert t['late_rms']['ctc'][specs[0][0]] < 1e-3      # the arm starts on the reference
    assert 'circle-0.0' in format_table(t)


def test_learning_off_is_the_papers_adaptation_whatever_the_preset_freezes():
    """The learning table's "off" column: the paper's NN, Gamma and sigma, adapting at any
    error, also for general, which stops adapting at 0.1 m of error (adaptation_max_error)."""
    from ibnlf_ros.offline.references import learning_off
    from ibnlf_ros.scenario import load_scenario
    sc = load_scenario('general')
    assert sc.controller_params.adaptation_max_error == 0.1
    off = learning_off(sc).controller_params
    assert off.adaptation_max_error == 0.0 and off.nn.basis == 'rbf'
    assert off.nn.nodes == 512 and off.gamma.tolist() == [100.0] * 3
    assert off.kz.tolist() == sc.controller_params.kz.tolist()      # the same law and gains
