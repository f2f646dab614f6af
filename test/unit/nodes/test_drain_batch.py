"""The compiled path's drain takes a batch of the C thread's records at once (a quiet batch
with no Python loop over its records, after_step only where it can report): held here to
the same records drained one at a time with every record through on_state and after_step,
as the drain did before (RecordByRecord below, the reference). Random batches of steps,
bad states, stale faults, refusals, holds, stamp jumps back and forth, capped gaps,
violations, saturation, margins near the bound or NaN, and parameter sets within a batch
that change state_decimation; after every drain the supervisor's counts and state, the
events in order, the states published (stamps and value bytes), the parameter events'
stamps and the node's last command, position and reference must be the same. No ROS."""

import threading
from types import SimpleNamespace

import numpy as np
import pytest

from ibnlf_ros.core.supervisor import WARN, Event, Supervisor, SupervisorSettings
from ibnlf_ros.nodes import compiled, rt
from ibnlf_ros.state_layout import STATE_TOPICS

FIELDS = tuple(STATE_TOPICS.values())
DTYPE = np.ctypeslib.as_array((rt.RtRecord * 1)()).dtype
KC = np.array([1.0, 1.0, 1.0])


class RecordByRecord(compiled.CompiledPath):
    """The reference: each record through the supervisor on its own, as the python path
    steps, its state published as it comes."""

    def drain(self) -> int:
        node = self.node
        recs = self.hp.drain()
        if recs is None:
            return 0
        sup = node.sup
        for r in recs:
            kind, stamp, now = int(r['kind']), int(r['stamp_ns']), int(r['now_ns'])
            self._apply_gen(int(r['gen']), stamp)
            if kind == rt.K_BAD_STATE:
                sup.last_state_at = now
                self._fault(f'bad JointState skipped: '
                            f'{compiled._bad_state_reason(r, node.joints)}', r)
                continue
            if kind == rt.K_STALE:
                reason = sup.stale(now) or (f'stale state: no JointState for '
                                            f'{float(r["info"][0]):.3f} s (state_timeout '
                                            f'{sup.settings.state_timeout:g} s, steady clock)')
                self._fault(reason, r)
                continue
            dt, events = sup.on_state(stamp, now)
            for e in events:
                node._report(e)
            if kind == rt.K_REFUSED:
                self._fault(f'control step refused: x_ref {r["info"][:3].tolist()} leaves '
                            f'the constraint set |x_i| < kc_i = {node.params.kc.tolist()}', r)
                continue
            d = r['d']
            if int(r['flags']) & rt.F_HOLD:
                x = d['x'].copy()
                self._hold_peak = np.abs(x)
                node._ref_peak = self.peak()
                node._report(Event(WARN, f'no reference yet: holding x = {x.tolist()}'))
            node._x_last = d['x'].copy()
            node._ref_now = (r['xd'].copy(), r['dxd'].copy(), r['ddxd'].copy())
            node._last_cmd = r['tau'].copy()
            node.samples += 1
            for e in sup.after_step(compiled._diagnostics(d), node.params.kc,
                                    node.params.effort_limit, dt):
                node._report(e)
            if node.samples % node.decimation == 0:
                node._publish_states([stamp], _row(r))
        node._ref_peak = self.peak()
        return len(recs)


def _row(r) -> np.ndarray:
    return np.concatenate([r['xd'] if f == 'x_ref' else r['d'][f] for f in FIELDS])[None]


def _settings(values) -> SupervisorSettings:
    return SupervisorSettings(state_timeout=float(values['state_timeout']),
                              max_adaptation_dt=0.01, fault_action='hold_last')


class FakeNode:
    """What the drain uses of ControllerNode, recording what it reports and publishes."""

    _settings = staticmethod(_settings)

    def __init__(self, decimation: int) -> None:
        self.sup = Supervisor(_settings({'state_timeout': 0.5}))
        self.samples, self.decimation = 0, decimation
        self.params = SimpleNamespace(kc=KC, effort_limit=np.full(3, 5.0))
        self.values, self.joints = {}, ['joint1', 'joint2', 'joint3']
        self._last_cmd, self._x_last, self._ref_now, self._ref_peak = np.zeros(3), None, None, None
        self._handoff, self._inbox = threading.Lock(), SimpleNamespace(params=None)
        self.events, self.states, self.param_events = [], [], []
        self.params_pub = SimpleNamespace(publish=lambda ev: self.param_events.append(
            (ev.gen, ev.stamp.sec, ev.stamp.nanosec)))

    def get_logger(self):
        return SimpleNamespace(info=lambda *a, **k: None)

    def _report(self, e) -> None:
        self.events.append((e.level, e.message, e.urgent))

    def _publish_states(self, stamps, values) -> None:
        for t, v in zip(np.ravel(stamps).tolist(), np.reshape(values, (-1, 24))):
            self.states.append((int(t), np.ascontiguousarray(v, dtype=np.float64).tobytes()))


class FakeRing:
    def __init__(self, batches) -> None:
        self.batches, self.dropped = list(batches), 0

    def drain(self):
        return self.batches.pop(0).copy() if self.batches else None


def path(cls, node, batches, sets):
    p = object.__new__(cls)
    p.node, p.hp, p.frozen = node, FakeRing(batches), False
    p._events = {g: (entry, SimpleNamespace(gen=g, stamp=SimpleNamespace(sec=0, nanosec=0)))
                 for g, entry in sets.items()}
    p._events_lock, p._gen_seen, p._hold_peak, p.last_dropped = threading.Lock(), 0, None, 0
    p.peak = lambda: None
    return p


