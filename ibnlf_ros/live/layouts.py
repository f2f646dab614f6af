"""The Foxglove layouts shipped in config/foxglove/ (docs/live.md), generated here.

``live.json``: a live run through the ``live`` node: x against x_d inside the bounds, z, the
task force, ‖Ŵ_i‖, p̂ and the margin, the 3D scene, the parameter panel, the parameter
changes and the diagnostics. ``bag.json``: a recorded bag opened as a file, the paper's
Fig. 1 from the bag's own topics: (a) x_i, x_d,i and the bounds, (b) z_i, (c) the applied
joint torques, (d) ‖Ŵ_i‖, against the samples' stamps. A bag has no bounds topic: a user
script of the layout derives them from the controller's ``~/parameters_in_effect``.

The plots read the controller's state from ``~/controller_state`` (one labelled
``sensor_msgs/JointState`` a sample: ``position[k]`` is the value labelled
``STATE_LABELS[k]``, docs/topics.md). ``bag-vector3.json`` is ``bag.json`` for bags of older
runs (or runs with ``state_vector_topics``), read from the eight Vector3Stamped topics.

``python -m ibnlf_ros.live.layouts DIR`` writes the three; test/unit/live/test_layouts.py
checks that the shipped files are what this module generates.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..state_layout import STATE_LABELS, STATE_TOPIC

__all__ = ['live_layout', 'bag_layout', 'write_layouts', 'plot_paths', 'BOUNDS_SCRIPT',
           'SCRIPT_TOPIC', 'bounds_script', 'state_path', 'LAYOUTS']

C = '/ibnlf_controller'
AXES = ('x', 'y', 'z')
SCRIPT_TOPIC = '/studio_script/ibnlf_bounds'


def state_path(quantity: str, ax: str, vector3: bool = False) -> str:
    """The message path of one state value: ``~/controller_state.position[k]`` (k: the index
    of the label ``quantity.ax``), or the older topic's ``~/quantity.vector.ax``."""
    if vector3:
        return f'{C}/{quantity}.vector.{ax}'
    return f'{C}/{STATE_TOPIC}.position[{STATE_LABELS.index(f"{quantity}.{ax}")}]'


def bounds_script(x_topic: str) -> str:
    """The user script of bag layouts: the bounds at each sample of ``x_topic``."""
    return _BOUNDS_SCRIPT.replace('{X}', x_topic)


_BOUNDS_SCRIPT = f"""\
// The bounds c - kc and c + kc of the parameter set in force, at each sample of x: a bag
// has no bounds topic, the controller's ~/parameters_in_effect holds kc and box_center.
import {{ Input }} from "./types";

export const inputs = ["{C}/parameters_in_effect", "{{X}}"];
export const output = "{SCRIPT_TOPIC}";

let kc = [NaN, NaN, NaN];
let c = [0, 0, 0];

type V = {{ x: number; y: number; z: number }};
type Out = {{ header: Input<"{{X}}">["message"]["header"]; lower: V; upper: V }};

export default function script(
  event: Input<"{C}/parameters_in_effect"> | Input<"{{X}}">,
): Out | undefined {{
  if (event.topic === "{C}/parameters_in_effect") {{
    for (const p of event.message.changed_parameters) {{
      if (p.name === "kc") kc = Array.from(p.value.double_array_value);
      if (p.name === "box_center") c = Array.from(p.value.double_array_value);
    }}
    return undefined;
  }}
  const v = (s: number): V =>
    ({{ x: c[0] + s * kc[0], y: c[1] + s * kc[1], z: c[2] + s * kc[2] }});
  return {{ header: event.message.header, lower: v(-1), upper: v(1) }};
}}
"""
BOUNDS_SCRIPT = bounds_script(f'{C}/{STATE_TOPIC}')


def _series(value: str, label: str, stamp: str, color: str | None = None) -> dict:
    s = {'value': value, 'enabled': True, 'timestampMethod': stamp, 'label': label}
    if color:
        s['color'] = color
    return s


