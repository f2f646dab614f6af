"""``demo --scenario SCENARIO --out DIR [--duration S]``: one scenario through the ROS nodes.

Starts the recorder, the reference, the controller and the plant (lockstep) as separate
processes, each in its own process group, waits until they are connected, runs the scenario
to its end showing progress in sim time, stops everything with SIGINT to each group, then
analyses the bag. With ``--live`` the live view (the ``live`` node, docs/live.md) serves the
run to the Foxglove app on 127.0.0.1:8765 (``--live-host``, ``--live-port``). DIR/bag/
holds the rosbag2 directory; DIR/ the report (metrics.json, figure.png) and DIR/logs/ the
nodes' output.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from .core.errors import ScenarioError
from .nodes.reference_node import PRELOAD
from .scenario import load_scenario

__all__ = ['main', 'Launcher']


def _exe(name: str) -> list[str]:
    """The installed executable lib/ibnlf_ros/<name> beside this one, else the module."""
    here = Path(sys.argv[0]).resolve().parent
    cand = here / name
    if cand.is_file() and os.access(cand, os.X_OK):
        return [str(cand)]
    modules = {'controller': 'ibnlf_ros.nodes.controller_node', 'plant': 'sim_plant.plant_node',
               'reference': 'ibnlf_ros.nodes.reference_node', 'record': 'ibnlf_ros.bag.record',
               'live': 'ibnlf_ros.live.node'}
    return [sys.executable, '-m', modules[name]]


class Launcher:
    """Child processes, each in its own process group; stopped with SIGINT to the group."""

    def __init__(self, logdir: Path, env: dict) -> None:
        self.logdir = logdir
        self.env = env
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs = []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.logdir / f'{name}.log', 'w')
        self._logs.append(log)
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=self.env,
                             start_new_session=True)
        self.procs[name] = p
        (self.logdir / 'pids.json').write_text(json.dumps(
            {n: q.pid for n, q in self.procs.items()}) + '\n')
        return p

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def stop(self, name: str, timeout: float = 10.0) -> int | None:
        p = self.procs.get(name)
        if p is None:
            return None
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if p.poll() is not None:
                break
            try:
                os.killpg(p.pid, sig)
            except ProcessLookupError:
                break
            try:
                p.wait(wait)
            except subprocess.TimeoutExpired:
                print(f'demo: {name} did not stop on {sig.name}', file=sys.stderr)
        return p.poll()

    def peak_rss_mb(self) -> dict:
        """Peak resident memory (VmHWM) of each running child, in MiB."""
        out = {}
        for name, p in self.procs.items():
            try:
                for line in Path(f'/proc/{p.pid}/status').read_text().splitlines():
                    if line.startswith('VmHWM:'):
                        out[name] = int(line.split()[1]) / 1024.0
            except OSError:
                pass
        return out

    def stop_all(self) -> dict:
        codes = {name: self.stop(name) for name in reversed(list(self.procs))}
        for log in self._logs:
            log.close()
        return codes

    def tail(self, name: str, n: int = 15) -> str:
        try:
            return ''.join((self.logdir / f'{name}.log').read_text().splitlines(True)[-n:])
        except OSError:
            return ''


def plant_summary(log: str) -> dict:
    """The plant's JSON summary line ('plant summary: {...}'), or {} when there is none."""
    for line in reversed(log.splitlines()):
        if line.startswith('plant summary: '):
            try:
                return json.loads(line[len('plant summary: '):])
            except ValueError:
                return {}
    return {}


def _wait(pred, timeout: float, what: str, spin) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise TimeoutError(f'timed out after {timeout:g} s waiting for {what}')
        spin(0.05)


