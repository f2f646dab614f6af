"""``replay BAG --out DIR [--params FILE] [--set name:=value ...]``: counterfactual replay.

Offline and pure (no rclpy, no ROS graph): the recorded ``/joint_states`` and the recorded
reference go through the core controller (``IblfController``) exactly as the controller node
takes them, with the recorded gains or with new ones. It writes, beside the recorded values:
the commanded efforts, the tracking error z = x - x_d, the virtual control error
omega = dx - alpha and the barrier margins 1 - |x_i|/kc_i (``DIR/replay.csv``), a figure
(``DIR/replay.png``), a table (printed), and ``DIR/replay.json`` with ``max_abs_effort_diff``,
the largest difference from the recorded efforts.

What it cannot show: the plant does not react. Every sample takes the recorded state, so new
gains change the efforts, never the motion that follows; it is open loop. The closed loop
with new gains is ``simulate`` (offline) or ``demo`` (through ROS).

The node's decisions, in its order (``controller_node._on_state``), sample by sample:
- a state is answered only while the controller was active: from the first state with a
  recorded command (``stamp=<ns>``) on; a ``joints`` command (deactivation) ends that, the
  next answered state starts a new time line (``Supervisor.restart``);
- a malformed state is the fault action; dt comes from ``Supervisor.on_state``;
- the parameter sets of ``~/parameters_in_effect`` come into force at the sample whose stamp
  they carry; the first one is the set the controller was configured with;
- a reference is picked up at some sample after it was published. The bag does not say
  which one, so, with the recorded gains, each candidate (picked up now, or later) is stepped
  and the one that reproduces the recorded command kept (a few candidates live side by side
  while they agree). That schedule is then used with the new gains. Before the first
  reference the controller holds its current position, as the node does;
- a fault between samples (``fault`` command: stale state) drops the pending adaptation step;
- W_hat and p_hat start from the parameter set's ``weights_file`` when it names one, read and
  checked as the node does at configure (a file of another basis, law, joints or model is
  refused, naming the difference); a missing file is an error: the run cannot be
  reproduced without it. A relative path is read from replay's working directory, and the
  file must hold the weights as they were at configure (``~/save_weights`` may have
  overwritten it since: then ``reproduces_recording`` is false).

Not in a bag, so not replayed: ``~/reset_adaptation`` and ``~/freeze_adaptation`` calls. A
run that used them shows up as ``reproduces_recording: false`` from their sample on.

Overrides: ``--params FILE`` (a ROS params file, or a scenario: the ``ibnlf_controller`` and
``/**`` sections) and ``--set name:=value`` (YAML values, the last one wins) replace those
parameters in every recorded set; a parameter they do not name keeps its recorded value and
its recorded live changes. A bag without ``parameters_in_effect`` needs ``--params``.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import sys
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..bag.reader import BagInputError, open_run
from ..core.controller import IblfController
from ..core.errors import ReferenceError_
from ..core.reference import PointTrajectory, ReferenceManager
from ..core.supervisor import Supervisor, SupervisorSettings
from ..core.weights import WeightsFileError, load_into, read_weights
from ..params import yamlfile
from ..params.controller import (
    CONTROLLER_NODE,
    CONTROLLER_SCHEMA,
    controller_params_from,
    kinematics_from,
    weights_identity,
)
from ..params.spec import merge
from ..state_layout import (
    STATE_TOPIC,
    STATE_TYPE,
    VECTOR_TYPE,
    StateLayoutError,
    columns,
    decode_state,
)
from .analyze import _label, _param_value

__all__ = ['replay', 'main', 'ReplayError', 'RecordedRun', 'read_run', 'parse_set',
           'overrides_from_file', 'TOLERANCE']

# [N m, N]: "reproduces the recorded command". On the machine that recorded the bag the replay
# is exact in practice (the same core step on the same float64 states, references and gains,
# bit for bit from CDR); the tolerance is for a bag replayed on another CPU, where numpy's SIMD
# kernels for exp/sin/tanh differ in the last ulp and the adaptive weights carry that
# difference from sample to sample. 1e-9 is far above that drift and far below what any
# gain change does to the command (test_replay: > 1 N for a change of kw and kz).
TOLERANCE = 1e-9
MAX_BRANCHES = 16          # candidate reference schedules followed side by side
JOINT_STATES = '/joint_states'
COMMANDS = '/effort_controller/commands'
STATE_SUFFIXES = {'z': '/tracking_error', 'omega': '/velocity_error',
                  'margin': '/barrier_margin', 'x_ref': '/task_reference'}
# the same quantities in ~/controller_state (labels <quantity>.x|y|z, docs/topics.md)
STATE_QUANTITIES = {k: v.lstrip('/') for k, v in STATE_SUFFIXES.items()}


class ReplayError(ValueError):
    """The bag or the overrides cannot be replayed; the message says why."""


# -- reading the bag ---------------------------------------------------------------------

@dataclass
class Command:
    kind: str                       # 'answer', 'fault', 'fault_answer', 'joints'
    stamp: int | None
    tau: np.ndarray
    publish_ns: int


@dataclass
class RecordedRun:
    states: list                    # [(publish_ns, JointState)] in publication order
    commands: list                  # [Command] in publication order
    references: list                # [(publish_ns, MultiDOFJointTrajectory)]
    parameter_sets: list            # [(stamp_ns, {name: value})]
    recorded: dict                  # 'z', 'omega', 'margin', 'x_ref' -> {stamp: (3,)}
    topics: dict = field(default_factory=dict)


def _command(raw_msg, publish_ns: int) -> Command:
    label = raw_msg.layout.dim[0].label if len(raw_msg.layout.dim) else ''
    tau = np.asarray(raw_msg.data, dtype=float).copy()
    fault = label.startswith('fault')
    rest = label.removeprefix('fault').strip()
    stamp = None
    if rest.startswith('stamp='):
        try:
            stamp = int(rest[6:])
        except ValueError:
            stamp = None
    if stamp is None:
        return Command('fault' if fault else 'joints', None, tau, publish_ns)
    return Command('fault_answer' if fault else 'answer', stamp, tau, publish_ns)


def read_run(path) -> RecordedRun:
    """The recorded states, commands, references, parameter sets and state topics."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    rb = open_run(path)
    mcap = rb.open_path if rb.recovered else rb.mcap
    store = get_typestore(Stores.ROS2_JAZZY)
    try:
        with open(mcap, 'rb') as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            chans = {c.topic: (summary.schemas[c.schema_id].name if c.schema_id in
                               summary.schemas else '') for c in summary.channels.values()}
            want = {}
            if chans.get(JOINT_STATES) == 'sensor_msgs/msg/JointState':
                want[JOINT_STATES] = 'states'
            if chans.get(COMMANDS) == 'std_msgs/msg/Float64MultiArray':
                want[COMMANDS] = 'commands'
            for topic, typ in chans.items():
                if typ == 'trajectory_msgs/msg/MultiDOFJointTrajectory' and \
                        topic.endswith('/reference'):
                    want[topic] = 'references'
                elif typ == 'rcl_interfaces/msg/ParameterEvent' and \
                        topic.endswith('/parameters_in_effect'):
                    want[topic] = 'parameter_sets'
                elif typ == VECTOR_TYPE:
                    for key, suffix in STATE_SUFFIXES.items():
                        if topic.endswith(f'/{CONTROLLER_NODE}{suffix}'):
                            want[topic] = key
                elif typ == STATE_TYPE and topic.endswith(f'/{CONTROLLER_NODE}/{STATE_TOPIC}'):
                    want[topic] = 'state'
            if 'state' in want.values():
                # one form is enough: the labelled message when the bag has it (both forms
                # carry the same values, with state_vector_topics)
                want = {t: k for t, k in want.items() if k not in STATE_SUFFIXES}
            missing = [t for t, k in ((JOINT_STATES, 'states'), (COMMANDS, 'commands'))
                       if k not in want.values()]
            if missing:
                raise ReplayError(f'{path}: the bag lacks {missing} (it has {sorted(chans)}); '
                                  'replay needs the recorded states and commands of a run')
            run = RecordedRun([], [], [], [], {k: {} for k in STATE_SUFFIXES}, want)
            cols = None
            for _, ch, m in reader.iter_messages(topics=list(want), log_time_order=True):
                kind = want[ch.topic]
                if kind == 'state':
                    stamp, labels, values = decode_state(bytes(m.data), ch.topic)
                    if cols is None or cols[0] != labels:
                        cols = (labels, columns(labels, STATE_QUANTITIES.values(), ch.topic))
                    for key, q in STATE_QUANTITIES.items():
                        run.recorded[key][stamp] = values[cols[1][q]]
                    continue
                msg = store.deserialize_cdr(bytes(m.data), chans[ch.topic])
                if kind == 'states':
                    run.states.append((m.publish_time, msg))
                elif kind == 'commands':
                    run.commands.append(_command(msg, m.publish_time))
                elif kind == 'references':
                    run.references.append((m.publish_time, msg))
                elif kind == 'parameter_sets':
                    stamp = int(msg.stamp.sec) * 1_000_000_000 + int(msg.stamp.nanosec)
                    values = {p.name: _param_value(p.value) for p in msg.changed_parameters}
                    run.parameter_sets.append((stamp, values))
                else:
                    s = msg.header.stamp
                    v = msg.vector
                    run.recorded[kind][int(s.sec) * 1_000_000_000 + int(s.nanosec)] = \
                        np.array([v.x, v.y, v.z])
    except (McapError, ValueError, KeyError, OSError) as exc:
        if isinstance(exc, ReplayError | BagInputError):
            raise
        if isinstance(exc, StateLayoutError):
            raise ReplayError(f'{path}: {exc}') from None
        raise ReplayError(f'{path}: cannot read the bag ({type(exc).__name__}: {exc})') from None
    # by publication time, which orders one publisher's messages (log times can tie)
    run.states.sort(key=lambda s: s[0])
    run.commands.sort(key=lambda c: c.publish_ns)
    run.references.sort(key=lambda r: r[0])
    run.parameter_sets.sort(key=lambda p: p[0])
    return run


