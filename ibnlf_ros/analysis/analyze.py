"""``analyze BAG [BAG ...] --out DIR``: the paper's figure and the metrics of recorded runs.

Each BAG is a rosbag2 directory (or a bare .mcap file) recorded from a run of the controller.
A truncated MCAP (after a SIGKILL or power loss) is recovered and the recovery reported.
Writes DIR/figure.png (Fig. 1: x with +-kc, z, tau, |W_i|), DIR/learning.png (how learning
went: |W_i| and the late RMS ||z|| over time, the RMS over the window that ends at each
time), DIR/metrics.json (docs/bags.md, section 5; its ``learning`` holds the late RMS of
consecutive windows counted back from the end) and prints the table, with the messages the
recorder lost and the learning line. Several bags, or one
bag whose gains changed during the run, give a side-by-side comparison table and an
overlaid figure; metrics.json then holds a list under ``runs``.

Gain segments: the controller publishes every parameter set in force on the latched topic
``~/parameters_in_effect`` (rcl_interfaces/ParameterEvent, the full set, stamped with the
state stamp of the first sample that used it). A segment starts at that stamp, in the
states' own time base (sim or wall time), and is judged against its own kc. Bags without
that topic fall back on ``/parameter_events``: a change is placed at the first state the
recorder received after the event (both on the recorder's clock), good to a few samples.

Streaming: the bag is read once, in log-time order, decoded in batches and reduced to
per-segment accumulators (``streaming.py``), so memory stays bounded whatever the length
of the bag; the figure is drawn from a min/max envelope of at most ``FIGURE_BINS`` bins a
line. The metrics equal ``compute_metrics`` on the full arrays.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from ..bag.reader import (
    BagInputError,
    IndexedMcap,
    bag_losses,
    decode_commands_batch,
    decode_float64_multi_array,
    decode_vector3_stamped_batch,
    open_run,
)
from ..core.metrics import DEFAULT_WINDOW
from ..state_layout import (
    STATE_TOPIC,
    STATE_TYPE,
    VECTOR_TYPE,
    StateLayoutError,
    columns,
    decode_state_batch,
)
from .report import (
    format_comparison,
    format_learning,
    format_table,
    write_figure,
    write_learning_figure,
    write_metrics,
)
from .streaming import Envelope, LearningCurve, StreamingMetrics

__all__ = ['load_run', 'analyze', 'main', 'REQUIRED_TOPICS', 'PARAMS_SUFFIX', 'GAIN_PARAMS',
           'STATE_FORMS', 'state_form_of']

NS = '/ibnlf_controller'
CMD_TOPIC = '/effort_controller/commands'
# the state in one labelled message a sample (sensor_msgs/JointState, docs/topics.md) ...
STATE_MSG_TOPIC = f'{NS}/{STATE_TOPIC}'
# ... or, in bags of older runs (and with state_vector_topics), one Vector3Stamped a quantity
REQUIRED_TOPICS = (f'{NS}/task_position', f'{NS}/task_reference', f'{NS}/weight_norms',
                   CMD_TOPIC)
VECTOR_TOPICS = {'x': f'{NS}/task_position', 'x_ref': f'{NS}/task_reference',
                 'weight_norms': f'{NS}/weight_norms', 'margin': f'{NS}/barrier_margin'}
# what each analysis stream takes from the labelled message: its quantity (labels <q>.x|y|z)
STATE_QUANTITIES = {'x': 'task_position', 'x_ref': 'task_reference',
                    'weight_norms': 'weight_norms', 'margin': 'barrier_margin'}
STATE_FORMS = ('auto', 'message', 'vector3')
PARAMS_SUFFIX = 'parameters_in_effect'
GAIN_PARAMS = ('kc', 'kz', 'kw', 'gamma', 'sigma', 'sigma_p', 'delta', 'effort_limit')

BATCH = 50_000         # high-rate messages decoded together (vectorised)
LAG_ROWS = 20_000      # joined samples held back until a gain change stamped on them arrives
FIGURE_BINS = 4_000    # min/max bins per line in the figure
MARGIN_KEEP = 50_000   # barrier margins kept for inferring kc when nothing else gives it
JOINED = ('x', 'x_ref', 'weight_norms', 'tau')


def _param_value(v):
    # rcl_interfaces/msg/ParameterValue
    kinds = {1: 'bool_value', 2: 'integer_value', 3: 'double_value', 4: 'string_value',
             6: 'bool_array_value', 7: 'integer_array_value', 8: 'double_array_value',
             9: 'string_array_value'}
    name = kinds.get(int(v.type))
    if name is None:
        return None
    val = getattr(v, name)
    return val.tolist() if hasattr(val, 'tolist') else (list(val) if name.endswith('array_value')
                                                        else val)


def _label(path: Path) -> str:
    """A run's name: the bag directory, or the run directory holding a bag/ (as demo writes)."""
    name = path.stem if path.suffix == '.mcap' else path.name
    return path.parent.name if name == 'bag' and path.parent.name else (name or str(path))


