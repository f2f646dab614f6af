"""Entry points of the node executables (``ros2 run ibnlf_ros <name>``).

Importing rclpy and numpy takes about a second. A SIGINT or SIGTERM in that time is noted
here and the process ends with status 0 and no traceback as soon as the imports are done
(raising from the handler instead would interrupt rclpy's C extension mid-import, which
rclpy reports as an ImportError); from then on ``hotpath.run_node`` takes over: the node
finishes its sample and stops cleanly. So this module imports nothing heavy before its
handlers are in place. Before it runs at all, for the first ~50 ms while Python starts and
the console-script wrapper reads the package metadata, a signal has Python's default effect.
"""

from __future__ import annotations

import importlib
import signal

__all__ = ['controller', 'plant', 'reference', 'record', 'play', 'live', 'early_signals']

early_signals: list[int] = []    # SIGINT/SIGTERM seen before the node's own handlers


def _early_stop(signum, frame):
    early_signals.append(signum)


def _run(module: str) -> int:
    signal.signal(signal.SIGINT, _early_stop)
    signal.signal(signal.SIGTERM, _early_stop)
    main = importlib.import_module(module).main
    if early_signals:
        return 0
    return main()


def controller() -> int:
    return _run('ibnlf_ros.nodes.controller_node')


def plant() -> int:
    return _run('sim_plant.plant_node')


def reference() -> int:
    return _run('ibnlf_ros.nodes.reference_node')


def record() -> int:
    return _run('ibnlf_ros.bag.record')


def play() -> int:
    return _run('ibnlf_ros.bag.play')


def live() -> int:
    return _run('ibnlf_ros.live.node')
