"""The controller node's side of ``hot_path: compiled`` (``rt.HotPath``, hotpath_rt.c).

In compiled mode the node has no Python /joint_states subscription and no Python command
publisher: the C thread takes every JointState, steps and publishes the effort. The node
keeps its parameters, lifecycle, validation, references, services and diagnostics, and
``CompiledPath`` is the bridge:

- hand-over (executor thread): a configured core or a new parameter set becomes a new model
  (``set_model``), a reference a trajectory record (``add_reference``), reset / freeze /
  ~/save_weights / (de)activation request bits; none of them waits for a sample, except
  deactivation, which waits until the C thread has published the zero effort that is the
  last command, and ~/save_weights, which waits for its copy of W and p_hat;
- the drain (main thread, every ``DRAIN_PERIOD``): the C thread's per-sample records feed
  the same ``Supervisor`` the python path uses (``on_state`` with the same stamps and steady
  times, ``after_step`` with the same diagnostics, ``stale`` and ``fault``), so the counts
  and reports are the python path's; the state topics go out through the node's
  ``_publish_states``, the batch's at once after its reports (so a report or a
  ~/parameters_in_effect of a batch can go out before the state messages of its earlier
  samples: readers go by stamps, and DDS orders nothing across topics); a batch of plain
  steps is taken without a loop over its records; ~/parameters_in_effect is stamped with
  the first sample that used the set. Records the ring had no room for are counted
  (``dropped_records`` in /diagnostics).
"""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np

from ..core.controller import INPUT_NAMES, check_plausible
from ..core.supervisor import WARN, Event
from ..offline.engine.one import CompiledModel
from ..offline.engine.one import unsupported as _unsupported
from ..state_layout import STATE_TOPICS
from . import rt

__all__ = ['CompiledPath', 'choose', 'DRAIN_PERIOD']

DRAIN_PERIOD = 0.01          # [s] the main thread drains the records this often


def choose(values: dict) -> tuple[str, str]:
    """('compiled' or 'python', why) for the parameter ``hot_path``; ('error', why) when
    compiled was asked for and cannot run here."""
    asked = values['hot_path']
    if asked == 'python':
        return 'python', 'hot_path python'
    why = _unsupported(values['robot'], values['law'], SimpleNamespace(
        box_center=np.asarray(values['box_center'], dtype=float),
        nn=SimpleNamespace(basis=values['nn.basis'])))
    if why is None:
        try:
            rt.library()
        except (rt.HotPathUnavailable, OSError) as exc:
            why = str(exc)
    if why is None:
        return 'compiled', 'hot_path compiled'
    return ('python' if asked == 'auto' else 'error'), why


def _domain_reason(r) -> str:
    """The python path's text for a refused input (``core.controller.check_plausible`` on
    the same q, dq and reference sample, batched as there): its name and values."""
    inputs = np.stack([r[k] for k in ('q', 'dq', 'xd', 'dxd', 'ddxd')])[:, None, :]
    try:
        check_plausible(inputs, INPUT_NAMES)
    except ValueError as exc:
        return str(exc)
    return 'dt must be finite'


def _names_of(r) -> tuple[list[str], bool]:
    """The names of a JointState refused for them (hotpath_rt.c: each ended by 0x1f, 0x1e
    when cut), and whether they are all there."""
    raw = bytes(r['names']).split(b'\0', 1)[0]
    whole = not raw.endswith(b'\x1e')
    parts = raw.rstrip(b'\x1e').split(b'\x1f')
    return [p.decode('utf-8', 'replace') for p in parts[:-1]], whole


