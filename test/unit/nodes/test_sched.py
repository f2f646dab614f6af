"""realtime_priority (ibnlf_ros/nodes/sched.py): SCHED_FIFO for every thread of the process
but the interpreter's; refused with a reason naming what it needs; 0 changes nothing."""

import ctypes
import errno
import os
import threading

import pytest

from ibnlf_ros.nodes import sched

pytestmark = pytest.mark.skipif(not hasattr(os, 'sched_setscheduler'), reason='Linux only')


@pytest.fixture
def native_thread():
    """A thread the interpreter does not know: a pthread started through libc, parked on a
    pipe read until the test ends (the middleware's threads are of this kind)."""
    libc = ctypes.CDLL(None, use_errno=True)
    r, w = os.pipe()
    READ = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_void_p)

    def body(_):
        os.read(r, 1)
        return None
    # a ctypes callback runs Python, but the thread is created by pthread_create, not by
    # threading: it is not in threading.enumerate() (it becomes a dummy only if asked)
    cb = READ(body)
    tid_before = set(sched.thread_policies())
    th = ctypes.c_ulong()
    assert libc.pthread_create(ctypes.byref(th), None, cb, None) == 0
    for _ in range(1000):
        new = set(sched.thread_policies()) - tid_before
        if new:
            break
        threading.Event().wait(0.001)
    (tid,) = new
    yield tid
    os.write(w, b'x')
    libc.pthread_join(th, None)
    os.close(r)
    os.close(w)


def _fifo_allowed() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except PermissionError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def test_zero_is_off_and_out_of_range_is_refused_by_value():
    before = sched.thread_policies()
    assert sched.promote_threads(0) == (0, None)
    assert sched.thread_policies() == before
    with pytest.raises(ValueError, match=r'\[1, 99\], got 100'):
        sched.promote_threads(100)


def test_every_thread_but_the_interpreters_goes_fifo(native_thread):
    if not _fifo_allowed():
        pytest.skip('SCHED_FIFO is not permitted here')
    worker = threading.Thread(target=threading.Event().wait, args=(5.0,), daemon=True)
    worker.start()
    try:
        n, why = sched.promote_threads(7)
        assert why is None and n >= 1
        pol = sched.thread_policies()
        assert pol[native_thread] == os.SCHED_FIFO
        assert os.sched_getparam(native_thread).sched_priority == 7
        assert pol[threading.get_native_id()] == os.SCHED_OTHER      # the main thread
        assert pol[worker.native_id] == os.SCHED_OTHER               # a Python thread
    finally:
        os.sched_setscheduler(native_thread, os.SCHED_OTHER, os.sched_param(0))


def test_a_refusal_names_what_it_needs_and_changes_nothing(native_thread, monkeypatch):
    def refuse(*a):
        raise PermissionError(errno.EPERM, 'Operation not permitted')
    monkeypatch.setattr(os, 'sched_setscheduler', refuse)
    n, why = sched.promote_threads(20)
    assert n == 0
    assert 'SCHED_FIFO 20 refused (EPERM)' in why and 'CAP_SYS_NICE' in why
    assert 'running at normal priority' in why
    assert sched.thread_policies()[native_thread] == os.SCHED_OTHER


class _Log:
    def __init__(self):
        self.lines = []

    def info(self, m):
        self.lines.append(('INFO', m))

    def warning(self, m):
        self.lines.append(('WARN', m))


def test_the_nodes_say_what_was_done(monkeypatch):
    log = _Log()
    assert sched.apply_realtime_priority(0, True, log) == 0 and log.lines == []
    assert sched.apply_realtime_priority(30, False, log) == 0
    assert log.lines[-1][0] == 'INFO' and 'not applied on the python path' in log.lines[-1][1]
    monkeypatch.setattr(sched, 'promote_threads', lambda p: (0, 'SCHED_FIFO 30 refused (x)'))
    assert sched.apply_realtime_priority(30, True, log) == 0
    assert log.lines[-1] == ('WARN', 'realtime_priority 30: SCHED_FIFO 30 refused (x)')
    monkeypatch.setattr(sched, 'promote_threads', lambda p: (9, None))
    assert sched.apply_realtime_priority(30, True, log) == 9
    assert log.lines[-1][0] == 'INFO' and 'SCHED_FIFO 30 for 9 threads' in log.lines[-1][1]