class _Join:
    """Joins the per-topic (stamp, values) streams on the state stamps, in bounded memory.

    Each topic arrives in stamp order, so a stamp below every topic's latest one can get no
    more messages: it is final. A stamp missing from any topic is dropped (as an
    intersection would); for commands the last one answering a stamp wins."""

    def __init__(self) -> None:
        e = (np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
        self.left = {k: e for k in JOINED}
        self.left_log = np.zeros(0, dtype=np.int64)

    def push(self, parts: dict, xlog: np.ndarray, final: bool = False):
        cat = {}
        for k in JOINED:
            t, v = parts.get(k, (None, None))
            lt, lv = self.left[k]
            cat[k] = (lt, lv) if t is None or t.size == 0 else (t, v) if lt.size == 0 else \
                (np.concatenate([lt, t]), np.concatenate([lv, v]))
        xl = np.concatenate([self.left_log, xlog]) if xlog.size else self.left_log
        if final:
            cut = np.iinfo(np.int64).max
        else:
            tops = [cat[k][0].max() if cat[k][0].size else None for k in JOINED]
            if any(x is None for x in tops):
                self.left, self.left_log = cat, xl
                return None
            cut = int(min(tops))
        rows = {}
        for k in JOINED:
            t, v = cat[k]
            keep = t >= cut
            self.left[k] = (t[keep], v[keep])
            done = ~keep
            rows[k] = (t[done], v[done])
            if k == 'x':
                self.left_log = xl[keep]
                xlog_done = xl[done]
        # unique stamps: the first of each for the vectors, the last for the commands
        sel = {}
        for k in JOINED:
            t, v = rows[k]
            order = np.argsort(t, kind='stable')
            t, v = t[order], v[order]
            if k == 'x':
                lg = xlog_done[order]
            if k == 'tau':
                _, last = np.unique(t[::-1], return_index=True)
                idx = t.size - 1 - last
            else:
                _, idx = np.unique(t, return_index=True)
            sel[k] = (t[idx], v[idx])
            if k == 'x':
                lg = lg[idx]
        common = sel['x'][0]
        for k in JOINED[1:]:
            common = np.intersect1d(common, sel[k][0], assume_unique=True)
        out = {}
        for k in JOINED:
            t, v = sel[k]
            out[k] = v[np.searchsorted(t, common)]
        out['log'] = lg[np.searchsorted(sel['x'][0], common)]
        return common, out


class _Segment:
    def __init__(self, index: int, kc, changes: dict, window: float, bin_size: int,
                 collect: bool, center=None) -> None:
        self.index, self.kc, self.changes = index, np.asarray(kc, dtype=float), changes
        self.center = np.zeros(3) if center is None else np.asarray(center, dtype=float)
        self.metrics = StreamingMetrics(self.kc, window, self.center)
        self.learning = LearningCurve(window)
        self.bin_size = bin_size
        self.env = None                  # x, x_ref, z, tau (one per joint), |W|: first rows
        self.t_start: float | None = None
        self.collect = [] if collect else None

    def add(self, t, rows) -> None:
        if self.t_start is None:
            self.t_start = float(t[0])
        z = rows['x'] - rows['x_ref']
        self.metrics.add(t, rows['x'], rows['x_ref'], rows['tau'], rows['weight_norms'])
        self.learning.add(t - self.t_start, z, rows['weight_norms'])
        if self.env is None:
            self.joints = rows['tau'].shape[1]
            self.env = Envelope(self.bin_size, 12 + self.joints)
        self.env.add(t - self.t_start, np.hstack([rows['x'], rows['x_ref'], z, rows['tau'],
                                                  rows['weight_norms']]))
        if self.collect is not None:
            self.collect.append((t, rows))


class _Run:
    """One bag read as a stream: joins, segments by gain changes, accumulates per segment."""

    def __init__(self, path, window: float, collect: bool = False) -> None:
        self.path = Path(path)
        self.window = window
        self.collect = collect
        self.join = _Join()
        self.pending: list[tuple] = []           # (stamps, rows) held back LAG_ROWS
        self.n_pending = 0
        self.first_ns: int | None = None
        self.segments: list[_Segment] = []
        self.changes: list[tuple[int, dict, dict]] = []    # (key ns, full params, changed)
        self.by_stamp = True                     # change keys are state stamps (else log)
        self.params: dict = {}                   # /parameter_events: parameters as known
        self.initial_params: dict | None = None
        self.diag_kc = None
        self.margin_t: list = []
        self.margin_v: list = []
        self.messages = 0
        self.recovered = None
        self.bin_size = 1
        self._releasing = None
        self.state_form = None                   # 'message' or 'vector3' (state_form_of)
        self.state_labels = None                 # the labels of ~/controller_state
        self.state_cols = None

    # -- gain changes ---------------------------------------------------------------------
    def on_params_in_effect(self, stamp_ns: int, params: dict) -> None:
        prev = self.changes[-1][1] if self.changes else None
        if prev is not None and all(prev.get(k) == params.get(k) for k in GAIN_PARAMS):
            return                               # no gain changed: the same segment
        changed = {k: params.get(k) for k in GAIN_PARAMS
                   if prev is not None and prev.get(k) != params.get(k)}
        self.changes.append((stamp_ns, dict(params), changed))

    def on_parameter_event(self, log_ns: int, new: dict, changed: dict) -> None:
        if new:
            self.params.update(new)
            if self.initial_params is None:
                self.initial_params = dict(self.params)
        gains = {k: v for k, v in changed.items() if k in GAIN_PARAMS}
        self.params.update(changed)
        if gains:
            self.changes.append((log_ns, dict(self.params), gains))

    # -- rows -------------------------------------------------------------------------------
    def push_rows(self, stamps: np.ndarray, rows: dict, final: bool = False) -> None:
        if stamps.size:
            self.pending.append((stamps, rows))
            self.n_pending += stamps.size
        while self.pending and (final or self.n_pending - self.pending[0][0].size >= LAG_ROWS):
            stamps, rows = self.pending.pop(0)
            self.n_pending -= stamps.size
            self._release(stamps, rows)

    def _kc0(self) -> list:
        init = self.initial_params or {}
        if self.by_stamp and self.changes:
            init = self.changes[0][1]
        if init.get('kc') is not None:
            return list(init['kc'])
        if self.diag_kc is not None:
            return self.diag_kc
        # margin = 1 - |x|/kc  =>  kc = |x| / (1 - margin), from the sample with the largest |x|
        held = [self._releasing] + self.pending
        if self.margin_t:
            mt = np.concatenate(self.margin_t)
            mv = np.concatenate(self.margin_v)
            st = np.concatenate([p[0] for p in held])
            sx = np.concatenate([p[1]['x'] for p in held])
            common, ia, ib = np.intersect1d(st, mt, return_indices=True)
            if common.size:
                x, m = sx[ia], mv[ib]
                i = np.argmax(np.abs(x), axis=0)
                return [abs(x[i[k], k]) / (1.0 - m[i[k], k]) for k in range(3)]
        raise BagInputError(f'{self.path}: cannot tell kc: no {PARAMS_SUFFIX}, '
                            '/parameter_events, /diagnostics or barrier_margin in the bag')

    def _center0(self):
        init = self.initial_params or {}
        if self.by_stamp and self.changes:
            init = self.changes[0][1]
        c = init.get('box_center')
        return None if c is None else list(c)

    def _segment(self, k: int) -> _Segment:
        while len(self.segments) <= k:
            i = len(self.segments)
            if i == 0:
                kc, changes = self._kc0(), {}
            else:
                # by stamp, changes[0] is the initial set; by log time, only changes
                params, changes = self.changes[i if self.by_stamp else i - 1][1:]
                kc = params.get('kc') if params.get('kc') is not None else \
                    self.segments[-1].kc
            self.segments.append(_Segment(i, kc, changes, self.window, self.bin_size,
                                          self.collect, self._center0()))
        return self.segments[k]

    def _release(self, stamps: np.ndarray, rows: dict) -> None:
        if self.first_ns is None:
            self.first_ns = int(stamps[0])
        t = (stamps - self.first_ns) * 1e-9
        if self.by_stamp:
            # the first set is the initial one: segment 0 runs from the start to the 2nd set
            keys = np.array([c[0] for c in self.changes[1:]], dtype=np.int64)
            seg = np.searchsorted(keys, stamps, side='right')
        else:
            keys = np.array([c[0] for c in self.changes], dtype=np.int64)
            seg = np.searchsorted(keys, rows['log'], side='right')
        rows = dict(rows, stamp=stamps)
        self._releasing = (stamps, rows)
        bounds = np.flatnonzero(np.diff(seg)) + 1
        for a, b in zip(np.r_[0, bounds], np.r_[bounds, seg.size]):
            self._segment(int(seg[a])).add(t[a:b], {n: v[a:b] for n, v in rows.items()})

    # -- results --------------------------------------------------------------------------
    def items(self, label: str, scenario: str) -> list[tuple[dict, dict]]:
        segs = [s for s in self.segments if s.metrics.n > 0]
        if len(segs) > 1:
            segs = [s for s in segs if s.metrics.n > 1]
        out = []
        first = (self.changes[0][1] if self.by_stamp and self.changes
                 else self.initial_params or {})
        law = first.get('law')                 # read-only: one law a bag
        for k, s in enumerate(segs):
            name = label if len(segs) == 1 else \
                f'{label}#{k}' + (' ' + ','.join(s.changes) if s.changes else '')
            m = s.metrics.result(scenario or label, extra={
                'label': name, 'source': str(self.path), 't_start': s.t_start,
                **({'law': str(law)} if law else {}), 'learning': s.learning.summary()})
            if self.recovered is not None:
                m['recovered'] = self.recovered
            t, v = s.env.series()
            n = s.joints
            series = {'t': t, 'x': v[:, 0:3], 'x_ref': v[:, 3:6], 'z': v[:, 6:9],
                      'tau': v[:, 9:9 + n], 'weight_norms': v[:, 9 + n:12 + n], 'kc': s.kc,
                      'box_center': s.center, 'label': name, 'envelope': s.env.b > 1,
                      'learning': s.learning.curve(), 'windows': m['learning']}
            out.append((m, series))
        return out


class _Conn:
    __slots__ = ('id', 'topic', 'msgtype', 'msgcount')

    def __init__(self, id_, topic, msgtype, msgcount) -> None:
        self.id, self.topic, self.msgtype, self.msgcount = id_, topic, msgtype, msgcount


class _RosbagsSource:
    """rosbags' AnyReader behind the interface of IndexedMcap (for unindexed bags)."""

    def __init__(self, path) -> None:
        from rosbags.highlevel import AnyReader
        self.reader = AnyReader([path])
        self.reader.open()
        self.connections = [_Conn(c.id, c.topic, c.msgtype, c.msgcount)
                            for c in self.reader.connections]

    def messages(self):
        for c, ts, raw in self.reader.messages():
            yield c.id, ts, raw

    def deserialize(self, raw, typename):
        return self.reader.deserialize(raw, typename)

    def close(self) -> None:
        self.reader.close()


class _IndexedSource:
    def __init__(self, mcap: IndexedMcap) -> None:
        self.m = mcap
        self.connections = [_Conn(cid, topic, typ, mcap.counts.get(cid, 0))
                            for cid, (topic, typ, _) in mcap.channels.items()]
        self.messages, self.deserialize = mcap.messages, mcap.deserialize

    def close(self) -> None:
        pass


def _source(rb):
    """The fastest reader for a bag: its chunk index, else rosbags."""
    mcap = rb.open_path if rb.recovered is not None else rb.mcap
    indexed = IndexedMcap.open(mcap) if mcap is not None else None
    if indexed is not None:
        return _IndexedSource(indexed)
    return _RosbagsSource(rb.open_path)


def _read(path, window: float, collect: bool = False, form: str = 'auto') -> _Run:
    """Stream one bag through a _Run. BagInputError for anything it cannot read."""
    if form not in STATE_FORMS:
        raise BagInputError(f'state form {form!r}; expected one of {list(STATE_FORMS)}')
    run = _Run(path, window, collect)
    rb = open_run(path)
    run.recovered = rb.recovered
    try:
        src = _source(rb)
    except BagInputError:
        raise
    except Exception as exc:                      # noqa: BLE001 - foreign or broken bags
        raise BagInputError(f'{path}: cannot be read as a recorded run of this controller '
                            f'({type(exc).__name__}: {str(exc).splitlines()[0][:200]}); '
                            f'expected an MCAP bag with {CMD_TOPIC} and {STATE_MSG_TOPIC} (or '
                            f'the older {list(REQUIRED_TOPICS[:3])})') from None
    try:
        try:
            _stream(run, src, path, form)
        except BagInputError:
            raise
        except StateLayoutError as exc:
            raise BagInputError(f'{path}: {exc}') from None
        except Exception as exc:                  # noqa: BLE001 - flipped bytes and the like
            first = str(exc).splitlines()[0][:200] if str(exc) else ''
            raise BagInputError(f'{path}: corrupted bag: reading its messages failed '
                                f'({type(exc).__name__}: {first})') from None
    finally:
        src.close()
        if rb._tmp is not None:
            rb._tmp.cleanup()
    return run


def state_form_of(conns, path, form: str = 'auto') -> str:
    """Which form of the controller's state the analysis reads from a bag's connections
    (``.topic``, ``.msgtype``, ``.msgcount``): 'message' (~/controller_state) or 'vector3'
    (the eight older topics). 'auto' takes the message when it has messages, else the
    older topics; a bag with both forms (state_vector_topics) gives the same result from
    either. BagInputError naming what is there and what was expected."""
    types, counts = {}, {}
    for c in conns:
        types.setdefault(c.topic, set()).add(c.msgtype)
        counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
    topics = sorted(types)

    def check(required):
        missing = [t for t in required if t not in types]
        if missing:
            return (f'lacks the topics {missing} that the analysis needs (it has {topics})')
        for t in required:
            if counts.get(t, 0) == 0:
                return f'has no messages on {t}; nothing to analyse'
        return None

    has_msg = STATE_MSG_TOPIC in types
    if has_msg and types[STATE_MSG_TOPIC] != {STATE_TYPE}:
        seen = sorted(types[STATE_MSG_TOPIC])
        if form == 'message' or not (form == 'auto' and check(REQUIRED_TOPICS) is None):
            raise BagInputError(f'{path}: {STATE_MSG_TOPIC} is {", ".join(seen)}; expected '
                                f'{STATE_TYPE} (labelled state, docs/topics.md)')
        has_msg = False
    if form == 'message' or (form == 'auto' and has_msg and counts.get(STATE_MSG_TOPIC, 0)):
        why = check((STATE_MSG_TOPIC, CMD_TOPIC))
        if why is not None:
            raise BagInputError(f'{path}: {why}')
        return 'message'
    why = check(REQUIRED_TOPICS)
    if why is not None:
        if form == 'auto' and check((CMD_TOPIC,)) is None:
            why = (f'lacks the controller state: neither {STATE_MSG_TOPIC} ({STATE_TYPE}) nor '
                   f'the older {list(REQUIRED_TOPICS[:3])} ({VECTOR_TYPE}) with messages '
                   f'(it has {topics})')
        elif form == 'auto' and not has_msg:
            missing = [t for t in (CMD_TOPIC, STATE_MSG_TOPIC) if t not in types]
            older = [t for t in REQUIRED_TOPICS[:3] if t not in types]
            if missing and older:
                why = (f'lacks the topics {missing} that the analysis needs (or, in bags of '
                       f'older runs, {older} for the state; it has {topics})')
        raise BagInputError(f'{path}: {why}')
    for t in VECTOR_TOPICS.values():
        if t in types and types[t] != {VECTOR_TYPE}:
            raise BagInputError(f'{path}: {t} is {", ".join(sorted(types[t]))}; expected '
                                f'{VECTOR_TYPE}')
    return 'vector3'


def _stream(run: _Run, reader, path, form: str = 'auto') -> None:
    conns = reader.connections
    form = state_form_of(conns, path, form)
    counts = {}
    for c in conns:
        counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
    raws = {k: [] for k in ('x', 'x_ref', 'weight_norms', 'margin', 'tau', 'state')}
    xlog: list[int] = []
    if form == 'message':
        run.bin_size = max(1, math.ceil(counts[STATE_MSG_TOPIC] / FIGURE_BINS))
        by_topic = {STATE_MSG_TOPIC: 'state'}
        xraw = raws['state']
    else:
        run.bin_size = max(1, math.ceil(counts[VECTOR_TOPICS['x']] / FIGURE_BINS))
        by_topic = {v: k for k, v in VECTOR_TOPICS.items()}
        xraw = raws['x']
    run.state_form = form
    by_topic[CMD_TOPIC] = 'tau'
    sink = {c.id: raws[by_topic[c.topic]] for c in conns if c.topic in by_topic}
    params_topics = sorted({c.topic for c in conns if c.topic.endswith(PARAMS_SUFFIX) and
                            c.msgtype == 'rcl_interfaces/msg/ParameterEvent'},
                           key=lambda s: (s != f'{NS}/{PARAMS_SUFFIX}', s))
    run.by_stamp = bool(params_topics)
    pie = {c.id for c in conns if params_topics and c.topic == params_topics[0]}
    pev = {c.id for c in conns if c.topic == '/parameter_events'} if not pie else set()
    diag = {c.id for c in conns if c.topic == '/diagnostics'}
    slow = {c.id: c for c in conns if c.id in pie | pev | diag}
    n = other = 0
    for cid, ts, raw in reader.messages():
        dst = sink.get(cid)
        if dst is None:
            other += 1
            if cid in slow:
                _slow(run, reader, slow[cid], ts, raw, cid in pie)
            continue
        dst.append(raw)
        if dst is xraw:
            xlog.append(ts)
        n += 1
        if n >= BATCH:
            run.messages += n
            n = 0
            _batch(run, raws, xlog)
            xlog = []
    run.messages += n + other
    _batch(run, raws, xlog, final=True)
    if not run.segments:
        topics = [STATE_MSG_TOPIC, CMD_TOPIC] if form == 'message' else list(REQUIRED_TOPICS)
        raise BagInputError(f'{path}: no state has all of {topics} with the '
                            'same stamp; nothing to analyse')


def _slow(run: _Run, reader, c, ts: int, raw: bytes, in_effect: bool) -> None:
    m = reader.deserialize(raw, c.msgtype)
    if in_effect:
        stamp = m.stamp.sec * 1_000_000_000 + m.stamp.nanosec
        run.on_params_in_effect(stamp, {p.name: _param_value(p.value) for p in
                                        list(m.new_parameters) + list(m.changed_parameters)})
    elif c.topic == '/parameter_events':
        if m.node.lstrip('/') != NS.lstrip('/'):
            return
        run.on_parameter_event(ts, {p.name: _param_value(p.value) for p in m.new_parameters},
                               {p.name: _param_value(p.value) for p in m.changed_parameters})
    elif run.diag_kc is None:
        for st in m.status:
            if st.name.startswith('ibnlf_controller'):
                for kv in st.values:
                    if kv.key == 'kc':
                        try:
                            run.diag_kc = [float(v) for v in kv.value.strip('[]').split(',')]
                        except ValueError:
                            pass


def _batch(run: _Run, raws: dict, xlog: list, final: bool = False) -> None:
    parts = {}
    for k in ('x', 'x_ref', 'weight_norms', 'margin'):
        if raws[k]:
            parts[k] = decode_vector3_stamped_batch(raws[k])
            raws[k].clear()
    if raws['state']:
        t_s, labels, v_s = decode_state_batch(raws['state'], STATE_MSG_TOPIC)
        raws['state'].clear()
        if run.state_labels != labels:
            if run.state_labels is not None:
                raise StateLayoutError(f'{STATE_MSG_TOPIC}: two layouts in one run: labels '
                                       f'changed from {run.state_labels} to {labels}; '
                                       'expected one')
            run.state_cols = columns(labels, STATE_QUANTITIES.values(), STATE_MSG_TOPIC)
            run.state_labels = labels
        for k, q in STATE_QUANTITIES.items():
            parts[k] = (t_s, v_s[:, run.state_cols[q]])
    if raws['tau']:
        t_c, tau_c, other = decode_commands_batch(raws['tau'])
        raws['tau'].clear()
        extra_t, extra_v = [], []
        width = tau_c.shape[1] if tau_c.shape[0] else None
        for r in other:                         # commands of another shape, one by one
            labels, data = decode_float64_multi_array(r)
            if width is None and len(data):
                width = len(data)
            if labels and labels[0].startswith('stamp=') and len(data) == width:
                try:
                    extra_t.append(int(labels[0][6:]))
                    extra_v.append(data)
                except ValueError:
                    pass
        if extra_t:
            t_c = np.concatenate([t_c, np.array(extra_t, dtype=np.int64)])
            tau_c = np.concatenate([tau_c, np.array(extra_v)]) if tau_c.shape[0] else \
                np.array(extra_v)
        parts['tau'] = (t_c, tau_c)
    if 'margin' in parts:
        run.margin_t.append(parts['margin'][0])
        run.margin_v.append(parts['margin'][1])
        while sum(a.size for a in run.margin_t) > MARGIN_KEEP and len(run.margin_t) > 1:
            run.margin_t.pop(0)
            run.margin_v.pop(0)
    got = run.join.push(parts, np.array(xlog, dtype=np.int64), final)
    if got is not None:
        run.push_rows(got[0], got[1], final)
    elif final:
        run.push_rows(np.zeros(0, dtype=np.int64), {}, final)


def load_run(path, window: float = DEFAULT_WINDOW, state_form: str = 'auto') -> dict:
    """Read one bag into full arrays: t [s], t_ns, x, x_ref, z, tau, weight_norms, kc (of
    the first segment), plus the segments. For tests and short bags; ``analyze`` streams."""
    run = _read(path, window, collect=True, form=state_form)
    ts, rows = [], {k: [] for k in (*JOINED, 'stamp')}
    for s in run.segments:
        for t, r in s.collect:
            ts.append(t)
            for k in rows:
                rows[k].append(r[k])
    t = np.concatenate(ts)
    a = {k: np.concatenate(v) for k, v in rows.items()}
    return {'t': t, 't_ns': a['stamp'],
            'x': a['x'], 'x_ref': a['x_ref'], 'z': a['x'] - a['x_ref'], 'tau': a['tau'],
            'weight_norms': a['weight_norms'], 'kc': run.segments[0].kc,
            'box_center': run.segments[0].center,
            'segments': [(s.t_start, s.kc.tolist(), s.changes) for s in run.segments],
            'messages': run.messages, 'recovered': run.recovered,
            'state_form': run.state_form,
            'label': _label(Path(path)), 'source': str(path)}


def analyze(paths, out: Path, window: float = DEFAULT_WINDOW, scenario: str = '',
            state_form: str = 'auto') -> dict:
    """Analyse bags into DIR/metrics.json and DIR/figure.png; returns the items (metrics of
    each run or segment), a summary of each run (source, recovered, lost_messages), the
    wall time and the number of messages read."""
    check_window(window)
    out = check_out(out)
    t0 = time.perf_counter()
    items, series, runs = [], [], []
    for p in paths:
        run = _read(p, window, form=state_form)
        try:
            losses = bag_losses(p)
        except BagInputError:
            losses = {}
        for m, s in run.items(_label(Path(p)), scenario):
            m['lost_messages'] = losses
            items.append(m)
            series.append(s)
        runs.append({'source': str(p), 'recovered': run.recovered, 'lost_messages': losses,
                     'messages': run.messages, 'segments': len(run.segments),
                     'state_form': run.state_form})
    out.mkdir(parents=True, exist_ok=True)
    doc = items[0] if len(items) == 1 else {'runs': items, 'comparison': True}
    write_metrics(out / 'metrics.json', doc)
    title = items[0]['label'] if len(items) == 1 else f'{len(items)} runs'
    write_figure(out / 'figure.png', series, title=f'{title} (from bag)')
    write_learning_figure(out / 'learning.png', series, title=f'{title} (from bag)')
    wall = time.perf_counter() - t0
    return {'items': items, 'runs': runs, 'wall': wall,
            'messages': sum(r['messages'] for r in runs)}


def check_window(window) -> float:
    try:
        w = float(window)
    except (TypeError, ValueError):
        raise BagInputError(f'--window must be a number of seconds; got {window!r}') from None
    if not math.isfinite(w) or w <= 0.0:
        raise BagInputError(f'--window must be a finite number of seconds > 0; got {window}')
    return w


def check_out(out) -> Path:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise BagInputError(f'--out {out} is an existing file; expected a directory (new or '
                            'existing) for metrics.json and figure.png')
    return out


def _window_arg(text: str) -> float:
    try:
        return check_window(text)
    except BagInputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='analyze', description=__doc__.split('\n\n')[0])
    ap.add_argument('bags', nargs='+', help='rosbag2 directories or .mcap files')
    ap.add_argument('--out', required=True, type=Path, help='output directory')
    ap.add_argument('--window', default=DEFAULT_WINDOW,
                    help='late window for the metrics [s] (default 4)')
    ap.add_argument('--scenario', default='', help='scenario name to put in metrics.json')
    ap.add_argument('--state-form', choices=STATE_FORMS, default='auto',
                    help='which form of the controller state to read: ~/controller_state '
                    '(message), the older Vector3Stamped topics (vector3), or auto: the '
                    'message if the bag has it, else the older topics (default)')
    a = ap.parse_args(argv)
    try:
        res = analyze(a.bags, a.out, a.window, a.scenario, a.state_form)
    except BagInputError as exc:
        print(f'analyze: {exc}', file=sys.stderr)
        return 2
    except OSError as exc:
        print(f'analyze: cannot write the report to {a.out}: {exc.strerror or exc}',
              file=sys.stderr)
        return 2
    for run in res['runs']:
        if run['recovered'] is not None:
            r = run['recovered']
            span = (r['last_ns'] - r['first_ns']) * 1e-9 if r['first_ns'] is not None else 0.0
            print(f'analyze: {run["source"]} was truncated; recovered {r["messages"]} '
                  f'messages on {r["channels"]} topics covering {span:.3f} s', file=sys.stderr)
    items = res['items']
    if len(items) == 1:
        print(format_table(items[0]))
    else:
        print(format_comparison(items))
    for m in items:
        print(format_learning(m))
    for run in res['runs']:
        lost = run['lost_messages']
        if lost:
            for topic, k in sorted(lost.items()):
                print(f'analyze: {run["source"]}: the recorder lost {k} messages on {topic}')
        else:
            print(f'analyze: {run["source"]}: the recorder reports no lost messages')
    print(f'analyze: {res["messages"]} messages in {res["wall"]:.2f} s; wrote '
          f'{a.out / "metrics.json"}, {a.out / "figure.png"} and {a.out / "learning.png"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
