"""The controller's safety policy (docs/safety.md) as a pure object: milliseconds, no ROS."""

from types import SimpleNamespace

import numpy as np
import pytest

from ibnlf_ros.core.supervisor import (
    ERROR,
    OK,
    WARN,
    LogThrottle,
    Supervisor,
    SupervisorSettings,
)

MS = 1_000_000
S = 1_000_000_000


def sup(**kw) -> Supervisor:
    return Supervisor(SupervisorSettings(**kw))


def test_dt_is_the_stamp_difference_and_the_first_state_has_none():
    s = sup()
    assert s.on_state(5 * S, 0) == (0.0, [])
    dt, events = s.on_state(5 * S + MS, MS)
    assert dt == pytest.approx(1e-3) and events == []


@pytest.mark.parametrize('step_ns', [0, -MS, -500 * MS])
def test_stamps_not_increasing_give_no_adaptation_step(step_ns):
    s = sup()
    s.on_state(10 * S, 0)
    dt, events = s.on_state(10 * S + step_ns, MS)
    assert dt == 0.0
    assert [e.level for e in events] == [WARN] and 'not increasing' in events[0].message
    assert s.counts['nonincreasing_stamps'] == 1
    # the time line is kept: the next good stamp is measured from the last good one
    assert s.on_state(10 * S + MS, 2 * MS)[0] == pytest.approx(1e-3)


def test_a_stamp_far_in_the_future_resynchronises_and_never_disables_adaptation():
    """The measured bug: one JointState stamped far ahead made every later one 'not
    increasing', so adaptation stopped for good."""
    s = sup(max_adaptation_dt=0.01)            # resync beyond 100 * 10 ms = 1 s
    s.on_state(1 * S, 0)
    dt, ev = s.on_state(1000 * S, MS)          # a bogus stamp, 999 s ahead
    assert dt == 0.0 and 'jumped forward by 999 s' in ev[0].message and ev[0].urgent
    dt, ev = s.on_state(1 * S + 2 * MS, 2 * MS)  # the stream goes on where it was
    assert dt == 0.0 and 'jumped back' in ev[0].message
    dt, ev = s.on_state(1 * S + 3 * MS, 3 * MS)
    assert dt == pytest.approx(1e-3) and ev == []
    assert s.counts['resyncs'] == 2


def test_a_gap_below_the_resync_threshold_is_a_gap_for_the_law_to_cap():
    s = sup(max_adaptation_dt=0.01)
    s.on_state(0, 0)
    dt, ev = s.on_state(500 * MS, 500 * MS)
    assert dt == pytest.approx(0.5) and ev == []   # the law caps it and the node reports it


def test_stale_state_fires_once_per_outage_on_the_given_steady_time_and_recovers():
    s = sup(state_timeout=0.2)
    assert s.stale(10 * S) is None                 # no state yet: nothing to be stale
    s.on_state(123 * S, 10 * S)                    # the stamp's clock does not matter
    assert s.stale(10 * S + 199 * MS) is None
    reason = s.stale(10 * S + 201 * MS)
    assert reason.startswith('stale state: no JointState for 0.201 s')
    assert s.stale(11 * S) is None and s.counts['stale'] == 1   # once per outage
    _, ev = s.on_state(123 * S + MS, 11 * S)
    assert [(e.level, e.message) for e in ev] == [
        (OK, 'state received again: recovered from stale state')]
    assert not s.stale_active


@pytest.mark.parametrize('action,expected', [('zero_effort', [0.0, 0.0, 0.0]),
                                             ('hold_last', [1.0, -2.0, 3.0])])
def test_fault_action(action, expected):
    s = sup(fault_action=action)
    tau, ev = s.fault('bad JointState skipped: x', np.array([1.0, -2.0, 3.0]))
    assert tau.tolist() == expected
    assert ev.level == ERROR and ev.message.endswith(f'fault action {action}')
    assert s.counts['faults'] == 1 and s.last_fault == 'bad JointState skipped: x'


def _diag(violation=False, saturated=False, margin=(0.5, 0.5, 0.5), capped=False,
          shortfall=None):
    return SimpleNamespace(
        x=np.array([[0.3, 0.1, 0.1]]), violation=np.array([violation]),
        saturated=np.array([saturated]), barrier_margin=np.array([margin]),
        tau_unsaturated=np.array([[120.0, 0.0, 0.0]]), dt_capped=capped,
        shortfall=None if shortfall is None else np.array([shortfall]))


def test_after_step_levels():
    s = sup()
    kc, lim = [0.25, 1.3, 1.3], [100.0, 100.0, 100.0]
    assert s.after_step(_diag(), kc, lim, 1e-3) == []
    ev = s.after_step(_diag(violation=True, shortfall=[0.0, 0.0, 12.5]), kc, lim, 1e-3)
    assert ev[0].level == ERROR and 'bound reached' in ev[0].message
    assert 'shortfall [0.0, 0.0, 12.5]' in ev[0].message
    ev = s.after_step(_diag(saturated=True), kc, lim, 1e-3)
    assert ev[0].level == WARN and 'clipped to +-[100.0, 100.0, 100.0]' in ev[0].message
    ev = s.after_step(_diag(margin=(0.01, 0.5, 0.5)), kc, lim, 1e-3)
    assert ev[0].level == WARN and ev[0].message.startswith('near a bound')
    ev = s.after_step(_diag(capped=True), kc, lim, 0.5)
    assert 'gap of 0.5000 s' in ev[0].message
    assert (s.counts['violations'], s.counts['saturated'], s.counts['capped_gaps']) == (1, 1, 1)