def _bad_state_reason(r, joints) -> str:
    code, info = int(r['code']), r['info']
    if code == rt.B_LENGTHS:
        return (f'JointState arrays have lengths name={int(info[0])}, position='
                f'{int(info[1])}, velocity={int(info[2])}; expected all equal')
    names, whole = _names_of(r)
    if code == rt.B_DUPLICATE:
        if not whole:
            return (f'JointState names one joint more than once (entries {int(info[0])} and '
                    f'{int(info[1])}): got names {names} and more; expected each name once')
        dup = sorted({name for name in names if names.count(name) > 1})
        return (f'JointState names joints {dup} more than once: got names {names}, '
                f'expected each name once')           # conversions.joint_state_arrays's
    if code == rt.B_MISSING:
        missing = [j for k, j in enumerate(joints) if int(info[0]) >> k & 1]
        got = names if whole else f'{names} and more ({int(info[1])} in all)'
        return f'JointState lacks joints {missing}: got names {got}, expected {list(joints)}'
    return (f'JointState not finite: position {info[:3].tolist()}, velocity '
            f'{info[3:].tolist()}')


# the diagnostics fields of ~/controller_state in the order of its labels (x_ref: the
# reference sampled, the record's xd; the others the record's OneStep)
_STATE_FIELDS = tuple(STATE_TOPICS.values())


def _state_rows(recs, idx) -> np.ndarray:
    """(m, 24) values of ~/controller_state for the records ``idx`` (STATE_LABELS' order)."""
    d = recs['d'][idx]
    return np.concatenate([recs['xd'][idx] if f == 'x_ref' else d[f] for f in _STATE_FIELDS],
                          axis=1)


def _diagnostics(d) -> SimpleNamespace:
    """One record's OneStep as the StepDiagnostics of one robot that Supervisor.after_step
    reads (rows of shape (1, 3))."""
    return SimpleNamespace(
        x=d['x'][None].copy(), z=d['z'][None].copy(), omega=d['omega'][None].copy(),
        tau_x=d['tau_x'][None].copy(), tau_unsaturated=d['tau_unsaturated'][None].copy(),
        weight_norms=d['weight_norms'][None].copy(), p_hat=d['p_hat'][None].copy(),
        barrier_margin=d['barrier_margin'][None].copy(), shortfall=d['shortfall'][None].copy(),
        saturated=np.array([bool(d['saturated'])]), violation=np.array([bool(d['violation'])]),
        adapted_dt=np.array([float(d['adapted_dt'])]), dt_capped=bool(d['dt_capped']),
        singular_value=None, near_singular=None)


