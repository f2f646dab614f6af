"""Draw a Foxglove layout's panels with matplotlib, from the data the app would show
(docs/live.md: the screenshots, since the Foxglove app and Lichtblick do not build here).

  python scripts/foxglove_panels.py capture --out CAP.json [--duration S]
      runs ``demo --live`` (needs the ROS lock), connects the test client
      (test/live_client.py), subscribes to every channel, sets kz once mid-run from the
      client, and saves what the client received plus the run's bag path.
  python scripts/foxglove_panels.py live CAP.json --out docs/live-view.png
      the panels of config/foxglove/live.json from the captured messages.
  python scripts/foxglove_panels.py bag BAG --out docs/live-bag.png
      the panels of config/foxglove/bag.json from a bag's own topics (the layout's user
      script is computed the same way here: the bounds from ~/parameters_in_effect).

The panels are placed as the layout's mosaic places them; each Plot panel draws each of its
series by evaluating the series' message path on the decoded messages, so a path that does
not resolve fails here.
"""

from __future__ import annotations

import argparse
import base64
import importlib
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'test'))
CTRL = '/ibnlf_controller'


def ros_class(typename: str):
    pkg, _, name = typename.replace('/msg/', '/').partition('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


def decode(schema_name: str, encoding: str, data: bytes):
    if encoding == 'json':
        return json.loads(data)
    from rclpy.serialization import deserialize_message
    return deserialize_message(data, ros_class(schema_name))


def get(obj, fields):
    for f in fields:
        if f.startswith('['):
            obj = obj[int(f[1:-1])]
        elif isinstance(obj, dict):
            obj = obj[f]
        else:
            obj = getattr(obj, f)
    return obj


def split_path(path: str, topics):
    topic = max((t for t in topics if path.startswith(t + '.')), key=len)
    return topic, [p for p in re.split(r'\.|(\[\d+\])', path[len(topic) + 1:]) if p]


def stamp_of(msg) -> float:
    h = msg['header'] if isinstance(msg, dict) else msg.header
    st = h['stamp'] if isinstance(h, dict) else h.stamp
    return (st['sec'] + st['nsec'] * 1e-9) if isinstance(st, dict) else (
        st.sec + st.nanosec * 1e-9)


def rects(node, x=0.0, y=0.0, w=1.0, h=1.0, out=None):
    """{panel id: (left, bottom, width, height)} in figure fractions, as the mosaic."""
    out = {} if out is None else out
    if isinstance(node, str):
        out[node] = (x, 1.0 - y - h, w, h)
        return out
    f = node['splitPercentage'] / 100.0
    if node['direction'] == 'row':
        rects(node['first'], x, y, w * f, h, out)
        rects(node['second'], x + w * f, y, w * (1 - f), h, out)
    else:
        rects(node['first'], x, y, w, h * f, out)
        rects(node['second'], x, y + h * f, w, h * (1 - f), out)
    return out


def draw(layout: dict, messages: dict, out: Path, title: str, extra: dict) -> Path:
    """``messages``: {topic: [(log_time_s, decoded)]}; ``extra``: what non-plot panels show
    ({'parameters': {...}, 'scene': SceneUpdate dict, 'markers': [...], 'text': {...}})."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(20, 12))
    fig.suptitle(title, fontsize=12)
    for pid, (x, y, w, h) in rects(layout['layout']).items():
        cfg = layout['configById'][pid]
        box = (x + 0.028, y * 0.95 + 0.03, w - 0.034, h * 0.95 - 0.045)
        name = cfg.get('foxglovePanelTitle', pid)
        if pid.startswith('Plot!'):
            ax = fig.add_axes(box)
            for s in cfg['paths']:
                topic, fields = split_path(s['value'], messages)
                pts = [(stamp_of(m) if s['timestampMethod'] == 'headerStamp' else t,
                        float(get(m, fields))) for t, m in messages[topic]]
                if not pts:
                    raise SystemExit(f'{pid}: no message for {s["value"]}')
                ts, vs = zip(*pts)
                ax.plot(ts, vs, lw=0.9, label=s['label'], color=s.get('color'))
            ax.set_title(name, fontsize=8)
            ax.tick_params(labelsize=6)
            ax.grid(True, lw=0.3)
            ax.legend(fontsize=6, loc='best')
        elif pid.startswith('3D!'):
            ax = fig.add_axes(box, projection='3d')
            draw_scene(ax, extra.get('scene_entities', []))
            ax.set_title(name, fontsize=8)
            ax.tick_params(labelsize=5)
        else:
            ax = fig.add_axes((x + 0.004, y * 0.95 + 0.012, w - 0.012, h * 0.95 - 0.02))
            ax.set_axis_off()
            ax.add_patch(plt.Rectangle((0, 0), 1, 1, fill=False, lw=0.6,
                                       transform=ax.transAxes))
            ax.text(0.01, 0.99, name, fontsize=8, weight='bold', va='top',
                    transform=ax.transAxes)
            ax.text(0.01, 0.90, extra['text'].get(pid, ''), fontsize=6.5, va='top',
                    family='monospace', transform=ax.transAxes)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def draw_scene(ax, entities) -> None:
    import itertools

    import numpy as np
    for e in entities:
        for cube in e.get('cubes', []):
            c = np.array([cube['pose']['position'][k] for k in 'xyz'])
            s = np.array([cube['size'][k] for k in 'xyz']) / 2
            corners = [c + s * np.array(d) for d in itertools.product((-1, 1), repeat=3)]
            for a, b in itertools.combinations(corners, 2):
                if np.sum(np.abs(a - b) > 1e-12) == 1:
                    ax.plot(*zip(a, b), color='#ff4d33', lw=0.8)
        for line in e.get('lines', []):
            p = np.array([[q[k] for k in 'xyz'] for q in line['points']])
            col = line['color']
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color=(col['r'], col['g'], col['b']),
                    lw=line['thickness'] * 0.6, label=e['id'])
        for sp in e.get('spheres', []):
            q = sp['pose']['position']
            ax.scatter([q['x']], [q['y']], [q['z']], color='#1acc33', s=25)
    ax.legend(fontsize=6, loc='upper left')
    ax.set_xlabel('x', fontsize=6)
    ax.set_ylabel('y', fontsize=6)
    ax.set_zlabel('z', fontsize=6)


# -- capture ------------------------------------------------------------------------------
def capture(out: Path, duration: float) -> None:
    import os
    import signal

    from live_client import FoxgloveClient
    tmp = Path(tempfile.mkdtemp(prefix='ibnlf-panels-'))
    lib = ROOT / 'install' / 'ibnlf_ros' / 'lib' / 'ibnlf_ros'
    log = tmp / 'demo.log'
    with open(log, 'w') as f:
        proc = subprocess.Popen([str(lib / 'demo'), '--scenario', 'paper', '--duration',
                                 str(duration), '--out', str(tmp / 'run'), '--live',
                                 '--live-port', '0', '--live-wait', '1'], stdout=f,
                                stderr=subprocess.STDOUT, start_new_session=True)
    try:
        while 'live view on ws://' not in log.read_text():
            if proc.poll() is not None:
                raise SystemExit(log.read_text())
            time.sleep(0.1)
        url = log.read_text().split('live view on ')[1].split(': ')[0]
        c = FoxgloveClient(url)
        c.wait(lambda: len(c.channels) >= 15, 60, 'channels')
        c.subscribe(sorted(ch['topic'] for ch in c.channels.values()))
        c.wait(lambda: c.server_times and c.server_times[-1] >= duration * 0.4e9, 600,
               'the middle of the run')
        c.set_parameters({f'{CTRL}.kz': [8.0, 8.0, 8.0]}, 'set')
        params = c.get_parameters([], 'get')
        proc.wait(600)
        c.close()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(60)
    doc = {'bag': str(tmp / 'run' / 'bag'), 'parameters': params, 'statuses': c.statuses,
           'channels': {str(k): v for k, v in c.channels.items()},
           'messages': {t: [(lt, base64.b64encode(d).decode()) for lt, d in v]
                        for t, v in c.messages.items()}}
    out.write_text(json.dumps(doc))
    print(f'{out}: {sum(len(v) for v in c.messages.values())} messages; bag {doc["bag"]}')


def live(cap: Path, out: Path) -> None:
    from ibnlf_ros.live.layouts import live_layout
    doc = json.loads(cap.read_text())
    by_topic = {c['topic']: c for c in doc['channels'].values()}
    msgs = {}
    for topic, items in doc['messages'].items():
        ch = by_topic[topic]
        msgs[topic] = [(lt / 1e9, decode(ch['schemaName'], ch['encoding'],
                                          base64.b64decode(d))) for lt, d in items]
    scene = msgs['/live/scene'][-1][1]
    params = doc['parameters']
    gains = ('kc', 'kz', 'kw', 'gamma', 'sigma', 'sigma_p', 'delta', 'effort_limit', 'law',
             'state_decimation')
    ptext = '\n'.join(f'{k:<36} {params[k]}' for k in sorted(params)
                      if k.split('.', 1)[1] in gains)
    change = msgs['/live/parameter_changes'][-1][1]
    ctext = json.dumps({k: change[k] for k in ('timestamp', 'sample_time', 'node',
                                               'changed')}, indent=1)
    diag = []
    for _, arr in msgs['/diagnostics'][-3:]:
        for st in arr.status:
            diag.append(f'[{"OK WARN ERROR STALE".split()[st.level[0]]}] {st.name}: '
                        f'{st.message}'[:90])
    status = [s['message'][:110] for s in doc['statuses']][-3:]
    text = {'Parameters!gains': ptext + '\n\napp status:\n' + '\n'.join(status),
            'RawMessages!changes': ctext,
            'DiagnosticSummary!diag': '\n'.join(dict.fromkeys(diag))}
    draw(live_layout(), msgs, out, 'config/foxglove/live.json: demo --live, paper '
         'scenario; kz set to [8, 8, 8] from the client mid-run (drawn from the messages '
         'the test client received)', {'scene_entities': scene['entities'], 'text': text})
    print(out)


def bag(path: Path, out: Path, label: str) -> None:
    from mcap.reader import make_reader

    from ibnlf_ros.live import channels as C
    from ibnlf_ros.live.layouts import SCRIPT_TOPIC, bag_layout
    (mcap,) = sorted(Path(path).glob('*.mcap')) if Path(path).is_dir() else [Path(path)]
    with open(mcap, 'rb') as f:              # the labelled state, or the older topics
        vector3 = f'{CTRL}/controller_state' not in {
            c.topic for c in make_reader(f).get_summary().channels.values()}
    x_topic = f'{CTRL}/task_position' if vector3 else f'{CTRL}/controller_state'
    msgs: dict = {}
    kc, c = None, [0.0, 0.0, 0.0]
    sets = []
    with open(mcap, 'rb') as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            topic = channel.topic
            if topic not in (f'{CTRL}/controller_state',
                             f'{CTRL}/task_position', f'{CTRL}/task_reference',
                             f'{CTRL}/tracking_error', f'{CTRL}/weight_norms',
                             '/joint_states', f'{CTRL}/parameters_in_effect',
                             f'{CTRL}/constraint_box', f'{CTRL}/reference_path'):
                continue
            m = decode(schema.name, 'cdr', message.data)
            msgs.setdefault(topic, []).append((message.log_time / 1e9, m))
            if topic == f'{CTRL}/parameters_in_effect':     # the layout's user script
                for p in m.changed_parameters:
                    if p.name == 'kc':
                        kc = list(p.value.double_array_value)
                    if p.name == 'box_center':
                        c = list(p.value.double_array_value)
                sets.append(m)
            if topic == x_topic and kc is not None:
                b = C.bounds_message(0, kc, c)
                msgs.setdefault(SCRIPT_TOPIC, []).append((message.log_time / 1e9, {
                    'header': {'stamp': {'sec': m.header.stamp.sec,
                                         'nsec': m.header.stamp.nanosec}},
                    'upper': b['upper'], 'lower': b['lower']}))
    ents = []
    for topic in (f'{CTRL}/constraint_box', f'{CTRL}/reference_path'):
        mk = msgs[topic][-1][1]
        col = {'r': mk.color.r, 'g': mk.color.g, 'b': mk.color.b}
        if mk.type == mk.CUBE:
            ents.append({'id': 'constraint_box', 'cubes': [{
                'pose': {'position': {'x': mk.pose.position.x, 'y': mk.pose.position.y,
                                      'z': mk.pose.position.z}},
                'size': {'x': mk.scale.x, 'y': mk.scale.y, 'z': mk.scale.z}}]})
        else:
            ents.append({'id': 'reference_path', 'lines': [{
                'points': [{'x': p.x, 'y': p.y, 'z': p.z} for p in mk.points],
                'color': col, 'thickness': 2.0}]})
    ptext = []
    for ev in sets:
        vals = {p.name: p.value for p in ev.changed_parameters}
        ptext.append(f'stamp {ev.stamp.sec + ev.stamp.nanosec * 1e-9:.3f} s: kc '
                     f'{list(vals["kc"].double_array_value)} kz '
                     f'{list(vals["kz"].double_array_value)}')
    name = 'bag-vector3.json' if vector3 else 'bag.json'
    draw(bag_layout(vector3), msgs, out, f'config/foxglove/{name} on {label}: the paper\'s '
         "Fig. 1 from the bag's own topics (drawn from the bag)",
         {'scene_entities': ents, 'text': {'RawMessages!params': '\n'.join(ptext)}})
    print(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    sub = ap.add_subparsers(dest='cmd', required=True)
    a1 = sub.add_parser('capture')
    a1.add_argument('--out', type=Path, required=True)
    a1.add_argument('--duration', type=float, default=20.0)
    a2 = sub.add_parser('live')
    a2.add_argument('capture', type=Path)
    a2.add_argument('--out', type=Path, required=True)
    a3 = sub.add_parser('bag')
    a3.add_argument('bag', type=Path)
    a3.add_argument('--out', type=Path, required=True)
    a3.add_argument('--label', default=None, help='what the bag is, for the title')
    a = ap.parse_args()
    if a.cmd == 'capture':
        capture(a.out, a.duration)
    elif a.cmd == 'live':
        live(a.capture, a.out)
    else:
        bag(a.bag, a.out, a.label or str(a.bag))
    return 0


if __name__ == '__main__':
    sys.exit(main())