def _plot(title: str, series: list[dict]) -> dict:
    return {'foxglovePanelTitle': title, 'paths': series, 'showXAxisLabels': True,
            'showYAxisLabels': True, 'showLegend': True, 'legendDisplay': 'floating',
            'showPlotValuesInLegend': False, 'isSynced': True, 'xAxisVal': 'timestamp',
            'sidebarDimension': 240}


def _split(ids: list, direction: str):
    """A mosaic of ``ids`` in equal parts along ``direction``."""
    if len(ids) == 1:
        return ids[0]
    half = len(ids) // 2
    return {'first': _split(ids[:half], direction), 'second': _split(ids[half:], direction),
            'direction': direction, 'splitPercentage': 100.0 * half / len(ids)}


def _grid(rows: list[list[str]]):
    return _split([_split(r, 'row') for r in rows], 'column')


def _doc(panels: dict, layout, user_nodes: dict | None = None) -> dict:
    return {'configById': panels, 'globalVariables': {}, 'userNodes': user_nodes or {},
            'playbackConfig': {'speed': 1.0}, 'layout': layout}


def _fig1_rows(stamp: str, bounds_topic: str, tau: tuple,
               vector3: bool = False) -> tuple[dict, list]:
    """Panels (a) to (d) of Fig. 1, one per axis: {id: config}, rows of ids. ``tau``: (the
    path of panel (c) for axis index i and name ax, its unit label)."""
    panels, rows = {}, []
    tau_topic, tau_label = tau
    for key, title in (('a', '({k}) x_{i}, x_d{i}, bounds [m]'), ('b', '({k}) z_{i} [m]'),
                       ('c', '({k}) tau_{i} ' + tau_label), ('d', '({k}) |W_{i}|')):
        ids = []
        for i, ax in enumerate(AXES):
            n = i + 1
            if key == 'a':
                series = [_series(state_path('task_position', ax, vector3), f'x_{n}', stamp,
                                  '#1f77b4'),
                          _series(state_path('task_reference', ax, vector3), f'x_d{n}', stamp,
                                  '#000000'),
                          _series(f'{bounds_topic}.upper.{ax}', f'c_{n} + kc_{n}', stamp,
                                  '#d62728'),
                          _series(f'{bounds_topic}.lower.{ax}', f'c_{n} - kc_{n}', stamp,
                                  '#d62728')]
            elif key == 'b':
                series = [_series(state_path('tracking_error', ax, vector3), f'z_{n}', stamp)]
            elif key == 'c':
                series = [_series(tau_topic(i, ax), f'tau_{n}', stamp)]
            else:
                series = [_series(state_path('weight_norms', ax, vector3), f'|W_{n}|', stamp)]
            pid = f'Plot!fig1{key}{n}'
            panels[pid] = _plot(title.format(k=key, i=n), series)
            ids.append(pid)
        rows.append(ids)
    return panels, rows


def _scene_3d(topics: dict, title: str) -> dict:
    return {'foxglovePanelTitle': title,
            'followTf': 'world', 'followMode': 'follow-none',
            'cameraState': {'distance': 3.0, 'perspective': True, 'phi': 55.0,
                            'thetaOffset': 45.0, 'target': [0, 0, 0],
                            'targetOffset': [0, 0, 0], 'targetOrientation': [0, 0, 0, 1],
                            'fovy': 45.0, 'near': 0.01, 'far': 5000.0},
            'scene': {}, 'transforms': {}, 'topics': topics,
            'layers': {'grid': {'visible': True, 'layerId': 'foxglove.Grid', 'size': 4,
                                'divisions': 8, 'frameId': 'world', 'position': [0, 0, 0],
                                'rotation': [0, 0, 0], 'order': 1}},
            'publish': {'type': 'point'}, 'imageMode': {}}