# -- overrides ---------------------------------------------------------------------------

def _flatten(tree: Mapping, prefix: str = '') -> dict:
    out = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f'{prefix}{k}.'))
        else:
            out[f'{prefix}{k}'] = v
    return out


def overrides_from_file(path) -> dict:
    """Controller parameters of a ROS params file (``/**`` then ``ibnlf_controller``)."""
    p = Path(path)
    try:
        doc = yamlfile.load(p.read_text())
    except OSError as exc:
        raise ReplayError(f'--params {p}: cannot read it ({exc.strerror or exc})') from None
    except yaml.YAMLError as exc:
        raise ReplayError(f'--params {p}: not valid YAML ({exc})') from None
    if not isinstance(doc, Mapping):
        raise ReplayError(f'--params {p}: expected a mapping of node sections, got '
                          f'{type(doc).__name__}')
    names = {s.name for s in CONTROLLER_SCHEMA}
    out = {}
    for section in ('/**', CONTROLLER_NODE, f'/{CONTROLLER_NODE}'):
        sec = doc.get(section)
        if sec is None:
            continue
        params = sec.get('ros__parameters') if isinstance(sec, Mapping) else None
        if not isinstance(params, Mapping):
            raise ReplayError(f'--params {p}: section {section!r} has no ros__parameters '
                              'mapping')
        out.update({k: v for k, v in _flatten(params).items() if k in names})
    if not out:
        raise ReplayError(f'--params {p}: no {CONTROLLER_NODE} parameter in it; expected a '
                          f'{CONTROLLER_NODE}: {{ros__parameters: ...}} section')
    return out


