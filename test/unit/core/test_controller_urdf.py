"""The controller core for any arm: n joints, the null space, singularities, a centred box."""

import numpy as np
import pytest

from ibnlf_ros.core.controller import SINGULAR_SIGMA, IblfController, nullspace_projector
from ibnlf_ros.core.errors import ParameterError, ReferenceError_, ShapeError
from ibnlf_ros.core.kinematics import RRPKinematics, UrdfKinematics, read_urdf
from ibnlf_ros.core.supervisor import WARN, Supervisor
from ibnlf_ros.params.controller import controller_params_from

PANDA = {'robot': 'urdf', 'base_frame': 'panda_link0', 'tip_frame': 'panda_hand_tcp',
         'robot_description_file':
             'package://example-robot-data/robots/panda_description/urdf/panda.urdf',
         'joints': [f'panda_joint{i}' for i in range(1, 8)],
         'nullspace_stiffness': 5.0, 'nullspace_damping': 1.0,
         'box_center': [0.45, 0.0, 0.4], 'kc': [0.25, 0.3, 0.3]}
Q_HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
rng = np.random.default_rng(7)


@pytest.fixture(scope='module')
def panda_kin():
    from ibnlf_ros.params.controller import kinematics_from
    return kinematics_from(PANDA)


def _panda(panda_kin, **over):
    values = dict(PANDA, **over)
    return IblfController(controller_params_from(values, panda_kin), panda_kin)


def test_per_joint_arrays_are_sized_by_the_model(panda_kin):
    p = controller_params_from(PANDA, panda_kin)
    assert p.effort_limit.tolist() == [87.0] * 4 + [12.0] * 3       # the URDF's
    with pytest.raises(ParameterError, match=r'effort_limit has 3 entries, expected one per '
                       r'joint of the model: 7 \(panda_joint1, '):
        controller_params_from(dict(PANDA, effort_limit=[50.0] * 3), panda_kin)
    with pytest.raises(ParameterError, match='posture has 2 entries, expected one per joint'):
        controller_params_from(dict(PANDA, posture=[0.0, 1.0]), panda_kin)
    with pytest.raises(ParameterError, match='effort_limit has 7 entries.*: 3'):
        IblfController(controller_params_from(dict(PANDA, effort_limit=[50.0] * 7), panda_kin))
    # rrp keeps today's default: 100 per joint
    assert controller_params_from({}).effort_limit.tolist() == [100.0] * 3


def test_redundant_arm_step_shapes_and_the_null_space(panda_kin):
    ctrl = _panda(panda_kin)
    x0 = panda_kin.fk(Q_HOME)
    tau, d = ctrl.step(Q_HOME, np.zeros(7), x0 + [0.0, 0.01, 0.0], np.zeros(3), np.zeros(3),
                       0.0)
    assert tau.shape == (7,) and np.isfinite(tau).all()
    assert d.x.shape == (1, 3) and not d.near_singular[0]
    # the posture term alone (zero task force) exerts no task force: N projects onto null(J)
    J = panda_kin.jacobian(Q_HOME)
    N, smin = nullspace_projector(J[None])
    assert smin[0] > SINGULAR_SIGMA
    assert np.allclose(J @ N[0], 0.0, atol=1e-12)
    assert np.allclose(N[0], N[0].T, atol=1e-12) and np.allclose(N[0] @ N[0], N[0], atol=1e-12)
    # with the gains zero the command is exactly J^T tau_x
    plain = _panda(panda_kin, nullspace_stiffness=0.0, nullspace_damping=0.0)
    tau0, d0 = plain.step(Q_HOME, np.zeros(7), x0 + [0.0, 0.01, 0.0], np.zeros(3),
                          np.zeros(3), 0.0)
    assert np.allclose(tau0, J.T @ d0.tau_x[0], atol=1e-12)
    # the difference is in the null space: same task force
    assert np.allclose(np.linalg.pinv(J.T) @ (tau - tau0), 0.0, atol=1e-9)


def test_batch_of_redundant_arms_matches_one_by_one(panda_kin):
    p = controller_params_from(PANDA, panda_kin)
    q = Q_HOME + rng.normal(0.0, 0.1, (4, 7))
    dq = rng.normal(0.0, 0.2, (4, 7))
    xr = panda_kin.fk(Q_HOME)
    batch = IblfController(p, panda_kin, batch=4)
    tb, _ = batch.step(q, dq, xr, np.zeros(3), np.zeros(3), 0.0)
    for i in range(4):
        one = IblfController(p, panda_kin)
        t1, _ = one.step(q[i], dq[i], xr, np.zeros(3), np.zeros(3), 0.0)
        assert np.allclose(tb[i], t1, atol=1e-12)
    with pytest.raises(ShapeError, match=r'q, dq must each have shape \(7,\) or \(4, 7\)'):
        batch.step(np.zeros(3), np.zeros(3), xr, np.zeros(3), np.zeros(3), 0.0)