def live_layout() -> dict:
    """For ``live``: every series against the stamps of the samples (the server's log
    times), the view's 3D scene, its parameter panel and what came into force."""
    stamp = 'receiveTime'
    panels, rows = _fig1_rows(stamp, '/live/bounds', (lambda i, ax: state_path(
        'task_force', ax), '(task force) [N]'))
    extra = {
        'Plot!margin': _plot('barrier margin 1 - |x_i - c_i| / kc_i', [
            _series(state_path('barrier_margin', ax), f'margin_{i + 1}', stamp)
            for i, ax in enumerate(AXES)]),
        'Plot!phat': _plot('p_hat_i', [_series(state_path('robust_gains', ax),
                                               f'p_hat_{i + 1}', stamp)
                                       for i, ax in enumerate(AXES)]),
        '3D!scene': _scene_3d({'/live/scene': {'visible': True}},
                              '3D: the box, the accepted path, the end-effector trail'),
        'Parameters!gains': {'foxglovePanelTitle': 'Gains of /ibnlf_controller (set here: '
                                                   'validated by the controller)'},
        'RawMessages!changes': {'foxglovePanelTitle': 'Parameter sets in force, with their '
                                                      'first sample',
                                'topicPath': '/live/parameter_changes', 'diffEnabled': False,
                                'diffMethod': 'custom', 'diffTopicPath': '',
                                'showFullMessageForDiff': False, 'expansion': 'all'},
        'DiagnosticSummary!diag': {'foxglovePanelTitle': 'Diagnostics', 'minLevel': 0,
                                   'pinnedIds': [], 'hardwareIdFilter': '',
                                   'topicToRender': '/diagnostics', 'sortByLevel': True},
    }
    panels.update(extra)
    left = _grid(rows + [['Plot!margin', 'Plot!phat']])
    right = _split(['3D!scene', 'Parameters!gains', 'RawMessages!changes',
                    'DiagnosticSummary!diag'], 'column')
    return _doc(panels, {'first': left, 'second': right, 'direction': 'row',
                         'splitPercentage': 68.0})


def bag_layout(vector3: bool = False) -> dict:
    """For a recorded bag: the paper's Fig. 1 from the bag's own topics, against the
    samples' header stamps (sim time in a demo's bag), the markers in 3D. ``vector3``: for
    a bag with the eight older Vector3Stamped state topics."""
    stamp = 'headerStamp'
    panels, rows = _fig1_rows(stamp, SCRIPT_TOPIC, (lambda i, ax: f'/joint_states.effort[{i}]',
                                                    '(applied, joint_states effort)'),
                              vector3)
    panels['3D!markers'] = _scene_3d({f'{C}/constraint_box': {'visible': True},
                                      f'{C}/reference_path': {'visible': True}},
                                     '3D: the box and the accepted path (markers)')
    panels['RawMessages!params'] = {'foxglovePanelTitle': 'Parameter sets in force',
                                    'topicPath': f'{C}/parameters_in_effect',
                                    'diffEnabled': False, 'diffMethod': 'custom',
                                    'diffTopicPath': '', 'showFullMessageForDiff': False}
    left = _grid(rows)
    right = _split(['3D!markers', 'RawMessages!params'], 'column')
    nodes = {'ibnlf-bounds': {'name': 'ibnlf bounds from parameters_in_effect',
                              'sourceCode': bounds_script(f'{C}/task_position') if vector3
                              else BOUNDS_SCRIPT}}
    return _doc(panels, {'first': left, 'second': right, 'direction': 'row',
                         'splitPercentage': 75.0}, nodes)


def plot_paths(layout: dict) -> list[tuple[str, str, str]]:
    """(panel id, message path, timestamp method) of every plotted series."""
    return [(pid, s['value'], s['timestampMethod'])
            for pid, cfg in layout['configById'].items() if pid.startswith('Plot!')
            for s in cfg['paths']]


def write_layouts(out: Path) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, make in LAYOUTS.items():
        doc = make()
        p = out / name
        p.write_text(json.dumps(doc, indent=2, ensure_ascii=False) + '\n')
        paths.append(p)
    return paths


LAYOUTS = {'live.json': live_layout, 'bag.json': bag_layout,
           'bag-vector3.json': lambda: bag_layout(vector3=True)}


if __name__ == '__main__':
    for p in write_layouts(Path(sys.argv[1] if len(sys.argv) > 1 else 'config/foxglove')):
        print(p)