def parse_set(text: str) -> tuple[str, object]:
    """``name:=value`` (value in YAML, as ``ros2 run ... -p`` reads it)."""
    if ':=' not in text:
        raise ReplayError(f'--set {text!r}: expected name:=value, e.g. kw:=[200.0, 20.0, 20.0]')
    name, value = text.split(':=', 1)
    name = name.strip()
    if name not in {s.name for s in CONTROLLER_SCHEMA}:
        raise ReplayError(f'--set {text!r}: unknown parameter {name!r}; expected one of the '
                          f'{CONTROLLER_NODE} parameters (e.g. kc, kz, kw, gamma)')
    try:
        return name, yamlfile.load(value)
    except yaml.YAMLError as exc:
        raise ReplayError(f'--set {text!r}: the value is not valid YAML ({exc})') from None


# -- the replay engine -------------------------------------------------------------------

def _settings(v: Mapping) -> SupervisorSettings:
    return SupervisorSettings(state_timeout=float(v['state_timeout']),
                              max_adaptation_dt=float(v['max_adaptation_dt']),
                              fault_action=v['fault_action'])


def _gains(values: Mapping, where: str):
    try:
        full = merge(CONTROLLER_SCHEMA, values, CONTROLLER_NODE)
        return full, controller_params_from(full)
    except ValueError as exc:
        raise ReplayError(f'{where}: {exc}') from None