class CompiledPath:
    """The node's bridge to its C thread (see the module docstring)."""

    def __init__(self, node, joints, lossless: bool, depth: int) -> None:
        self.node = node
        self.hp = rt.HotPath(node, joints, lossless, depth)
        self.frozen = False
        self._events: dict[int, tuple] = {}   # gen -> (params entry or None, ParameterEvent)
        # the executor thread adds to _events, the main thread's drain takes from it: a set
        # and its entry under one lock, so a record of the new model cannot be drained before
        # its entry is there, and the drain never iterates while a set adds (a controller
        # under parameter sets at 1 kHz died of 'dictionary changed size during iteration')
        self._events_lock = threading.Lock()
        self._gen_seen = 0
        self._hold_peak = None
        self.last_dropped = 0

    # -- hand-over (executor thread) ------------------------------------------------------
    @staticmethod
    def make_core(params, kinematics) -> CompiledModel:
        return CompiledModel(params, kinematics, rt.library())

    def configured(self, core: CompiledModel, settings, event) -> None:
        """A configured core: references start over, the model applies from the next
        sample, and ``event`` is published stamped with it."""
        self.hp.request(rt.R_CLEAR)
        self._hold_peak = None
        with self._events_lock:
            gen = self.hp.set_model(core, settings)
            self._events[gen] = (None, event)

    def new_params(self, core: CompiledModel, entry, settings) -> None:
        values, params, event = entry
        core.set_params(params)
        with self._events_lock:
            gen = self.hp.set_model(core, settings)
            self._events[gen] = (entry, event)

    def add_reference(self, start_ns, traj, peak) -> str | None:
        """None when handed over, else why not."""
        if self.hp.pending_references() >= 200:
            return (f'{self.hp.pending_references()} trajectories are in force or scheduled '
                    f'already; expected fewer than 200 (send one that replaces them)')
        if not self.hp.add_reference(start_ns, traj, peak):
            return 'the hot path has 256 references waiting for the next sample; expected fewer'
        # judged from now on: a kc must hold against it before its first sample too
        self.node._ref_peak = self.peak()
        return None

    def peak(self):
        p = self.hp.peak()
        if self._hold_peak is None:
            return p
        return self._hold_peak if p is None else np.maximum(p, self._hold_peak)

    def last_x(self):
        """The x of the last sample stepped, or None: current to the last command sent
        (node._x_last waits for the drain, up to DRAIN_PERIOD behind)."""
        return self.hp.last_x()

    def reference_active(self) -> bool:
        return self.hp.pending_references() > 0 or self._hold_peak is not None

    def reset(self) -> None:
        self.hp.request(rt.R_RESET)

    def freeze(self, on: bool) -> None:
        self.frozen = bool(on)
        self.hp.request(rt.R_FREEZE if on else rt.R_THAW)

    def clear(self) -> None:
        self.hp.request(rt.R_CLEAR)
        self._hold_peak = None

    def activate(self) -> bool:
        return self.hp.request(rt.R_ACTIVATE, 2.0)

    def stop_commanding(self) -> None:
        self.hp.stop_commanding(2.0)

    def snapshot(self):
        return self.hp.snapshot(2.0)

    # -- the drain (main thread) ----------------------------------------------------------
    def drain(self) -> int:
        node = self.node
        recs = self.hp.drain()
        dropped = self.hp.dropped
        if dropped != self.last_dropped:
            node._report(Event(WARN, f'{dropped - self.last_dropped} sample records of the '
                               f'compiled hot path dropped (ring full; {dropped} in all): '
                               'their state topics and reports are missing', True))
            self.last_dropped = dropped
        if recs is None:
            return 0
        sup = node.sup
        # the batch's columns as Python lists, once: a numpy scalar a field a record costs
        # more than the step did (docs/performance.md, "The drain")
        kinds, stamps = recs['kind'].tolist(), recs['stamp_ns'].tolist()
        nows, gens, flags = recs['now_ns'].tolist(), recs['gen'].tolist(), recs['flags'].tolist()
        d_all = recs['d']
        # the samples after_step can report something on (it returns nothing for the rest);
        # a new parameter set within the batch may change near_bound: then all of them
        if max(gens) > self._gen_seen:
            noisy = [True] * len(kinds)
        else:
            noisy = ((d_all['dt_capped'] != 0) | (d_all['violation'] != 0)
                     | (d_all['saturated'] != 0)
                     | (d_all['barrier_margin'].min(axis=1) < sup.settings.near_bound)).tolist()
        taus = recs['tau']
        publish, last = [], None
        if self._quiet_batch(kinds, stamps, flags, noisy):
            # every record a plain step whose stamp follows the last one's: what the loop
            # below would do, a batch at once (on_state: no event, t_prev and last_state_at
            # the last record's; after_step: nothing to report)
            sup.t_prev, sup.last_state_at = stamps[-1], nows[-1]
            first = node.samples + 1
            node.samples += len(kinds)
            k0 = -first % node.decimation            # the first record whose count publishes
            publish = list(range(k0, len(kinds), node.decimation))
            last = len(kinds) - 1
            node._last_cmd = taus[last]               # (copied below)
        for i, kind in enumerate(kinds if last is None else ()):
            stamp, now = stamps[i], nows[i]
            self._apply_gen(gens[i], stamp)
            if kind == rt.K_BAD_STATE:
                sup.last_state_at = now
                self._fault(f'bad JointState skipped: '
                            f'{_bad_state_reason(recs[i], node.joints)}', recs[i])
                continue
            if kind == rt.K_STALE:
                reason = sup.stale(now) or (f'stale state: no JointState for '
                                            f'{float(recs[i]["info"][0]):.3f} s (state_timeout '
                                            f'{sup.settings.state_timeout:g} s, steady clock)')
                self._fault(reason, recs[i])
                continue
            dt, events = sup.on_state(stamp, now)
            for e in events:
                node._report(e)
            if kind == rt.K_REFUSED:
                r = recs[i]
                code = int(r['code'])
                why = ('x_ref: no reference yet' if code == rt.F_NO_REFERENCE else
                       f'x_ref {r["info"][:3].tolist()} leaves the constraint set |x_i| < '
                       f'kc_i = {node.params.kc.tolist()}' if code == 1 else
                       _domain_reason(r))
                self._fault(f'control step refused: {why}', r)
                continue
            if flags[i] & rt.F_HOLD:
                x = d_all['x'][i].copy()
                self._hold_peak = np.abs(x)
                node._ref_peak = self.peak()
                node._report(Event(WARN, f'no reference yet: holding x = {x.tolist()}'))
            node._last_cmd = taus[i]                  # a view, copied once after the loop
            node.samples += 1
            last = i
            if noisy[i]:
                for e in sup.after_step(_diagnostics(d_all[i]), node.params.kc,
                                        node.params.effort_limit, dt):
                    node._report(e)
            if node.samples % node.decimation == 0:
                publish.append(i)
        if np.may_share_memory(node._last_cmd, recs):
            node._last_cmd = node._last_cmd.copy()     # not a view that keeps the batch alive
        if last is not None:
            r = recs[last]
            node._x_last = r['d']['x'].copy()
            node._ref_now = (r['xd'].copy(), r['dxd'].copy(), r['ddxd'].copy())
        if publish:
            node._publish_states(recs['stamp_ns'][publish], _state_rows(recs, publish))
        node._ref_peak = self.peak()
        return len(recs)

    def _quiet_batch(self, kinds, stamps, flags, noisy) -> bool:
        """Whether every record of the batch is a plain step (no fault, refusal, hold or
        thing to report) whose stamp is the last one's plus a step within resync_after, with
        the supervisor receiving states: then on_state and after_step report nothing."""
        sup = self.node.sup
        if sup.stale_active or sup.t_prev is None or any(noisy) or any(kinds) \
                or any(flags):
            return False
        limit = sup.settings.resync_after
        prev = sup.t_prev
        for t in stamps:
            dt = (t - prev) * 1e-9
            if not 0.0 < dt <= limit:
                return False
            prev = t
        return True

    def _apply_gen(self, gen: int, stamp: int) -> None:
        """The first record of model ``gen``: its parameter set is in effect from here."""
        if gen <= self._gen_seen or stamp < 0:     # (a stale fault has no stamp)
            return
        node = self.node
        with self._events_lock:
            due = [(g, self._events.pop(g)) for g in sorted(k for k in self._events
                                                            if k <= gen)]
        for g, (entry, event) in due:
            if entry is not None:
                values, params, _ = entry
                node.params, node.values = params, values
                node.sup.settings = node._settings(values)
                node.decimation = int(values['state_decimation'])
                with node._handoff:
                    if node._inbox.params is entry:
                        node._inbox.params = None
                node.get_logger().info('new parameters in effect from this sample on')
            if g == gen and event is not None and stamp >= 0:
                sec, nsec = divmod(stamp, 1_000_000_000)
                event.stamp.sec, event.stamp.nanosec = sec, nsec
                node.params_pub.publish(event)
        self._gen_seen = gen

    def _fault(self, reason: str, r) -> None:
        node = self.node
        _, event = node.sup.fault(reason, node._last_cmd)    # counts it, as the python path
        node._last_cmd = r['tau'].copy()                      # what the C thread published
        node._report(event)

    # -- teardown ------------------------------------------------------------------------
    def wait_acked(self, timeout: float) -> bool:
        return self.hp.wait_acked(timeout)

    def destroy(self) -> None:
        self.hp.destroy()