def test_near_singular_gives_finite_efforts_and_a_warn(panda_kin):
    """A Panda configuration where the position Jacobian nearly loses rank (s_min 2.6e-4 m,
    found by minimising s_min within the joint limits), and one nearby."""
    ctrl = _panda(panda_kin, kc=[2.0, 2.0, 2.0], box_center=[0.0, 0.0, 0.5])
    sup = Supervisor()
    q = np.array([-2.364, -1.004, 2.1693, -0.3879, 1.5787, 2.7444, 1.8288])
    for qq in (q + 0.005, q):
        s = np.linalg.svd(panda_kin.jacobian(qq), compute_uv=False)
        assert s[-1] < SINGULAR_SIGMA
        x = panda_kin.fk(qq)
        tau, d = ctrl.step(qq, rng.normal(0, 0.5, 7), x - [0.05, 0.05, 0.05], np.zeros(3),
                           np.zeros(3), 0.001)
        assert np.isfinite(tau).all() and np.all(np.abs(tau) <= ctrl.params.effort_limit)
        assert d.near_singular[0]
    events = sup.after_step(d, ctrl.params.kc, ctrl.params.effort_limit, 0.001)
    warn = [e for e in events if 'singular' in e.message]
    assert warn and warn[0].level == WARN and sup.counts['near_singular'] == 1
    assert not [e for e in sup.after_step(d, ctrl.params.kc, ctrl.params.effort_limit, 0.001)
                if 'singular' in e.message]          # reported once, counted each sample
    assert sup.counts['near_singular'] == 2
    tau, d = ctrl.step(Q_HOME, np.zeros(7), panda_kin.fk(Q_HOME), np.zeros(3), np.zeros(3),
                       0.001)
    assert not d.near_singular[0]
    assert [e.message for e in sup.after_step(d, ctrl.params.kc, ctrl.params.effort_limit,
                                              0.001)] == ['away from the singular '
                                                          'configuration again']


def test_box_center_shifts_the_box_and_zero_keeps_the_paper():
    kin = RRPKinematics()
    base = controller_params_from({'effort_limit': [1000.0] * 3})
    q, dq = kin.ik(np.array([0.21, 0.64, 0.84])), np.array([0.1, -0.2, 0.3])
    xd = np.array([0.2, 0.6, 0.8])
    c = np.array([0.1, -0.2, 0.3])
    t0, d0 = IblfController(base, kin).step(q, dq, xd, np.zeros(3), np.zeros(3), 0.0)
    t1, d1 = IblfController(controller_params_from({'effort_limit': [1000.0] * 3,
                                                    'box_center': [0.0, 0.0, 0.0]}),
                            kin).step(q, dq, xd, np.zeros(3), np.zeros(3), 0.0)
    assert np.array_equal(t0, t1)
    # the law with centre c equals the law of the box at 0 fed with x - c (the NN's inputs
    # are centred too), here through a translated copy of the kinematics
    shifted = controller_params_from({'effort_limit': [1000.0] * 3, 'box_center': c.tolist()})

    class Moved:
        n, joint_names, revolute, guards = 3, kin.joint_names, kin.revolute, 'rrp'
        l1 = kin.l1

        def fk_jacobian(self, q):
            x, J = kin.fk_jacobian(q)
            return x + c, J

    t2, d2 = IblfController(shifted, Moved()).step(q, dq, xd + c, np.zeros(3), np.zeros(3),
                                                   0.0)
    assert np.allclose(t2, t0, atol=1e-12)
    assert np.allclose(d2.x, d0.x + c) and np.allclose(d2.barrier_margin, d0.barrier_margin)
    with pytest.raises(ReferenceError_, match=r'\|x_i - c_i\| < kc_i .* c = \[0.1, -0.2, 0.3\]'):
        IblfController(shifted, kin).step(q, dq, c + [0.3, 0.0, 0.0], np.zeros(3),
                                          np.zeros(3), 0.0)


def test_the_rrp_urdf_through_the_controller_equals_the_rrp_model_away_from_its_guards():
    """Pinocchio's kinematics of rrp.urdf in the law: the same efforts as the hand-written
    model where none of the RRP guards (keep-out, spin brake) acts."""
    urdf = UrdfKinematics(read_urdf('', 'package://ibnlf_ros/config/robots/rrp.urdf'),
                          'base_link', 'link3')
    p = controller_params_from({'effort_limit': [1000.0] * 3})
    a, b = IblfController(p, RRPKinematics()), IblfController(p, urdf)
    q, dq = RRPKinematics().ik(np.array([0.21, 0.64, 0.84])), np.zeros(3)
    for k in range(20):
        xd = np.array([0.2, -np.cos(0.05 * k), np.sin(0.05 * k)])
        ta, _ = a.step(q, dq, xd, np.zeros(3), np.zeros(3), 0.001 * (k > 0))
        tb, db = b.step(q, dq, xd, np.zeros(3), np.zeros(3), 0.001 * (k > 0))
        assert np.allclose(ta, tb, rtol=1e-10, atol=1e-10)
        assert not db.near_singular[0]


def test_outside_the_box_a_redundant_arm_is_pushed_back_within_its_limits(panda_kin):
    """The generic parts of ``saturation`` on a (3, 7) Jacobian: push back and allocation."""
    ctrl = _panda(panda_kin, box_center=[0.3, 0.0, 0.4], kc=[0.1, 0.2, 0.2])
    x = panda_kin.fk(Q_HOME)                     # x1 = 0.484: outside |x1 - 0.3| < 0.1
    tau, d = ctrl.step(Q_HOME, np.zeros(7), [0.3, 0.0, 0.4], np.zeros(3), np.zeros(3), 0.0)
    assert d.violation[0] and np.isfinite(tau).all()
    lim = ctrl.params.effort_limit
    assert np.all(np.abs(tau) <= lim)
    p = np.clip(x - ctrl.params.box_center, -ctrl.params.kc, ctrl.params.kc) - \
        (x - ctrl.params.box_center)
    J = panda_kin.jacobian(Q_HOME)
    assert p @ (J @ tau) > 0.0                   # the effort moves the TCP back in
    # inside, with a command far beyond the limits: every joint within its own limit
    ctrl2 = _panda(panda_kin, kw=[1e5, 1e5, 1e5])
    tau2, d2 = ctrl2.step(Q_HOME, np.full(7, 0.5), x + [0.0, 0.05, 0.0], np.zeros(3),
                          np.zeros(3), 0.0)
    assert d2.saturated[0] and np.all(np.abs(tau2) <= lim + 1e-12)