def _start_weights(core, values: Mapping, params, kin) -> str | None:
    """W_hat and p_hat from the parameter set's ``weights_file``, as the node loads them at
    configure (refused unless the file belongs to this basis, law, joints and model); the
    path read, or None when ``weights_file`` is empty (W_hat(0) = weight_initial)."""
    source = values.get('weights_file') or ''
    if not source:
        return None
    path = Path(source).expanduser()
    try:
        saved = read_weights(path, weights_identity(values, kin, params=params))
    except WeightsFileError as exc:
        raise ReplayError(f"the run started from weights_file {source!r}, and replay starts "
                          f"from it too, as the node did at configure: {exc}. Pass the file "
                          f"as it was then with --set 'weights_file:=PATH', or --set "
                          f"'weights_file:=\"\"' to start from weight_initial") from None
    load_into(core, saved.W, saved.p_hat)
    return str(path)


class _Controller:
    """The controller node's per-sample state and decisions, without ROS."""

    def __init__(self, values: dict, params) -> None:
        self.values, self.params = values, params
        self.kin = kinematics_from(values)
        self.joints = list(values['joints']) if values['robot'] == 'rrp' else \
            list(self.kin.joint_names)
        self.core = IblfController(params, self.kin)
        self.weights_file = _start_weights(self.core, values, params, self.kin)
        self.sup = Supervisor(_settings(values))
        self.refs = ReferenceManager()
        self.last_cmd = np.zeros(len(self.joints))
        self.refused: list[str] = []

    def fault(self) -> np.ndarray:
        self.core.discard_pending()
        tau, _ = self.sup.fault('replay', self.last_cmd)
        self.last_cmd = tau
        return tau

    def sample(self, msg, new_set, refs: list) -> tuple[str, np.ndarray, object, object]:
        """One state, as ``_on_state``: (kind, tau, diagnostics or None, x_d or None)."""
        from ..nodes.conversions import MessageError, joint_state_arrays
        try:
            q, dq, t_ns = joint_state_arrays(msg, self.joints)
        except MessageError:
            return 'fault', self.fault(), None, None
        dt, _ = self.sup.on_state(t_ns, 0)
        if new_set is not None:                               # _pick_up: parameters first
            self.values, self.params = new_set
            self.core.set_params(self.params)
            self.sup.settings = _settings(self.values)
        for start, traj, peak in refs:                        # then the references
            if np.any(self.params.box_center):
                peak = np.asarray(traj.peak_about(self.params.box_center), dtype=float)
            if self.sup.check_reference(peak, self.params.kc) is None:
                self.refs.add(start, traj)
            else:
                self.refused.append(f'reference with max |x_d| {peak.tolist()} refused under '
                                    f'kc {self.params.kc.tolist()}')
        if not self.refs.active:
            x_now = self.kin.fk(q)
            if np.all(np.abs(x_now - self.params.box_center) < self.params.kc):
                self.refs.add(t_ns, PointTrajectory([0.0], [x_now]))
        try:
            xd, dxd, ddxd = self.refs.sample(t_ns)
            tau, d = self.core.step(q, dq, xd, dxd, ddxd, dt)
        except (ValueError, ReferenceError_):
            return 'fault', self.fault(), None, None
        self.last_cmd = tau
        return 'answer', tau, d, xd


