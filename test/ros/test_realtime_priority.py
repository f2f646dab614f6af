"""realtime_priority on the real nodes (ibnlf_ros/nodes/sched.py): with the compiled paths,
the controller's and the plant's C threads and the middleware's threads run SCHED_FIFO at
the priority asked for, the interpreter's main thread stays SCHED_OTHER, and each node says
so; on the python path nothing changes and the node says why."""

import os
import time

import pytest
from rosutil import Procs, new_domain, require_install

from ibnlf_ros.nodes.sched import thread_policies

pytestmark = [pytest.mark.ros]


def _fifo_allowed() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except PermissionError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@pytest.fixture
def procs(tmp_path):
    require_install()
    p = Procs(tmp_path, new_domain())
    yield p
    p.stop_all()


def _wait_log(procs, name, text, timeout=60.0):
    end = time.monotonic() + timeout
    while text not in procs.log(name):
        assert procs.procs[name].poll() is None, procs.log(name)
        assert time.monotonic() < end, f'no {text!r} in the {name} log:\n{procs.log(name)}'
        time.sleep(0.05)
    return procs.log(name)


def test_compiled_nodes_run_their_loop_threads_fifo(procs):
    if not _fifo_allowed():
        pytest.skip('SCHED_FIFO is not permitted here')
    ctl = procs.start('controller', 'controller', '--ros-args', '-p', 'hot_path:=compiled',
                      '-p', 'realtime_priority:=6')
    plant = procs.start('plant', 'plant', '--ros-args', '-p', 'hot_path:=compiled',
                        '-p', 'realtime_priority:=7', '-p', 'mode:=realtime',
                        '-p', 'duration:=600.0', '-p', 'wait_for_subscribers:=1')
    for name, proc, prio in (('controller', ctl, 6), ('plant', plant, 7)):
        _wait_log(procs, name, f'realtime_priority {prio}: SCHED_FIFO {prio} for ')
        pol = thread_policies(proc.pid)
        assert pol[proc.pid] == os.SCHED_OTHER, (name, pol)         # the interpreter's
        fifo = [t for t, p in pol.items() if p == os.SCHED_FIFO]
        assert len(fifo) >= 2, (name, pol)       # the C thread and the middleware's
        assert {os.sched_getparam(t).sched_priority for t in fifo} == {prio}
    # the loop runs: the plant ticks and the controller answers (its commands are counted)
    _wait_log(procs, 'plant', 'starting: ')


def test_the_python_path_changes_nothing_and_says_why(procs):
    ctl = procs.start('controller', 'controller', '--ros-args', '-p', 'hot_path:=python',
                      '-p', 'realtime_priority:=6')
    _wait_log(procs, 'controller', 'realtime_priority 6: not applied on the python path')
    assert set(thread_policies(ctl.pid).values()) == {os.SCHED_OTHER}