def records(rng, n: int, rich: int):
    """n records; ``rich`` 0: plain steps 1 ms apart only, 1: stamp jumps and reports,
    2: faults, refusals and holds too, 3: parameter sets within the run as well."""
    r = np.zeros(n, dtype=DTYPE)
    t, now, gen, sets = 10 ** 9, 5 * 10 ** 9, 1, {}
    for i in range(n):
        u = rng.random()
        step = 10 ** 6
        if rich >= 1 and u < 0.02:
            step = -int(rng.integers(0, 3)) * 10 ** 6           # back, or the same stamp
        elif rich >= 1 and u < 0.03:
            step = int(rng.choice([2, 3, -2])) * 10 ** 9        # a jump past resync_after
        elif rich >= 1 and u < 0.05:
            step = 20 * 10 ** 6                                 # a gap
        t += step
        now += 10 ** 6 + int(rng.integers(0, 5000))
        kind = 0
        if rich >= 2:
            v = rng.random()
            kind = (rt.K_BAD_STATE if v < 0.02 else rt.K_STALE if v < 0.03 else
                    rt.K_REFUSED if v < 0.05 else 0)
            if kind == rt.K_STALE:
                now += 10 ** 9
        if rich >= 3 and rng.random() < 0.01:
            gen += 1
            sets[gen] = int(rng.integers(1, 5))                 # its state_decimation
        rec = r[i]
        rec['kind'], rec['now_ns'], rec['gen'] = kind, now, gen
        rec['stamp_ns'] = -1 if kind == rt.K_STALE else t
        rec['code'] = 1 if kind == rt.K_REFUSED else 0
        rec['info'][0] = 0.6
        rec['tau'] = rng.standard_normal(3)
        if kind:
            continue
        rec['flags'] = rt.F_HOLD if rich >= 2 and rng.random() < 0.01 else 0
        for f in ('x', 'z', 'omega', 'tau_x', 'tau_unsaturated', 'weight_norms', 'p_hat',
                  'shortfall'):
            rec['d'][f] = rng.standard_normal(3)
        rec['d']['barrier_margin'] = rng.uniform(0.06, 1.0, 3)
        if rich >= 1:
            w = rng.random()
            if w < 0.02:
                rec['d']['barrier_margin'][int(rng.integers(3))] = 0.01    # near a bound
            elif w < 0.03:
                rec['d']['saturated'] = 1
            elif w < 0.04:
                rec['d']['violation'] = 1
            elif w < 0.05:
                rec['d']['dt_capped'] = 1
            elif w < 0.055:
                rec['d']['barrier_margin'][0] = np.nan
        rec['xd'], rec['dxd'], rec['ddxd'] = (rng.standard_normal(3) for _ in range(3))
    return r, sets


def run(cls, recs, cuts, sets, decimation):
    node = FakeNode(decimation)
    entries = {g: ({'state_timeout': 0.5, 'state_decimation': d},
                   SimpleNamespace(kc=KC, effort_limit=np.full(3, 5.0)), None)
               for g, d in sets.items()}
    p = path(cls, node, [recs[a:b] for a, b in zip(cuts[:-1], cuts[1:]) if b > a], entries)
    after = []
    while p.hp.batches:
        p.drain()
        s = node.sup
        after.append((dict(s.counts), s.t_prev, s.last_state_at, s.stale_active, s.last_fault,
                      node.samples, node.decimation, node._last_cmd.tobytes(),
                      None if node._x_last is None else node._x_last.tobytes(),
                      None if node._ref_now is None else
                      tuple(a.tobytes() for a in node._ref_now),
                      None if p._hold_peak is None else p._hold_peak.tobytes(), p._gen_seen,
                      len(node.events), len(node.states), len(node.param_events)))
    return node, after


@pytest.mark.parametrize('seed', range(24))
def test_the_batch_drain_is_the_record_by_record_drain(seed):
    rng = np.random.default_rng(seed)
    rich = seed % 4
    n = int(rng.integers(50, 1200))
    recs, sets = records(rng, n, rich)
    cuts = sorted({0, n, *rng.integers(0, n, int(rng.integers(1, 40))).tolist()})
    decimation = int(rng.integers(1, 5))
    want, want_after = run(RecordByRecord, recs, cuts, sets, decimation)
    got, got_after = run(compiled.CompiledPath, recs, cuts, sets, decimation)
    assert got.events == want.events
    assert got.states == want.states
    assert got.param_events == want.param_events
    for k, (g, w) in enumerate(zip(got_after, want_after)):
        assert g == w, f'after drain {k}'
    if rich == 0:                      # plain steps: the quiet path published the states
        assert len(got.states) == n // decimation and not got.events


def test_the_last_command_does_not_hold_the_batch():
    """The node's last command is its own array, not a view that keeps a drained batch of
    up to 4,096 records (3 MB) alive."""
    rng = np.random.default_rng(3)
    recs, _ = records(rng, 500, 0)
    node, _ = run(compiled.CompiledPath, recs, [0, 500], {}, 1)
    assert node._last_cmd.base is None and node._last_cmd.tolist() == recs['tau'][-1].tolist()