def _trajectory(msg):
    from ..nodes.conversions import MessageError, trajectory_from_msg
    try:
        start, traj = trajectory_from_msg(msg)
        return start, traj, np.asarray(traj.bounds(), dtype=float)
    except (MessageError, ValueError):
        return None


@dataclass
class _Sample:
    index: int
    stamp: int
    msg: object
    publish_ns: int
    command: Command | None
    before: list                    # stamp-less commands published just before it


def _samples(run: RecordedRun) -> list[_Sample]:
    """States with their recorded answer and the stamp-less commands before it."""
    by_stamp: dict[int, deque] = {}
    for i, c in enumerate(run.commands):
        if c.stamp is not None:
            by_stamp.setdefault(c.stamp, deque()).append(i)
    used = set()
    out = []
    for k, (pub, msg) in enumerate(run.states):
        s = msg.header.stamp
        stamp = int(s.sec) * 1_000_000_000 + int(s.nanosec)
        q = by_stamp.get(stamp)
        ci = q.popleft() if q else None
        if ci is not None:
            used.add(ci)
        out.append(_Sample(k, stamp, msg, pub, run.commands[ci] if ci is not None else None,
                           []))
    # a stamp-less command goes before the first sample answered after it
    answered = [(s.command.publish_ns, s) for s in out if s.command is not None]
    j = 0
    for i, c in enumerate(run.commands):
        if c.stamp is not None or i in used:
            continue
        while j < len(answered) and answered[j][0] < c.publish_ns:
            j += 1
        if j < len(answered):
            answered[j][1].before.append(c)
    return out


def _matches(kind: str, tau: np.ndarray, command: Command | None) -> bool:
    if command is None:
        return True
    return (tau.shape == command.tau.shape and (kind == 'fault') == command.kind.startswith(
        'fault') and float(np.max(np.abs(tau - command.tau), initial=0.0)) <= TOLERANCE)


class _Rows:
    """What each sample computed, in arrays (a long bag must not keep an object a sample):
    kind 0 (not answered: the controller was inactive), 1 (a command) or 2 (the fault
    action); the effort, z, omega, the barrier margins and x_d."""

    def __init__(self, n: int) -> None:
        self.kind = np.zeros(n, dtype=np.int8)
        for name in ('tau', 'z', 'omega', 'margin', 'x_ref'):
            setattr(self, name, np.full((n, 3), np.nan))

    def put(self, i: int, kind: str, tau, d, xd) -> None:
        self.kind[i] = 2 if kind == 'fault' else 1
        self.tau[i] = tau
        if d is not None:
            self.z[i], self.omega[i], self.margin[i] = d.z[0], d.omega[0], d.barrier_margin[0]
            self.x_ref[i] = xd