def run_demo(scenario: str, out: Path, duration: float | None = None,
             startup_timeout: float = 60.0, stall_timeout: float = 60.0,
             live: dict | None = None, state_vector_topics: bool = False,
             hot_path: str | None = None) -> dict:
    """``live``: None, or the live view's {'host', 'port', 'wait_clients'}; with
    ``wait_clients`` N > 0 the run starts once N clients have subscribed to it.
    ``state_vector_topics``: the controller also publishes the eight older Vector3Stamped
    state topics (the bag then holds both forms). ``hot_path``: the controller's and the
    plant's ``hot_path`` parameter (python, compiled or auto); None: the scenario's, else
    the nodes' default (auto)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    sc = load_scenario(scenario, duration)
    bag = out / 'bag'
    if bag.exists():
        raise FileExistsError(f'{bag} already exists; choose a new --out directory')
    logdir = out / 'logs'
    logdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('ROS_LOG_DIR', str(logdir / 'ros'))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    params = str(sc.path.resolve())
    dur = f'duration:={sc.duration!r}'
    L = Launcher(logdir, env)

    rclpy.init(args=['demo'])
    node = rclpy.create_node('ibnlf_demo')
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    state = {'t': 0.0, 'ref': False, 'diag': '', 'matched': 0, 'live_url': None,
             'live_clients': 0}

    def on_diag(m):
        # progress from the plant's 1 Hz diagnostics: a /clock subscriber here would let
        # the plant start before the recorder is matched on /clock (wait_for_subscribers)
        for st in m.status:
            if st.name.startswith('plant'):
                for kv in st.values:
                    if kv.key == 'sim_time':
                        state['t'] = float(kv.value)
            if st.name.startswith('ibnlf_controller'):
                state['diag'] = st.message
                for kv in st.values:
                    if kv.key == 'reference_active' and kv.value == 'True':
                        state['ref'] = True
                    if kv.key == 'outputs_matched':
                        state['matched'] = int(kv.value)
            if st.name.startswith('ibnlf_live'):
                for kv in st.values:
                    if kv.key == 'url':
                        state['live_url'] = kv.value
                    if kv.key == 'subscribed_clients':
                        state['live_clients'] = int(kv.value)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    spin = lambda s: ex.spin_once(timeout_sec=s)  # noqa: E731
    t_wall0 = time.monotonic()
    result = {'scenario': sc.name, 'bag': str(bag), 'out': str(out)}
    try:
        print(f'demo: scenario {sc.name} ({sc.path}), {sc.duration:g} s sim time; logs in '
              f'{logdir}', file=sys.stderr)
        L.start('record', [*_exe('record'), '-o', str(bag)])
        _wait(lambda: 'recorder' in node.get_node_names() or not L.alive('record'),
              startup_timeout, 'the recorder', spin)
        if not L.alive('record'):
            raise RuntimeError('the recorder exited at start:\n' + L.tail('record'))
        # The controller computes from the state stamps alone, so it needs no /clock; the
        # reference needs it only when the run outlasts what it sends at start-up. Every
        # Python subscriber of a 1 kHz /clock costs a core's worth of executor time.
        sim = 'true' if sc.duration > PRELOAD else 'false'
        L.start('reference', [*_exe('reference'), '--ros-args', '--params-file', params,
                              '-p', dur, '-p', f'use_sim_time:={sim}'])
        # state_timeout 5 s: in lockstep no state means the simulation paused (the plant
        # waits up to about 3 s for its readers' acknowledgements at the end, or for a
        # stalled recorder), not a stale arm; 1 s gave one spurious stale-state ERROR per run
        L.start('controller', [*_exe('controller'), '--ros-args', '--params-file', params,
                               '-p', 'state_decimation:=1', '-p', 'state_timeout:=5.0',
                               '-p', 'lossless_outputs:=true', '-p',
                               f'state_vector_topics:={str(state_vector_topics).lower()}',
                               *(['-p', f'hot_path:={hot_path}'] if hot_path else [])])
        _wait(lambda: state['ref'] or not L.alive('controller'), startup_timeout,
              'the controller to accept the reference', spin)
        if not L.alive('controller'):
            raise RuntimeError('the controller exited at start:\n' + L.tail('controller'))
        # the recorder must be matched on every controller output before the run starts
        # (matched at the controller's writers, as its diagnostics report; a subscription
        # in this node's graph can come before the match, and then the first samples go
        # to nobody)
        _wait(lambda: state['matched'] >= 1 or not L.alive('controller'), startup_timeout,
              'the recorder to be matched on the controller outputs', spin)
        if live is not None:
            _start_live(L, live, state, startup_timeout, spin)
            result['live_url'] = state['live_url']
        L.start('plant', [*_exe('plant'), '--ros-args', '--params-file', params, '-p', dur,
                          '-p', 'wait_for_subscribers:=2', '-p', 'start_delay:=0.5',
                          *(['-p', f'hot_path:={hot_path}'] if hot_path else [])])
        print('demo: all nodes up; running', file=sys.stderr)
        t_run0 = time.monotonic()
        last_print, last_t, last_progress = 0.0, -1.0, time.monotonic()
        while L.alive('plant'):
            spin(0.05)
            now = time.monotonic()
            if state['t'] != last_t:
                last_t, last_progress = state['t'], now
            elif now - last_progress > stall_timeout:
                raise RuntimeError(f'no progress in sim time for {stall_timeout:g} s at t = '
                                   f'{state["t"]:.3f} s; plant log:\n' + L.tail('plant'))
            if now - last_print >= 1.0:
                last_print = now
                rtf = state['t'] / max(now - t_run0, 1e-9)
                print(f'\r  sim time {state["t"]:7.3f} / {sc.duration:g} s '
                      f'({100 * state["t"] / sc.duration:5.1f} %, real-time factor {rtf:.2f})',
                      end='', file=sys.stderr, flush=True)
        run_wall = time.monotonic() - t_run0
        print(f'\r  sim time {state["t"]:7.3f} / {sc.duration:g} s (100.0 %)' + ' ' * 24,
              file=sys.stderr)
        if L.procs['plant'].returncode != 0:
            raise RuntimeError(f'the plant failed (exit {L.procs["plant"].returncode}):\n' +
                               L.tail('plant'))
        for _ in range(10):          # let the last messages reach the recorder
            spin(0.05)
        summary = plant_summary((logdir / 'plant.log').read_text())
        result.update(sim_time=summary.get('sim_time', state['t']), run_wall=run_wall,
                      real_time_factor=summary.get('sim_time', state['t']) / run_wall,
                      plant=summary)
    finally:
        result['peak_rss_mb'] = L.peak_rss_mb()
        (logdir / 'rss.json').write_text(json.dumps(result['peak_rss_mb']) + '\n')
        codes = L.stop_all()
        result['exit_codes'] = codes
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    result['wall'] = time.monotonic() - t_wall0
    return result


def _start_live(L: Launcher, live: dict, state: dict, timeout: float, spin) -> None:
    """The live node, after the recorder is matched (its subscriptions must not count as
    the recorder's); waits for its server and, if asked, for its clients."""
    L.start('live', [*_exe('live'), '--host', str(live.get('host', '127.0.0.1')),
                     '--port', str(live.get('port', 8765))])
    _wait(lambda: state['live_url'] is not None or not L.alive('live'), timeout,
          'the live view', spin)
    if not L.alive('live'):
        raise RuntimeError('the live view exited at start:\n' + L.tail('live'))
    print(f'demo: live view on {state["live_url"]}: in Foxglove, Open connection > Foxglove '
          'WebSocket (docs/live.md)', file=sys.stderr, flush=True)
    n = int(live.get('wait_clients', 0))
    if n > 0:
        print(f'demo: waiting for {n} live client(s) to subscribe', file=sys.stderr,
              flush=True)
        _wait(lambda: state['live_clients'] >= n or not L.alive('live'), timeout,
              f'{n} live client(s)', spin)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='demo', description=__doc__.split('\n\n')[0])
    ap.add_argument('--scenario', default='paper',
                    help='paper, tuned, panda (a 7-joint Panda from its URDF), or a scenario '
                         'YAML path')
    ap.add_argument('--out', type=Path, default=None,
                    help='output directory (default results/<scenario>-<time>)')
    ap.add_argument('--duration', type=float, default=None, help='override the duration [s]')
    ap.add_argument('--live', action='store_true',
                    help='serve the run live to the Foxglove app (docs/live.md)')
    ap.add_argument('--live-host', default='127.0.0.1',
                    help='address of the live view (default 127.0.0.1; another one lets '
                         'anyone who reaches it watch and set gains)')
    ap.add_argument('--live-port', type=int, default=8765,
                    help='port of the live view (default 8765; 0: any free port)')
    ap.add_argument('--live-wait', type=int, default=0, metavar='N',
                    help='with --live: start the run once N clients subscribed (default 0)')
    ap.add_argument('--state-vector-topics', action='store_true',
                    help='the controller also publishes the eight older Vector3Stamped '
                    'state topics beside ~/controller_state (the bag holds both forms)')
    ap.add_argument('--hot-path', choices=('python', 'compiled', 'auto'), default=None,
                    help="the 1 kHz paths of the controller and the plant (docs/parameters.md: "
                    "hot_path); default the scenario's, else the nodes' default, auto")
    a = ap.parse_args(argv)
    if not 0 <= a.live_port <= 65535:
        ap.error(f'--live-port must be in [0, 65535], got {a.live_port}')
    if a.live_wait < 0:
        ap.error(f'--live-wait must be >= 0, got {a.live_wait}')
    live = ({'host': a.live_host, 'port': a.live_port, 'wait_clients': a.live_wait}
            if a.live else None)
    out = a.out or Path('results') / f'{Path(a.scenario).stem}-{time.strftime("%Y%m%d-%H%M%S")}'
    try:
        res = run_demo(a.scenario, out, a.duration, live=live,
                       state_vector_topics=a.state_vector_topics, hot_path=a.hot_path)
    except (ScenarioError, FileExistsError) as exc:
        print(f'demo: {exc}', file=sys.stderr)
        return 2
    except (RuntimeError, TimeoutError) as exc:
        print(f'\ndemo: failed: {exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('\ndemo: interrupted; nodes stopped', file=sys.stderr)
        return 130
    bad = {k: v for k, v in res['exit_codes'].items() if v not in (0, None)}
    if bad:
        print(f'demo: warning: nodes exited with {bad}', file=sys.stderr)
    from .analysis.analyze import analyze
    from .analysis.report import format_table
    from .bag.reader import BagInputError
    try:
        an = analyze([res['bag']], out, scenario=res['scenario'])
    except BagInputError as exc:
        print(f'demo: analysis failed: {exc}', file=sys.stderr)
        return 1
    metrics = an['items'][0]
    print(format_table(metrics))
    print(f'demo: {res["sim_time"]:.3f} s of sim time in {res["run_wall"]:.1f} s wall '
          f'(real-time factor {res["real_time_factor"]:.2f}); total {res["wall"]:.1f} s')
    rss = ', '.join(f'{k} {v:.0f}' for k, v in res.get('peak_rss_mb', {}).items())
    print(f'demo: peak memory [MiB]: {rss}')
    print(f'demo: bag    {res["bag"]}')
    print(f'demo: report {out / "metrics.json"}, {out / "figure.png"}')
    missing = incomplete_topics(res['bag'], res.get('plant', {}))
    if missing:
        print('demo: THE BAG IS INCOMPLETE (a lockstep run loses nothing by construction): ' +
              '; '.join(f'{t} has {got} of {want}' for t, (got, want) in missing.items()),
              file=sys.stderr)
        return 1
    if metrics.get('violations', 0) > 0:
        ratio = ', '.join(f'{v:.3f}' for v in metrics['max_abs_x_over_kc'])
        print('*' * 78 + f'\nLEFT THE BOX: {metrics["violations"]} samples with |x_i| >= kc_i; '
              f'max |x|/kc = [{ratio}]\n' + '*' * 78, file=sys.stderr)
        return 4
    return 0


def incomplete_topics(bag, plant: dict) -> dict:
    """Topics of a lockstep run with fewer messages in the bag than the plant sent:
    {topic: (in the bag, expected)}. One state per step plus the first, and one answer
    and one ~/controller_state for each (state_decimation 1, as the demo runs); the eight
    older state topics too if the bag has any of them (state_vector_topics)."""
    if plant.get('mode') != 'lockstep' or 'steps' not in plant:
        return {}
    from .bag.reader import bag_counts
    from .state_layout import STATE_TOPIC, STATE_TOPICS
    states = int(plant['steps']) + 1
    want = {t: states for t in ('/joint_states', '/clock', '/plant/end_effector',
                                '/effort_controller/commands',
                                f'/ibnlf_controller/{STATE_TOPIC}')}
    counts = bag_counts(bag)
    vectors = [f'/ibnlf_controller/{t}' for t in STATE_TOPICS]
    if any(t in counts for t in vectors):
        want.update({t: states for t in vectors})
    return {t: (counts.get(t, 0), n) for t, n in want.items() if counts.get(t, 0) < n}


if __name__ == '__main__':
    sys.exit(main())