def test_reference_and_parameters_are_judged_against_each_other():
    s = sup()
    assert s.check_reference([0.2, 0.9, 0.8], [0.25, 1.3, 1.3]) is None
    reason = s.check_reference([0.2, 1.4, 0.8], [0.25, 1.3, 1.3])
    assert 'axis [2]' in reason and 'max |x_d| = [0.2, 1.4, 0.8]' in reason
    assert s.counts['refused_references'] == 1
    assert s.check_parameters([0.25, 1.3, 1.3], np.array([0.2, 0.5, 0.5]), None) == []
    r = s.check_parameters([0.15, 1.3, 1.3], np.array([0.2, 0.5, 0.5]), None)
    assert len(r) == 1 and 'current state x = [0.2, 0.5, 0.5]' in r[0]
    r = s.check_parameters([0.25, 0.85, 1.3], None, np.array([0.2, 0.9, 0.8]))
    assert len(r) == 1 and 'active reference' in r[0] and '[0.2, 0.9, 0.8]' in r[0]


@pytest.mark.parametrize('kw,match', [
    (dict(fault_action='brake'), 'fault_action must be one of'),
    (dict(state_timeout=0.0), 'state_timeout must be finite and > 0, got 0.0'),
    (dict(max_adaptation_dt=float('nan')), 'max_adaptation_dt must be finite'),
])
def test_settings_are_validated(kw, match):
    with pytest.raises(ValueError, match=match):
        SupervisorSettings(**kw)


def test_a_target_is_refused_outside_the_box_near_a_face_or_not_finite_with_the_reason():
    from ibnlf_ros.core.supervisor import Supervisor
    c, kc = np.array([0.5, 0.0, 0.4]), np.array([0.1, 0.2, 0.2])
    assert Supervisor.check_target([0.55, 0.1, 0.3], c, kc, 0.01) is None
    outside = Supervisor.check_target([0.65, 0.0, 0.4], c, kc, 0.01)
    assert 'outside the box on axis 1' in outside and 'kc = [0.1, 0.2, 0.2]' in outside
    near = Supervisor.check_target([0.5, 0.195, 0.4], c, kc, 0.01)
    assert 'closer than target_margin 0.01 m on axis 2' in near
    assert 'finite' in Supervisor.check_target([0.5, float('nan'), 0.4], c, kc, 0.01)


def test_the_log_throttle_holds_back_repeats_but_never_a_different_message():
    """One log line per kind of message and period: a different WARN within the period is
    logged at once (rclpy's call-site throttle hid it), a repeat with new values is not,
    and the next line of that kind says how many were held back."""
    th = LogThrottle(1.0)
    nan_at = 'fault stamp={}: JointState position is not finite: {}'
    first = nan_at.format(1000000, '[1.0, nan, 0.5]')
    assert th.admit(first, 10.0) == first
    # new stamp, new values, NaN elsewhere, inf: the same kind
    assert th.admit(nan_at.format(1001000, '[2.5e-3, 1.2, nan]'), 10.001) is None
    assert th.admit(nan_at.format(1002000, '[-inf, 0.25, 1.0]'), 10.002) is None
    refusal = "reference refused, previous one kept: frame_id 'map' is not base_frame 'world'"
    assert th.admit(refusal, 10.003) == refusal
    assert th.admit(refusal, 10.5) is None
    for k in range(3, 10):
        assert th.admit(nan_at.format(1000000 + k * 1000, f'[{k}.5, nan, 0.0]'),
                        10.0 + k / 100) is None
    late = th.admit(nan_at.format(2000000, '[0.1, nan, 0.0]'), 11.0)
    assert late.startswith('fault stamp=2000000: ') and '(9 more like it held back' in late
    assert th.admit(refusal, 11.003).endswith('(1 more like it held back since the last '
                                              'such line)')
    assert th.admit(refusal, 12.01) == refusal      # the count starts again after each line


@pytest.mark.parametrize('a, b', [
    ('reference leaves the constraint set on axis [1]: max |x_d| = [0.3, 0.6, 0.8], '
     'expected < kc = [0.25, 1.3, 1.3]',
     'reference leaves the constraint set on axis [3]: max |x_d| = [0.2, 0.6, 1.8], '
     'expected < kc = [0.25, 1.3, 1.3]'),
    ("JointState lacks joints ['joint1']: got names ['a']",
     "JointState lacks joints ['joint2']: got names ['a']")])
def test_the_log_throttle_tells_axes_and_joints_apart(a, b):
    """A name's digits and an axis are not values: two refusals that differ only there are
    two messages, both logged."""
    th = LogThrottle(1.0)
    assert th.admit(a, 0.0) == a and th.admit(b, 0.01) == b


def test_the_log_throttle_caps_all_kinds_together_and_counts_what_it_held():
    """However many kinds, at most ``lines`` lines a period (rclpy's throttle had one a
    call site); a kind held by the cap is counted on its next line."""
    th = LogThrottle(1.0, lines=20)
    out = [th.admit(f'refused: reason {chr(97 + i)}', 0.0 + i * 1e-3) for i in range(25)]
    assert sum(o is not None for o in out) == 20 and out[20:] == [None] * 5
    again = th.admit('refused: reason y', 1.5)
    assert again == 'refused: reason y (1 more like it held back since the last such line)'


def test_the_log_throttle_forgets_old_kinds_first_and_stays_bounded():
    th = LogThrottle(1.0, kinds=4)
    for i, word in enumerate('abcd'):
        assert th.admit(f'{word} refused', 0.0 + i * 0.1) == f'{word} refused'
    assert th.admit('e refused', 1.05) == 'e refused'      # a, at 0.0, is outside its period
    assert th.admit('b refused', 1.05) is None              # b (0.1) is still inside: kept
    for i in range(100):
        th.admit(f'text {"xyz"[i % 3]}{i % 7} refused', 2.0 + i * 1e-4)
    assert len(th._last) <= 4