def _run(samples, sets_at, initial, refs, schedule=None):
    """Step every sample; returns (rows, pick-ups {sample index: references}, the first
    sample whose recorded command was not reproduced or None).

    ``schedule`` fixes the pick-ups. Without it they are found against the recorded
    commands: at a sample where references published before its command are waiting, the
    earliest pick-up that reproduces the command is taken (picking up all of them, then one
    fewer, ...). When none does, all are picked up and the sample is the mismatch."""
    ctl = _Controller(*initial)
    active = False
    next_ref = 0
    pickups: dict[int, int] = {}
    rows = _Rows(len(samples))
    mismatch = None
    for k, s in enumerate(samples):
        for c in s.before:
            if c.kind == 'joints':                 # deactivated: a zero effort, then nothing
                active = False
                ctl.last_cmd = np.zeros_like(ctl.last_cmd)
            elif active:                           # the fault action between samples
                ctl.fault()
        if not active:
            if s.command is None:
                continue
            active = True                          # activated: a new time line
            ctl.sup.restart()
        if schedule is not None:
            options = [schedule.get(s.index, 0)]
        else:
            limit = s.command.publish_ns if s.command is not None else s.publish_ns
            ready = next_ref
            while ready < len(refs) and refs[ready][0] <= limit:
                ready += 1
            options = list(range(ready - next_ref, -1, -1))
        tried = []
        for n in options:
            trial = ctl if len(options) == 1 else copy.deepcopy(ctl)
            picked = [r[1] for r in refs[next_ref:next_ref + n] if r[1] is not None]
            kind, tau, d, xd = trial.sample(s.msg, sets_at.get(s.index), picked)
            tried.append((trial, n, (kind, tau, d, xd), _matches(kind, tau, s.command)))
            if tried[-1][3]:
                break
        # none reproduces the command: all that were published before it are picked up
        chosen = tried[-1] if tried[-1][3] else tried[0]
        ctl, n, row, ok = chosen
        if n:
            pickups[s.index] = n
            next_ref += n
        rows.put(k, *row)
        if not ok and mismatch is None:
            mismatch = s
    return rows, pickups, ctl, mismatch


# -- the replay --------------------------------------------------------------------------

def _table(rec: dict, rep: dict) -> str:
    rows = [('RMS z [m]', 'rms_z'), ('max |z| [m]', 'max_abs_z'),
            ('min barrier margin', 'min_barrier_margin'), ('peak |tau|', 'peak_tau'),
            ('RMS tau', 'rms_tau')]
    lines = [f"{'metric':<22}{'':>10}{'axis 1':>13}{'axis 2':>13}{'axis 3':>13}"]
    for label, key in rows:
        for name, m in (('recorded', rec), ('replayed', rep)):
            vals = m.get(key)
            cells = ''.join(f'{v:>13.5g}' if v is not None else f"{'-':>13}"
                            for v in (vals or [None] * 3))
            lines.append(f'{label:<22}{name:>10}{cells}')
    return '\n'.join(lines)


def _metrics(z, tau, margin) -> dict:
    def per_axis(f, a):
        a = a[np.isfinite(a).all(axis=1)] if a.size else a
        return None if a.size == 0 else [float(v) for v in f(a)]
    return {'rms_z': per_axis(lambda a: np.sqrt(np.mean(a * a, axis=0)), z),
            'max_abs_z': per_axis(lambda a: np.max(np.abs(a), axis=0), z),
            'min_barrier_margin': per_axis(lambda a: np.min(a, axis=0), margin),
            'peak_tau': per_axis(lambda a: np.max(np.abs(a), axis=0), tau),
            'rms_tau': per_axis(lambda a: np.sqrt(np.mean(a * a, axis=0)), tau)}


def _figure(path: Path, t, cols: dict, title: str) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(3, 3, figsize=(13, 8), sharex=True)
    for row, (key, label) in enumerate((('tau', 'effort'), ('z', 'z = x - x_d [m]'),
                                        ('margin', 'barrier margin'))):
        for ax_i in range(3):
            ax = axes[row, ax_i]
            ax.plot(t, cols[f'{key}_recorded'][:, ax_i], color='0.6', lw=2.0, label='recorded')
            ax.plot(t, cols[f'{key}_replayed'][:, ax_i], color='C0', lw=0.9, label='replayed')
            ax.set_title(f'{label}, axis {ax_i + 1}', fontsize=9)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel('t [s]')
    fig.suptitle(f'{title} (open loop: the recorded states, the plant does not react)',
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def replay(bag, out, params_file=None, sets=()) -> dict:
    """Replay a bag into DIR (see the module docstring); returns the replay.json document."""
    run = read_run(bag)
    overrides = overrides_from_file(params_file) if params_file else {}
    for text in sets:
        name, value = parse_set(text)
        overrides[name] = value
    if not run.parameter_sets and not params_file:
        raise ReplayError(f'{bag}: no ~/parameters_in_effect in the bag, so the recorded gains '
                          'are unknown; pass --params FILE with the gains to replay')
    samples = _samples(run)
    if not any(s.command is not None for s in samples):
        raise ReplayError(f'{bag}: no recorded command answers any of the '
                          f'{len(samples)} states (label stamp=<ns>); expected a run of the '
                          'controller')
    index_of = {}
    for s in samples:
        index_of.setdefault(s.stamp, s.index)
    refs = [(pub, _trajectory(msg)) for pub, msg in run.references]

    def schedule_sets(extra: Mapping):
        recorded = run.parameter_sets or [(samples[0].stamp, {})]
        first_values = dict(recorded[0][1])
        first_values.update(extra)
        initial = _gains(first_values, 'the first parameter set' + (' with the overrides'
                                                                   if extra else ''))
        at, applied = {}, []
        for stamp, values in recorded[1:]:
            v = dict(values)
            v.update(extra)
            k = index_of.get(stamp)
            if k is None:
                applied.append({'stamp_ns': stamp, 'sample': None})
                continue
            at[k] = _gains(v, f'the parameter set stamped {stamp}')
            applied.append({'stamp_ns': stamp, 'sample': k})
        return initial, at, applied

    # 1. the recorded gains: find when the references were picked up, check the bag
    base_over = {} if run.parameter_sets else overrides
    initial, sets_at, applied = schedule_sets(base_over)
    rows, schedule, ctl, mismatch = _run(samples, sets_at, initial, refs)
    recorded_rows = rows
    recorded_weights = ctl.weights_file
    # 2. the new gains over the same samples and schedule
    if overrides and run.parameter_sets:
        initial, sets_at, applied = schedule_sets(overrides)
        rows, _, ctl, _ = _run(samples, sets_at, initial, refs, schedule)

    n = len(samples)
    nan3 = np.full(3, np.nan)
    t_ns = np.array([s.stamp for s in samples], dtype=np.int64)
    tau_rec = np.full((n, 3), np.nan)
    for i, s in enumerate(samples):
        if s.command is not None and s.command.tau.shape == (3,):
            tau_rec[i] = s.command.tau
    has_cmd = np.array([s.command is not None for s in samples], dtype=bool)
    cols = {'tau_recorded': tau_rec, 'tau_replayed': rows.tau,
            'z_recorded': np.array([run.recorded['z'].get(s.stamp, nan3) for s in samples]),
            'z_replayed': rows.z,
            'omega_recorded': np.array([run.recorded['omega'].get(s.stamp, nan3)
                                        for s in samples]),
            'omega_replayed': rows.omega,
            'margin_recorded': np.array([run.recorded['margin'].get(s.stamp, nan3)
                                         for s in samples]),
            'margin_replayed': rows.margin, 'x_ref_replayed': rows.x_ref}
    answered = rows.kind > 0
    fault = rows.kind == 2

    def diff_of(r: _Rows) -> float:
        d = np.abs(r.tau - tau_rec)[(r.kind > 0) & has_cmd]
        return float(np.max(d, initial=0.0)) if not np.isnan(d).any() else float('inf')

    keep = answered
    t0 = int(t_ns[keep][0]) if keep.any() else 0
    t = (t_ns - t0) * 1e-9

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ReplayError(f'--out {out} is an existing file; expected a directory')
    out.mkdir(parents=True, exist_ok=True)
    with open(out / 'replay.csv', 'w', newline='') as f:
        w = csv.writer(f)
        names = ['sample', 't', 'stamp_ns', 'fault'] + [f'{k}_{i + 1}' for k in cols
                                                         for i in range(3)]
        w.writerow(names)
        for i in np.flatnonzero(keep):
            w.writerow([int(i), repr(float(t[i])), int(t_ns[i]), int(fault[i])] +
                       [repr(float(v)) for k in cols for v in cols[k][i]])
    _figure(out / 'replay.png', t[keep], {k: v[keep] for k, v in cols.items()},
            f"{_label(Path(bag))}: {'recorded gains' if not overrides else 'new gains'}")

    rec_diff = diff_of(recorded_rows)
    doc = {
        'bag': str(bag),
        'gains': 'recorded' if not overrides else
                 ('recorded with overrides' if run.parameter_sets else 'from --params'),
        'overrides': {k: v for k, v in overrides.items()},
        'weights_file': ctl.weights_file,
        'recorded_gains_weights_file': recorded_weights,
        'samples': int(keep.sum()),
        'states_in_bag': n,
        'states_without_recorded_command': int(np.sum(answered & ~has_cmd)),
        'max_abs_effort_diff': diff_of(rows),
        'recorded_gains_max_abs_effort_diff': rec_diff,
        'reproduces_recording': bool(mismatch is None and rec_diff <= TOLERANCE),
        'tolerance': TOLERANCE,
        'first_mismatch': None if mismatch is None else
        {'sample': mismatch.index, 'stamp_ns': mismatch.stamp},
        'parameter_sets': [{'stamp_ns': run.parameter_sets[0][0],
                            'sample': index_of.get(run.parameter_sets[0][0])}]
        if run.parameter_sets else [],
        'references': [{'published_ns': int(refs[i][0]), 'sample': None, 'refused': False}
                       for i in range(len(refs))],
        'faults': int(fault.sum()),
        'refused_references': ctl.refused,
        'recorded': _metrics(cols['z_recorded'][keep], cols['tau_recorded'][keep],
                             cols['margin_recorded'][keep]),
        'replayed': _metrics(cols['z_replayed'][keep], cols['tau_replayed'][keep],
                             cols['margin_replayed'][keep]),
        'open_loop': 'the recorded states are replayed: the plant does not react to the '
                     'replayed efforts; the closed loop is simulate or demo',
    }
    doc['parameter_sets'] += applied
    k = 0
    for sample, count in sorted(schedule.items()):
        for _ in range(count):
            if k < len(doc['references']):
                doc['references'][k]['sample'] = int(sample)
                doc['references'][k]['refused'] = refs[k][1] is None
            k += 1
    (out / 'replay.json').write_text(json.dumps(_clean(doc), indent=2, allow_nan=False) + '\n')
    doc['table'] = _table(doc['recorded'], doc['replayed'])
    return doc


def _clean(v):
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, np.generic):
        return _clean(v.item())
    return v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='replay', description=__doc__.split('\n\n')[0])
    ap.add_argument('bag', help='rosbag2 directory or .mcap file of a controller run')
    ap.add_argument('--out', required=True, type=Path, help='output directory')
    ap.add_argument('--params', default=None, metavar='FILE',
                    help='ROS params file whose ibnlf_controller values replace the recorded')
    ap.add_argument('--set', action='append', default=[], metavar='NAME:=VALUE',
                    help='replace one parameter, e.g. --set kw:=[200.0,20.0,20.0]')
    a = ap.parse_args(argv)
    try:
        doc = replay(a.bag, a.out, a.params, a.set)
    except (ReplayError, BagInputError) as exc:
        print(f'replay: {exc}', file=sys.stderr)
        return 2
    except OSError as exc:
        print(f'replay: cannot write to {a.out}: {exc.strerror or exc}', file=sys.stderr)
        return 2
    print(doc['table'])
    print(f"replay: {doc['samples']} samples, gains {doc['gains']}; max |effort - recorded| "
          f"= {doc['max_abs_effort_diff']:.3g}")
    if not doc['reproduces_recording']:
        where = doc['first_mismatch']
        print(f"replay: WARNING: with the recorded gains the replay does not reproduce the "
              f"recorded commands (max diff {doc['recorded_gains_max_abs_effort_diff']:.3g}, "
              f"expected <= {TOLERANCE:g}" + (f"; first at sample {where['sample']}, stamp "
                                               f"{where['stamp_ns']}" if where else '') +
              '): a reset or freeze service call, or a bag from another controller?',
              file=sys.stderr)
    else:
        print(f'replay: the recorded gains reproduce the recorded commands to {TOLERANCE:g}')
    print('replay: open loop: the plant did not react to these efforts (closed loop: '
          'simulate or demo)')
    print(f"replay: wrote {a.out / 'replay.json'}, {a.out / 'replay.csv'}, "
          f"{a.out / 'replay.png'}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
